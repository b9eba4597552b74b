"""The two sources of stochasticity of Discrete Latent Planning (App. "Two Sources of Stochasticity").

Site 1 perturbs the continuous intent query with temporally smoothed Gaussian noise; Site 2
discretises with a top-K-restricted Gumbel-max whose Gumbel noise is smoothed over time too.
"""

from __future__ import annotations

import torch

__all__ = ["ema_smooth", "ema_gain", "gumbel_noise", "topk_mask", "topk_gumbel_max", "gumbel_temperature",
           "gumbel_smoothing"]


def ema_smooth(noise: torch.Tensor, alpha: float) -> torch.Tensor:
    """Eq. site1: e~[t] = alpha e[t] + (1 - alpha) e~[t-1] along dim 1 (time), e~[0] = e[0].
    noise (B, T, ...) -> same shape. alpha = 1 leaves the noise independent per step."""
    if not 0 < alpha <= 1:
        raise ValueError(f"alpha={alpha!r} is invalid: expected a number in (0, 1]")
    out = torch.empty_like(noise)
    out[:, 0] = noise[:, 0]
    for t in range(1, noise.shape[1]):
        out[:, t] = alpha * noise[:, t] + (1 - alpha) * out[:, t - 1]
    return out


def ema_gain(alpha: float, steps: int) -> torch.Tensor:
    """Std of step t of :func:`ema_smooth` applied to unit Gaussian noise: (steps,).
    e~[t] = sum_j w_j e[j] with w = (1 - alpha)^t for j = 0 and alpha (1 - alpha)^(t - j) after,
    so std_t = sqrt((1 - alpha)^(2t) + alpha^2 sum_{k<t} (1 - alpha)^(2k)); dividing by it gives
    smooth noise of unit std at every step (the level tends to alpha / sqrt(1 - (1 - alpha)^2))."""
    if not 0 < alpha <= 1:
        raise ValueError(f"alpha={alpha!r} is invalid: expected a number in (0, 1]")
    t = torch.arange(steps, dtype=torch.float64)
    r2 = (1 - alpha) ** 2
    tail = alpha ** 2 * (1 - r2 ** t) / (1 - r2) if r2 < 1 else torch.zeros(steps, dtype=torch.float64)
    return torch.sqrt(r2 ** t + tail).float()


def gumbel_noise(shape, generator: torch.Generator | None = None, device=None) -> torch.Tensor:
    """g = -log(-log u), u ~ U(0, 1) (clamped away from 0 and 1)."""
    u = torch.rand(shape, generator=generator).clamp_(1e-10, 1 - 1e-7)
    return (-torch.log(-torch.log(u))).to(device)


def gumbel_temperature(rho0: float, iteration: int) -> float:
    """Simulated annealing: rho^(i) = rho_0 * 0.1^i."""
    return rho0 * 0.1 ** iteration


def gumbel_smoothing(iteration: int) -> float:
    """alpha_gum^(i) = min(0.4 + 0.15 i, 1.0)."""
    return min(0.4 + 0.15 * iteration, 1.0)


def topk_mask(logits: torch.Tensor, k: int) -> torch.Tensor:
    """M_{t,c} = 0 if c is among the K largest logits at t, else -inf: (..., V) -> (..., V)."""
    k = min(k, logits.shape[-1])
    idx = logits.topk(k, dim=-1).indices
    mask = torch.full_like(logits, float("-inf"))
    return mask.scatter(-1, idx, 0.0)


def topk_gumbel_max(logits: torch.Tensor, k: int, rho: float, gumbel: torch.Tensor | None) -> torch.Tensor:
    """Top-K Gumbel-max: c_t = argmax_c (s_{t,c} / rho + g_{t,c} + M_{t,c}).

    logits (..., V) (forbidden codes already -inf), gumbel (..., V) or None for greedy.
    Forbidden codes stay forbidden: -inf logits never enter the top-K unless fewer than K codes
    are allowed, and even then -inf + g stays -inf.
    """
    if rho <= 0:
        raise ValueError(f"rho={rho!r} is invalid: expected a temperature > 0")
    score = logits / rho + topk_mask(logits, k)
    if gumbel is not None:
        score = score + gumbel
    return score.argmax(-1)
