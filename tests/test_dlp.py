import time

import numpy as np
import pytest
import torch

from hydra_server.planning import CodeConstraints, CodeMotionTable, Deadline, Goal, History, KPCWeights
from hydra_server.planning.context import PlanningContext
from hydra_server.planning.costs import geometric_goal_cost
from hydra_server.planning.dlp import DiscreteLatentPlanner, DLPConfig
from hydra_server.planning.kinematics import integrate_unicycle, unicycle_actions


def _history(batch):
    return History(poses=batch["hist_poses"][0], actions=batch["hist_actions"][0], latents=batch["hist_latents"][0])


def test_plan_shapes_and_argmin(tiny_model, tiny_batch):
    cfg = DLPConfig(iterations=3, candidates=6)
    plan = DiscreteLatentPlanner(tiny_model, cfg).plan(_history(tiny_batch), Goal(position=[1.0, 0.5]),
                                                       generator=torch.Generator().manual_seed(0))
    h = tiny_model.config.horizon
    assert plan.actions.shape == (h, 2) and plan.poses.shape == (h, 3)
    assert plan.candidate_poses.shape == (18, h, 3) and plan.candidate_costs.shape == (18,)
    assert plan.iterations_done == 3 and not plan.partial
    # The winner is the argmin over every candidate evaluated, in every iteration.
    assert plan.cost_terms["total"] == pytest.approx(float(plan.candidate_costs.min()), rel=1e-5)
    parts = sum(plan.cost_terms[k] for k in ("geo", "img", "prior", "ent", "vq"))
    assert parts == pytest.approx(plan.cost_terms["total"], rel=1e-5)
    # C_geo is the winner's (default: reach) goal cost.
    best = torch.as_tensor(plan.candidate_poses[int(plan.candidate_costs.argmin())])[None]
    assert plan.cost_terms["geo"] == pytest.approx(float(geometric_goal_cost(best, torch.tensor([1.0, 0.5]), "reach")),
                                                   rel=1e-4)
    assert {"vae", "encode", "search", "decode", "total"} <= set(plan.timing)
    assert np.isfinite(plan.actions).all() and np.isfinite(plan.poses).all()


def test_noise_free_search_is_the_greedy_prior(tiny_model, tiny_batch):
    hist = _history(tiny_batch)
    cfg = DLPConfig(iterations=3, candidates=4, sigma0=0.0, gumbel=False, momentum=0.0)
    plan = DiscreteLatentPlanner(tiny_model, cfg).plan(hist, Goal(position=[1.0, 0.0]))
    with torch.inference_mode():
        ctx = PlanningContext(tiny_model, hist, tiny_model.config.horizon)
    assert np.array_equal(plan.pose_codes, ctx.prior.pose.codes[0].numpy())
    # Coupled: the action codes are those of the commands that drive the prior's rollout.
    with torch.inference_mode():
        expected = ctx.action_codes_for(unicycle_actions(ctx.prior_rollout.poses, tiny_model.config.dt))
    assert np.array_equal(plan.action_codes, expected[0].numpy())
    # Every candidate is that same trajectory.
    np.testing.assert_allclose(plan.candidate_poses, np.broadcast_to(ctx.prior_rollout.poses.numpy(),
                                                                     plan.candidate_poses.shape), atol=1e-5)


def test_top1_is_nearest_code(tiny_model, tiny_batch):
    # With K = 1, Gumbel noise cannot move a code off the nearest one; Site 1 noise still varies intents.
    hist = _history(tiny_batch)
    planner = DiscreteLatentPlanner(tiny_model, DLPConfig(iterations=1, candidates=8, top_k=1, sigma0=0.0))
    plan = planner.plan(hist, Goal(position=[1.0, 0.0]), generator=torch.Generator().manual_seed(1))
    with torch.inference_mode():
        ctx = PlanningContext(tiny_model, hist, tiny_model.config.horizon)
    assert np.array_equal(plan.pose_codes, ctx.prior.pose.codes[0].numpy())


def test_gumbel_explores(tiny_model, tiny_batch):
    cfg = DLPConfig(iterations=1, candidates=16, top_k=8, rho0=5.0, sigma0=0.0)
    plan = DiscreteLatentPlanner(tiny_model, cfg).plan(_history(tiny_batch), Goal(position=[1.0, 0.0]),
                                                       generator=torch.Generator().manual_seed(2))
    assert len({tuple(np.round(p.reshape(-1), 5)) for p in plan.candidate_poses}) > 1


def test_forbidden_codes_never_chosen(tiny_model, tiny_batch):
    table = CodeMotionTable(tiny_model)
    limit = float(table.pose_speed.median())
    constraints = CodeConstraints(max_speed=max(limit, float(table.action_speed.median())))
    fp, fa = table.forbidden(constraints)
    assert fp.any()
    planner = DiscreteLatentPlanner(tiny_model, DLPConfig(iterations=3, candidates=12, rho0=10.0, top_k=16),
                                    motion=table)
    for seed in range(3):
        plan = planner.plan(_history(tiny_batch), Goal(position=[2.0, 0.0]), constraints=constraints,
                            generator=torch.Generator().manual_seed(seed))
        assert not fp[torch.from_numpy(plan.pose_codes)].any()
        assert not fa[torch.from_numpy(plan.action_codes)].any()


def test_tight_deadline_returns_partial_result(tiny_model, tiny_batch):
    planner = DiscreteLatentPlanner(tiny_model, DLPConfig(iterations=50, candidates=6))
    t0 = time.perf_counter()
    plan = planner.plan(_history(tiny_batch), Goal(position=[1.0, 0.0]), deadline=Deadline(0.0))
    elapsed = time.perf_counter() - t0
    assert plan.iterations_done == 1 and plan.partial and plan.iterations_requested == 50
    assert plan.actions.shape == (tiny_model.config.horizon, 2)
    full = DiscreteLatentPlanner(tiny_model, DLPConfig(iterations=50, candidates=6))
    t0 = time.perf_counter()
    assert full.plan(_history(tiny_batch), Goal(position=[1.0, 0.0])).iterations_done == 50
    assert elapsed < (time.perf_counter() - t0)  # bounded: far less than the full search


def test_image_goal_cost_only_when_visible(tiny_model, tiny_batch):
    hist = _history(tiny_batch)
    lat = tiny_batch["fut_latents"][0, -1]
    cfg = DLPConfig(iterations=1, candidates=4, weights=KPCWeights(img=1.0, normalize=False))  # raw: C_img > 0
    seen = DiscreteLatentPlanner(tiny_model, cfg).plan(hist, Goal(latent=lat, visible=True))
    unseen = DiscreteLatentPlanner(tiny_model, cfg).plan(hist, Goal(latent=lat, visible=False))
    assert seen.cost_terms["img"] > 0 and unseen.cost_terms["img"] == 0.0
    assert seen.cost_terms["geo"] == 0.0  # no goal position: no geometric term


def test_config_validation(tiny_model):
    with pytest.raises(ValueError, match="dlp.candidates=0"):
        DLPConfig(candidates=0)
    with pytest.raises(ValueError, match="dlp.horizon=99"):
        DiscreteLatentPlanner(tiny_model, DLPConfig(horizon=99))


def test_goal_cost_form_is_validated():
    assert DLPConfig().goal_cost == "reach"  # heading-aware (costs.goal_reach_cost)
    DLPConfig(goal_cost="closest")
    DLPConfig(goal_cost="final")  # the paper's form
    with pytest.raises(ValueError, match="dlp.goal_cost='nearest' is invalid"):
        DLPConfig(goal_cost="nearest")


def test_uint8_images_plan_as_their_unit_scaled_floats(tiny_model, tiny_batch):
    # The server keeps wire images as uint8 and the planner scales them (types.pixels): the
    # plan must equal the one from the same images given as floats in [0, 1], goal view included.
    c = tiny_model.config
    g = torch.Generator().manual_seed(3)
    u8 = torch.randint(0, 256, (c.context_length, 3, c.image_size, c.image_size), dtype=torch.uint8, generator=g)
    goal_u8 = torch.randint(0, 256, (3, c.image_size, c.image_size), dtype=torch.uint8, generator=g)
    b = tiny_batch
    cfg = DLPConfig(iterations=2, candidates=4, weights=KPCWeights(img=1.0, normalize=False))
    plans = []
    for imgs, goal_img in ((u8, goal_u8), (u8.float() / 255.0, goal_u8.float() / 255.0)):
        hist = History(poses=b["hist_poses"][0], actions=b["hist_actions"][0], images=imgs)
        plans.append(DiscreteLatentPlanner(tiny_model, cfg).plan(
            hist, Goal(position=[1.0, 0.5], image=goal_img, visible=True), generator=torch.Generator().manual_seed(0)))
    a, f = plans
    assert a.cost_terms["img"] > 0
    np.testing.assert_array_equal(a.actions, f.actions)
    np.testing.assert_array_equal(a.candidate_costs, f.candidate_costs)
    assert u8.dtype == torch.uint8  # scaled into a new tensor, never in place
