"""Path following: the shared vocabulary candidates (Eq. candidates), CFG (vocabulary and
extrapolation) scored by Eq. subgoal, and Sampling scored by Eq. chamfer / Eq. pathcost."""

import math
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from hydra_server.planning.candidates import candidate_split, decode_vocabulary_candidates, vocabulary_candidates
from hydra_server.planning.cfg import CFGConfig, CFGPathFollower, resample_path
from hydra_server.planning.context import PlanningContext
from hydra_server.planning.kinematics import unicycle_actions
from hydra_server.planning.subgoal import densify
from hydra_server.planning.costs import chamfer_path_cost, path_cost, prior_deviation, subgoal_tracking_cost
from hydra_server.planning.motion import CodeConstraints, CodeMotionTable
from hydra_server.planning.sampling import SamplingConfig, SamplingPathFollower
from hydra_server.planning.types import Deadline, Goal, History

H = 4  # the tiny preset's horizon
GOAL = Goal(position=[1.0, 0.5])


@pytest.fixture
def history(tiny_batch):
    b = tiny_batch
    return History(poses=b["hist_poses"][0], actions=b["hist_actions"][0], latents=b["hist_latents"][0])


def _ctx(model, history, forbidden=(None, None)):
    with torch.inference_mode():
        return PlanningContext(model, history, H, *forbidden)


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _mix_target(mix, z_bar, codebook, allowed):
    """The code c whose span{z_bar_t, e_c} holds every step of a (normalised) mix, and lambda."""
    best = None
    for c in allowed.nonzero().squeeze(-1).tolist():
        A = torch.stack([z_bar, codebook[c].expand_as(z_bar)], dim=-1)  # (h, D, 2)
        coef = torch.linalg.lstsq(A, mix[..., None]).solution  # (h, 2, 1)
        res = (A @ coef - mix[..., None]).norm(dim=(-2, -1)).max()
        if best is None or res < best[0]:
            lam = coef[:, 1, 0] / coef[:, :, 0].sum(-1)  # b / (a + b): the mix before normalising
            best = (float(res), c, lam)
    return best


def test_candidate_split():
    assert candidate_split(33, 64) == (16, 16)
    assert candidate_split(33, 5) == (5, 27)  # each allowed code once; the rest become mixes
    assert candidate_split(4, 64) == (2, 1)
    assert candidate_split(1, 64) == (0, 0)


def test_vocabulary_candidates_structure(tiny_model, history):
    ctx = _ctx(tiny_model, history)
    z_bar, book = ctx.prior.pose.z, tiny_model.pose_codebook.codebook()
    V = book.shape[0]
    allowed = torch.zeros(V, dtype=torch.bool)
    allowed[[1, 4, 6, 9, 13]] = True
    for n, allow in ((33, None), (33, allowed), (9, None)):
        mask = torch.ones(V, dtype=torch.bool) if allow is None else allow
        cand = vocabulary_candidates(z_bar, book, n, allow, _gen())
        n_pure, n_mix = candidate_split(n, int(mask.sum()))
        assert cand.shape == (n, H, book.shape[1])
        torch.testing.assert_close(cand.norm(dim=-1), torch.ones(n, H))
        assert torch.equal(cand[0], z_bar[0])  # the expert default, untouched
        pure = cand[1:1 + n_pure]
        assert torch.equal(pure, pure[:, :1].expand_as(pure))  # constant over the horizon
        codes = (pure[:, 0] @ book.t()).argmax(-1)
        torch.testing.assert_close(pure[:, 0], book[codes])  # exactly codebook entries
        assert len(set(codes.tolist())) == n_pure  # without replacement
        assert mask[codes].all()
        for mix in cand[1 + n_pure:]:
            res, c, lam = _mix_target(mix, z_bar[0], book, mask)
            assert res < 1e-4 and mask[c]  # a mix only ever moves toward an allowed code
            assert float(lam.min()) >= 0.25 - 1e-3 and float(lam.max()) <= 1 + 1e-3
    # Budget below the vocabulary: a random subset, different per seed.
    subsets = {tuple((vocabulary_candidates(z_bar, book, 9, None, _gen(s))[1:5, 0] @ book.t()).argmax(-1).tolist())
               for s in range(4)}
    assert len(subsets) > 1


def test_vocabulary_candidate_noise(tiny_model, history):
    ctx = _ctx(tiny_model, history)
    z_bar, book = ctx.prior.pose.z, tiny_model.pose_codebook.codebook()
    clean = vocabulary_candidates(z_bar, book, 9, None, _gen())
    noisy = vocabulary_candidates(z_bar, book, 9, None, _gen(), noise_scale=0.3)
    assert torch.equal(noisy[0], z_bar[0])  # never on the expert default
    torch.testing.assert_close(noisy.norm(dim=-1), torch.ones(9, H))
    assert (noisy[1:] - clean[1:]).abs().amax(dim=(1, 2)).min() > 1e-3  # every other one perturbed
    with pytest.raises(ValueError, match="noise_alpha"):
        vocabulary_candidates(z_bar, book, 9, None, _gen(), noise_scale=0.3, noise_alpha=0.0)
    with pytest.raises(ValueError, match="allowed"):
        vocabulary_candidates(z_bar, book, 9, torch.zeros(book.shape[0], dtype=torch.bool))


def test_cfg_extrapolation_omega_zero_is_the_prior(tiny_model, history):
    ctx = _ctx(tiny_model, history)
    plan = CFGPathFollower(tiny_model, CFGConfig(variant="extrapolation", omega=0.0)).plan(history, GOAL)
    np.testing.assert_array_equal(plan.pose_codes, ctx.prior.pose.codes[0].numpy())
    np.testing.assert_array_equal(plan.action_codes, ctx.prior.action.codes[0].numpy())
    np.testing.assert_allclose(plan.poses, ctx.prior_rollout.poses[0].numpy(), atol=1e-6)
    np.testing.assert_allclose(plan.actions, ctx.prior_rollout.actions[0].numpy(), atol=1e-6)
    assert plan.candidate_poses.shape == (1, H, 3) and plan.cost_terms["track"] == plan.cost_terms["total"]
    # A strong guidance scale moves the plan away from the prior (on this seeded model).
    strong = CFGPathFollower(tiny_model, CFGConfig(variant="extrapolation", omega=3.0)).plan(history, GOAL)
    assert (strong.pose_codes != plan.pose_codes).any()
    assert strong.planner == "cfg" and strong.iterations_done == strong.iterations_requested == 1


def test_resample_path_is_even_in_arc_length():
    poses = resample_path(torch.tensor([[1.0, 0.0], [1.0, 1.0]]), 4)  # an L of length 2 from the robot
    torch.testing.assert_close(poses[:, :2], torch.tensor([[0.5, 0.0], [1.0, 0.0], [1.0, 0.5], [1.0, 1.0]]))
    torch.testing.assert_close(poses[:, 2], torch.tensor([0.0, 0.0, np.pi / 2, np.pi / 2]))
    assert torch.equal(resample_path(torch.zeros(1, 2), 3), torch.zeros(3, 3))  # null path: stay put


def test_cfg_vocabulary_requantises_every_candidate_and_picks_the_argmin(tiny_model, history):
    n = 33
    plan = CFGPathFollower(tiny_model, CFGConfig(num_candidates=n)).plan(history, GOAL, generator=_gen())
    ctx = _ctx(tiny_model, history)
    book = tiny_model.pose_codebook.codebook()
    z = vocabulary_candidates(ctx.prior.pose.z, book, n, None, _gen())  # the planner's candidates, same seed
    codes = (F.normalize(z, dim=-1) @ book.t()).argmax(-1)  # (n, h) nearest code of every intent
    assert codes.min() >= 0 and codes.max() < book.shape[0]
    with torch.inference_mode():
        snapped = ctx.rollout(codes, ctx.prior.action.codes.expand(n, -1)).poses
    np.testing.assert_allclose(plan.candidate_poses, snapped.numpy(), atol=1e-5)
    # Candidate 0 is the prior; the pure maneuvers are constant-code plans.
    np.testing.assert_allclose(plan.candidate_poses[0], ctx.prior_rollout.poses[0].numpy(), atol=1e-6)
    n_pure, _ = candidate_split(n, book.shape[0])
    assert torch.equal(codes[1:1 + n_pure], codes[1:1 + n_pure, :1].expand(-1, H))
    # Scored by Eq. subgoal; the winner is the argmin and is executed exactly as it was scored.
    expected = subgoal_tracking_cost(torch.as_tensor(plan.candidate_poses), GOAL.position).numpy()
    np.testing.assert_allclose(plan.candidate_costs, expected, rtol=1e-5)
    b = int(plan.candidate_costs.argmin())
    np.testing.assert_array_equal(plan.poses, plan.candidate_poses[b])
    np.testing.assert_array_equal(plan.pose_codes, codes[b].numpy())
    assert plan.cost_terms["total"] == pytest.approx(float(plan.candidate_costs.min()))
    # Actions: the arcs through the winner's poses, which integrate back onto them; the action
    # codes are the codes of those commands.
    with torch.inference_mode():
        actions = unicycle_actions(torch.as_tensor(plan.poses)[None], tiny_model.config.dt)
        action_codes = ctx.action_codes_for(actions)
    np.testing.assert_array_equal(plan.action_codes, action_codes[0].numpy())
    np.testing.assert_allclose(plan.actions, actions[0].numpy(), atol=1e-6)
    assert set(plan.timing) >= {"search", "decode", "total"}


def _forbidding_constraints(motion, chosen):
    """Constraints that forbid at least one of the pose codes the planner chooses unconstrained,
    so the test fails if the mask is ignored."""
    tries = [CodeConstraints(no_left_turns=True), CodeConstraints(no_right_turns=True),
             CodeConstraints(max_speed=float(motion.pose_speed.median())),
             CodeConstraints(max_speed=float(motion.pose_speed[chosen].min()) - 1e-3)]
    for c in tries:
        try:
            fp, fa = motion.forbidden(c)
        except ValueError:  # forbids every code
            continue
        if fp[chosen].any():
            return c, fp, fa
    pytest.fail("no constraint forbids a chosen pose code of the tiny model")


@pytest.mark.parametrize("planner", ["cfg", "cfg-extrapolation", "sampling"])
def test_forbidden_codes_are_never_chosen(tiny_model, history, planner):
    motion = CodeMotionTable(tiny_model)
    # The corridor off: this checks the vocabulary's masks (the turn in place has its own test).
    p = {"cfg": lambda: CFGPathFollower(tiny_model, CFGConfig(corridor_m=0.0), motion=motion),
         "cfg-extrapolation": lambda: CFGPathFollower(tiny_model, CFGConfig(variant="extrapolation", omega=2.0),
                                                      motion=motion),
         "sampling": lambda: SamplingPathFollower(tiny_model, motion=motion)}[planner]()
    goal = Goal(position=[0.5, 1.5], path=[[0.3, 0.3], [0.5, 1.5]])
    free = p.plan(history, goal, generator=_gen())
    constraints, fp, fa = _forbidding_constraints(motion, torch.as_tensor(free.pose_codes))
    for seed in range(3):
        plan = p.plan(history, goal, constraints=constraints, generator=_gen(seed))
        assert not fp[torch.as_tensor(plan.pose_codes)].any()
        assert not fa[torch.as_tensor(plan.action_codes)].any()
    if planner != "cfg-extrapolation":  # no candidate at all, not just the winner, uses a forbidden code
        ctx = _ctx(tiny_model, history, (fp, fa))
        with torch.inference_mode():
            codes, _ = decode_vocabulary_candidates(ctx, 33, _gen())
        assert not fp[codes].any()


def test_masked_vocabulary_uses_allowed_codes_only(tiny_model, history):
    # Forbid the prior's own codes and half the vocabulary: the expert default must snap elsewhere,
    # and the pure maneuvers are exactly the allowed codes (none is spent on a forbidden one).
    free = _ctx(tiny_model, history)
    V = tiny_model.config.pose_codebook_size
    fp = torch.zeros(V, dtype=torch.bool)
    fp[::2] = True
    fp[free.prior.pose.codes[0]] = True
    ctx = _ctx(tiny_model, history, (fp, None))
    with torch.inference_mode():
        codes, poses = decode_vocabulary_candidates(ctx, 33, _gen())
    assert not fp[codes].any()
    assert torch.equal(codes[0], ctx.prior.pose.codes[0])  # the masked prior's greedy codes
    n_pure = int((~fp).sum())
    assert torch.equal(codes[1:1 + n_pure, 0], (~fp).nonzero().squeeze(-1))
    assert torch.equal(codes[1:1 + n_pure], codes[1:1 + n_pure, :1].expand(-1, H))
    assert poses.shape == (33, H, 3)


def test_chamfer_ignores_speed_and_rewards_progress():
    path = torch.stack([torch.linspace(0, 3, 31), torch.zeros(31)], dim=-1)  # a 3 m straight line
    t = torch.arange(1, H + 1, dtype=torch.float32)
    fast = torch.stack([0.25 * t, torch.zeros(H), torch.zeros(H)], dim=-1)
    slow = fast.clone()
    slow[:, 0] *= 0.5  # the same line at half the speed
    both = torch.stack([fast, slow])
    near = chamfer_path_cost(both, path, progress_weight=0.0)
    torch.testing.assert_close(near[0], near[1])  # the nearest-point term is blind to speed
    cost = chamfer_path_cost(both, path, progress_weight=1.0)
    assert cost[0] < cost[1]  # further along = lower
    torch.testing.assert_close(near - cost, torch.tensor([10 / 30, 5 / 30]))  # rho = argmin index / (S - 1)


def test_path_cost_clamp():
    d, dev = torch.tensor([0.3, -0.2]), torch.tensor([5.0, 100.0])
    torch.testing.assert_close(path_cost(d, dev, 1.5), 1.5 * d)  # omega > 1: the prior term has zero weight
    torch.testing.assert_close(path_cost(d, dev, 1.0), d)
    torch.testing.assert_close(path_cost(d, dev, 0.25), 0.25 * d + 0.75 * dev)


@pytest.mark.parametrize("omega", [0.5, 1.0, 2.0])
def test_sampling_picks_the_minimal_path_cost(tiny_model, history, omega):
    cfg = SamplingConfig(omega=omega, progress_weight=1.0)
    goal = Goal(path=[[0.25, 0.0], [0.5, 0.1], [0.75, 0.25], [1.0, 0.4]])
    plan = SamplingPathFollower(tiny_model, cfg).plan(history, goal, generator=_gen())
    ctx = _ctx(tiny_model, history)
    poses = torch.as_tensor(plan.candidate_poses)
    # Scored against the path itself: the curve from the robot through the waypoints, every 10 cm.
    d_path = chamfer_path_cost(poses, densify(goal.reference_path(), shape="spline"), cfg.progress_weight)
    dev = prior_deviation(poses, ctx.prior_rollout.poses)
    np.testing.assert_allclose(plan.candidate_costs, path_cost(d_path, dev, omega).numpy(), rtol=1e-5, atol=1e-6)
    b = int(plan.candidate_costs.argmin())
    np.testing.assert_array_equal(plan.poses, plan.candidate_poses[b])
    t = plan.cost_terms
    assert t["total"] == pytest.approx(float(plan.candidate_costs.min()), abs=1e-6)
    assert t["path"] + t["prior"] == pytest.approx(t["total"], abs=1e-6)
    if omega >= 1:
        assert t["prior"] == 0.0
    np.testing.assert_allclose(plan.candidate_poses[0], ctx.prior_rollout.poses[0].numpy(), atol=1e-6)
    assert plan.planner == "sampling" and plan.iterations_done == 1


def test_sampling_scores_the_distance_to_the_path_not_to_sparse_waypoints():
    from hydra_server.planning.costs import chamfer_path_cost

    # Waypoints 2 m apart on the x axis; a candidate driving exactly along it is up to 1 m from
    # every waypoint, one 0.5 m beside it is nearer some of them. Against the densified path the
    # one on it wins.
    path = torch.tensor([[2.0, 0.0], [4.0, 0.0]])
    x = torch.linspace(0.25, 3.0, 12)
    on = torch.stack([x, torch.zeros(12), torch.zeros(12)], -1)
    beside = torch.stack([x, torch.full((12,), 0.5), torch.zeros(12)], -1)
    both = torch.stack([on, beside])
    dense = chamfer_path_cost(both, densify(path), 0.0)
    assert float(dense[0]) < 0.03 and float(dense[1]) > 0.45  # within the 10 cm resampling
    sparse = chamfer_path_cost(both, path, 0.0)
    assert float(sparse[0]) > 0.5  # the waypoints alone barely tell the two apart
    assert densify(path).shape == (41, 2) and torch.equal(densify(path)[0], torch.zeros(2))


def test_spline_reads_sparse_waypoints_as_the_route_they_sample():
    from hydra_server.planning.subgoal import _distance_to, catmull_rom, path_curve

    # A route around a right-angle bend of radius 1 m (the arc centred on (0, 1)), sampled every ~2 m
    # of arc as a global planner would: the chords cut the bend's inside, the curve stays near it.
    th = torch.linspace(0, math.pi / 2, 200)
    route = torch.cat([torch.stack([torch.linspace(-3, 0, 60), torch.zeros(60)], -1),
                       torch.stack([torch.sin(th), 1 - torch.cos(th)], -1),
                       torch.stack([torch.ones(60), torch.linspace(1, 4, 60)], -1)])
    waypoints = torch.tensor([[-1.0, 0.0], [0.841, 0.460], [1.0, 2.43], [1.0, 4.0]]) - torch.tensor([-3.0, 0.0])
    route = route - torch.tensor([-3.0, 0.0])  # robot at the origin, 3 m before the bend

    def worst(shape):
        return float(_distance_to(densify(waypoints, shape=shape), route).max())

    assert worst("polyline") > 0.25 and worst("spline") < 0.5 * worst("polyline")
    curve = path_curve(waypoints, "spline")
    # It passes through the robot and every waypoint, and a straight path stays straight.
    assert float(_distance_to(waypoints, curve).max()) < 1e-5 and torch.equal(curve[0], torch.zeros(2))
    line = catmull_rom(torch.tensor([[0.0, 0.0], [1.0, 0.0], [4.0, 0.0], [4.5, 0.0]]))
    assert float(line[:, 1].abs().max()) < 1e-6 and float(line[:, 0].min()) >= 0 and float(line[:, 0].max()) <= 4.5
    # Uneven gaps do not make it loop back (centripetal parametrisation): x never decreases.
    uneven = catmull_rom(torch.tensor([[0.0, 0.0], [0.1, 0.0], [3.0, 1.0], [3.1, 1.0]]))
    assert bool((torch.diff(uneven[:, 0]) >= -1e-6).all())
    with pytest.raises(ValueError, match="path shape='bezier'"):
        path_curve(waypoints, "bezier")


def test_single_pass_honours_any_deadline(tiny_model, history):
    for p in (CFGPathFollower(tiny_model, CFGConfig(num_candidates=1)), SamplingPathFollower(tiny_model)):
        plan = p.plan(history, GOAL, deadline=Deadline(0.0))
        assert not plan.partial and plan.actions.shape == (H, 2) and plan.poses.shape == (H, 3)


def test_configs_name_the_bad_field(tiny_model):
    for kwargs, field in (({"variant": "linear"}, "cfg.variant"), ({"omega": -1.0}, "cfg.omega"),
                          ({"num_candidates": 0}, "cfg.num_candidates"), ({"noise_scale": -0.1}, "cfg.noise_scale"),
                          ({"noise_alpha": 1.5}, "cfg.noise_alpha"), ({"horizon": 0}, "cfg.horizon"),
                          ({"path_shape": "arc"}, "cfg.path_shape")):
        with pytest.raises(ValueError, match=field):
            CFGConfig(**kwargs)
    for kwargs, field in (({"omega": -0.5}, "sampling.omega"), ({"omega": float("nan")}, "sampling.omega"),
                          ({"progress_weight": -1.0}, "sampling.progress_weight"),
                          ({"num_candidates": 2.5}, "sampling.num_candidates"),
                          ({"path_shape": "arc"}, "sampling.path_shape")):
        with pytest.raises(ValueError, match=field):
            SamplingConfig(**kwargs)
    assert SamplingConfig(omega=3.0).omega == 3.0  # omega > 1 is permitted
    with pytest.raises(ValueError, match="cfg.horizon=5"):
        CFGPathFollower(tiny_model, CFGConfig(horizon=5))
    with pytest.raises(ValueError, match="sampling.horizon=5"):
        SamplingPathFollower(tiny_model, SamplingConfig(horizon=5))


# --- the subgoal a path gives CFG ------------------------------------------------------------------

BEND = torch.tensor([[0.5, 0.0], [1.0, 0.0], [1.5, 0.0], [2.0, 0.0], [2.0, 1.0], [2.0, 2.0], [2.0, 3.0]])
BOX = (1.3, 0.5, 1.8, 3.0)  # x0, y0, x1, y1: what the path bends around (inside the L)


def _cuts(a, b, box) -> bool:
    """Does the segment a -> b pass through the axis-aligned box?"""
    t = torch.linspace(0, 1, 200)[:, None]
    q = torch.as_tensor(a) + t * (torch.as_tensor(b) - torch.as_tensor(a))
    x0, y0, x1, y1 = box
    return bool(((q[:, 0] > x0) & (q[:, 0] < x1) & (q[:, 1] > y0) & (q[:, 1] < y1)).any())


def test_lookahead_subgoal_follows_a_bend_and_never_cuts_it():
    from hydra_server.planning.subgoal import CORRIDOR_M, _distance_to, lookahead_subgoal

    assert _cuts((0, 0), BEND[-1], BOX)  # heading for the last waypoint drives through the box
    for reach in (0.5, 1.0, 2.0, 3.0, 6.0):
        for shape in ("polyline", "spline"):
            g = lookahead_subgoal(BEND, reach, shape=shape)
            assert not _cuts((0, 0), g, BOX), (reach, shape, g)
        g = lookahead_subgoal(BEND, reach)
        # on the path, never much past the reach
        assert float(_distance_to(g[None], BEND)[0]) < 1e-5
        assert float(torch.linalg.vector_norm(g)) <= reach + 0.5 + 1e-6
    # Short reach: a point ahead on the first leg; long reach: just past the bend, not the end.
    torch.testing.assert_close(lookahead_subgoal(BEND, 1.0), torch.tensor([1.5, 0.0]))
    far = lookahead_subgoal(BEND, 6.0)
    assert float(far[0]) == pytest.approx(2.0) and 0.0 < float(far[1]) <= CORRIDOR_M + 0.1
    # From the bend, the subgoal moves up the second leg.
    shifted = BEND - torch.tensor([2.0, 0.2])  # the robot at (2.0, 0.2), the path re-expressed
    assert float(lookahead_subgoal(shifted, 2.0)[1]) > 1.5
    torch.testing.assert_close(lookahead_subgoal(torch.tensor([[3.0, 1.0]]), 1.0), torch.tensor([3.0, 1.0]))
    with pytest.raises(ValueError, match="path: expected shape"):
        lookahead_subgoal(torch.zeros(0, 2), 1.0)


def test_cfg_tracks_the_lookahead_subgoal_of_a_path_not_its_end(tiny_model, history):
    from hydra_server.planning.subgoal import MIN_REACH_M, lookahead_subgoal

    # The corridor off: it adds Eq. corridor's penalty (its own test below).
    planner = CFGPathFollower(tiny_model, CFGConfig(num_candidates=17, corridor_m=0.0))
    plan = planner.plan(history, Goal(path=BEND), generator=_gen())
    ctx = _ctx(tiny_model, history)
    prior = ctx.prior_rollout.poses[0, :, :2]
    reach = max(0.5 * float(torch.linalg.vector_norm(torch.diff(torch.cat([torch.zeros(1, 2), prior]), dim=0),
                                                     dim=-1).sum()), MIN_REACH_M)  # reach_fraction 0.5
    g = lookahead_subgoal(BEND, reach, shape="spline")  # CFGConfig.path_shape
    assert not _cuts((0, 0), g, BOX)
    poses = torch.as_tensor(plan.candidate_poses)
    # Eq. subgoal to g, plus the mean distance to the path itself (path_weight 1).
    expected = (subgoal_tracking_cost(poses, g) + chamfer_path_cost(poses, densify(BEND, shape="spline"), 0.0)).numpy()
    np.testing.assert_allclose(plan.candidate_costs, expected, rtol=1e-5)
    subgoal_only = CFGPathFollower(tiny_model, CFGConfig(num_candidates=17, path_weight=0.0, corridor_m=0.0)).plan(
        history, Goal(path=BEND), generator=_gen())
    np.testing.assert_allclose(subgoal_only.candidate_costs, subgoal_tracking_cost(poses, g).numpy(), rtol=1e-5)
    far_end = subgoal_tracking_cost(torch.as_tensor(plan.candidate_poses), BEND[-1]).numpy()
    assert not np.allclose(plan.candidate_costs, far_end)


def test_corridor_excess_is_the_distance_beyond_the_half_width():
    from hydra_server.planning.costs import corridor_excess

    path = densify(torch.tensor([[0.0, 1.0], [0.0, 3.0]]))  # from the robot straight along +y
    poses = torch.zeros(3, 4, 3)
    poses[0, :, 1] = torch.arange(1, 5) * 0.5  # on the path
    poses[1, :, 0] = torch.tensor([0.1, 0.2, 0.5, 0.9])  # drifts off to +x
    poses[1, :, 1] = torch.arange(1, 5) * 0.5
    poses[2, :, 0] = torch.tensor([0.1, 0.2, 0.5, 0.9])
    torch.testing.assert_close(corridor_excess(poses, path, 0.3, 4), torch.tensor([0.0, 0.6, 0.6]), atol=1e-6, rtol=0)
    # Only the first steps count: the drift to 0.5 m at step 3 is outside a 2-step window.
    torch.testing.assert_close(corridor_excess(poses, path, 0.3, 2), torch.tensor([0.0, 0.0, 0.0]))
    torch.testing.assert_close(corridor_excess(poses, path, 0.3, 3)[1], torch.tensor(0.2), atol=1e-6, rtol=0)


def _box_clearance(poses: np.ndarray, boxes) -> float:
    """Smallest distance from any pose (x, y) to any axis-aligned box (x0, y0, x1, y1); 0 inside."""
    xy = np.asarray(poses)[..., :2].reshape(-1, 2)
    out = []
    for x0, y0, x1, y1 in boxes:
        dx = np.maximum(np.maximum(x0 - xy[:, 0], xy[:, 0] - x1), 0)
        dy = np.maximum(np.maximum(y0 - xy[:, 1], xy[:, 1] - y1), 0)
        out.append(np.hypot(dx, dy).min())
    return float(min(out))


# A route that turns to thread between two boxes, 0.5 m from each.
GAP_ROUTE = torch.tensor([[0.0, 0.5], [0.0, 1.0], [0.0, 2.0]])
GAP_BOXES = [(-0.9, 0.5, -0.5, 1.5), (0.5, 0.5, 0.9, 1.5)]


def test_cfg_holds_the_corridor_between_two_boxes(tiny_model, history):
    route_clearance = _box_clearance(densify(GAP_ROUTE).numpy(), GAP_BOXES)
    assert route_clearance == pytest.approx(0.5)
    goal = Goal(path=GAP_ROUTE)
    held = CFGPathFollower(tiny_model).plan(history, goal, generator=_gen())
    loose = CFGPathFollower(tiny_model, CFGConfig(corridor_m=0.0)).plan(history, goal, generator=_gen())
    w = CFGConfig().corridor_m
    # Without the corridor, the best-scored maneuver swings into a box (the test can fail)...
    assert _box_clearance(loose.poses, GAP_BOXES) < route_clearance - w
    # ...with it, the plan keeps within w of the route, so it comes at most w nearer a box than
    # the route does: a 0.2 m robot's footprint stays clear of both.
    assert held.cost_terms["corridor"] == 0.0
    assert _box_clearance(held.poses, GAP_BOXES) >= route_clearance - w - 1e-6
    assert _box_clearance(held.poses, GAP_BOXES) > 0.2


def test_cfg_turns_in_place_when_no_maneuver_stays_inside(tiny_model, history):
    # The route leaves to the robot's right, where none of the tiny model's arcs goes (a narrow
    # corridor: its slowest arcs would otherwise stay within 0.3 m of the robot).
    goal = Goal(path=[[0.3, -0.3], [1.0, -1.0], [2.0, -2.0]])
    motion = CodeMotionTable(tiny_model)
    planner = CFGPathFollower(tiny_model, CFGConfig(corridor_m=0.15), motion=motion)
    plan = planner.plan(history, goal, generator=_gen())
    n_vocab = CFGConfig().num_candidates
    assert plan.candidate_poses.shape[0] == n_vocab + 1  # the turn in place joined the candidates
    assert plan.cost_terms["corridor"] == 0.0
    assert (plan.candidate_costs[:n_vocab] > 1000 * 1e-3).all()  # every maneuver left it, and pays
    np.testing.assert_allclose(plan.poses[:, :2], 0.0, atol=1e-6)  # on the spot...
    np.testing.assert_allclose(plan.actions[:, 0], 0.0, atol=1e-6)
    g = planner.subgoal(_ctx(tiny_model, history), goal, 0.5, "spline")
    bearing = math.atan2(float(g[1]), float(g[0]))  # about -45 deg
    w_max = float(-motion.action_yaw_rate.min())  # the fastest right turn of an action code
    assert bearing < 0 and (plan.actions[:, 1] < 0).all()  # ...turning right, toward the subgoal
    assert float(-plan.actions[:, 1].min()) <= w_max + 1e-4
    assert float(plan.poses[-1, 2]) == pytest.approx(-min(w_max * plan.dt * len(plan.poses), -bearing), abs=1e-4)
    # A request that forbids right turns gets none faster than the constraint allows.
    constraints = CodeConstraints(no_right_turns=True, turn_threshold=w_max / 2)
    limited = planner.plan(history, goal, constraints=constraints, generator=_gen())
    assert float(limited.actions[:, 1].min()) >= -constraints.turn_threshold - 1e-4
    # The corridor off: no extra candidate, and an arc away from the route wins.
    free = CFGPathFollower(tiny_model, CFGConfig(corridor_m=0.0), motion=motion).plan(history, goal, generator=_gen())
    assert free.candidate_poses.shape[0] == n_vocab
    assert float(np.abs(free.poses[-1, :2]).max()) > 0.15
