"""Early-fusion tokenizer (Sec. "Unified Multimodal Encoding via Early Fusion", App. "Early Fusion").

Each frame becomes P tokens: a Linear of each 16-dim latent patch, plus the Fourier-mapped pose
and action of that step, broadcast over the P tokens and scaled by 1/sqrt(P) (so the broadcast
does not hand poses/actions P duplicated gradients), plus a 3-D sinusoidal positional encoding
(time, row, column). A missing modality (telemetry dropout, masked future condition) is replaced
by its own learned mask embedding. Fusion is a pure sum: no extra parameters beyond the
per-modality embeddings (App. "Early Fusion").
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .config import HydraConfig

__all__ = ["FourierFeatures", "sinusoidal_encoding_1d", "sinusoidal_encoding_3d", "patchify", "unpatchify",
           "EarlyFusionTokenizer"]


class FourierFeatures(nn.Module):
    """gamma(x) = [x, sin(2 pi f_j x), cos(2 pi f_j x)]_j with log-spaced f_j (Tancik et al. 2020).

    Deterministic frequencies (not a random Gaussian matrix) so that a checkpoint never depends
    on a seed, and so that one band spacing covers both metres and radians.
    """

    def __init__(self, in_dim: int, bands: int, min_freq: float, max_freq: float):
        super().__init__()
        freqs = torch.logspace(math.log10(min_freq), math.log10(max_freq), bands)
        self.register_buffer("freqs", freqs, persistent=False)
        self.in_dim = in_dim
        self.out_dim = in_dim * (1 + 2 * bands)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        ang = 2 * math.pi * x[..., None] * self.freqs  # (..., in_dim, bands)
        feats = torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1).flatten(-2)  # (..., in_dim * 2 * bands)
        return torch.cat([x, feats], dim=-1)


def sinusoidal_encoding_1d(pos: torch.Tensor, dim: int) -> torch.Tensor:
    """Vaswani et al. sin/cos encoding of positions (N,) into (N, dim); dim must be even."""
    half = dim // 2
    inv = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=pos.device) / max(half, 1))
    ang = pos.float()[:, None] * inv[None]
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)


def sinusoidal_encoding_3d(times: torch.Tensor, grid: int, dim: int) -> torch.Tensor:
    """3-D sinusoidal encoding for (time, row, column) -> (T, grid*grid, dim).

    Rows and columns get 2*floor(dim/6) channels each; time gets the rest (>= dim/3), because
    time is the axis the dynamics model reasons over.
    """
    spatial = 2 * (dim // 6)
    tdim = dim - 2 * spatial
    t_enc = sinusoidal_encoding_1d(times, tdim)  # (T, tdim)
    idx = torch.arange(grid, device=times.device)
    r_enc = sinusoidal_encoding_1d(idx, spatial)  # (grid, spatial)
    rows = r_enc[:, None, :].expand(grid, grid, spatial).reshape(grid * grid, spatial)  # (P, spatial)
    cols = r_enc[None, :, :].expand(grid, grid, spatial).reshape(grid * grid, spatial)  # (P, spatial)
    T, P = times.shape[0], grid * grid
    return torch.cat([
        t_enc[:, None, :].expand(T, P, tdim),
        rows[None].expand(T, P, spatial),
        cols[None].expand(T, P, spatial),
    ], dim=-1)  # (T, P, dim)


def patchify(latents: torch.Tensor, patch: int) -> torch.Tensor:
    """(..., C, h, w) latents -> (..., P, C*patch*patch) patches in row-major grid order."""
    *lead, C, h, w = latents.shape
    g_h, g_w = h // patch, w // patch
    x = latents.reshape(*lead, C, g_h, patch, g_w, patch)  # (..., C, gh, p, gw, p)
    n = len(lead)
    x = x.permute(*range(n), n + 1, n + 3, n, n + 2, n + 4)  # (..., gh, gw, C, p, p)
    return x.reshape(*lead, g_h * g_w, C * patch * patch)  # (..., P, patch_dim)


def unpatchify(patches: torch.Tensor, patch: int, channels: int) -> torch.Tensor:
    """(..., P, C*patch*patch) -> (..., C, h, w); inverse of :func:`patchify` (square grids)."""
    *lead, P, _ = patches.shape
    g = int(round(math.sqrt(P)))
    if g * g != P:
        raise ValueError(f"patches: expected a square number of tokens, got P={P}")
    n = len(lead)
    x = patches.reshape(*lead, g, g, channels, patch, patch)  # (..., gh, gw, C, p, p)
    x = x.permute(*range(n), n + 2, n, n + 3, n + 1, n + 4)  # (..., C, gh, p, gw, p)
    return x.reshape(*lead, channels, g * patch, g * patch)  # (..., C, h, w)


class EarlyFusionTokenizer(nn.Module):
    """Turns (latent, pose, action) frames into fused tokens; also builds decoder queries."""

    def __init__(self, config: HydraConfig):
        super().__init__()
        c = config
        self.config = c
        d = c.d_model
        self.patch_embed = nn.Linear(c.patch_dim, d)
        self.pose_fourier = FourierFeatures(3, c.fourier_bands, c.fourier_min_freq, c.fourier_max_freq)
        self.action_fourier = FourierFeatures(2, c.fourier_bands, c.fourier_min_freq, c.fourier_max_freq)
        self.pose_embed = nn.Linear(self.pose_fourier.out_dim, d)
        self.action_embed = nn.Linear(self.action_fourier.out_dim, d)
        # One learned mask embedding per modality (App. "Infilling Curriculum Strategy").
        self.image_mask_embedding = nn.Parameter(torch.randn(d) * 0.02)
        self.pose_mask_embedding = nn.Parameter(torch.randn(d) * 0.02)
        self.action_mask_embedding = nn.Parameter(torch.randn(d) * 0.02)
        self.broadcast_scale = 1.0 / math.sqrt(c.tokens_per_frame)

    def positional_encoding(self, times: torch.Tensor) -> torch.Tensor:
        """(T,) integer step indices (0 = now, negative = history) -> (T, P, d)."""
        return sinusoidal_encoding_3d(times, self.config.grid_size, self.config.d_model)

    def step_embedding(self, poses: torch.Tensor | None, pose_valid: torch.Tensor | None,
                       actions: torch.Tensor | None, action_valid: torch.Tensor | None,
                       shape: tuple[int, int]) -> torch.Tensor:
        """Per-step kinodynamic embedding, already scaled by 1/sqrt(P): (B, T, d).

        ``poses`` (B, T, 3) / ``actions`` (B, T, 2) may be None (fully masked); ``*_valid`` (B, T)
        booleans select the learned mask embedding where False.
        """
        B, T = shape
        d = self.config.d_model
        pm = self.pose_mask_embedding.expand(B, T, d)
        am = self.action_mask_embedding.expand(B, T, d)
        pe = pm if poses is None else self.pose_embed(self.pose_fourier(poses))
        if poses is not None and pose_valid is not None:
            pe = torch.where(pose_valid[..., None], pe, pm)
        ae = am if actions is None else self.action_embed(self.action_fourier(actions))
        if actions is not None and action_valid is not None:
            ae = torch.where(action_valid[..., None], ae, am)
        return (pe + ae) * self.broadcast_scale

    def history_tokens(self, latents: torch.Tensor, poses: torch.Tensor, actions: torch.Tensor,
                       image_valid: torch.Tensor | None = None, pose_valid: torch.Tensor | None = None,
                       action_valid: torch.Tensor | None = None) -> torch.Tensor:
        """Fused history tokens (B, K, P, d), positional encoding not yet added."""
        B, K = latents.shape[:2]
        img = self.patch_embed(patchify(latents, self.config.patch_size))  # (B, K, P, d)
        if image_valid is not None:
            img = torch.where(image_valid[:, :, None, None], img, self.image_mask_embedding)
        kin = self.step_embedding(poses, pose_valid, actions, action_valid, (B, K))  # (B, K, d)
        return img + kin[:, :, None, :]

    def query_steps(self, poses: torch.Tensor | None, pose_valid: torch.Tensor | None,
                    actions: torch.Tensor | None, action_valid: torch.Tensor | None,
                    shape: tuple[int, int]) -> torch.Tensor:
        """Per-step continuous decoder queries (B, h, d): future images are unknown, so the image
        part is always the image mask embedding; poses/actions are given or masked."""
        return self.image_mask_embedding + self.step_embedding(poses, pose_valid, actions, action_valid, shape)
