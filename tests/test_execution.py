"""The robot executes what the planner scored: unicycle kinematics (Eq. arc), DLP's coupled
commands, the calibrated KPC, the client's path tracker and the closed-loop harness's verdicts."""

import math

import numpy as np
import pytest
import torch

from hydra_server.planning import DiscreteLatentPlanner, DLPConfig, Goal, History, KPCWeights
from hydra_server.planning.context import PlanningContext
from hydra_server.planning.costs import geometric_goal_cost, kpc_cost
from hydra_server.planning.kinematics import arc_command, integrate_unicycle, unicycle_actions

DT = 0.25


def _commands():
    # forward arcs, a turn in place, a right arc: what the demonstrations do
    return torch.tensor([[0.8, 0.5]] * 5 + [[0.0, 1.2]] * 3 + [[0.5, -0.7]] * 4)


def test_arcs_through_a_drivable_path_are_its_commands():
    a = _commands()
    poses = integrate_unicycle(a, DT)
    torch.testing.assert_close(unicycle_actions(poses, DT), a, atol=1e-4, rtol=0)
    # batched, any leading shape
    b = torch.stack([a, a.flip(0)])
    torch.testing.assert_close(unicycle_actions(integrate_unicycle(b, DT), DT), b, atol=1e-4, rtol=0)


def test_arcs_hit_every_waypoint_of_a_path_that_slides_sideways():
    # A pose path no unicycle can follow exactly (a sideways slide of 4 cm per step while going
    # straight): every waypoint's position is still reached, errors never accumulate.
    poses = torch.stack([torch.arange(1, 13) * 0.2, torch.arange(1, 13) * 0.04, torch.zeros(12)], dim=-1)
    reached = integrate_unicycle(unicycle_actions(poses, DT), DT)
    assert float((reached[:, :2] - poses[:, :2]).norm(dim=-1).max()) < 1e-4


def test_slow_steps_turn_by_the_waypoint_heading():
    v, w = arc_command(torch.tensor(0.01), torch.tensor(0.02), torch.tensor(0.3), DT)
    assert float(v) == pytest.approx(0.04) and float(w) == pytest.approx(1.2)
    v, w = arc_command(torch.tensor(1.0), torch.tensor(0.0), torch.tensor(0.0), 1.0)
    assert float(v) == pytest.approx(1.0) and float(w) == 0.0
    with pytest.raises(ValueError, match="poses: expected shape"):
        unicycle_actions(torch.zeros(4, 2), DT)
    with pytest.raises(ValueError, match="dt=0"):
        unicycle_actions(torch.zeros(4, 3), 0)


def _history(batch):
    return History(poses=batch["hist_poses"][0], actions=batch["hist_actions"][0], latents=batch["hist_latents"][0])


@pytest.mark.parametrize("execute", ["scored", "flow"])
def test_dlp_commands_realise_the_returned_poses(tiny_model, tiny_batch, execute):
    dt = tiny_model.config.dt
    for bearing in (-75, -30, 0, 45, 75):
        b = math.radians(bearing)
        plan = DiscreteLatentPlanner(tiny_model, DLPConfig(candidates=8, execute=execute)).plan(
            _history(tiny_batch), Goal(position=[2 * math.cos(b), 2 * math.sin(b)]),
            generator=torch.Generator().manual_seed(bearing + 100))
        # The commands are the arcs through the returned poses (a random model's poses may jump
        # behind the robot, so the round trip itself is checked on drivable paths above).
        np.testing.assert_allclose(plan.actions, unicycle_actions(torch.as_tensor(plan.poses), dt).numpy(), atol=1e-5)
        if execute == "scored":  # the executed poses are the winner's scored rollout
            best = plan.candidate_poses[int(plan.candidate_costs.argmin())]
            np.testing.assert_allclose(plan.poses, best, atol=1e-6)


def test_dlp_first_iteration_is_the_unperturbed_prior(tiny_model, tiny_batch):
    hist = _history(tiny_batch)
    cfg = DLPConfig(iterations=2, candidates=5, gumbel=False)
    plan = DiscreteLatentPlanner(tiny_model, cfg).plan(hist, Goal(position=[1.0, 0.0]),
                                                       generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        ctx = PlanningContext(tiny_model, hist, tiny_model.config.horizon)
    # Without Site 2, iteration 0's candidates all are the prior's greedy rollout ...
    np.testing.assert_allclose(plan.candidate_poses[:5], np.broadcast_to(ctx.prior_rollout.poses.numpy(), (5, 4, 3)),
                               atol=1e-5)
    # ... and Site 1 varies iteration 1's (candidate 0 of it is its unperturbed intent).
    assert len({tuple(np.round(p.reshape(-1), 4)) for p in plan.candidate_poses[5:]}) > 1


def _terms(c_geo, c_vq, weights):
    B, T = c_vq.shape
    zeros = torch.zeros(B, T)
    return kpc_cost(c_geo=c_geo, c_img=zeros, c_prior=zeros, c_ent=zeros, c_vq=c_vq, weights=weights)


def test_normalised_kpc_lets_manifold_rejection_decide():
    # Four candidates; 0 and 1 are otherwise equal, 1 drives into what the visual codebook cannot
    # represent (a quantisation error spike). In raw units that spike (0.003 cosine for 3 steps)
    # is worth under a centimetre; normalised, it is worth C_geo's spread and candidate 1 loses.
    c_geo = torch.tensor([1.00, 0.99, 1.20, 1.40])
    c_vq = torch.full((4, 6), 0.010)
    c_vq[1, :3] = 0.013
    raw = _terms(c_geo, c_vq, KPCWeights(normalize=False))
    norm = _terms(c_geo, c_vq, KPCWeights())
    assert int(raw["total"].argmin()) == 1  # raw units: the spike is invisible
    assert int(norm["total"].argmin()) == 0  # normalised: an otherwise equal candidate wins
    torch.testing.assert_close(norm["geo"] + norm["img"] + norm["prior"] + norm["ent"] + norm["vq"], norm["total"])
    # A term that does not vary across the candidates (an uninformed codebook) adds nothing.
    flat = _terms(c_geo, torch.full((4, 6), 0.3), KPCWeights())
    assert float(flat["vq"].abs().max()) == 0.0 and int(flat["total"].argmin()) == 1
    # Noise below a term's floor is not blown up to C_geo's scale.
    jitter = _terms(c_geo, 0.3 + 1e-5 * torch.randn(4, 6, generator=torch.Generator().manual_seed(0)), KPCWeights())
    assert int(jitter["total"].argmin()) == 1


def test_reach_cost_charges_a_drift_off_the_goal_bearing():
    # Two 2.4 m plans toward a goal 8 m ahead: one straight, one drifting 0.3 m right while
    # turning away. Their end distances differ by millimetres; the heading term separates them.
    t = torch.linspace(0.2, 2.4, 12)
    straight = torch.stack([t, torch.zeros(12), torch.zeros(12)], -1)
    drift = torch.stack([t, -0.3 * (t / 2.4) ** 2, -0.25 * t / 2.4], -1)
    both = torch.stack([straight, drift])
    goal = torch.tensor([8.0, 0.0])
    final = geometric_goal_cost(both, goal, "final")
    reach = geometric_goal_cost(both, goal, "reach")
    assert float(final[1] - final[0]) < 0.01
    assert float(reach[1] - reach[0]) > 0.1
    # Through the goal: the heading term fades out there, so passing through it costs ~0.
    through = torch.stack([torch.linspace(0.25, 3.0, 12), torch.zeros(12), torch.zeros(12)], -1)[None]
    assert float(geometric_goal_cost(through, torch.tensor([1.5, 0.0]), "reach")) < 1e-6
    assert DLPConfig().goal_cost == "reach"


class _Plan:
    def __init__(self, poses, stamp, dt=DT):
        self.poses, self.observation_stamp, self.dt = np.asarray(poses, float), stamp, dt
        self.valid_until = stamp + len(poses) * dt


def test_path_tracker_follows_the_ensembled_path_with_feedback():
    from hydra_client import PathTracker

    tr = PathTracker(lookahead=0.5)
    assert tr.command(0.0, (0, 0, 0)) is None  # nothing to follow: stop
    # A straight 1 m/s plan from the odometry pose (2, 1, 90 deg): the path runs along +y there.
    poses = [(0.25 * (k + 1), 0.0, 0.0) for k in range(12)]
    tr.add(_Plan(poses, 10.0), (2.0, 1.0, math.pi / 2))
    ref = tr.reference(10.0, 11.0)
    np.testing.assert_allclose(ref, [2.0, 2.0, math.pi / 2], atol=1e-9)
    v, w = tr.command(10.0, (2.0, 1.0, math.pi / 2))  # on the path: drive it straight at its speed
    assert v == pytest.approx(1.0) and w == pytest.approx(0.0, abs=1e-9)
    # 20 cm off it at +x: heading +y, the path lies at -x, to the robot's left: steer left.
    v, w = tr.command(10.0, (2.2, 1.0, math.pi / 2))
    assert w > 0.5
    # Two overlapping plans: the newer weighs more (ACT weights, m < 0).
    tr.add(_Plan([(0.25 * (k + 1), 0.5, 0.0) for k in range(12)], 10.5), (2.0, 1.5, math.pi / 2))
    ref = tr.reference(10.5, 11.5)
    assert 1.5 < ref[0] < 1.75 and ref[1] == pytest.approx(2.5)  # between the paths' x (2.0, 1.5), nearer the new
    assert tr.command(14.0, (2.0, 3.0, math.pi / 2)) is None  # both expired: stop, never reuse


def test_outcome_classes():
    from hydra_sim.evaluate import classify

    assert classify(True, None, 0.4, (0.1, 0.3)) == "success"
    assert classify(False, "obstacle", 4.0, (3.0, 1.0)) == "obstacle_contact"
    assert classify(False, "wall", 3.0, (2.0, -1.0)) == "wall_contact"
    assert classify(False, None, 0.9, (0.1, -0.9)) == "missed_lateral"
    assert classify(False, "wall", 0.9, (0.1, -0.9)) == "missed_lateral"  # near miss first, then the wall
    assert classify(False, None, 0.8, (-0.7, 0.2)) == "overshoot"
    assert classify(False, None, 5.0, (5.0, 0.0)) == "timeout"


def test_charge_latency_option():
    import argparse

    from hydra_sim.cli import charge_latency

    assert charge_latency("measured") is None and charge_latency("0.9") == 0.9
    for bad in ("-1", "soon", "nan", "inf"):
        with pytest.raises(argparse.ArgumentTypeError, match="measured"):
            charge_latency(bad)


def test_reference_rows_bound_the_table(tmp_path):
    pytest.importorskip("pybullet")
    from hydra_sim.evaluate import evaluate, run_reference_trial

    ceiling = run_reference_trial("expert", "obstructed", 500, 0.35, max_time=40)
    assert ceiling.success and ceiling.outcome == "success" and ceiling.closest_approach_m <= 0.5
    floor = run_reference_trial("pursuit", "obstructed", 500, 0.35, max_time=40)
    assert floor.outcome == "obstacle_contact" and floor.collided and floor.contact == "obstacle"
    s = evaluate(None, family="corner", planner="pursuit", trials=1, seed=500, max_time=40, plot_dir=tmp_path)
    assert s["outcomes"] == {"wall_contact": 1} and s["executor"] is None
    png = list(tmp_path.glob("pursuit_corner_500_*.png"))
    assert len(png) == 1 and png[0].stat().st_size > 1000


def _stacked_unicycle_actions(poses, dt):
    """Eq. arc on stacked (..., 3) poses, step by step: the reference the per-axis loop must match."""
    from hydra_server.model.geometry import wrap_angle

    def arc_end(q, v, w):
        half = w * dt / 2
        sinc = torch.where(half.abs() > 1e-6, torch.sin(half) / half.where(half.abs() > 1e-6, torch.ones_like(half)),
                           torch.ones_like(half))
        chord = v * dt * sinc
        th = q[..., 2]
        return torch.stack([q[..., 0] + chord * torch.cos(th + half), q[..., 1] + chord * torch.sin(th + half),
                            wrap_angle(th + w * dt)], dim=-1)

    q, out, reached = torch.zeros_like(poses[..., 0, :]), [], []
    for k in range(poses.shape[-2]):
        t = poses[..., k, :]
        dx, dy = t[..., 0] - q[..., 0], t[..., 1] - q[..., 1]
        c, s = torch.cos(q[..., 2]), torch.sin(q[..., 2])
        v, w = arc_command(c * dx + s * dy, -s * dx + c * dy, t[..., 2] - q[..., 2], dt)
        out.append(torch.stack([v, w], dim=-1))
        q = arc_end(q, v, w)
        reached.append(q)
    return torch.stack(out, dim=-2), torch.stack(reached, dim=-2)


@pytest.mark.parametrize("scale", [1.0, 0.01])  # 0.01: below the arc speed, steered by heading
def test_unicycle_recurrences_match_the_stacked_reference(scale):
    g = torch.Generator().manual_seed(3)
    poses = torch.cumsum(torch.randn(18, 12, 3, generator=g) * torch.tensor([0.2 * scale, 0.1 * scale, 0.3]), dim=1)
    poses[::3, :, 2] = 0  # straight: the sinc's small-angle branch
    actions, reached = _stacked_unicycle_actions(poses, DT)
    # With autograd the recurrences run on torch tensors: bit for bit the stacked reference.
    with_grad, grad_actions = poses.clone().requires_grad_(), actions.clone().requires_grad_()
    assert torch.equal(unicycle_actions(with_grad, DT).detach(), actions)
    assert torch.equal(integrate_unicycle(grad_actions, DT).detach(), reached)
    unicycle_actions(with_grad, DT).sum().backward()
    assert with_grad.grad is not None and torch.isfinite(with_grad.grad).all()
    # Without, on NumPy arrays on the host: the same lines, float32 libm instead of torch's kernels.
    host = unicycle_actions(poses, DT)
    assert host.dtype == poses.dtype and host.device == poses.device and not host.requires_grad
    torch.testing.assert_close(host, actions, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(integrate_unicycle(actions, DT), reached, rtol=1e-5, atol=1e-5)
    # float64 stays float64 on the host, and the leading axes may be absent.
    torch.testing.assert_close(unicycle_actions(poses.double(), DT), actions.double(), rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(unicycle_actions(poses[0], DT), actions[0], rtol=1e-5, atol=1e-4)
