"""GNM dataset loader: layout round trip, robot-frame poses, derived actions, safe unpickling,
validation errors, backward-window filter, deterministic split, latent cache."""

import io
import math
import os
import pickle

import cv2
import numpy as np
import pytest
import torch

from hydra_server.model.geometry import to_frame
from hydra_server.training.gnm import (GNMDataset, GNMError, LatentCache, RestrictedUnpickler, derive_actions,
                                       load_image, load_traj_data, load_trajectories, load_trajectory,
                                       split_fraction, split_trajectories)
from hydra_server.training.synthetic import unicycle_rollout, write_synthetic_gnm, write_trajectory


@pytest.fixture(scope="module")
def gnm_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("gnm")
    write_synthetic_gnm(root, n_trajectories=3, length=30, seed=1)
    return root


def _load(tmp_path, name="traj"):
    return load_trajectory(tmp_path / name)


# --- layout round trip ---------------------------------------------------------------------------
def test_round_trip_shapes_and_robot_frame(gnm_dir, tiny_config):
    c = tiny_config
    K, H, S = c.context_length, c.horizon, c.image_size
    ds = GNMDataset(load_trajectories([gnm_dir]), c)
    assert len(ds) == 3 * (30 - K - H)  # t = K .. T-H, no backward motion in the synthetic data
    assert ds.dropped_backward == 0 and ds.num_frames == 90
    sample = ds[7]
    assert set(sample) == {"hist_images", "fut_images", "hist_poses", "hist_actions", "fut_poses", "fut_actions"}
    assert sample["hist_images"].shape == (K, 3, S, S) and sample["fut_images"].shape == (H, 3, S, S)
    assert sample["hist_images"].dtype == torch.float32
    assert 0.0 <= float(sample["hist_images"].min()) and float(sample["hist_images"].max()) <= 1.0
    assert sample["hist_poses"].shape == (K, 3) and sample["fut_poses"].shape == (H, 3)
    assert sample["hist_actions"].shape == (K, 2) and sample["fut_actions"].shape == (H, 2)

    # The newest history pose is the origin; everything else is the odometry expressed in its frame.
    traj, t = ds.window_frames(7)
    torch.testing.assert_close(sample["hist_poses"][-1], torch.zeros(3))
    odom = torch.from_numpy(traj.poses)
    torch.testing.assert_close(sample["fut_poses"], to_frame(odom[t + 1:t + H + 1], odom[t]).float())
    torch.testing.assert_close(sample["hist_poses"], to_frame(odom[t - K + 1:t + 1], odom[t]).float())
    # Actions: history a_{t-K}..a_{t-1}, future a_t..a_{t+H-1}, straight from actions.npy.
    acts = np.load(traj.folder / "actions.npy")
    np.testing.assert_allclose(sample["hist_actions"].numpy(), acts[t - K:t], rtol=1e-6)
    np.testing.assert_allclose(sample["fut_actions"].numpy(), acts[t:t + H], rtol=1e-6)
    # Images: frames t-K+1..t and t+1..t+H, RGB, INTER_AREA-resized.
    expected = load_image(traj.folder / f"{t + 1}.jpg", S)
    np.testing.assert_allclose(sample["fut_images"][0].permute(1, 2, 0).numpy(), expected / 255.0, atol=1e-6)
    bgr = cv2.imread(str(traj.folder / f"{t}.jpg"))
    rgb = cv2.resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), (S, S), interpolation=cv2.INTER_AREA)
    np.testing.assert_allclose(sample["hist_images"][-1].permute(1, 2, 0).numpy(), rgb / 255.0, atol=1e-6)
    # The batch path gathers the same windows.
    batch = ds.batch([7, 3])
    for k, v in sample.items():
        torch.testing.assert_close(batch[k][0], v)


def test_derived_actions_match_a_known_unicycle(tmp_path, tiny_config):
    n = 25
    t = np.arange(n)
    actions = np.stack([0.4 + 0.5 * (t % 7) / 7, 1.2 * np.sin(t / 3.0)], axis=1)
    poses = unicycle_rollout(actions, 0.25, start=(3.0, -2.0, 2.5))
    write_trajectory(tmp_path / "traj", poses)  # no actions.npy: derived from poses
    traj = _load(tmp_path)
    assert traj.actions_source == "derived"
    np.testing.assert_allclose(traj.actions[:-1], actions[:-1], atol=1e-6)
    # Yaw wraps through +-pi without a 2 pi jump in w.
    wrapped = poses.copy()
    wrapped[:, 2] = np.arctan2(np.sin(poses[:, 2]), np.cos(poses[:, 2]))
    np.testing.assert_allclose(derive_actions(wrapped[:, :2], wrapped[:, 2], 0.25)[:-1], actions[:-1], atol=1e-6)
    # And the dataset hands them out as a_t.
    ds = GNMDataset([traj], tiny_config)
    s = ds[0]
    K = tiny_config.context_length
    np.testing.assert_allclose(s["fut_actions"].numpy(), actions[K:K + tiny_config.horizon], atol=1e-5)


def test_frame_step_subsamples_a_faster_recording(tmp_path):
    n = 41
    actions = np.stack([np.full(n, 0.8), np.full(n, 0.4)], axis=1)
    poses = unicycle_rollout(actions, 0.125)  # an 8 Hz recording
    write_trajectory(tmp_path / "traj", poses, actions=actions)
    write_trajectory(tmp_path / "plain", poses)
    fast = load_trajectory(tmp_path / "traj", dt=0.25, frame_step=2)
    assert len(fast) == 21 and fast.images[1].name == "2.jpg"
    np.testing.assert_allclose(fast.poses, poses[::2])
    np.testing.assert_allclose(fast.actions, actions[::2])  # averaged over each pair: constant here
    derived = load_trajectory(tmp_path / "plain", dt=0.25, frame_step=2)
    np.testing.assert_allclose(derived.actions[:-1], actions[::2][:-1], atol=1e-6)


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_every_pickle_protocol_loads(tmp_path, protocol):
    poses = unicycle_rollout(np.tile([0.5, 0.1], (6, 1)))
    write_trajectory(tmp_path / "traj", poses, pickle_protocol=protocol)
    traj = _load(tmp_path)
    np.testing.assert_allclose(traj.poses, poses)


def test_wide_frames_are_centre_cropped_to_4_3(tmp_path):
    img = np.zeros((30, 80, 3), np.uint8)
    img[:, :20] = 255  # a white band at the far left, outside the central 40 px (4:3 of 30 rows)
    cv2.imwrite(str(tmp_path / "wide.png"), img)
    out = load_image(tmp_path / "wide.png", 16)
    assert out.shape == (16, 16, 3) and out.max() == 0


# --- safe unpickling -----------------------------------------------------------------------------
class _SystemCall:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _EvalCall:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (eval, (f"open({str(self.marker)!r}, 'w').close()",))


class _NumpyLoad:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (np.load, (str(self.marker),))


@pytest.mark.parametrize("payload,culprit", [(_SystemCall, f"{os.system.__module__}.system"),
                                             (_EvalCall, "builtins.eval"),
                                             (_NumpyLoad, "numpy.load")])
def test_malicious_pickle_is_refused_without_running(tmp_path, payload, culprit):
    marker = tmp_path / "pwned"
    folder = tmp_path / "traj"
    write_trajectory(folder, unicycle_rollout(np.tile([0.5, 0.0], (4, 1))))
    with open(folder / "traj_data.pkl", "wb") as f:
        pickle.dump({"position": payload(marker), "yaw": np.zeros(4)}, f)
    with pytest.raises(GNMError) as e:
        load_trajectory(folder)
    assert not marker.exists()
    msg = str(e.value)
    assert culprit in msg and str(folder / "traj_data.pkl") in msg and "refusing" in msg


def test_restricted_unpickler_refuses_allocation_and_object_tricks():
    # numpy.ndarray may only appear as _reconstruct's argument: calling it would allocate at will
    # (the stream below is hand-written protocol 0: ndarray((100000000000,))).
    bomb = b"cnumpy\nndarray\n((I100000000000\ntp0\ntR."
    with pytest.raises(pickle.UnpicklingError):
        RestrictedUnpickler(io.BytesIO(bomb)).load()
    with pytest.raises(pickle.UnpicklingError, match="object dtype"):
        RestrictedUnpickler(io.BytesIO(pickle.dumps(np.array([1, None], dtype=object)))).load()
    with pytest.raises(pickle.UnpicklingError, match="refusing to load global numpy.ndarray.tofile"):
        RestrictedUnpickler(io.BytesIO(b"\x80\x04\x8c\x05numpy\x8c\x0endarray.tofile\x93.")).load()


# --- validation errors ---------------------------------------------------------------------------
def _write_pkl(folder, obj, n=5):
    write_trajectory(folder, unicycle_rollout(np.tile([0.5, 0.0], (n, 1))))
    with open(folder / "traj_data.pkl", "wb") as f:
        pickle.dump(obj, f)


def test_truncated_pickle_names_the_file(tmp_path):
    folder = tmp_path / "traj"
    write_trajectory(folder, unicycle_rollout(np.tile([0.5, 0.0], (5, 1))))
    data = (folder / "traj_data.pkl").read_bytes()
    (folder / "traj_data.pkl").write_bytes(data[:len(data) // 2])
    with pytest.raises(GNMError, match="truncated or corrupt") as e:
        load_trajectory(folder)
    assert str(folder / "traj_data.pkl") in str(e.value)


@pytest.mark.parametrize("obj,field,what", [
    ({"position": np.zeros((5, 3)), "yaw": np.zeros(5)}, "position", r"expected shape \(N, 2\)"),
    ({"position": np.zeros((5, 2)), "yaw": np.zeros((5, 2))}, "yaw", r"expected shape \(N,\)"),
    ({"position": np.zeros((5, 2)), "yaw": np.zeros(4)}, "yaw", "has 4 entries but 'position' has 5"),
    ({"position": np.zeros((5, 2))}, "yaw", "missing"),
    ({"position": np.full((5, 2), np.nan), "yaw": np.zeros(5)}, "position", "non-finite value at index 0"),
    ({"position": [[0, 0]] * 5, "yaw": np.zeros(5)}, "position", "expected a numpy array"),
    ({"position": np.array(["a"] * 10).reshape(5, 2), "yaw": np.zeros(5)}, "position", "numeric array"),
])
def test_malformed_fields_name_file_and_field(tmp_path, obj, field, what):
    folder = tmp_path / "traj"
    _write_pkl(folder, obj)
    with pytest.raises(GNMError, match=what) as e:
        load_trajectory(folder)
    assert f"'{field}'" in str(e.value) and str(folder / "traj_data.pkl") in str(e.value)


def test_not_a_dict_size_limit_missing_frames_and_bad_actions(tmp_path):
    folder = tmp_path / "traj"
    _write_pkl(folder, [1, 2, 3])
    with pytest.raises(GNMError, match="expected a dict"):
        load_trajectory(folder)
    _write_pkl(folder, {"position": np.zeros((5, 2)), "yaw": np.zeros(5)})
    with pytest.raises(GNMError, match="over the 16-byte limit"):
        load_trajectory(folder, max_pkl_bytes=16)
    with pytest.raises(GNMError, match="over the 16-byte limit"):
        load_traj_data(folder / "traj_data.pkl", max_bytes=16)
    (folder / "3.jpg").unlink()
    with pytest.raises(GNMError, match=r"3\.jpg: frame missing"):
        load_trajectory(folder)
    write_trajectory(folder, unicycle_rollout(np.tile([0.5, 0.0], (5, 1))))
    np.save(folder / "actions.npy", np.zeros((4, 2)))
    with pytest.raises(GNMError, match=r"actions\.npy: field 'actions': expected shape \(5, 2\)"):
        load_trajectory(folder)
    np.save(folder / "actions.npy", np.array([object()] * 10, dtype=object).reshape(5, 2), allow_pickle=True)
    with pytest.raises(GNMError, match="without pickle"):
        load_trajectory(folder)


def test_dataset_directory_errors(tmp_path):
    with pytest.raises(GNMError, match="does not exist"):
        load_trajectories([tmp_path / "nope"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(GNMError, match="holds no trajectory folder"):
        load_trajectories([tmp_path / "empty"])


# --- backward filter, split, cache ---------------------------------------------------------------
def test_backward_windows_are_filtered_and_counted(tmp_path, tiny_config):
    c = tiny_config
    K, H = c.context_length, c.horizon
    n = 30
    v = np.full(n, 0.6)
    v[14] = -0.4  # step 14 -> 15 reverses by 0.1 m (> 0.05 m); step 20 creeps back 2.5 cm (allowed)
    v[20] = -0.1
    actions = np.stack([v, np.zeros(n)], axis=1)
    write_trajectory(tmp_path / "traj", unicycle_rollout(actions), actions=actions)
    ds = GNMDataset(load_trajectories([tmp_path]), c)
    ts = range(K, n - H)
    expected_dropped = sum(1 for t in ts if t <= 14 <= t + H - 1)
    assert expected_dropped == H
    assert ds.dropped_backward == expected_dropped and len(ds) == len(ts) - expected_dropped
    assert ds.summary()["dropped_backward_windows"] == expected_dropped
    kept = {ds.window_frames(i)[1] for i in range(len(ds))}
    assert all(not (t <= 14 <= t + H - 1) for t in kept) and 20 in kept


def test_perturbed_windows_are_dropped_and_counted(tmp_path, tiny_config):
    c = tiny_config
    K, H = c.context_length, c.horizon
    n = 30
    v = np.full(n, 0.6)
    v[22] = -0.4  # a backward step too: its windows count as backward, not twice
    actions = np.stack([v, np.zeros(n)], axis=1)
    write_trajectory(tmp_path / "traj", unicycle_rollout(actions), actions=actions)
    perturbed = np.zeros(n, bool)
    perturbed[10:12] = True  # actions a_10, a_11 were perturbed
    perturbed[22] = True
    np.save(tmp_path / "traj" / "perturbed.npy", perturbed, allow_pickle=False)
    ds = GNMDataset(load_trajectories([tmp_path]), c)
    ts = range(K, n - H)
    backward = {t for t in ts if t <= 22 <= t + H - 1}
    future_perturbed = {t for t in ts if perturbed[t:t + H].any()}
    assert backward <= future_perturbed and future_perturbed - backward
    assert ds.dropped_backward == len(backward)
    assert ds.dropped_perturbed == len(future_perturbed - backward)
    assert ds.summary()["dropped_perturbed_windows"] == len(future_perturbed - backward)
    kept = {ds.window_frames(i)[1] for i in range(len(ds))}
    assert kept == set(ts) - future_perturbed
    # histories may hold perturbed steps: the windows right after the burst (the recovery) are kept
    assert {t for t in kept if perturbed[t - K:t].any()}
    for i in range(len(ds)):
        traj, t = ds.window_frames(i)
        assert not traj.perturbed[t:t + H].any()
    # no perturbed.npy: nothing is dropped for it
    (tmp_path / "traj" / "perturbed.npy").unlink()
    plain = GNMDataset(load_trajectories([tmp_path]), c)
    assert plain.dropped_perturbed == 0 and plain.summary()["dropped_perturbed_windows"] == 0
    assert load_trajectory(tmp_path / "traj").perturbed is None
    assert len(plain) == len(ts) - len(backward)


def test_perturbed_mask_follows_frame_step(tmp_path):
    n = 21
    actions = np.stack([np.full(n, 0.8), np.zeros(n)], axis=1)
    write_trajectory(tmp_path / "traj", unicycle_rollout(actions, 0.125), actions=actions)
    perturbed = np.zeros(n, bool)
    perturbed[[3, 10]] = True
    np.save(tmp_path / "traj" / "perturbed.npy", perturbed, allow_pickle=False)
    traj = load_trajectory(tmp_path / "traj", frame_step=2)
    assert len(traj) == 11
    # kept step j covers frames 2j, 2j+1: perturbed when either command was
    np.testing.assert_array_equal(np.nonzero(traj.perturbed)[0], [1, 5])


@pytest.mark.parametrize("arr,what", [
    (np.zeros(5, np.uint8), "expected a bool array, got dtype uint8"),
    (np.zeros(5, np.float32), "expected a bool array, got dtype float32"),
    (np.zeros(4, bool), r"expected shape \(5,\) \(one flag per frame\), got \(4,\)"),
    (np.zeros((5, 1), bool), r"expected shape \(5,\) \(one flag per frame\), got \(5, 1\)"),
    (np.array([object()] * 5, dtype=object), "without pickle"),
    (None, "not a readable .npy"),
])
def test_malformed_perturbed_npy_names_the_file(tmp_path, arr, what):
    folder = tmp_path / "traj"
    write_trajectory(folder, unicycle_rollout(np.tile([0.5, 0.0], (5, 1))))
    path = folder / "perturbed.npy"
    if arr is None:
        path.write_bytes(b"not an npy file")
    else:
        np.save(path, arr, allow_pickle=arr.dtype == object)
    with pytest.raises(GNMError, match=what) as e:
        load_trajectory(folder)
    assert str(path) in str(e.value)


def test_split_is_deterministic_and_by_trajectory(tmp_path):
    class T:  # the split only needs .name and .key
        def __init__(self, name):
            self.name, self.key = name, f"/data/{name}"

    trajs = [T(f"run_{i:03d}") for i in range(200)]
    train, val = split_trajectories(trajs, 0.1, seed=0)
    train2, val2 = split_trajectories(list(reversed(trajs)), 0.1, seed=0)
    assert {t.name for t in val} == {t.name for t in val2} and len(train) + len(val) == 200
    assert 8 <= len(val) <= 35
    assert {t.name for t in val} == {t.name for t in trajs if split_fraction(t.name, 0) < 0.1}
    _, val_other = split_trajectories(trajs, 0.1, seed=1)
    assert {t.name for t in val_other} != {t.name for t in val}
    # Adding trajectories never moves an existing one across the split.
    _, val_more = split_trajectories(trajs + [T(f"new_{i}") for i in range(50)], 0.1, seed=0)
    assert {t.name for t in val} <= {t.name for t in val_more}
    # A small dataset still gets one validation trajectory; 0 disables validation.
    train, val = split_trajectories(trajs[:3], 0.1)
    assert len(val) == 1 and len(train) == 2
    assert split_trajectories(trajs[:3], 0.0)[1] == []
    with pytest.raises(ValueError, match="val_fraction"):
        split_trajectories(trajs, 1.0)


def test_latent_cache_serves_the_vae_latents(gnm_dir, tiny_config):
    from hydra_server.model.vae import VAEAdapter

    torch.manual_seed(0)
    vae = VAEAdapter(tiny_config.vae, tiny_config.image_size)
    trajs = load_trajectories([gnm_dir])
    ds = GNMDataset(trajs, tiny_config)
    cache = LatentCache.build(vae, trajs, batch_size=16)
    assert len(cache) == 90 and cache.latents.dtype == torch.float16
    images = ds.batch([5, 40])
    ds.attach_latents(cache)
    latents = ds.batch([5, 40])
    assert set(latents) == {"hist_latents", "fut_latents", "hist_poses", "hist_actions", "fut_poses", "fut_actions"}
    B, K = 2, tiny_config.context_length
    want = vae.encode(images["hist_images"].reshape(B * K, *images["hist_images"].shape[2:]))
    torch.testing.assert_close(latents["hist_latents"].reshape(want.shape), want, atol=2e-3, rtol=2e-3)
    torch.testing.assert_close(latents["fut_poses"], images["fut_poses"])
    assert math.isfinite(float(latents["fut_latents"].sum()))


def test_latent_store_reuses_latents_and_notices_changes(tmp_path, tiny_config):
    import os

    from hydra_server.model.vae import VAEAdapter

    write_synthetic_gnm(tmp_path / "data", n_trajectories=3, length=12, seed=2)
    torch.manual_seed(0)
    vae = VAEAdapter(tiny_config.vae, tiny_config.image_size)
    trajs = load_trajectories([tmp_path / "data"])
    store = tmp_path / "store"
    first = LatentCache.build(vae, trajs, batch_size=5, store=store, dtype=torch.float32)
    plain = LatentCache.build(vae, trajs, batch_size=16, dtype=torch.float32)
    torch.testing.assert_close(first.latents, plain.latents)  # batches across trajectories, rows in place
    files = sorted((store).rglob("*.safetensors"))
    assert len(files) == 3

    calls = []
    real_encode = vae.encode

    def counting(images):
        calls.append(len(images))
        return real_encode(images)

    vae.encode = counting
    again = LatentCache.build(vae, trajs, batch_size=5, store=store, dtype=torch.float32)
    assert calls == [] and torch.equal(again.latents, first.latents)  # nothing encoded twice
    # A changed frame re-encodes its trajectory only; a corrupt file is encoded again, not trusted.
    frame = trajs[1].images[3]
    os.utime(frame, ns=(os.stat(frame).st_atime_ns, os.stat(frame).st_mtime_ns + 10**9))
    from hydra_server.training.latent_store import LatentStore

    from hydra_server.training.latent_store import store_key

    LatentStore(store, vae)._file(store_key(trajs[0])).write_bytes(b"not a safetensors file")
    third = LatentCache.build(vae, trajs, batch_size=64, store=store, dtype=torch.float32)
    assert sum(calls) == 2 * 12 and torch.equal(third.latents, first.latents)
    # The key is the trajectory's content: the same data under another path is not encoded again,
    # and a file stored under a folder's path (before content keys) is still read.
    os.symlink(tmp_path / "data", tmp_path / "moved")
    moved = load_trajectories([tmp_path / "moved"])
    assert [t.key for t in moved] != [t.key for t in trajs]
    calls.clear()
    assert torch.equal(LatentCache.build(vae, moved, store=store, dtype=torch.float32).latents, first.latents)
    assert calls == []
    disk = LatentStore(store, vae)
    disk.put(moved[0].key, moved[0].images, disk.get_for(moved[0]))
    disk._file(store_key(moved[0])).unlink()
    assert torch.equal(disk.get_for(moved[0]), first.latents[:12])
    # Another VAE gets its own latents.
    torch.manual_seed(1)
    other = VAEAdapter(tiny_config.vae, tiny_config.image_size)
    LatentCache.build(other, trajs, store=store)
    assert len({p.parent for p in store.rglob("*.safetensors")}) == 2
