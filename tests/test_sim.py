"""hydra_sim: scenarios, the pybullet world, the expert and GNM recording (fast, CPU)."""
import json
import math
import os
import pickle
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("pybullet")

from hydra_sim.expert import ExpertParams, astar, plan_path, run_episode  # noqa: E402
from hydra_sim.scene import (  # noqa: E402
    ALL_FAMILIES,
    FAMILIES,
    FOLLOW_FAMILIES,
    MAX_EXPERT_CLEARANCE,
    PAPER_START_YAW_OFFSETS,
    ROBOT_RADIUS,
    generate_scenario,
)
from hydra_sim.world import SimWorld  # noqa: E402

SEEDS = range(8)


@pytest.mark.parametrize("family", ALL_FAMILIES)
def test_scenario_deterministic_per_seed(family):
    a, b, c = generate_scenario(family, 11), generate_scenario(family, 11), generate_scenario(family, 12)
    assert a == b and a.to_dict() == b.to_dict()
    assert json.loads(json.dumps(a.to_dict())) == a.to_dict()  # pure data
    assert a != c
    np.testing.assert_array_equal(a.occupancy().occ, b.occupancy().occ)
    with SimWorld(a) as wa, SimWorld(b) as wb, SimWorld(c) as wc:
        ia, ib, ic = wa.render(), wb.render(), wc.render()
    assert ia.shape == (64, 64, 3) and ia.dtype == np.uint8
    np.testing.assert_array_equal(ia, ib)
    assert np.abs(ia.astype(int) - ic.astype(int)).mean() > 2.0
    assert ia.std() > 5.0  # the image carries information


def test_start_yaw_offset_keeps_geometry():
    base = generate_scenario("obstructed", 3)
    assert base.start_yaw_offset == 0.0
    for off in PAPER_START_YAW_OFFSETS:
        sc = generate_scenario("obstructed", 3, start_yaw_offset=off)
        assert sc == base.with_start_yaw_offset(off)
        assert (sc.walls, sc.obstacles, sc.goal, sc.start[:2]) == (base.walls, base.obstacles, base.goal, base.start[:2])
        assert math.isclose(math.remainder(sc.start[2] - sc.heading_ref - off, 2 * math.pi), 0.0, abs_tol=1e-9)
    # for the room families the reference heading points at the goal
    gx, gy = base.goal[0] - base.start[0], base.goal[1] - base.start[1]
    assert math.isclose(base.heading_ref, math.atan2(gy, gx), abs_tol=1e-5)


def test_occupancy_grid_and_inflation():
    sc = generate_scenario("unobstructed", 0)
    g = sc.occupancy()
    assert g.resolution == pytest.approx(0.1)
    for w in sc.walls:
        assert not g.is_free(w.x, w.y)
    assert g.is_free(*sc.start[:2]) and g.is_free(*sc.goal)
    big = g.inflate(0.5)
    assert (big.occ >= g.occ).all() and big.occ.sum() > g.occ.sum()
    ob = next(o for o in sc.obstacles if o.shape == "cylinder") if any(
        o.shape == "cylinder" for o in sc.obstacles) else None
    if ob is not None:  # a point 0.4 m off the cylinder's surface: free, but not after 0.5 inflation
        px, py = ob.x + ob.r + 0.4, ob.y
        assert g.is_free(px, py) and not big.is_free(px, py)


@pytest.mark.parametrize("family", FAMILIES)
def test_family_defining_property(family):
    for seed in SEEDS:
        sc = generate_scenario(family, seed)
        g = sc.occupancy()
        footprint = g.inflate(ROBOT_RADIUS)
        s, goal = sc.start[:2], sc.goal
        if family == "unobstructed":
            assert footprint.segment_free(s, goal), seed
            assert 7.5 <= sc.straight_distance() <= 8.5
        elif family == "obstructed":
            assert not footprint.segment_free(s, goal), seed
            path = astar(g, np.array(s), np.array(goal), ROBOT_RADIUS + MAX_EXPERT_CLEARANCE)
            assert path is not None and len(path) > 2, seed
            assert 7.5 <= sc.straight_distance() <= 8.5
        else:
            assert not g.line_of_sight(s, goal), seed
            with SimWorld(sc) as w:
                assert not w.goal_in_line_of_sight() and not w.goal_visible(), seed
            path = plan_path(sc, ExpertParams())
            assert path is not None
            length = np.linalg.norm(np.diff(path, axis=0), axis=1).sum()
            assert 6.5 <= length <= 10.0, (seed, length)
    if family == "unobstructed":
        with SimWorld(sc) as w:
            assert w.goal_in_line_of_sight() and w.goal_visible()


def test_training_mix_covers_layouts():
    layouts = {generate_scenario("training", s).layout for s in range(30)}
    assert layouts == {"unobstructed", "obstructed", "corner", "roam"}


def test_collision_with_wall_is_detected_by_contact():
    sc = generate_scenario("corner", 0)  # leg 1 runs along +x from the start; an end wall closes it
    with SimWorld(sc) as w:
        assert np.allclose(w.pose(), 0.0)
        infos = [w.step(1.0, 0.0) for _ in range(60)]
        hits = [i for i, inf in enumerate(infos) if inf.collided]
        assert hits, "driving into the end wall must collide"
        assert not w.in_collision()  # stopped at the last contact-free pose
        assert w.velocity == (0.0, 0.0)
        x_hit = w.world_pose()[0]
        # the physics engine agrees the robot is touching (within one collision substep)
        import pybullet as p
        d = min(pt[8] for b in w._obstacle_ids
                for pt in p.getClosestPoints(w._robot, b, 1.0, physicsClientId=w._client))
        assert 0.0 <= d <= w.collision_step + 1e-6
        # pushing on does not move it; backing away works
        again = w.step(1.0, 0.0)
        assert again.collided and abs(w.world_pose()[0] - x_hit) < w.collision_step + 1e-9
        back = w.step(-0.5, 0.0)
        assert not back.collided and w.world_pose()[0] < x_hit


def test_speed_and_acceleration_limits():
    sc = generate_scenario("unobstructed", 1)
    with SimWorld(sc) as w:
        prev = (0.0, 0.0)
        for v, wz in [(5.0, 5.0)] * 8 + [(-5.0, -5.0)] * 4:
            info = w.step(v, wz)
            assert info.commanded == (v, wz)
            av, aw = info.applied
            assert abs(av - prev[0]) <= w.max_accel * w.dt + 1e-9
            assert abs(aw - prev[1]) <= w.max_yaw_accel * w.dt + 1e-9
            assert abs(av) <= w.max_speed + 1e-9 and abs(aw) <= w.max_yaw_rate + 1e-9
            prev = info.applied
        assert max(abs(prev[0]), abs(prev[1])) > 0
        # advance: time passes by the requested amount, with the same limits, at the current command
        w.reset()
        info = w.advance(0.6, 1.0, 0.0)
        assert w.time == pytest.approx(0.6) and info.time == pytest.approx(0.6)
        assert info.applied[0] <= 0.6 * w.max_accel + 1e-9
        x = w.pose()[0]
        # integrated distance of the stepwise ramp: 0.25*0.25 + 0.5*0.25 + 0.6*0.1
        assert x == pytest.approx(0.25 * 0.25 + 0.5 * 0.25 + 0.6 * 0.1, abs=1e-6)
        info = w.advance(0.5)  # keeps executing the current command
        assert info.applied[0] == pytest.approx(1.0) and w.time == pytest.approx(1.1)


def test_odometry_frame():
    sc = generate_scenario("obstructed", 2, start_yaw_offset=math.radians(30))
    with SimWorld(sc) as w:
        assert np.allclose(w.pose(), 0.0)
        g = w.goal_odom()
        assert np.hypot(*g) == pytest.approx(w.distance_to_goal())
        assert math.atan2(g[1], g[0]) == pytest.approx(-math.radians(30), abs=1e-4)
        for _ in range(4):
            w.step(0.5, 0.0)
        x, y, yaw = w.pose()
        assert x > 0.3 and abs(y) < 1e-9 and abs(yaw) < 1e-9


def test_render_speed():
    with SimWorld(generate_scenario("training", 5), supersample=2) as w:
        w.render()
        t = time.perf_counter()
        for _ in range(10):
            w.render()
        ms = (time.perf_counter() - t) / 10 * 1000
    assert ms < 50.0, f"64x64 render took {ms:.1f} ms"


def test_render_labels_match_the_image():
    from hydra_sim.world import LABEL_MIXED, LABEL_OBSTACLE, LABEL_OTHER, LABEL_WALL

    sc = generate_scenario("obstructed", 9000)  # the start faces the goal; an obstacle blocks the way
    with SimWorld(sc, supersample=2) as w:
        x, y, yaw = w.world_pose()
        img, lab = w.render_labels_at(x, y, yaw)
        assert np.array_equal(img, w.render_at(x, y, yaw)) and lab.shape == (64, 64)
        assert set(np.unique(lab)) == {LABEL_MIXED, LABEL_OTHER, LABEL_WALL, LABEL_OBSTACLE}
        assert (lab[-1] == LABEL_OTHER).all()  # the bottom row is floor


@pytest.mark.parametrize("family", ALL_FAMILIES)
def test_expert_demonstrations_are_safe_and_reach_the_goal(family):
    for seed in range(3):
        sc = generate_scenario(family, 100 + seed)
        if family != "training":
            sc = sc.with_start_yaw_offset(PAPER_START_YAW_OFFSETS[(seed * 2) % 5])
        params = ExpertParams.sample(seed)
        with SimWorld(sc) as w:
            ep = run_episode(w, params, render=False)
            assert ep.success and not ep.collided and w.collisions == 0, (family, seed, ep.reason)
            assert ep.final_distance <= 0.5
            a = ep.actions
            assert np.all(np.abs(a[:, 0]) <= w.max_speed + 1e-6) and np.all(np.abs(a[:, 1]) <= w.max_yaw_rate + 1e-6)
            assert np.all(np.abs(np.diff(a[:-1, 0])) <= w.max_accel * w.dt + 1e-5)
            assert np.all(np.abs(np.diff(a[:-1, 1])) <= w.max_yaw_accel * w.dt + 1e-5)
            assert np.allclose(ep.actions, ep.applied, atol=1e-6)  # the expert respects the limits
            assert a[:-1, 0].max() <= params.cruise_speed + 1e-6


def test_record_gnm_layout(tmp_path, capsys):
    from hydra_sim.cli import main
    from hydra_sim.record import load_gnm_trajectory

    out = tmp_path / "ds"
    rc = main(["record", "--out", str(out), "--episodes", "2", "--seed", "3", "--families", "corner,training",
               "--image-size", "32", "--quiet"])
    assert rc == 0
    assert "kept 2/2 episodes" in capsys.readouterr().out
    summary = json.loads((out / "dataset.json").read_text())
    assert summary["kept"] == 2 and len(summary["trajectories"]) == 2
    for name in summary["trajectories"]:
        d = out / name
        meta = json.loads((d / "meta.json").read_text())
        n = meta["frames"]
        jpgs = sorted(f for f in os.listdir(d) if f.endswith(".jpg"))
        assert len(jpgs) == n and {f"{t}.jpg" for t in range(n)} == set(jpgs)
        with open(d / "traj_data.pkl", "rb") as f:
            traj = pickle.load(f)
        assert set(traj) == {"position", "yaw"}
        assert traj["position"].shape == (n, 2) and traj["position"].dtype == np.float64
        assert traj["yaw"].shape == (n,) and traj["yaw"].dtype == np.float64
        acts = np.load(d / "actions.npy", allow_pickle=False)
        assert acts.shape == (n, 2) and acts.dtype == np.float32
        np.testing.assert_array_equal(acts[-1], acts[-2])
        assert np.allclose(traj["position"][0], 0) and traj["yaw"][0] == 0.0
        assert meta["success"] and meta["family"] in ("corner", "training")
        assert np.hypot(*(traj["position"][-1] - meta["goal_odom"])) <= 0.5
        # poses follow the commanded actions (unicycle, dt = 0.25): consistent frames and actions
        step = np.linalg.norm(np.diff(traj["position"], axis=0), axis=1)
        assert np.allclose(step, np.abs(acts[:-1, 0]) * meta["dt"], atol=0.02)
        back = load_gnm_trajectory(str(d))
        assert len(back["frames"]) == n and back["frames"][0].shape == (32, 32, 3)
        # the scenario is rebuilt from (family, seed)
        assert generate_scenario(meta["family"], meta["seed"]).goal == tuple(meta["goal_world"])


def test_cli_eval_needs_a_server():
    from hydra_sim.cli import main

    with pytest.raises(SystemExit):
        main(["eval"])  # --server is required


def test_sim_does_not_import_torch():
    code = ("import sys, hydra_sim, hydra_sim.world, hydra_sim.expert, hydra_sim.record, hydra_sim.cli; "
            "assert 'torch' not in sys.modules and 'hydra_server' not in sys.modules; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_failed_attempts_are_discarded_and_counted(tmp_path, monkeypatch):
    import hydra_sim.expert as expert
    from hydra_sim.record import record_dataset

    monkeypatch.setattr(expert, "plan_path", lambda sc, params: None)  # A* "fails" everywhere
    s = record_dataset(str(tmp_path / "ds"), 1, 0, ("obstructed",), image_size=16, max_attempts=2)
    fam = s["per_family"]["obstructed"]
    assert s["kept"] == 0 and fam["discarded"] == 2 and fam["discarded_by_reason"] == {"no_path": 2}
    assert fam["failed_indices"] == [0] and fam["discard_rate"] == 1.0
    assert sorted(os.listdir(tmp_path / "ds")) == ["dataset.json"]  # nothing half-written is left


@pytest.mark.parametrize("family", FOLLOW_FAMILIES)
def test_path_following_families(family):
    for seed in range(4):
        sc = generate_scenario(family, seed)
        g = sc.occupancy()
        path = plan_path(sc, ExpertParams())
        assert path is not None, seed
        length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
        s, goal = sc.start[:2], sc.goal
        if family == "obstructed_goal":  # blocked and hidden: the goal is right behind the obstacle
            assert not g.line_of_sight(s, goal) and not g.inflate(ROBOT_RADIUS).segment_free(s, goal), seed
            assert 6.0 <= sc.straight_distance() <= 9.0 and length > sc.straight_distance(), seed
        elif family == "long_distance":  # 20-30 m, crossing the divider's open side at the fork
            assert 20.0 <= length <= 30.0, (seed, length)
            side = np.sign(s[1])
            mid = path[(path[:, 0] > sc.start[0] + 6.0) & (path[:, 0] < sc.goal[0] - 6.0)]
            assert np.sign(goal[1]) == side and len(mid) and (np.sign(mid[:, 1]) == -side).all(), seed
        else:  # corridor: two turns, no line of sight
            assert not g.line_of_sight(s, goal), seed
            assert 8.0 <= length <= 15.0, (seed, length)


def test_route_gives_the_waypoints_ahead():
    from hydra_sim.evaluate import Route

    sc = generate_scenario("long_distance", 3)
    route = Route(sc, 2.0)
    gaps = np.linalg.norm(np.diff(route.waypoints, axis=0), axis=1)
    assert gaps.max() <= 2.0 + 1e-6 and np.allclose(route.waypoints[-1], sc.goal, atol=0.06)
    first = route.ahead(*sc.start[:2])
    assert len(first) == len(route.waypoints)  # at the start everything lies ahead
    wx, wy = route.waypoints[4]
    later = route.ahead(wx, wy)
    assert len(later) == len(route.waypoints) - 5 and np.allclose(later[-1], route.waypoints[-1])
    # Progress never runs backwards: back at the start, the passed waypoints stay passed.
    assert len(route.ahead(*sc.start[:2])) == len(later)
    with pytest.raises(ValueError, match="waypoint_spacing"):
        Route(sc, 0.0)
