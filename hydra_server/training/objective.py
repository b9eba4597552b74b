"""Training objective: flow losses + VQ commitment + deterministic anchoring MSE, with the
paper's infilling curriculum (App. "Infilling Curriculum Strategy") and variable target horizon.

A batch is a dict of what a GNM window holds (``hist_latents`` or ``hist_images``,
``hist_poses``, ``hist_actions``, their ``fut_*`` counterparts, optional ``hist_*_valid`` and
``target_horizon``), poses in the robot frame at t (docs/DESIGN.md §2); each key's shape and
meaning: docs/training.md §1, "The batch".
"""

from __future__ import annotations

import contextlib
import math
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

from ..model.anchor import anchor_loss
from ..model.flow import flow_matching_loss, flow_path
from ..model.geometry import poses_to_deltas
from ..model.tokenizer import patchify
from .noise import SampleNoise

if TYPE_CHECKING:
    from ..model.config import HydraConfig
    from ..model.hydra import HydraModel

__all__ = [
    "MASK_STATES",
    "build_optimizer",
    "compute_losses",
    "curriculum_probabilities",
    "optimizer_step",
    "sample_mask_states",
]

# Order of the mask states sampled per sample (which future conditions the decoder sees).
MASK_STATES = ("joint", "fkd", "ikd", "unconditional")
# Where compute_losses draws its randomness (None: torch's global generator).
Noise = torch.Generator | SampleNoise | None


def curriculum_probabilities(epoch: float, config: HydraConfig) -> dict[str, float]:
    """Eq. curriculum: p_joint = end + (start - end) * 1/2 (1 + cos(pi * min(1, (e - 1) / E_warmup))),
    p_fkd = p_ikd = (1 - p_joint) / 2 — paper values start 0.5, end 0.1, E_warmup 10.

    An unconditional state (both future modalities masked; trains the unbiased expert prior)
    takes ``p_unconditional`` off the top, and the curriculum shares out the rest.
    """
    c = config
    frac = min(1.0, max(0.0, (epoch - 1) / c.curriculum_warmup_epochs))
    p_joint = c.p_joint_end + (c.p_joint_start - c.p_joint_end) * 0.5 * (1 + math.cos(math.pi * frac))
    rest = 1.0 - c.p_unconditional
    return {"joint": rest * p_joint, "fkd": rest * (1 - p_joint) / 2, "ikd": rest * (1 - p_joint) / 2,
            "unconditional": c.p_unconditional}


def sample_mask_states(batch_size: int, probs: dict[str, float], generator: Noise = None,
                       device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Per sample, which future conditions are given: (pose_given, action_given), each (B,) bool.
    joint: both; FKD: actions only (infer poses); IKD: poses only (infer actions); unconditional: none."""
    p = torch.tensor([probs[s] for s in MASK_STATES], dtype=torch.float32)
    if isinstance(generator, SampleNoise):
        state = generator.multinomial(p, batch_size).to(device)
    else:
        state = torch.multinomial(p, batch_size, replacement=True, generator=generator).to(device)
    pose_given = (state == 0) | (state == 2)
    action_given = (state == 0) | (state == 1)
    return pose_given, action_given


def _rand(shape, generator: Noise, device) -> torch.Tensor:
    if isinstance(generator, SampleNoise):
        return generator.rand(shape).to(device)
    return torch.rand(shape, generator=generator).to(device)


def _randn(shape, generator: Noise, device) -> torch.Tensor:
    if isinstance(generator, SampleNoise):
        return generator.randn(shape).to(device)
    return torch.randn(shape, generator=generator).to(device)


def _target_horizon(low: int, high: int, generator: Noise) -> int:
    """h in [low, high]: one per batch (per micro-batch, the same on every process, with SampleNoise)."""
    if isinstance(generator, SampleNoise):
        return generator.randint(low, high + 1)
    return int(torch.randint(low, high + 1, (1,), generator=generator))


def compute_losses(model: HydraModel, batch: dict[str, torch.Tensor], epoch: float = 1.0,
                   generator: Noise = None) -> dict[str, torch.Tensor]:
    """All training losses for one batch; ``loss`` is the total to back-propagate.

    ``generator``: a torch.Generator (or None, the global one), or the trainer's
    :class:`~.noise.SampleNoise`, whose draws depend on each sample's place in the data order only.

    loss = image_flow_weight * L_flow(image) + L_flow(pose) + L_flow(action) + sum of VQ commitments
           + det_loss_weight * (MSE_pose + MSE_action + MSE_image)
           + anchor_weight * L_anchor + image_code_ce_weight * CE(image logits, ground-truth codes)

    The flow losses are the squared norm per prediction (``flow_loss_reduction="sum"``, the
    paper's) or per element; the anchor and cross-entropy terms are reduced over a step's P slots
    the same way, so a frame's terms keep their ratio to its flow loss.
    """
    c = model.config
    K, H = c.context_length, c.horizon
    for key in ("hist_poses", "hist_actions", "fut_poses", "fut_actions"):
        if key not in batch:
            raise ValueError(f"batch is missing {key!r}")
    hist_lat = batch["hist_latents"] if "hist_latents" in batch else model.encode_images(batch["hist_images"])
    fut_lat = batch["fut_latents"] if "fut_latents" in batch else model.encode_images(batch["fut_images"])
    B, device = hist_lat.shape[0], hist_lat.device
    available = min(fut_lat.shape[1], batch["fut_poses"].shape[1], batch["fut_actions"].shape[1], H)
    if "target_horizon" in batch:
        h = int(batch["target_horizon"])
    else:
        h = _target_horizon(min(c.min_target_horizon, available), available, generator)
    if not 1 <= h <= available:
        raise ValueError(f"target_horizon={h} is invalid: expected 1..{available}")

    # History telemetry dropout (missing pose/action readings), on top of any given validity.
    ones = torch.ones(B, K, dtype=torch.bool, device=device)
    pose_valid = batch.get("hist_pose_valid", ones) & (_rand((B, K), generator, device) >= c.history_pose_dropout)
    action_valid = batch.get("hist_action_valid", ones) & (
        _rand((B, K), generator, device) >= c.history_action_dropout)
    ctx = model.encode_history(hist_lat, batch["hist_poses"], batch["hist_actions"],
                               batch.get("hist_image_valid"), pose_valid, action_valid)  # (B, H*P, d)

    fut_poses, fut_actions = batch["fut_poses"][:, :h], batch["fut_actions"][:, :h]
    pose_given, action_given = sample_mask_states(B, curriculum_probabilities(epoch, c), generator, device)
    queries = model.intent_queries(fut_poses, fut_actions, pose_given[:, None].expand(B, h),
                                   action_given[:, None].expand(B, h))  # (B, h, d)
    intents = model.decode_intents(ctx, queries)

    # Targets; pose deltas and actions standardised (see .normalizer).
    deltas = model.pose_target.normalize(poses_to_deltas(fut_poses))  # (B, h, 3)
    fut_actions_n = model.action_target.normalize(fut_actions)  # (B, h, 2)
    patches = patchify(fut_lat[:, :h], c.patch_size)  # (B, h, P, patch_dim)
    P, D = c.tokens_per_frame, c.code_dim

    # Deterministic anchoring heads on the (straight-through) quantised codes.
    det_pose = F.mse_loss(model.pose_det_head(intents.pose.quantized), deltas)
    det_action = F.mse_loss(model.action_det_head(intents.action.quantized), fut_actions_n)
    det_image = F.mse_loss(model.image_det_head(intents.image.quantized), patches)

    # Image anchoring to the ground-truth future (codebook "targets" form, see model.anchor): the
    # REPA term, the cross-entropy against the ground-truth code, and the share of slots whose
    # predicted code is the ground truth's (a diagnostic: do the codes describe real futures?).
    slots = (lambda x: x.sum(-1).mean()) if c.flow_loss_reduction == "sum" else (lambda x: x.mean())
    anchor = code_ce = code_match = torch.zeros((), device=device)
    if model.image_target_embedding is not None:
        targets = model.image_target_embedding(patches)  # (B, h, P, D) unit
        gt_codes = model.image_codebook.fit_targets(targets)  # (B, h, P)
        anchor = slots(anchor_loss(intents.image.z, targets))
        V = intents.image.logits.shape[-1]
        code_ce = slots(F.cross_entropy(intents.image.logits.reshape(-1, V).float(), gt_codes.reshape(-1),
                                        reduction="none").reshape(B, h, P))
        code_match = (intents.image.codes == gt_codes).float().mean()

    # Rectified-flow losses, conditioned on each step's (slot's) quantised code.
    red = c.flow_loss_reduction
    n = B * h
    s = _rand((n,), generator, device)
    x1 = deltas.reshape(n, 3)
    x0 = _randn((n, 3), generator, device)
    flow_pose = flow_matching_loss(
        model.pose_flow_head(flow_path(x0, x1, s[:, None]), s, intents.pose.quantized.reshape(n, D)), x0, x1, red)
    s = _rand((n,), generator, device)
    x1 = fut_actions_n.reshape(n, 2)
    x0 = _randn((n, 2), generator, device)
    flow_action = flow_matching_loss(
        model.action_flow_head(flow_path(x0, x1, s[:, None]), s, intents.action.quantized.reshape(n, D)), x0, x1, red)
    s = _rand((n,), generator, device)
    x1 = patches.reshape(n, P, c.patch_dim)
    x0 = _randn((n, P, c.patch_dim), generator, device)
    flow_image = flow_matching_loss(
        model.visual_flow_head(flow_path(x0, x1, s[:, None, None]), s, intents.image.quantized.reshape(n, P, D)),
        x0, x1, red)

    commit = intents.image.commitment + intents.pose.commitment + intents.action.commitment
    det_total = det_pose + det_action + det_image
    loss = (c.image_flow_weight * flow_image + flow_pose + flow_action + commit + c.det_loss_weight * det_total
            + c.anchor_weight * anchor + c.image_code_ce_weight * code_ce)
    return {
        "loss": loss,
        "flow_image": flow_image, "flow_pose": flow_pose, "flow_action": flow_action,
        "commitment": commit,
        "det_pose": det_pose, "det_action": det_action, "det_image": det_image,
        "vq_error_image": intents.image.error.mean().detach(),
        "anchor_image": anchor, "code_ce_image": code_ce, "code_match_image": code_match,
        "target_horizon": torch.tensor(float(h)),
    }


def build_optimizer(model: HydraModel) -> torch.optim.AdamW:
    """AdamW with the Table's settings (lr 2e-4, weight decay 0.08). Weight decay applies to
    matrices only; biases, norms, mask embeddings and prediction tokens are not decayed."""
    c = model.config
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (decay if p.dim() >= 2 and "mask_embedding" not in name and "prediction_tokens" not in name
         else no_decay).append(p)
    return torch.optim.AdamW([{"params": decay, "weight_decay": c.weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=c.learning_rate)


def optimizer_step(model: HydraModel, optimizer: torch.optim.Optimizer, batch: dict[str, torch.Tensor],
                   epoch: float = 1.0, generator: Noise = None,
                   autocast=contextlib.nullcontext) -> dict[str, float]:
    """One update: losses (under ``autocast()``, e.g. bf16 where the device runs it natively; the
    weights, gradients and AdamW state stay fp32), backward, gradient clipping (1.0), AdamW step.
    Returns float losses."""
    model.train()
    optimizer.zero_grad(set_to_none=True)
    with autocast():
        losses = compute_losses(model, batch, epoch=epoch, generator=generator)
    losses["loss"].backward()
    torch.nn.utils.clip_grad_norm_([p for p in model.parameters() if p.requires_grad], model.config.grad_clip)
    optimizer.step()
    return {k: float(v.detach()) for k, v in losses.items()}
