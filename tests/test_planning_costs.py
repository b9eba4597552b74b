import math

import pytest
import torch

from hydra_server.planning.costs import (KPCWeights, discount, geometric_goal_cost, kpc_cost, kpc_reference, prior_nll,
                                         visual_entropy, visual_goal_cost, visual_quantisation_error)
from hydra_server.planning.motion import CodeConstraints, CodeMotionTable
from hydra_server.planning.noise import (ema_smooth, gumbel_smoothing, gumbel_temperature, topk_gumbel_max,
                                         topk_mask)
from hydra_server.planning.types import Deadline


def test_discount():
    torch.testing.assert_close(discount(0.5, 3), torch.tensor([0.5, 0.25, 0.125]))


def test_kpc_against_hand_computed_values():
    w = KPCWeights(img=2.0, prior=0.5, ent=0.1, vq=3.0, gamma=0.5, normalize=False)  # Eq. kpc in raw units
    c_geo = torch.tensor([1.0, 2.0])
    c_img = torch.tensor([[1.0, 1.0], [0.0, 2.0]])
    c_prior = torch.tensor([[2.0, 0.0], [1.0, 1.0]])
    c_ent = torch.tensor([[10.0, 10.0], [0.0, 0.0]])
    c_vq = torch.tensor([[0.1, 0.2], [0.0, 0.4]])
    t = kpc_cost(c_geo=c_geo, c_img=c_img, c_prior=c_prior, c_ent=c_ent, c_vq=c_vq, weights=w)
    # candidate 0: 1 + 2*(.5*1 + .25*1) + .5*(.5*2) + .1*(.5*10 + .25*10) + 3*(.5*.1 + .25*.2)
    assert float(t["total"][0]) == pytest.approx(1 + 1.5 + 0.5 + 0.75 + 0.3)
    # candidate 1: 2 + 2*(.25*2) + .5*(.5 + .25) + 0 + 3*(.25*.4)
    assert float(t["total"][1]) == pytest.approx(2 + 1.0 + 0.375 + 0.3)
    assert float(t["img"][1]) == pytest.approx(1.0) and float(t["vq"][0]) == pytest.approx(0.3)
    torch.testing.assert_close(t["geo"] + t["img"] + t["prior"] + t["ent"] + t["vq"], t["total"])


def test_a_shared_reference_scores_every_candidate_set_on_one_scale():
    w = KPCWeights()
    T = 4
    g = torch.Generator().manual_seed(0)

    def cands(B, ent_varies):
        ent = 5.0 + (torch.rand(B, 1, generator=g) if ent_varies else torch.zeros(B, 1)).expand(B, T)
        return dict(c_geo=torch.rand(B, generator=g) * 2, c_img=torch.zeros(B, T),
                    c_prior=torch.rand(B, T, generator=g) * 3, c_ent=ent.clone(),
                    c_vq=torch.rand(B, T, generator=g) * 0.01 if ent_varies else torch.full((B, T), 0.004))
    prior, search = cands(6, False), cands(6, True)
    # Alone, a set whose safety terms do not vary pays none of them, however high they are.
    alone = kpc_cost(**prior, weights=w)
    assert float(alone["ent"].abs().max()) == 0.0 and float(alone["vq"].abs().max()) == 0.0
    # On a shared reference, the same candidate costs the same in whichever set it is scored.
    both = {k: torch.cat([prior[k], search[k]]) for k in prior}
    ref = kpc_reference(**both, weights=w)
    joint = kpc_cost(**both, weights=w, reference=ref)["total"]
    torch.testing.assert_close(kpc_cost(**prior, weights=w, reference=ref)["total"], joint[:6])
    torch.testing.assert_close(kpc_cost(**search, weights=w, reference=ref)["total"], joint[6:])
    # and a reference of the set itself is what kpc_cost does without one
    torch.testing.assert_close(kpc_cost(**search, weights=w, reference=kpc_reference(**search, weights=w))["total"],
                               kpc_cost(**search, weights=w)["total"])
    torch.testing.assert_close(kpc_cost(**prior, weights=w, reference=ref)["ent"],
                               w.ent * ref["geo"][1] * (prior["c_ent"] * discount(w.gamma, T)).sum(-1).sub(ref["ent"][0])
                               / ref["ent"][1])


def test_dlp_scores_the_prior_iteration_on_the_search_scale(tiny_model, monkeypatch):
    import hydra_server.planning.dlp as dlp
    from hydra_server.planning import DiscreteLatentPlanner, Goal, History

    calls, refs = [], []
    real_cost, real_ref = dlp.kpc_cost, dlp.kpc_reference
    monkeypatch.setattr(dlp, "kpc_cost", lambda **kw: calls.append(kw) or real_cost(**kw))
    monkeypatch.setattr(dlp, "kpc_reference", lambda **kw: refs.append(real_ref(**kw)) or refs[-1])
    c = tiny_model.config
    K = c.context_length
    hist = History(poses=torch.zeros(K, 3), actions=torch.zeros(K, 2), images=torch.rand(K, 3, c.image_size, c.image_size))
    planner = DiscreteLatentPlanner(tiny_model, dlp.DLPConfig(iterations=3, candidates=5))
    plan = planner.plan(hist, Goal(position=torch.tensor([2.0, 0.5])), generator=torch.Generator().manual_seed(0))
    costs = torch.as_tensor(plan.candidate_costs)
    assert costs.shape == (15,) and len(refs) == 1  # one reference for the whole search
    # iteration 0 (scored alone first, then again), 1 and 2 all on that reference
    assert [kw.get("reference") is refs[0] for kw in calls] == [False, True, True, True]
    first = {k: v for k, v in calls[0].items() if k != "reference"}
    torch.testing.assert_close(costs[:5], real_cost(**first, reference=refs[0])["total"])
    assert plan.cost_terms["total"] == pytest.approx(float(costs.min()), rel=1e-5, abs=1e-5)


def test_term_functions():
    poses = torch.tensor([[[0.0, 0.0, 0.0], [3.0, 4.0, 0.0]]])
    assert float(geometric_goal_cost(poses, torch.tensor([0.0, 0.0]))) == pytest.approx(5.0)
    assert float(geometric_goal_cost(poses, None)) == 0.0
    # Closest approach: a trajectory through the goal that drives on scores 0, the paper's final form does not.
    through = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]])
    goal_xy = torch.tensor([1.0, 0.0])
    assert float(geometric_goal_cost(through, goal_xy, "closest")) == 0.0
    assert float(geometric_goal_cost(through, goal_xy, "final")) == pytest.approx(1.0)
    assert float(geometric_goal_cost(poses, torch.tensor([9.0, 12.0]), "closest")) == pytest.approx(10.0)  # = final
    with pytest.raises(ValueError, match="reduce='mean' is invalid"):
        geometric_goal_cost(poses, goal_xy, "mean")
    pred = torch.ones(1, 2, 4, 2, 2)
    goal = torch.zeros(4, 2, 2)
    torch.testing.assert_close(visual_goal_cost(pred, goal, visible=True), torch.ones(1, 2))
    # C_img is off when the goal is not visible.
    torch.testing.assert_close(visual_goal_cost(pred, goal, visible=False), torch.zeros(1, 2))
    logits = torch.log(torch.tensor([[[0.5, 0.25, 0.25]]]))  # (1, T=1, V=3)
    torch.testing.assert_close(prior_nll(logits, torch.tensor([[1]])), torch.tensor([[math.log(4)]]))
    # Uniform over 4 codes: entropy log 4 in every slot.
    torch.testing.assert_close(visual_entropy(torch.zeros(2, 3, 5, 4)), torch.full((2, 3), math.log(4)))
    torch.testing.assert_close(visual_quantisation_error(torch.tensor([[[0.1, 0.3]]])), torch.tensor([[0.2]]))


def test_weights_validation():
    with pytest.raises(ValueError, match="weights.gamma"):
        KPCWeights(gamma=1.0)
    with pytest.raises(ValueError, match="weights.vq"):
        KPCWeights(vq=-1.0)


def test_ema_smooth_and_schedules():
    e = torch.tensor([[1.0, 0.0, 0.0]])
    torch.testing.assert_close(ema_smooth(e, 0.5), torch.tensor([[1.0, 0.5, 0.25]]))
    torch.testing.assert_close(ema_smooth(e, 1.0), e)
    assert gumbel_temperature(2.0, 2) == pytest.approx(0.02)
    assert [gumbel_smoothing(i) for i in range(6)] == pytest.approx([0.4, 0.55, 0.7, 0.85, 1.0, 1.0])


def test_topk_gumbel_never_leaves_the_topk():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(64, 12, 32, generator=g)
    top = logits.topk(3, dim=-1).indices
    for _ in range(5):
        noise = 50 * torch.randn(64, 12, 32, generator=g)  # overwhelming noise
        codes = topk_gumbel_max(logits, 3, 1.0, noise)
        assert (top == codes[..., None]).any(-1).all()
    assert torch.equal(topk_gumbel_max(logits, 3, 1.0, None), logits.argmax(-1))
    assert (topk_mask(logits, 3) == 0).sum(-1).eq(3).all()
    masked = logits.clone()
    masked[..., 0] = float("-inf")
    assert (topk_gumbel_max(masked, 40, 1.0, noise) != 0).all()  # forbidden stays forbidden


def test_code_motion_table(tiny_model):
    table = CodeMotionTable(tiny_model)
    V = tiny_model.config.pose_codebook_size
    assert table.pose_speed.shape == (V,) and table.pose_yaw_rate.shape == (V,)
    assert table.forbidden(None) == (None, None)
    limit = float(table.pose_speed.median())
    fp, fa = table.forbidden(CodeConstraints(max_speed=limit))
    assert torch.equal(fp, table.pose_speed > limit)
    fp, _ = table.forbidden(CodeConstraints(no_left_turns=True, turn_threshold=0.0))
    assert torch.equal(fp, table.pose_yaw_rate > 0)  # left = counter-clockwise = positive yaw rate
    fp, _ = table.forbidden(CodeConstraints(no_right_turns=True, turn_threshold=0.0))
    assert torch.equal(fp, table.pose_yaw_rate < 0)
    with pytest.raises(ValueError, match="every pose code"):
        table.forbidden(CodeConstraints(max_speed=float(table.pose_speed.min()) / 2))


def test_deadline():
    assert not Deadline(None).expired() and Deadline(None).allows(1e9)
    d = Deadline(10.0)
    assert d.allows(1.0) and not d.allows(20.0)
    assert Deadline(0.0).expired()
    with pytest.raises(ValueError, match="deadline"):
        Deadline(float("nan"))


@pytest.mark.parametrize("shape", [(18, 12, 16, 512), (1, 12, 16, 512), (129, 1, 1, 512), (5, 4, 4, 32),
                                   (7, 3, 5, 4096), (5, 1, 1, 20000), (3, 1, 1, 40000)])
@pytest.mark.parametrize("threads", [1, 2])
def test_visual_entropy_in_blocks_is_the_formula_bit_for_bit(shape, threads):
    # Blocked for the cache, with a last short block and one block for a huge V: the same bits as
    # the formula over the whole tensor at once.
    x = torch.randn(*shape, generator=torch.Generator().manual_seed(0)) * 3
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        logp = torch.log_softmax(x, dim=-1)
        assert torch.equal(visual_entropy(x), -(logp.exp() * logp).sum(-1).mean(-1))
    finally:
        torch.set_num_threads(before)
