"""Vocabulary candidate generation shared by the path followers (App. "Classifier-Free Guidance
for Navigation Trajectory Generation", Eq. candidates; Sec. "Path Following via Global Guidance":
both strategies "share a single candidate-generation mechanism").

Candidates are built only from the unconditional expert prior and the pose codebook (the goal
condition is masked), so after re-quantisation every one is a valid, on-manifold maneuver.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from .context import PlanningContext
from .noise import ema_smooth

__all__ = ["vocabulary_candidates", "candidate_split", "decode_vocabulary_candidates"]

# Eq. candidates: lambda_j ~ U[0.25, 1]; below 0.25 a mix is nearly the expert default again.
MIX_LOW, MIX_HIGH = 0.25, 1.0


def candidate_split(num_candidates: int, num_allowed: int) -> tuple[int, int]:
    """(pure maneuvers, convex mixes) after the expert default: the budget N - 1 split evenly
    (the odd one to the pure maneuvers), each allowed code at most once as a pure maneuver (a
    repeat would decode to the same trajectory); what the vocabulary cannot fill goes to mixes."""
    rest = num_candidates - 1
    pure = min((rest + 1) // 2, num_allowed)
    return pure, rest - pure


def vocabulary_candidates(prior_pose_z: torch.Tensor, codebook: torch.Tensor, num_candidates: int,
                          allowed: torch.Tensor | None = None, generator: torch.Generator | None = None,
                          noise_scale: float = 0.0, noise_alpha: float = 0.3) -> torch.Tensor:
    """Eq. candidates: C = {z_bar} U {e_c}_{c in V_p'} U {z_bar + lambda_j (e_{c_j} - z_bar)},
    lambda_j ~ U[0.25, 1]. prior_pose_z (1, h, D) unit, codebook (V, D) unit -> (B, h, D) unit,
    B = ``num_candidates``, to be re-quantised (Q(.)) before decoding.

    - Candidate 0 is the mean-pooled expert default z_bar_0: the model's pose intent is already
      the mean over the P slots, linearly projected (``quantize_tokens``; the projection is
      affine, so it commutes with the mean), so ``prior.pose.z`` *is* the paper's mean pooling.
    - Then the pure maneuvers e_c, constant over the horizon: every allowed code, or a random
      subset without replacement when the budget is smaller (:func:`candidate_split`).
    - Then the convex mixes toward random allowed codes c_j (drawn with replacement).
    - ``allowed`` (V,) bool: forbidden codes are never a pure maneuver or a mix target.
    - ``noise_scale`` > 0 adds Gaussian noise drawn once per candidate and timestep, EMA-smoothed
      over time (``noise_alpha``, Eq. site1's smoothing), never on candidate 0 (the expert default
      is always scored as is). The appendix asks for noise "shared across the K intent slots"
      because independent per-slot noise cancels under mean pooling (central limit theorem),
      collapsing every candidate onto the default. Here that holds by construction: the noise is
      added to the already pooled intent, so there is one draw per step for all slots together.
    """
    if prior_pose_z.dim() != 3 or prior_pose_z.shape[0] != 1:
        raise ValueError(f"prior_pose_z: expected shape (1, h, D), got {tuple(prior_pose_z.shape)}")
    _, h, D = prior_pose_z.shape
    if codebook.dim() != 2 or codebook.shape[1] != D:
        raise ValueError(f"codebook: expected shape (V, {D}), got {tuple(codebook.shape)}")
    V = codebook.shape[0]
    if not (isinstance(num_candidates, int) and num_candidates >= 1):
        raise ValueError(f"num_candidates={num_candidates!r} is invalid: expected an integer >= 1")
    if allowed is not None and (allowed.shape != (V,) or allowed.dtype != torch.bool):
        raise ValueError(f"allowed: expected a bool mask of shape ({V},), got {allowed.dtype} {tuple(allowed.shape)}")
    if not (math.isfinite(noise_scale) and noise_scale >= 0):
        raise ValueError(f"noise_scale={noise_scale!r} is invalid: expected a finite number >= 0")
    if not 0 < noise_alpha <= 1:
        raise ValueError(f"noise_alpha={noise_alpha!r} is invalid: expected a number in (0, 1]")
    dev = prior_pose_z.device
    codebook = codebook.to(prior_pose_z)
    vocab = torch.arange(V, device=dev) if allowed is None else allowed.to(dev).nonzero().squeeze(-1)  # (V',)
    if vocab.numel() == 0:
        raise ValueError("allowed: every code is forbidden, no candidate can be built")
    n_pure, n_mix = candidate_split(num_candidates, vocab.numel())
    z_bar = prior_pose_z  # (1, h, D)

    parts = [z_bar]
    if n_pure:
        # Random draws on the CPU: a CPU generator then seeds the same candidates on any device.
        perm = torch.randperm(vocab.numel(), generator=generator).to(dev)
        pure = vocab[perm[:n_pure].sort().values]  # (n_pure,) sorted: a stable order for viewers
        parts.append(codebook[pure][:, None, :].expand(n_pure, h, D))  # constant intent over the horizon
    if n_mix:
        targets = vocab[torch.randint(vocab.numel(), (n_mix,), generator=generator).to(dev)]  # (n_mix,)
        lam = MIX_LOW + (MIX_HIGH - MIX_LOW) * torch.rand(n_mix, 1, 1, generator=generator).to(z_bar)  # (n_mix, 1, 1)
        mixes = z_bar + lam * (codebook[targets][:, None, :] - z_bar)  # (n_mix, h, D)
        # Back to the unit sphere, so noise_scale means the same for every candidate.
        parts.append(F.normalize(mixes, dim=-1))
    cand = torch.cat(parts, dim=0)  # (B, h, D)

    if noise_scale > 0 and num_candidates > 1:
        eps = ema_smooth(torch.randn(num_candidates - 1, h, D, generator=generator), noise_alpha).to(cand)
        cand = torch.cat([cand[:1], F.normalize(cand[1:] + noise_scale * eps, dim=-1)], dim=0)
    return cand


def decode_vocabulary_candidates(ctx: PlanningContext, num_candidates: int, generator: torch.Generator | None = None,
                                 noise_scale: float = 0.0, noise_alpha: float = 0.3
                                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. candidates on a request's expert prior, each candidate re-quantised through Q(.) with
    the request's code mask, then decoded by the deterministic pose head (App. cfg,
    "Deterministic Intent Decoding": pointwise stable, so scores compare across the batch).
    -> (pose codes (B, h), poses (B, h, 3)). No decoder pass: the candidates are built and
    snapped in code space."""
    forbidden = ctx.forbidden_pose
    z = vocabulary_candidates(ctx.prior.pose.z, ctx.model.pose_codebook.codebook(), num_candidates,
                              None if forbidden is None else ~forbidden, generator, noise_scale, noise_alpha)
    codes = ctx.decode_pose_intents(z)  # (B, h): even the mixes land on valid, allowed codes
    # Poses depend on the pose codes only; the prior's action codes just fill the rollout's slot.
    roll = ctx.rollout(codes, ctx.prior.action.codes.expand(codes.shape[0], -1))
    return codes, roll.poses
