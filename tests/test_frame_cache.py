"""The frame-latent cache: bounded in entries and bytes, least recently used out, keyed by pixels and
the encoder's scope; plans with it are bit-identical to plans without; a sliding window encodes one
frame per plan; a Drive session's cache is dropped with it; bad frames never enter."""

import queue

import grpc
import numpy as np
import pytest
import torch
from test_server import FAST, TIMEOUT, ServerThread, goal, obs, patched, tiny_model

from hydra_client._proto import hydra_pb2 as pb
from hydra_server.planning import (
    DiscreteLatentPlanner,
    DLPConfig,
    FrameCache,
    FrameCacheConfig,
    Goal,
    History,
)
from hydra_server.planning.frame_cache import encoder_scope, frame_digest
from hydra_server.planning.frame_latents import batch_invariant, history_latents
from hydra_server.planning.sampling import SamplingPathFollower
from hydra_server.serving.frame_caches import FrameCaches


def _latent(value: float, n: int = 4) -> torch.Tensor:
    return torch.full((n,), float(value))  # n float32 = 4n bytes


def _counting(model):
    """Patch model.encode_images to count the frames the VAE encodes and its calls: returns
    (context, counter)."""
    counter = {"frames": 0, "calls": 0}

    def wrap(fn):
        def counted(images):
            counter["frames"] += images.shape[0] * images.shape[1]
            counter["calls"] += 1
            return fn(images)
        return counted
    return patched(model, "encode_images", wrap), counter


# --- the cache itself ------------------------------------------------------------------------------
@pytest.mark.parametrize("field", ["max_frames", "max_bytes", "max_robots"])
@pytest.mark.parametrize("bad", [-1, 1.5, True, None])
def test_config_names_the_bad_field(field, bad):
    with pytest.raises(ValueError, match=f"frame_cache.{field}="):
        FrameCacheConfig(**{field: bad})


def test_bounded_in_entries_least_recently_used_first_out():
    cache = FrameCache(FrameCacheConfig(max_frames=3))
    for i in range(3):
        cache.put(("k", i), _latent(i))
    assert cache.get(("k", 0)) is not None  # 0 is now the most recently used
    cache.put(("k", 3), _latent(3))
    assert len(cache) == 3 and cache.get(("k", 1)) is None  # 1 was the least recently used
    assert all(cache.get(("k", i)) is not None for i in (0, 2, 3))
    cache.put(("k", 2), _latent(20))  # replacing a key keeps one entry
    assert len(cache) == 3 and float(cache.get(("k", 2))[0]) == 20.0


def test_bounded_in_bytes():
    cache = FrameCache(FrameCacheConfig(max_frames=100, max_bytes=40))
    for i in range(5):
        cache.put(i, _latent(i))  # 16 bytes each: two fit
    assert len(cache) == 2 and cache.nbytes == 32 and cache.get(3) is not None and cache.get(4) is not None
    cache.put("big", _latent(0.0, n=11))  # 44 bytes, larger than the whole bound: not kept, nothing dropped
    assert cache.get("big") is None and len(cache) == 2
    view = torch.zeros(100)[:4]  # a view of a larger tensor is copied, not kept pinning it
    cache.put("view", view)
    assert cache.get("view").untyped_storage().nbytes() == 16 and cache.nbytes <= 40
    cache.clear()
    assert len(cache) == 0 and cache.nbytes == 0


def test_off_keeps_nothing():
    cache = FrameCache(FrameCacheConfig(max_frames=0))
    cache.put(1, _latent(1))
    assert len(cache) == 0
    caches = FrameCaches(FrameCacheConfig(max_frames=0))
    assert caches.session() is None and caches.for_robot("r1") is None


def test_unary_caches_per_robot_bounded_and_none_without_an_id():
    caches = FrameCaches(FrameCacheConfig(max_robots=2))
    a, b = caches.for_robot("a"), caches.for_robot("b")
    assert a is not b and caches.for_robot("a") is a  # "a" is now the most recently planned
    caches.for_robot("c")
    assert caches.robots == 2 and caches.for_robot("a") is a and caches.for_robot("b") is not b
    assert caches.for_robot("") is None  # anonymous calls share nothing
    assert caches.session() is not caches.session()  # every Drive session its own


def test_keys_follow_pixels_and_the_encoder_scope():
    model = tiny_model()
    img = torch.zeros(3, 16, 16, dtype=torch.uint8)
    assert frame_digest(img) == frame_digest(img.clone())
    assert frame_digest(img) != frame_digest(img.float())  # the dtype is part of the pixels
    other = img.clone()
    other[0, 0, 0] = 1
    assert frame_digest(img) != frame_digest(other)
    # A decoded frame is a permuted (H, W, 3) view; its digest is the (3, H, W) frame's.
    hwc = torch.from_numpy(np.ascontiguousarray(other.permute(1, 2, 0).numpy()))
    assert frame_digest(hwc.permute(2, 0, 1)) == frame_digest(other)
    scope = encoder_scope(model)
    assert encoder_scope(model) == scope
    assert encoder_scope(tiny_model()) != scope  # another VAE
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert encoder_scope(model) != scope  # another precision
    model.vae.load_state_dict(model.vae.state_dict())  # the same module, weights written in place
    assert encoder_scope(model) != scope


# --- plans ---------------------------------------------------------------------------------------
def _window(config, frames: torch.Tensor, t: int, valid: torch.Tensor | None = None) -> History:
    K = config.context_length
    return History(poses=torch.zeros(K, 3), actions=torch.full((K, 2), 0.3), images=frames[t - K + 1:t + 1].clone(),
                   image_valid=valid)


@pytest.fixture(scope="module")
def model():
    m = tiny_model()
    with torch.inference_mode():
        assert batch_invariant(m, "cpu")  # checked once per encoder scope: before any frame is counted
    return m


@pytest.fixture(scope="module")
def frames(model):
    S = model.config.image_size
    return (torch.rand(8, 3, S, S, generator=torch.Generator().manual_seed(0)) * 255).to(torch.uint8)


def test_frames_encoded_together_get_the_bits_each_gets_alone(model, frames):
    # One VAE call for the history, and the latent a frame gets never depends on its company,
    # which is what makes a cached latent equal a fresh one.
    K = model.config.context_length
    ctx, vae = _counting(model)
    with torch.inference_mode():
        with ctx:
            lat, counts = history_latents(model, frames[:K], None, "cpu")
        assert vae == {"frames": K, "calls": 1}
        alone = torch.cat([model.encode_images(frames[k:k + 1][None].float() / 255)[0] for k in range(K)])
    assert torch.equal(lat, alone) and (counts.encoded, counts.cached) == (K, 0)


def test_the_small_presets_vae_is_batch_invariant_on_the_cpu():
    # The small preset's VAE: for a batch of one torch would pick its own im2col kernel for some
    # of these convolutions, a few ULPs off oneDNN's; the encoder runs them on one kernel.
    from hydra_server.model import HydraModel, get_preset

    torch.manual_seed(0)
    m = HydraModel(get_preset("small")).eval()
    x = torch.rand(4, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    with torch.inference_mode():
        together = m.vae.encode(x)
        assert all(torch.equal(m.vae.encode(x[k:k + 1])[0], together[k]) for k in range(4))
        assert batch_invariant(m, "cpu")
    # The same parameters and state-dict keys as a plain AutoencoderKL of the same config.
    from diffusers import AutoencoderKL

    plain = AutoencoderKL(**m.config.vae.diffusers_kwargs(m.config.image_size))
    assert type(m.vae.autoencoder.encoder.conv_in) is not torch.nn.Conv2d  # the encoder's own convolution
    assert {k: v.shape for k, v in m.vae.autoencoder.state_dict().items()} == \
        {k: v.shape for k, v in plain.state_dict().items()}


def test_a_vae_whose_bits_depend_on_the_batch_encodes_one_frame_per_call(frames):
    fresh = tiny_model()  # its own encoder scope: checked anew

    calls = []

    def batch_dependent(fn):  # as a kernel chosen by batch size would: the last bits move with n
        def encode(images):
            calls.append(images.shape[1])
            return fn(images) + 1e-6 * (images.shape[1] > 1)
        return encode
    K = fresh.config.context_length
    with patched(fresh, "encode_images", batch_dependent), torch.inference_mode():
        assert not batch_invariant(fresh, "cpu")
        calls.clear()
        lat, counts = history_latents(fresh, frames[:K], None, "cpu")
        assert calls == [1] * K and counts.encoded == K
        alone = torch.cat([fresh.encode_images(frames[k:k + 1][None].float() / 255)[0] for k in range(K)])
    assert torch.equal(lat, alone)


def test_a_frame_repeated_in_the_history_is_encoded_once(model, frames):
    K = model.config.context_length
    images = torch.cat([frames[:1], frames[:K - 1]])  # frame 0 twice
    cache = FrameCache()
    ctx, vae = _counting(model)
    with ctx, torch.inference_mode():
        lat, counts = history_latents(model, images, None, "cpu", cache=cache)
    assert vae["frames"] == K - 1 and (counts.encoded, counts.cached) == (K - 1, 1) and len(cache) == K - 1
    assert torch.equal(lat[0], lat[1])


@pytest.mark.parametrize("planner", ["dlp", "sampling"])
def test_cached_plans_are_bit_identical_and_a_sliding_window_encodes_one_frame(model, frames, planner):
    K = model.config.context_length
    p = (DiscreteLatentPlanner(model, DLPConfig(iterations=2, candidates=5)) if planner == "dlp"
         else SamplingPathFollower(model))
    g = Goal(position=[2.0, 0.4], path=torch.tensor([[1.0, 0.1], [2.0, 0.4]]))
    cache = FrameCache()
    ctx, vae = _counting(model)
    with ctx:
        for t in range(K - 1, len(frames)):
            before = vae["frames"]
            cold = p.plan(_window(model.config, frames, t), g, generator=torch.Generator().manual_seed(t))
            assert vae["frames"] - before == K
            before = vae["frames"]
            warm = p.plan(_window(model.config, frames, t), g, generator=torch.Generator().manual_seed(t),
                          frame_cache=cache)
            expected = K if t == K - 1 else 1  # the first window fills the cache; then one new frame a plan
            assert vae["frames"] - before == expected
            assert (warm.timing["vae_frames_encoded"], warm.timing["vae_frames_cached"]) == (expected, K - expected)
            assert (cold.timing["vae_frames_encoded"], cold.timing["vae_frames_cached"]) == (K, 0)
            for name in ("actions", "poses", "candidate_poses", "candidate_costs", "pose_codes", "action_codes"):
                assert np.array_equal(getattr(cold, name), getattr(warm, name)), name
            assert cold.cost_terms == warm.cost_terms


def test_missing_frames_are_not_encoded(model, frames):
    K = model.config.context_length
    valid = torch.tensor([False] + [True] * (K - 1))
    p = DiscreteLatentPlanner(model, DLPConfig(iterations=1, candidates=3))
    plans = []
    ctx, vae = _counting(model)
    with ctx:
        for masked in (0, K):  # only the masked frame's pixels differ: the plan does not see them
            images = torch.cat([frames[masked:masked + 1], frames[1:K]])
            h = History(poses=torch.zeros(K, 3), actions=torch.full((K, 2), 0.3), images=images, image_valid=valid)
            plans.append(p.plan(h, Goal(position=[2.0, 0.0]), generator=torch.Generator().manual_seed(0)))
    assert vae["frames"] == 2 * (K - 1) and plans[0].timing["vae_frames_encoded"] == K - 1
    assert np.array_equal(plans[0].candidate_costs, plans[1].candidate_costs)


def test_a_non_finite_latent_is_not_kept(model, frames):
    K = model.config.context_length
    cache = FrameCache()

    def nan(fn):
        return lambda images: torch.full_like(fn(images), float("nan"))
    with patched(model, "encode_images", nan), torch.inference_mode():
        _, counts = history_latents(model, frames[:K], None, "cpu", cache=cache)
    assert counts.encoded == K and len(cache) == 0
    with pytest.raises(ValueError, match="history.image_digests"):
        History(poses=torch.zeros(K, 3), actions=torch.zeros(K, 2), images=frames[:K], image_digests=(b"x",))


# --- the server ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def srv(model):
    s = ServerThread(model)
    yield s
    s.close()


def _frames_counter(srv) -> dict[str, float]:
    m = srv.server.metrics.frame_cache_frames
    return {r: m.labels(result=r)._value.get() for r in ("hit", "miss")}


def test_drive_session_encodes_one_frame_a_plan_and_drops_its_cache(srv, model):
    K, n = model.config.context_length, 6
    made = []
    caches = srv.server.service.pipeline.frame_caches
    original = caches.session
    caches.session = lambda: made.append(original()) or made[-1]
    answered: queue.Queue = queue.Queue()

    def requests():  # one observation per plan, so none is superseded and each plan adds one frame
        yield pb.DriveRequest(config=pb.DriveConfig(options=FAST, robot_id="r-cache"))
        yield pb.DriveRequest(goal=goal())
        for i in range(n):
            yield pb.DriveRequest(observation=obs(1.0 + 0.25 * i, x=0.1 * i, seed=i))
            answered.get(timeout=TIMEOUT)

    ctx, vae = _counting(model)
    per_plan, counter = [], []
    try:
        with ctx:
            before = vae["frames"]
            for r in srv.stub.Drive(requests(), timeout=TIMEOUT):
                per_plan.append(vae["frames"] - before)
                counter.append(_frames_counter(srv))
                before = vae["frames"]
                answered.put(r)
    finally:
        caches.session = original
    assert len(per_plan) == n and per_plan == [1] * n  # padding frames are not encoded; then one new frame each
    assert counter[-1]["hit"] - counter[0]["hit"] == sum(min(i, K - 1) for i in range(1, n))
    assert len(made) == 1 and len(made[0]) == 0  # dropped with the session
    assert caches.for_robot("r-cache") is not None and len(caches.for_robot("r-cache")) == 0  # not the unary one


def test_unary_plans_share_their_robots_frames_and_bad_frames_never_enter(srv, model):
    K = model.config.context_length
    caches = srv.server.service.pipeline.frame_caches
    hist = [obs(10.0 + 0.25 * i, x=0.1 * i, seed=100 + i) for i in range(K + 1)]
    ctx, vae = _counting(model)
    with ctx:
        srv.stub.Plan(pb.PlanRequest(history=hist[:K], goal=goal(), options=FAST, robot_id="r-unary"),
                      timeout=TIMEOUT)
        assert vae["frames"] == K
        srv.stub.Plan(pb.PlanRequest(history=hist[1:], goal=goal(), options=FAST, robot_id="r-unary"),
                      timeout=TIMEOUT)
        assert vae["frames"] == K + 1  # K - 1 frames shared with the robot's previous call
        srv.stub.Plan(pb.PlanRequest(history=hist[1:], goal=goal(), options=FAST), timeout=TIMEOUT)
        assert vae["frames"] == 2 * K + 1  # no robot id: nothing shared
    assert len(caches.for_robot("r-unary")) == K + 1
    bad = [obs(20.0, seed=7), obs(20.25, seed=8)]
    bad[1].image.encoded = bad[1].image.encoded[:40]  # truncated JPEG
    with pytest.raises(grpc.RpcError) as e:
        srv.stub.Plan(pb.PlanRequest(history=bad, goal=goal(), options=FAST, robot_id="r-bad"), timeout=TIMEOUT)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert len(caches.for_robot("r-bad")) == 0


def test_the_server_flag_turns_it_off():
    from hydra_server.serving.cli import _config
    from hydra_server.serving.cli import _parser as build_parser

    base = ["--checkpoint", "demo", "--port", "0"]
    assert _config(build_parser().parse_args(base)).frame_cache == FrameCacheConfig()
    assert not _config(build_parser().parse_args([*base, "--frame-cache-frames", "0"])).frame_cache.enabled
    assert f"default {FrameCacheConfig.max_frames};" in " ".join(build_parser().format_help().split())
