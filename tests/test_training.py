import math

import pytest
import torch

from hydra_server.training.objective import (build_optimizer, compute_losses, curriculum_probabilities,
                                         optimizer_step, sample_mask_states)


def test_curriculum_follows_the_paper(tiny_config):
    c = tiny_config.replace(curriculum_warmup_epochs=10, p_unconditional=0.0)
    p1 = curriculum_probabilities(1, c)
    assert p1["joint"] == pytest.approx(0.5) and p1["fkd"] == pytest.approx(0.25) == p1["ikd"]
    assert curriculum_probabilities(11, c)["joint"] == pytest.approx(0.1)
    assert curriculum_probabilities(40, c)["joint"] == pytest.approx(0.1)
    # Midway, the cosine gives exactly the mean of start and end.
    assert curriculum_probabilities(6, c)["joint"] == pytest.approx(0.3)
    joints = [curriculum_probabilities(e, c)["joint"] for e in range(1, 12)]
    assert all(a >= b for a, b in zip(joints, joints[1:]))
    cu = tiny_config.replace(p_unconditional=0.2)
    for e in (1, 3.5, 20):
        p = curriculum_probabilities(e, cu)
        assert sum(p.values()) == pytest.approx(1.0) and p["unconditional"] == pytest.approx(0.2)


def test_mask_states_frequencies():
    g = torch.Generator().manual_seed(0)
    probs = {"joint": 0.4, "fkd": 0.2, "ikd": 0.3, "unconditional": 0.1}
    pose, act = sample_mask_states(20000, probs, g)
    assert abs(float((pose & act).float().mean()) - 0.4) < 0.02
    assert abs(float((~pose & act).float().mean()) - 0.2) < 0.02  # FKD: actions given, poses inferred
    assert abs(float((pose & ~act).float().mean()) - 0.3) < 0.02  # IKD
    assert abs(float((~pose & ~act).float().mean()) - 0.1) < 0.02


def test_losses_are_finite_and_sum_up(tiny_model, tiny_batch):
    tiny_model.train()
    out = compute_losses(tiny_model, tiny_batch, generator=torch.Generator().manual_seed(0))
    for k in ("loss", "flow_image", "flow_pose", "flow_action", "commitment", "det_pose", "det_action",
              "det_image", "anchor_image", "code_ce_image"):
        assert math.isfinite(float(out[k].detach())), k
    c = tiny_model.config
    expected = (c.image_flow_weight * out["flow_image"] + out["flow_pose"] + out["flow_action"] + out["commitment"]
                + c.det_loss_weight * (out["det_pose"] + out["det_action"] + out["det_image"])
                + c.anchor_weight * out["anchor_image"] + c.image_code_ce_weight * out["code_ce_image"])
    torch.testing.assert_close(out["loss"], expected)
    h = int(out["target_horizon"])
    assert c.min_target_horizon <= h <= c.horizon
    # The visual flow term's weight scales that term alone: the same draws (generator seed) in eval
    # mode, where the codebooks' EMA does not move between the two calls.
    tiny_model.eval()
    full = compute_losses(tiny_model, tiny_batch, generator=torch.Generator().manual_seed(0))
    tiny_model.config = c.replace(image_flow_weight=0.25)
    try:
        light = compute_losses(tiny_model, tiny_batch, generator=torch.Generator().manual_seed(0))
    finally:
        tiny_model.config = c
    torch.testing.assert_close(light["flow_image"], full["flow_image"])
    torch.testing.assert_close(light["loss"], full["loss"] - 0.75 * full["flow_image"])


def test_gradients_reach_the_trainable_parts_only(tiny_model, tiny_batch):
    tiny_model.train()
    compute_losses(tiny_model, tiny_batch, generator=torch.Generator().manual_seed(0))["loss"].backward()
    for name in ("tokenizer.patch_embed.weight", "encoder.layers.0.self_attn.qkv_proj.weight",
                 "decoder.layers.0.cross_attn.kv_proj.weight", "pose_projection.weight", "image_det_head.weight",
                 "visual_flow_head.final.out.weight", "pose_flow_head.final.out.weight", "prediction_tokens"):
        p = dict(tiny_model.named_parameters())[name]
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert all(p.grad is None for p in tiny_model.vae.parameters())


def test_missing_batch_key_is_named(tiny_model, tiny_batch):
    del tiny_batch["fut_actions"]
    with pytest.raises(ValueError, match="fut_actions"):
        compute_losses(tiny_model, tiny_batch)


def test_training_from_images_uses_the_vae(tiny_model, tiny_config):
    from conftest import make_batch

    b = make_batch(tiny_config)
    S, K, H = tiny_config.image_size, tiny_config.context_length, tiny_config.horizon
    b["hist_images"] = torch.rand(2, K, 3, S, S)
    b["fut_images"] = torch.rand(2, H, 3, S, S)
    del b["hist_latents"], b["fut_latents"]
    tiny_model.train()
    assert math.isfinite(float(compute_losses(tiny_model, b)["loss"].detach()))


def test_overfits_one_batch(tiny_model, tiny_batch):
    torch.manual_seed(0)
    tiny_batch["target_horizon"] = tiny_model.config.horizon
    opt = build_optimizer(tiny_model)
    losses = []
    for step in range(300):
        # Fixed noise/masks per step: the objective is deterministic, so falling loss is learning.
        losses.append(optimizer_step(tiny_model, opt, tiny_batch, generator=torch.Generator().manual_seed(0))["loss"])
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < 0.5 * first, (first, last)
