"""The continuous baselines (CEM the NWM way, MPPI the VertiFormer way), Imagine, and hydra-bench."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from hydra_server.planning import CodeConstraints, CodeMotionTable, Deadline, Goal, History
from hydra_server.planning.action_box import ActionBox
from hydra_server.planning.cem import CEMConfig, CEMPlanner
from hydra_server.planning.context import PlanningContext
from hydra_server.planning.costs import visual_entropy, visual_quantisation_error
from hydra_server.planning.imagine import ImaginedFrame, imagine
from hydra_server.planning.mppi import MPPIConfig, MPPIPlanner

NFE = 2  # visual flow-head steps in tests: the count, not the quality, is under test


@pytest.fixture
def history(tiny_batch):
    b = tiny_batch
    return History(poses=b["hist_poses"][0], actions=b["hist_actions"][0], latents=b["hist_latents"][0])


@pytest.fixture
def model(tiny_model):
    """The tiny model with its action embedding boosted 10x: an untrained decoder barely reacts
    to its conditions, so without this most candidates quantise to the same codes and every
    ranking below would be a tie."""
    with torch.no_grad():
        tiny_model.tokenizer.action_embed.weight.mul_(10.0)
        tiny_model.tokenizer.action_embed.bias.mul_(10.0)
    return tiny_model


def _goal(**kw):
    return Goal(position=[2.0, 0.5], **kw)


def _count(monkeypatch, model, name):
    """Wrap model.<name>; record the leading (candidate) dim of every call."""
    calls = []
    orig = getattr(model, name)

    def wrapped(x, *a, **k):
        calls.append(x.shape[0])
        return orig(x, *a, **k)

    monkeypatch.setattr(model, name, wrapped)
    return calls


def _finite(plan):
    for a in (plan.actions, plan.poses, plan.candidate_poses, plan.candidate_costs):
        assert np.isfinite(a).all()
    assert all(np.isfinite(v) for v in plan.cost_terms.values())


# --- configs ----------------------------------------------------------------------------------

def test_configs_validate_and_name_the_field(tiny_model):
    c = CEMConfig()
    assert (c.iterations, c.candidates, c.elites, c.visual_nfe) == (3, 18, 4, None)
    assert c.initial_mean == (0.5, 0.0) and c.initial_std == (0.5, 0.5)
    fast = dataclasses.replace(c, max_speed=2.0)  # the defaults follow the limits
    assert fast.initial_mean == (1.0, 0.0) and fast.initial_std == (1.0, 0.5)
    assert CEMConfig(init_mean=[0.2, 0.1]).initial_mean == (0.2, 0.1)
    m = MPPIConfig()
    assert (m.iterations, m.candidates, m.temperature, m.noise_std, m.image_weight) == (1, 18, 1.0, (0.3, 0.3), 0.0)
    for kw, field in ((dict(elites=19), "cem.elites"), (dict(iterations=0), "cem.iterations"),
                      (dict(max_speed=0.0), "cem.max_speed"), (dict(init_std=(0.1, 0.0)), "cem.init_std"),
                      (dict(init_mean=(1.0,)), "cem.init_mean"), (dict(pixel_weight=-1.0), "cem.pixel_weight"),
                      (dict(visual_nfe=0), "cem.visual_nfe")):
        with pytest.raises(ValueError, match=field):
            CEMConfig(**kw)
    for kw, field in ((dict(temperature=0.0), "mppi.temperature"), (dict(noise_std=(0.1, -1.0)), "mppi.noise_std"),
                      (dict(candidates=0), "mppi.candidates"), (dict(image_weight=float("nan")), "mppi.image_weight")):
        with pytest.raises(ValueError, match=field):
            MPPIConfig(**kw)
    with pytest.raises(ValueError, match="cem.horizon"):
        CEMPlanner(tiny_model, CEMConfig(horizon=tiny_model.config.horizon + 1))
    with pytest.raises(ValueError, match="mppi.horizon"):
        MPPIPlanner(tiny_model, MPPIConfig(horizon=tiny_model.config.horizon + 1))


# --- CEM --------------------------------------------------------------------------------------

def test_cem_plan_shapes_and_best_of_all_iterations(model, history, tiny_batch):
    h = model.config.horizon
    cfg = CEMConfig(visual_nfe=NFE)
    plan = CEMPlanner(model, cfg).plan(history, _goal(latent=tiny_batch["fut_latents"][0, -1]),
                                       generator=torch.Generator().manual_seed(0))
    assert plan.planner == "cem"
    assert plan.actions.shape == (h, 2) and plan.poses.shape == (h, 3)
    assert plan.pose_codes.shape == plan.action_codes.shape == (h,)
    assert plan.candidate_poses.shape == (cfg.candidates * cfg.iterations, h, 3)
    assert plan.iterations_done == plan.iterations_requested == 3
    _finite(plan)
    # The plan is the best candidate over all iterations: its cost and rolled-out poses.
    b = int(plan.candidate_costs.argmin())
    assert plan.cost_terms["total"] == pytest.approx(float(plan.candidate_costs[b]), rel=1e-5)
    np.testing.assert_allclose(plan.poses, plan.candidate_poses[b], atol=1e-5)
    assert plan.cost_terms["img"] > 0  # the goal view was compared in pixel space
    # Actions stay in the sampling box: v in [0, max_speed], |w| <= max_yaw_rate.
    assert (plan.actions[:, 0] >= 0).all() and (plan.actions[:, 0] <= cfg.max_speed + 1e-6).all()
    assert (np.abs(plan.actions[:, 1]) <= cfg.max_yaw_rate + 1e-6).all()
    assert plan.timing["render"] > 0


@pytest.mark.parametrize("goal_kind", ["latent", "image", "none"])
def test_cem_renders_every_candidate_to_pixels(model, history, tiny_batch, monkeypatch, goal_kind):
    cfg = CEMConfig(iterations=2, candidates=5, elites=2, visual_nfe=NFE, decode_chunk=2)
    S = model.config.image_size
    kw = {"latent": dict(latent=tiny_batch["fut_latents"][0, -1]), "image": dict(image=torch.rand(3, S, S)),
          "none": {}}[goal_kind]
    flow = _count(monkeypatch, model, "flow_decode_image")
    vae = _count(monkeypatch, model, "decode_latents")
    CEMPlanner(model, cfg).plan(history, _goal(**kw), generator=torch.Generator().manual_seed(0))
    n = cfg.candidates * cfg.iterations
    assert sum(flow) == n  # every candidate through the visual flow head ...
    assert sum(vae) == n + (goal_kind == "latent")  # ... and the VAE decoder (+ the goal view once)
    assert len(vae) == cfg.iterations * 3 + (goal_kind == "latent")  # chunks of 2, 2, 1 candidates


def test_cem_deadline_returns_after_one_iteration(model, history, tiny_batch):
    plan = CEMPlanner(model, CEMConfig(visual_nfe=NFE)).plan(history, _goal(), deadline=Deadline(0.0),
                                                            generator=torch.Generator().manual_seed(0))
    assert plan.iterations_done == 1 < plan.iterations_requested == 3
    assert plan.partial
    assert plan.candidate_poses.shape[0] == 18
    _finite(plan)


def test_cem_is_reproducible_with_a_seeded_generator(model, history, tiny_batch):
    p = CEMPlanner(model, CEMConfig(iterations=2, visual_nfe=NFE))
    a = p.plan(history, _goal(), generator=torch.Generator().manual_seed(3))
    b = p.plan(history, _goal(), generator=torch.Generator().manual_seed(3))
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.candidate_costs, b.candidate_costs)


# --- MPPI -------------------------------------------------------------------------------------

def _mppi_samples(model, cfg, seed):
    """The samples MPPI draws in its first iteration: eps ~ N(0, std^2) from the CPU generator."""
    h = cfg.horizon or model.config.horizon
    box = ActionBox.from_limits(cfg.max_speed, cfg.max_yaw_rate)
    nominal = box.clip(torch.tensor([cfg.max_speed / 2, 0.0]).expand(h, 2))
    eps = torch.randn(cfg.candidates, h, 2, generator=torch.Generator().manual_seed(seed)) * torch.tensor(cfg.noise_std)
    return box.clip(nominal + eps)


def test_mppi_plan_is_the_exponentially_weighted_average(model, history, tiny_batch):
    h = model.config.horizon
    cfg = MPPIConfig(temperature=0.1)
    goal = _goal()
    plan = MPPIPlanner(model, cfg).plan(history, goal, generator=torch.Generator().manual_seed(0))
    assert plan.planner == "mppi" and plan.actions.shape == (h, 2) and plan.poses.shape == (h, 3)
    assert plan.candidate_poses.shape == (18, h, 3) and plan.iterations_done == 1
    _finite(plan)
    samples = _mppi_samples(model, cfg, 0)
    # Recompute J = C_geo of every sample through the same forward dynamics.
    with torch.inference_mode():
        ctx = PlanningContext(model, history, h)
        it = ctx.rollout_actions(samples)
        roll = ctx.rollout(it.pose.codes, it.action.codes)
        J = torch.linalg.vector_norm(roll.poses[:, -1, :2] - goal.position, dim=-1)
    np.testing.assert_allclose(plan.candidate_costs, J.numpy(), rtol=1e-5, atol=1e-6)
    assert np.unique(plan.candidate_costs.round(5)).size > 1  # not a tie: the weights matter
    w = torch.softmax(-J / cfg.temperature, dim=0)
    np.testing.assert_allclose(plan.actions, (w[:, None, None] * samples).sum(0).numpy(), rtol=1e-5, atol=1e-6)
    # The plan's poses and codes are the rollout of the averaged sequence itself.
    with torch.inference_mode():
        it = ctx.rollout_actions(torch.as_tensor(plan.actions)[None])
    np.testing.assert_array_equal(plan.pose_codes, it.pose.codes[0].numpy())
    np.testing.assert_array_equal(plan.action_codes, it.action.codes[0].numpy())


def test_mppi_tiny_temperature_picks_the_best_sample(model, history, tiny_batch):
    cfg = MPPIConfig(temperature=1e-8)
    plan = MPPIPlanner(model, cfg).plan(history, _goal(), generator=torch.Generator().manual_seed(1))
    b = int(plan.candidate_costs.argmin())
    np.testing.assert_allclose(plan.actions, _mppi_samples(model, cfg, 1)[b].numpy(), atol=1e-6)
    np.testing.assert_allclose(plan.poses, plan.candidate_poses[b], atol=1e-5)
    assert plan.cost_terms["total"] == pytest.approx(float(plan.candidate_costs[b]), rel=1e-5)


def test_mppi_never_renders_and_uses_only_geometric_and_image_terms(model, history, tiny_batch, monkeypatch):
    flow = _count(monkeypatch, model, "flow_decode_image")
    vae = _count(monkeypatch, model, "decode_latents")
    goal = _goal(latent=tiny_batch["fut_latents"][0, -1], visible=True)
    plan = MPPIPlanner(model).plan(history, goal, generator=torch.Generator().manual_seed(0))
    assert set(plan.cost_terms) == {"geo", "img", "total"} and plan.cost_terms["img"] == 0.0
    with_img = MPPIPlanner(model, MPPIConfig(image_weight=1.0)).plan(history, goal,
                                                                      generator=torch.Generator().manual_seed(0))
    assert with_img.cost_terms["img"] > 0
    assert flow == [] and vae == []


# --- code constraints -------------------------------------------------------------------------

@pytest.mark.parametrize("planner", ["cem", "mppi"])
def test_forbidden_codes_never_appear(model, history, tiny_batch, planner):
    motion = CodeMotionTable(model)
    cons = CodeConstraints(max_speed=float(motion.pose_speed.median()), no_left_turns=True)
    fp, fa = motion.forbidden(cons)
    assert fp.any() and fa.any()  # the test means something: some codes of each modality are forbidden
    if planner == "cem":
        p = CEMPlanner(model, CEMConfig(visual_nfe=NFE), motion=motion)
    else:
        p = MPPIPlanner(model, MPPIConfig(noise_std=(1.0, 1.0)), motion=motion)
    free = p.plan(history, _goal(), generator=torch.Generator().manual_seed(0))
    assert fp[torch.as_tensor(free.pose_codes)].any()  # unconstrained, the plan would use forbidden codes
    plan = p.plan(history, _goal(), constraints=cons, generator=torch.Generator().manual_seed(0))
    assert not fp[torch.as_tensor(plan.pose_codes)].any()
    assert not fa[torch.as_tensor(plan.action_codes)].any()
    # Continuous actions are clipped to the allowed action codes' envelope.
    box = ActionBox.from_limits(1.0, 1.0, motion, fa)
    assert box.w_max <= cons.turn_threshold
    assert (plan.actions[:, 0] <= box.v_max + 1e-6).all() and (plan.actions[:, 1] <= box.w_max + 1e-6).all()
    _finite(plan)


# --- Imagine ----------------------------------------------------------------------------------

def test_imagine_streams_frames_past_the_horizon(model, history, monkeypatch):
    c = model.config
    H, S = c.horizon, c.horizon + 3  # beyond H: the context slides once
    actions = torch.tensor([[0.6, 0.2]]).expand(S, 2).clone()
    flow = _count(monkeypatch, model, "flow_decode_image")
    enc = _count(monkeypatch, model, "encode_history")
    gen = imagine(model, history, actions, nfe=NFE, generator=torch.Generator().manual_seed(0))
    first = next(gen)
    # Streaming: the first frame arrives after one visual decode, long before the rollout ends.
    assert len(flow) == 1 and len(enc) == 1
    assert not torch.is_inference_mode_enabled()  # the suspended generator leaks no inference mode
    frames = [first, *gen]
    assert len(flow) == S and len(enc) == 2  # one decode per frame; one re-encode after H steps
    assert [f.step for f in frames] == list(range(1, S + 1))
    for f in frames:
        assert isinstance(f, ImaginedFrame)
        assert f.image.shape == (3, c.image_size, c.image_size)
        assert float(f.image.min()) >= 0 and float(f.image.max()) <= 1
        assert f.latent.shape == (c.latent_channels, c.latent_size, c.latent_size)
        assert f.pose.shape == (3,) and bool(torch.isfinite(f.pose).all())
        assert np.isfinite(f.c_vq) and 0 <= f.c_vq <= 2
        assert np.isfinite(f.c_ent) and f.c_ent >= 0
    # The first H frames are the single-chunk rollout: same poses, same C_vq / C_ent, same frames.
    short = list(imagine(model, history, actions[:H], nfe=NFE, generator=torch.Generator().manual_seed(0)))
    for a, b in zip(frames[:H], short):
        torch.testing.assert_close(a.pose, b.pose)
        torch.testing.assert_close(a.latent, b.latent)
        assert a.c_vq == pytest.approx(b.c_vq) and a.c_ent == pytest.approx(b.c_ent)


def test_imagine_signals_and_poses_match_a_teacher_forced_decode(model, history):
    c = model.config
    H = c.horizon
    actions = torch.tensor([[0.5, -0.1], [0.7, 0.0], [0.4, 0.3], [0.6, 0.1]])[:H]
    frames = list(imagine(model, history, actions, nfe=NFE))
    from hydra_server.model.geometry import integrate_deltas

    with torch.inference_mode():
        ctx = model.encode_history(history.latents[None], history.poses[None], history.actions[None])
        it = model.decode_intents(ctx, model.intent_queries(actions=actions[None]))
        poses = integrate_deltas(model.decode_deterministic(it.pose.quantized, it.action.quantized).pose_deltas)[0]
        c_vq = visual_quantisation_error(it.image.error)[0]
        c_ent = visual_entropy(it.image.logits)[0]
    for k, f in enumerate(frames):
        torch.testing.assert_close(f.pose, poses[k])
        assert f.c_vq == pytest.approx(float(c_vq[k]), rel=1e-5)
        assert f.c_ent == pytest.approx(float(c_ent[k]), rel=1e-5)


def test_imagine_slides_the_context_in_the_newest_predicted_frame(model, history):
    """Chunk 2 = the last K predicted (latents, poses, commanded actions), re-expressed in the
    frame of the newest predicted pose and re-encoded; its poses come back in the robot frame at t."""
    from hydra_server.model.geometry import integrate_deltas, to_frame

    c = model.config
    H, K = c.horizon, c.context_length
    assert K <= H  # tiny: the second window holds predicted frames only
    S = H + 3
    actions = torch.stack([torch.full((S,), 0.8), torch.linspace(-0.3, 0.3, S)], dim=-1)  # (S, 2)
    frames = list(imagine(model, history, actions, nfe=NFE, generator=torch.Generator().manual_seed(0)))
    first = frames[:H]
    newest = first[-1].pose  # chunk 1 is in the robot frame at t
    win_lat = torch.stack([f.latent for f in first[-K:]])  # (K, C, h, w)
    win_pose = to_frame(torch.stack([f.pose for f in first[-K:]]), newest)  # (K, 3), last = origin
    win_act = actions[H - K:H]  # the commands that led to those observations
    with torch.inference_mode():
        ctx = model.encode_history(win_lat[None], win_pose[None], win_act[None])
        it = model.decode_intents(ctx, model.intent_queries(actions=actions[H:][None]))
        local = integrate_deltas(model.decode_deterministic(it.pose.quantized, it.action.quantized).pose_deltas)[0]
        c_vq = visual_quantisation_error(it.image.error)[0]
    second = torch.stack([f.pose for f in frames[H:]])  # (S - H, 3) robot frame at t
    torch.testing.assert_close(to_frame(second, newest), local, atol=1e-5, rtol=1e-5)
    assert [f.c_vq for f in frames[H:]] == pytest.approx(c_vq.tolist(), rel=1e-5)
    assert float(torch.linalg.vector_norm(newest[:2])) > 0.1  # composition is not a no-op here


def test_imagine_validates_its_inputs_before_the_first_frame(model, history):
    with pytest.raises(ValueError, match="actions"):
        imagine(model, history, torch.zeros(3, 3))
    with pytest.raises(ValueError, match="actions"):
        imagine(model, history, torch.zeros(0, 2))
    with pytest.raises(ValueError, match="actions"):
        imagine(model, history, torch.tensor([[float("nan"), 0.0]]))
    with pytest.raises(ValueError, match="nfe"):
        imagine(model, history, torch.zeros(2, 2), nfe=0)
    with pytest.raises(ValueError, match="history"):
        imagine(model, "history", torch.zeros(2, 2))
    bad = History(poses=history.poses, actions=history.actions, latents=history.latents[:, :2])
    with pytest.raises(ValueError, match="history.latents"):
        imagine(model, bad, torch.zeros(2, 2))


# --- hydra-bench ------------------------------------------------------------------------------

def test_bench_reports_times_and_ratios(tmp_path, capsys):
    from hydra_server.benchmarking.cli import main

    out = tmp_path / "bench.json"
    # The plan-time section only (tests/test_bench.py runs every section); one thread: see there.
    assert main(["--preset", "tiny", "--repeats", "2", "--warmup", "0", "--sections", "planners", "--threads", "1",
                 "--no-tune-malloc", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["preset"] == "tiny" and rep["device"] == "cpu"
    assert set(rep["plan_time_ms_p50"]) == set(rep["plan_time_ms_p95"]) == {"dlp", "cem", "mppi"}
    assert all(v > 0 for v in rep["plan_time_ms_p50"].values())
    assert rep["dlp_cem_ratio"] > 0 and rep["dlp_mppi_ratio"] > 0
    assert (rep["iterations"], rep["candidates"], rep["horizon"]) == (3, 18, 4)  # h capped at tiny's H
    assert rep["iterations_done"] == {"dlp": 3, "cem": 3, "mppi": 1}
    assert "CEM / DLP" in capsys.readouterr().out


def test_bench_runs_without_dlp(tmp_path):
    from hydra_server.benchmarking.cli import main

    out = tmp_path / "bench.json"
    assert main(["--preset", "tiny", "--repeats", "1", "--planners", "cem,mppi", "--no-tune-malloc",
                 "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert set(rep["plan_time_ms_p50"]) == {"cem", "mppi"} and rep["dlp_cem_ratio"] is None
    with pytest.raises(SystemExit):
        main(["--preset", "tiny", "--planners", "astar"])
