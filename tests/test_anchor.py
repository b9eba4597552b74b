"""The image codebook fitted on ground-truth futures, the REPA-style anchor, the calibrated code
distribution, the paper's flow-loss weighting, and DLP's image terms read on the executed path."""

import pytest
import torch
import torch.nn.functional as F

from hydra_server.model.anchor import GroundTruthEmbedding
from hydra_server.model.config import HydraConfig, get_preset
from hydra_server.model.flow import flow_matching_loss
from hydra_server.model.hydra import HydraModel
from hydra_server.model.vq import VectorQuantizer
from hydra_server.planning import Goal, History, KPCWeights
from hydra_server.planning.context import PlanningContext
from hydra_server.planning.costs import discount, visual_entropy, visual_quantisation_error
from hydra_server.planning.dlp import DiscreteLatentPlanner, DLPConfig
from hydra_server.training.objective import build_optimizer, compute_losses, optimizer_step

VQ = dict(decay=0.9, commitment=0.25, temperature=0.1, dead_threshold=1e-2)


def test_ground_truth_embedding_keeps_the_centred_patches_cosines():
    emb = GroundTruthEmbedding(16, 48, decay=0.99).train()
    x = torch.randn(64, 16) + 3.0  # a common offset the embedding must remove
    y = emb(x)
    assert torch.allclose(emb.patch_mean, x.mean(0))  # set outright by the first training batch
    assert torch.allclose(y.norm(dim=-1), torch.ones(64), atol=1e-5)
    xc = F.normalize(x - x.mean(0), dim=-1)
    assert torch.allclose(y @ y.t(), xc @ xc.t(), atol=1e-5)  # orthonormal map: cosines preserved
    emb.eval()
    emb(torch.randn(8, 16) + 10.0)
    assert torch.allclose(emb.patch_mean, x.mean(0))  # frozen outside training
    with pytest.raises(ValueError, match="code_dim=8"):
        GroundTruthEmbedding(16, 8, decay=0.99)


def test_targets_codebook_is_fitted_on_targets_not_on_intents():
    torch.manual_seed(0)
    centres = F.normalize(torch.randn(4, 32), dim=-1)
    vq = VectorQuantizer(8, 32, fit_on="targets", **VQ).train()
    for _ in range(60):
        pick = torch.randint(0, 4, (256,))
        targets = F.normalize(centres[pick] + 0.05 * torch.randn(256, 32), dim=-1)
        vq.fit_targets(targets)
        before = vq.embedding.clone()
        vq(torch.randn(256, 32))  # the model's intents, far from the data: must not move the codes
        assert torch.equal(vq.embedding, before)
    # Every centre has a code on it, and the ground-truth codes separate the centres.
    assert (centres @ vq.codebook().t()).amax(-1).min() > 0.99
    assert len(set(vq.fit_targets(centres).tolist())) == 4
    with pytest.raises(ValueError, match="fit_on='model'"):
        VectorQuantizer(4, 32, fit_on="model", **VQ)


def test_learned_temperature_is_trained_by_the_code_cross_entropy():
    vq = VectorQuantizer(8, 16, learn_temperature=True, **VQ).eval()  # eval: no EMA update after the logits
    assert float(vq.temperature.detach()) == pytest.approx(0.1)
    out = vq(torch.randn(32, 16, requires_grad=True))
    torch.testing.assert_close(out.logits, (out.z @ vq.codebook().t()) / vq.temperature)
    F.cross_entropy(out.logits, torch.randint(0, 8, (32,))).backward()
    assert vq.log_temperature.grad is not None and float(vq.log_temperature.grad.abs()) > 0
    fixed = VectorQuantizer(8, 16, **VQ)
    assert fixed.temperature == 0.1 and not any(n.endswith("temperature") for n, _ in fixed.named_parameters())


def test_flow_loss_sum_is_the_squared_norm_per_prediction():
    v, x0, x1 = torch.randn(5, 4, 6), torch.randn(5, 4, 6), torch.randn(5, 4, 6)
    per = (v - (x1 - x0)).pow(2).sum(dim=(1, 2))  # (5,)
    assert float(flow_matching_loss(v, x0, x1, "sum")) == pytest.approx(float(per.mean()), rel=1e-5)
    assert float(flow_matching_loss(v, x0, x1)) == pytest.approx(float(per.mean()) / 24, rel=1e-5)
    with pytest.raises(ValueError, match="reduction='max'"):
        flow_matching_loss(v, x0, x1, "max")


def test_config_defaults_validation_and_legacy_checkpoints():
    c = get_preset("small-p4")
    assert (c.image_codebook_fit, c.flow_loss_reduction, c.patch_size, c.tokens_per_frame) == ("targets", "sum", 4, 4)
    with pytest.raises(ValueError, match="anchor_weight=0.5 is invalid"):
        get_preset("tiny").replace(image_codebook_fit="intents")
    with pytest.raises(ValueError, match="flow_loss_reduction='max'"):
        get_preset("tiny").replace(flow_loss_reduction="max")
    # A config written before the fields existed means what those checkpoints were trained with.
    d = get_preset("tiny").to_dict()
    for k in ("image_codebook_fit", "anchor_weight", "image_code_ce_weight", "flow_loss_reduction"):
        d.pop(k)
    old = HydraConfig.from_dict(d)
    assert (old.image_codebook_fit, old.anchor_weight, old.image_code_ce_weight, old.flow_loss_reduction) == \
        ("intents", 0.0, 0.0, "mean")
    m = HydraModel(old)
    assert m.image_target_embedding is None and m.image_codebook.log_temperature is None


def _batch(c, B=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    K, H, C, s = c.context_length, c.horizon, c.latent_channels, c.latent_size
    steps = torch.rand(B, H, 1, generator=g) * 0.1 + 0.1
    fut_poses = torch.cat([torch.cumsum(steps, 1), torch.zeros(B, H, 1), torch.zeros(B, H, 1)], -1)
    return dict(hist_latents=torch.randn(B, K, C, s, s, generator=g), fut_latents=torch.randn(B, H, C, s, s, generator=g),
                hist_poses=torch.zeros(B, K, 3), hist_actions=torch.rand(B, K, 2, generator=g),
                fut_poses=fut_poses, fut_actions=torch.cat([steps * 4, torch.zeros(B, H, 1)], -1),
                target_horizon=H)


def test_anchor_terms_reach_the_projection_and_the_temperature():
    # (That the terms add up to the loss: tests/test_training.py.)
    torch.manual_seed(0)
    m = HydraModel(get_preset("tiny")).train()
    c = m.config
    losses = compute_losses(m, _batch(c), generator=torch.Generator().manual_seed(0))
    # Summed over a step's slots (the flow's reduction): up to P per step, not up to 1.
    assert 0 < float(losses["anchor_image"]) <= 2 * c.tokens_per_frame
    losses["loss"].backward()
    assert float(m.image_codebook.log_temperature.grad.abs()) > 0
    assert m.image_projection.weight.grad.abs().sum() > 0


def test_training_aligns_image_intents_with_their_ground_truth_codes():
    # One batch, many steps: the anchor and the cross-entropy must drive the model's image codes
    # onto the ground truth's (chance is 1 in 32), which a bug in either term would stop.
    torch.manual_seed(0)
    m = HydraModel(get_preset("tiny")).train()
    opt = build_optimizer(m)
    batch = _batch(m.config, B=2, seed=1)
    first = optimizer_step(m, opt, batch, generator=torch.Generator().manual_seed(0))
    for i in range(120):
        last = optimizer_step(m, opt, batch, generator=torch.Generator().manual_seed(i + 1))
    assert last["anchor_image"] < 0.85 * first["anchor_image"]
    assert last["code_ce_image"] < 0.5 * first["code_ce_image"]
    assert last["code_match_image"] > 0.4 > 0.1 > first["code_match_image"]


def _plan(model, hist, safety_from, seed=0):
    cfg = DLPConfig(iterations=2, candidates=6, safety_from=safety_from,
                    weights=KPCWeights(ent=1.0, vq=1.0, prior=0.0, normalize=False))
    return DiscreteLatentPlanner(model, cfg).plan(hist, Goal(position=[1.0, 0.5]),
                                                  generator=torch.Generator().manual_seed(seed))


def test_dlp_image_terms_judge_the_executed_path(tiny_model, tiny_batch):
    b = tiny_batch
    hist = History(poses=b["hist_poses"][0], actions=b["hist_actions"][0], latents=b["hist_latents"][0])
    plan = _plan(tiny_model, hist, "executed")
    with torch.inference_mode():
        ctx = PlanningContext(tiny_model, hist, tiny_model.config.horizon)
        poses, actions = torch.as_tensor(plan.poses)[None], torch.as_tensor(plan.actions)[None]
        it = ctx.decode(tiny_model.intent_queries(poses=poses, actions=actions))
        g = discount(0.9, poses.shape[1])
        ent = float((g * visual_entropy(it.image.logits)).sum())
        vq = float((g * visual_quantisation_error(it.image.error)).sum())
    # The winner's C_ent and C_vq are those of the future of the path it drives.
    assert plan.cost_terms["ent"] == pytest.approx(ent, rel=1e-4)
    assert plan.cost_terms["vq"] == pytest.approx(vq, rel=1e-4)
    with pytest.raises(ValueError, match="dlp.safety_from='rollout'"):
        DLPConfig(safety_from="rollout")
