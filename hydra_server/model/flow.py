"""Rectified flow matching: the probability path, its loss and the Euler solver (pure functions),
and the conditional velocity networks of the three flow heads (Sec. "Multimodal Generative Flow
Matching", App. "Flow Matching Head").

- Pose and action heads: pointwise AdaLN-Zero MLPs (no self-attention, for latency).
- Visual head: a DiT over the P latent patches of one future frame, conditioned per token on that
  slot's quantised image code and the flow time s.
All are AdaLN-Zero (Peebles & Xie 2023): modulation layers start at zero, so every block starts
as the identity and the head starts by predicting zero velocity.
"""

from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

from .tokenizer import sinusoidal_encoding_1d

__all__ = ["flow_path", "flow_target", "flow_matching_loss", "euler_integrate", "TimestepEmbedder",
           "PointwiseFlowHead", "VisualFlowHead"]


def flow_path(x0: torch.Tensor, x1: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Eq. flow path: psi_s = (1 - s) psi_0 + s psi_1 (s broadcast against x)."""
    return (1 - s) * x0 + s * x1


def flow_target(x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
    """Rectified-flow velocity target u(psi_s) = psi_1 - psi_0."""
    return x1 - x0


def flow_matching_loss(v_pred: torch.Tensor, x0: torch.Tensor, x1: torch.Tensor,
                       reduction: str = "mean") -> torch.Tensor:
    """L_flow = E || v_theta(psi_s, s, e_c) - (psi_1 - psi_0) ||^2 over predictions (N, ...):
    ``"sum"`` is the equation's squared norm over each prediction's values, averaged over the N
    predictions; ``"mean"`` averages over elements too (the norm divided by the values a prediction has)."""
    if reduction == "mean":
        return F.mse_loss(v_pred, flow_target(x0, x1))
    if reduction == "sum":
        return (v_pred - flow_target(x0, x1)).pow(2).flatten(1).sum(1).mean()
    raise ValueError(f"reduction={reduction!r} is invalid: expected 'sum' or 'mean'")


def euler_integrate(velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], x0: torch.Tensor,
                    nfe: int) -> torch.Tensor:
    """Integrate d psi / ds = v(psi, s) from s=0 (noise) to s=1 (data) with ``nfe`` Euler steps."""
    if nfe < 1:
        raise ValueError(f"nfe={nfe} is invalid: expected an integer >= 1")
    x, ds = x0, 1.0 / nfe
    for i in range(nfe):
        s = torch.full(x.shape[:1], i * ds, dtype=x.dtype, device=x.device)
        x = x + ds * velocity(x, s)
    return x


class TimestepEmbedder(nn.Module):
    """Flow time s in [0, 1] -> (N, hidden): sinusoidal features of 1000*s through a 2-layer MLP."""

    def __init__(self, hidden: int, freq_dim: int = 256):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return self.mlp(sinusoidal_encoding_1d(s * 1000.0, self.freq_dim).to(s.dtype))


def _source_noise(shape, generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
    """psi_0 ~ N(0, I), drawn on the generator's device (CPU by default) and moved to ``like``'s:
    one seeded CPU generator then reproduces the same samples on any device."""
    dev = generator.device if generator is not None else like.device
    return torch.randn(shape, generator=generator, device=dev).to(device=like.device, dtype=like.dtype)


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale) + shift


class _AdaLNMLPBlock(nn.Module):
    """Pointwise AdaLN-Zero residual MLP block."""

    def __init__(self, hidden: int, mlp_ratio: float):
        super().__init__()
        inner = int(hidden * mlp_ratio)
        self.norm = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(nn.Linear(hidden, inner), nn.GELU(approximate="tanh"), nn.Linear(inner, hidden))
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden, 3 * hidden))
        nn.init.zeros_(self.modulation[1].weight)
        nn.init.zeros_(self.modulation[1].bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift, scale, gate = self.modulation(c).chunk(3, dim=-1)
        return x + gate * self.mlp(_modulate(self.norm(x), shift, scale))


class _DiTBlock(nn.Module):
    """DiT block with per-token AdaLN-Zero conditioning (self-attention over the frame's patches)."""

    def __init__(self, hidden: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.heads = heads
        inner = int(hidden * mlp_ratio)
        self.norm_attn = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.qkv_proj = nn.Linear(hidden, 3 * hidden)
        self.out_proj = nn.Linear(hidden, hidden)
        self.norm_mlp = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(nn.Linear(hidden, inner), nn.GELU(approximate="tanh"), nn.Linear(inner, hidden))
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden, 6 * hidden))
        nn.init.zeros_(self.modulation[1].weight)
        nn.init.zeros_(self.modulation[1].bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        N, P, hd = x.shape
        sh_a, sc_a, g_a, sh_m, sc_m, g_m = self.modulation(c).chunk(6, dim=-1)  # each (N, P, hidden)
        h = _modulate(self.norm_attn(x), sh_a, sc_a)
        qkv = self.qkv_proj(h).reshape(N, P, 3, self.heads, hd // self.heads)  # (N, P, 3, h, d_h)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each (N, h, P, d_h)
        a = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(N, P, hd)  # (N, P, hidden)
        x = x + g_a * self.out_proj(a)
        return x + g_m * self.mlp(_modulate(self.norm_mlp(x), sh_m, sc_m))


class _FinalLayer(nn.Module):
    def __init__(self, hidden: int, out_dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden, 2 * hidden))
        self.out = nn.Linear(hidden, out_dim)
        for lin in (self.modulation[1], self.out):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift, scale = self.modulation(c).chunk(2, dim=-1)
        return self.out(_modulate(self.norm(x), shift, scale))


class PointwiseFlowHead(nn.Module):
    """v_theta(psi_s, s, e_c) for a low-dimensional signal (pose delta or action), per step.

    x: (N, data_dim) noisy state, s: (N,) flow time, code: (N, code_dim) quantised intent.
    """

    def __init__(self, data_dim: int, code_dim: int, hidden: int, depth: int, mlp_ratio: float):
        super().__init__()
        self.data_dim = data_dim
        self.input_proj = nn.Linear(data_dim, hidden)
        self.code_proj = nn.Linear(code_dim, hidden)
        self.time_embed = TimestepEmbedder(hidden)
        self.blocks = nn.ModuleList(_AdaLNMLPBlock(hidden, mlp_ratio) for _ in range(depth))
        self.final = _FinalLayer(hidden, data_dim)

    def forward(self, x: torch.Tensor, s: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        c = self.code_proj(code) + self.time_embed(s)
        h = self.input_proj(x)
        for blk in self.blocks:
            h = blk(h, c)
        return self.final(h, c)

    def sample(self, code: torch.Tensor, nfe: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Integrate from psi_0 ~ N(0, I) to a sample (N, data_dim) given codes (N, code_dim)."""
        x0 = _source_noise((code.shape[0], self.data_dim), generator, code)
        return euler_integrate(lambda x, s: self(x, s, code), x0, nfe)


class VisualFlowHead(nn.Module):
    """DiT over one frame's P latent patches: x (N, P, patch_dim), s (N,), codes (N, P, code_dim)."""

    def __init__(self, patch_dim: int, code_dim: int, hidden: int, depth: int, heads: int, mlp_ratio: float,
                 grid: int):
        super().__init__()
        self.patch_dim, self.tokens = patch_dim, grid * grid
        self.input_proj = nn.Linear(patch_dim, hidden)
        self.code_proj = nn.Linear(code_dim, hidden)
        self.time_embed = TimestepEmbedder(hidden)
        # Fixed 2-D sin/cos position of each patch (row half, column half).
        half = 2 * (hidden // 4)
        idx = torch.arange(grid)
        enc = sinusoidal_encoding_1d(idx, half)  # (grid, half)
        pos = torch.zeros(grid * grid, hidden)
        pos[:, :half] = enc[:, None, :].expand(grid, grid, half).reshape(-1, half)
        pos[:, half:2 * half] = enc[None, :, :].expand(grid, grid, half).reshape(-1, half)
        self.register_buffer("pos_embed", pos, persistent=False)
        self.blocks = nn.ModuleList(_DiTBlock(hidden, heads, mlp_ratio) for _ in range(depth))
        self.final = _FinalLayer(hidden, patch_dim)

    def forward(self, x: torch.Tensor, s: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
        c = self.code_proj(codes) + self.time_embed(s)[:, None, :]  # (N, P, hidden)
        h = self.input_proj(x) + self.pos_embed
        for blk in self.blocks:
            h = blk(h, c)
        return self.final(h, c)

    def sample(self, codes: torch.Tensor, nfe: int, generator: torch.Generator | None = None) -> torch.Tensor:
        N, P, _ = codes.shape
        x0 = _source_noise((N, P, self.patch_dim), generator, codes)
        return euler_integrate(lambda x, s: self(x, s, codes), x0, nfe)
