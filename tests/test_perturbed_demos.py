"""Perturbed expert demonstrations (DART-style bursts, hydra_sim.expert.PerturbParams): off by
default and then bit-identical to the recordings before the feature; deterministic; the mask marks
exactly the perturbed commands; episodes still succeed and come closer to obstacles; the GNM
loader drops the windows whose future holds a perturbed command (fast, CPU)."""
import hashlib
import json
import os

import numpy as np
import pytest

pytest.importorskip("pybullet")

from hydra_sim.expert import (ExpertParams, PerturbParams, Perturber, clearance, perturb_seed,  # noqa: E402
                              run_episode)
from hydra_sim.record import episode_seeds  # noqa: E402
from hydra_sim.scene import generate_scenario  # noqa: E402
from hydra_sim.world import SimWorld  # noqa: E402

# sha256 (first 16 hex digits) of an episode's frames, poses, actions and applied commands, and of a
# whole recording's files, computed with the code before perturbation existed (commit bacb265) in
# this project's environment (pybullet 3.2.x TinyRenderer, OpenCV's JPEG encoder). A change here
# means the default (unperturbed) demonstrations changed.
EPISODE_SHA = {("training", 5): "7152fc21d1b6be50", ("obstructed", 3): "ab65c4158b40e8fe"}
RECORDING_SHA = "558f0a0fefad19b5"  # hydra-sim record --episodes 3 --seed 7 --image-size 32


def _episode_sha(ep) -> str:
    m = hashlib.sha256()
    m.update(np.ascontiguousarray(ep.poses, np.float64).tobytes())
    m.update(np.ascontiguousarray(ep.actions, np.float32).tobytes())
    m.update(np.ascontiguousarray(ep.applied, np.float32).tobytes())
    for f in ep.frames:
        m.update(np.ascontiguousarray(f).tobytes())
    return m.hexdigest()[:16]


def _recording_sha(root) -> str:
    m = hashlib.sha256()
    for name in sorted(os.listdir(root)):
        d = os.path.join(root, name)
        if not os.path.isdir(d):
            continue
        for f in sorted(os.listdir(d)):
            m.update(f"{name}/{f}".encode())
            with open(os.path.join(d, f), "rb") as fh:
                m.update(fh.read())
    return m.hexdigest()[:16]


def _training_episode(base: int, i: int, perturb=None, render=False):
    """Episode i of a ``training`` recording with base seed ``base`` (first attempt), as record does."""
    sc_seed, ex_seed = episode_seeds(base, i, 0)
    sc = generate_scenario("training", sc_seed)
    params = ExpertParams.sample(np.random.default_rng(ex_seed))
    with SimWorld(sc) as w:
        return run_episode(w, params, render=render, perturb=perturb, perturb_seed=perturb_seed(ex_seed))


@pytest.mark.parametrize("family,seed", sorted(EPISODE_SHA))
def test_off_by_default_is_bit_identical(family, seed):
    sc = generate_scenario(family, seed)
    for kw in ({}, {"perturb": None}, {"perturb": PerturbParams(rate=0.0)}, {"perturb": PerturbParams(yaw_rate=0.0)}):
        with SimWorld(sc, image_size=16, supersample=1) as w:
            ep = run_episode(w, ExpertParams.sample(seed), render=True, **kw)
        assert ep.success and _episode_sha(ep) == EPISODE_SHA[(family, seed)], kw
        assert ep.perturbed is None and ep.nominal is None and ep.bursts == []


def test_unperturbed_recording_is_bit_identical(tmp_path):
    from hydra_sim.cli import main

    out = tmp_path / "ds"
    assert main(["record", "--out", str(out), "--episodes", "3", "--seed", "7", "--image-size", "32", "--quiet"]) == 0
    assert _recording_sha(out) == RECORDING_SHA
    assert not list(out.glob("*/perturbed.npy"))
    assert "perturbation" not in json.loads((out / "dataset.json").read_text())
    assert all("perturbation" not in json.loads(p.read_text()) for p in out.glob("*/meta.json"))


def test_perturbed_episodes_are_deterministic():
    pp = PerturbParams(rate=0.3)
    a, b = _training_episode(3, 1, pp), _training_episode(3, 1, pp)
    assert a.bursts and a.bursts == b.bursts
    for k in ("poses", "actions", "applied", "perturbed", "nominal"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    # the schedule is a function of the seed alone
    s1, s2 = Perturber(pp, 11, 0.25), Perturber(pp, 11, 0.25)
    assert [s1.offset(k) for k in range(400)] == [s2.offset(k) for k in range(400)]
    s3 = Perturber(pp, 12, 0.25)
    assert [s1.offset(k) for k in range(400, 800)] != [s3.offset(k) for k in range(400, 800)]


def test_poisson_schedule_rate_and_durations():
    pp = PerturbParams(rate=0.2, duration=(1.0, 2.0), yaw_rate=1.0, toward=0.5)
    s = Perturber(pp, 5, 0.25)
    offs = [s.offset(k) for k in range(40000)]  # 10 000 s
    n = [b[1] for b in s.bursts]
    assert all(4 <= k <= 8 for k in n)  # 1-2 s at 4 Hz
    free_s = 10000.0 - 0.25 * sum(n)
    assert len(n) / free_s == pytest.approx(0.2, rel=0.1)  # bursts per second of unperturbed time
    w = np.array([o[1] for o in offs if o is not None])
    assert np.abs(w).max() <= 1.0 + 1e-12 and (w > 0).mean() == pytest.approx(0.5, abs=0.05)  # a fair coin
    assert all(o[0] == 0.0 for o in offs if o is not None)  # yaw only by default
    assert sum(o is not None for o in offs) == sum(n)


def test_bursts_deviate_from_the_expert_and_the_mask_marks_exactly_them():
    pp = PerturbParams()
    checked = 0
    for i in range(6):
        ep = _training_episode(0, i, pp)
        off = _training_episode(0, i)
        mask = ep.perturbed
        T = ep.steps
        assert mask.shape == (T + 1,) and mask.dtype == bool and mask[-1] == mask[-2]
        expected = np.zeros(T, bool)
        for k, n in ep.bursts:
            expected[k:k + n] = True
        np.testing.assert_array_equal(mask[:-1], expected)
        a, nom = ep.actions[:-1], ep.nominal[:-1]
        # outside the bursts the expert's own command is executed
        np.testing.assert_array_equal(a[~expected], nom[~expected])
        if not ep.bursts:
            continue
        # before the first burst the episode is the unperturbed one
        k0 = ep.bursts[0][0]
        np.testing.assert_array_equal(ep.actions[:k0], off.actions[:k0])
        np.testing.assert_array_equal(ep.poses[:k0 + 1], off.poses[:k0 + 1])
        # during the bursts the yaw rate is not the expert's, by at most the offset bound
        dw = np.abs(a[expected, 1] - nom[expected, 1])
        assert (dw > 1e-3).mean() >= 0.75 and dw.max() <= pp.yaw_rate + 1e-5
        # still within the robot's limits and rate limits, like the expert's own commands
        assert np.all(np.abs(a[:, 1]) <= 1.5 + 1e-6) and np.all(np.abs(np.diff(a[:, 1])) <= 0.75 + 1e-5)
        assert np.all(np.abs(np.diff(a[:, 0])) <= 0.25 + 1e-5) and a[:, 0].min() >= 0.0
        assert np.allclose(ep.actions, ep.applied, atol=1e-6)
        checked += 1
    assert checked >= 3


def test_perturbed_episodes_succeed_and_come_closer_to_obstacles():
    pp = PerturbParams()
    on, off, bursts = [], [], 0
    for i in range(16):
        a, b = _training_episode(0, i), _training_episode(0, i, pp)
        assert a.success and b.success and not b.collided, (i, b.reason)
        off.append(clearance(a.scenario, a.poses).min())
        on.append(clearance(b.scenario, b.poses).min())
        bursts += len(b.bursts)
    on, off = np.array(on), np.array(off)
    assert bursts >= 8
    # measured with the defaults: mean 0.412 vs 0.436 m, 4 of 16 closer, none farther
    assert on.mean() < off.mean() - 0.01, (on.mean(), off.mean())
    assert (on < off - 1e-6).sum() >= 3


def test_clearance_and_nearer_side_read_the_grid():
    from hydra_sim.expert import nearer_side
    from hydra_sim.scene import OccupancyGrid

    sc = generate_scenario("corner", 0)
    g = sc.occupancy()
    # odometry pose (0, 0, 0) is the scenario's start; 1 m ahead of it is the start moved along its heading
    sx, sy, syaw = sc.start
    cl = clearance(sc, np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    r, c = g.world_to_cell(np.array([sx, sx + np.cos(syaw)]), np.array([sy, sy + np.sin(syaw)]))
    np.testing.assert_allclose(cl, g.distance_field()[r, c] - 0.2, atol=1e-6)
    assert (cl > 0).all()
    # a wall along y = +0.7 (left of a robot at the origin facing +x), open to the right down to y = -2
    occ = np.zeros((40, 40), bool)
    occ[27:, :] = True  # rows 27.. cover y >= 0.7 with origin (-2, -2), 0.1 m cells
    grid = OccupancyGrid(occ, (-2.0, -2.0), 0.1)
    dist = grid.distance_field()
    assert nearer_side(grid, dist, (0.0, 0.0, 0.0)) == 1.0
    assert nearer_side(grid, dist, (0.0, 0.0, np.pi)) == -1.0  # facing -x the wall is on the right


def test_perturb_params_validation_and_cli_flags(tmp_path):
    from hydra_sim.cli import main

    for bad in (dict(rate=-1), dict(duration=(2.0, 1.0)), dict(duration=(0.0, 1.0)), dict(yaw_rate=-0.1),
                dict(toward=1.5), dict(speed=float("nan"))):
        with pytest.raises(ValueError):
            PerturbParams(**bad)
    base = ["record", "--out", str(tmp_path / "x"), "--episodes", "1", "--quiet"]
    with pytest.raises(SystemExit, match="needs --perturb-rate"):
        main(base + ["--perturb-yaw-rate", "1.0"])
    with pytest.raises(SystemExit, match="must be >= 0"):
        main(base + ["--perturb-rate", "-0.1"])
    with pytest.raises(SystemExit, match="duration"):
        main(base + ["--perturb-rate", "0.1", "--perturb-duration", "2", "1"])
    assert not (tmp_path / "x").exists()


def test_record_perturbed_writes_the_mask_and_the_parameters(tmp_path, capsys):
    from hydra_sim.cli import main
    from hydra_sim.record import load_gnm_trajectory

    out = tmp_path / "ds"
    rc = main(["record", "--out", str(out), "--episodes", "2", "--seed", "7", "--image-size", "16",
               "--perturb-rate", "0.4", "--perturb-duration", "1", "1.5", "--perturb-yaw-rate", "1.0",
               "--perturb-speed", "0.1", "--perturb-toward", "0.5"])
    assert rc == 0 and "perturbed:" in capsys.readouterr().out
    summary = json.loads((out / "dataset.json").read_text())
    pz = summary["perturbation"]
    assert pz["rate"] == 0.4 and pz["duration"] == [1.0, 1.5] and pz["yaw_rate"] == 1.0 and pz["speed"] == 0.1
    assert pz["toward"] == 0.5 and pz["replan"] is True and pz["bursts"] >= 1 and 0 < pz["perturbed_share"] < 1
    total = 0
    for name in summary["trajectories"]:
        d = out / name
        meta = json.loads((d / "meta.json").read_text())
        mask = np.load(d / "perturbed.npy", allow_pickle=False)
        assert mask.dtype == bool and mask.shape == (meta["frames"],)
        mp = meta["perturbation"]
        assert mp["rate"] == 0.4 and mp["perturbed_steps"] == int(mask[:-1].sum())
        expected = np.zeros(meta["frames"] - 1, bool)
        for k, n in mp["bursts"]:
            expected[k:k + n] = True
        np.testing.assert_array_equal(mask[:-1], expected)
        assert mp["min_clearance_m"] >= 0.0
        np.testing.assert_array_equal(load_gnm_trajectory(str(d))["perturbed"], mask)
        total += int(mask[:-1].sum())
    assert total == pz["perturbed_steps"] > 0


def test_gnm_drops_the_windows_whose_future_holds_a_perturbed_command(tmp_path, tiny_config):
    pytest.importorskip("torch")
    from hydra_sim.cli import main
    from hydra_server.training.gnm import GNMDataset, load_trajectories

    out = tmp_path / "ds"
    assert main(["record", "--out", str(out), "--episodes", "3", "--seed", "7", "--image-size", "16", "--quiet",
                 "--perturb-rate", "0.3"]) == 0
    trajs = load_trajectories([out])
    ds = GNMDataset(trajs, tiny_config)
    K, H = tiny_config.context_length, tiny_config.horizon
    expected_drop = expected_kept = 0
    history_perturbed = False
    kept = {}
    for i in range(len(ds)):
        traj, t = ds.window_frames(i)
        kept.setdefault(traj.name, set()).add(t)
    for traj in trajs:
        assert traj.perturbed is not None
        for t in range(K, len(traj) - H):
            future = traj.perturbed[t:t + H].any()
            expected_drop += int(future)
            expected_kept += int(not future)
            assert (t in kept.get(traj.name, set())) == (not future), (traj.name, t)
            history_perturbed |= (not future) and bool(traj.perturbed[t - K:t].any())
    assert expected_drop > 0 and history_perturbed  # recoveries after a burst are kept
    assert ds.dropped_backward == 0 and ds.dropped_perturbed == expected_drop and len(ds) == expected_kept
    assert ds.summary()["dropped_perturbed_windows"] == expected_drop
