"""The embedding of the ground-truth visual future that the image intents are anchored to.

App. "Learning Perspective": an MSE commitment "aligns the transformer output and the embedding
of the ground truth modality", mimicking REPA (Yu et al. 2024), where a frozen encoder embeds the
target and the model's hidden states are projected onto it. Here the frozen encoder is the
simplest one that keeps the latent's geometry: centre the ground-truth latent patch (an EMA of
its mean, so cosine sees the spread, not the offset; see :mod:`.vq` on centring) and map it into
the code space with a fixed matrix of orthonormal columns, so that cosine similarities between
embeddings equal those between centred patches (Eq. anchor: y = W (x - mu), W^T W = I).

The image codebook fitted on these embeddings (``VectorQuantizer(fit_on="targets")``) is then a
spherical k-means of the futures the data contains, and the anchor loss pulls each image intent
toward the embedding of the future that happened.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from . import ema_sync

__all__ = ["GroundTruthEmbedding", "anchor_loss"]


def anchor_loss(z_unit: torch.Tensor, target_unit: torch.Tensor) -> torch.Tensor:
    """Eq. repa: L_anchor = 1 - cos(z, y), per intent: unit intents and unit targets (..., D) -> (...)."""
    return 1.0 - (z_unit * target_unit).sum(-1)


class GroundTruthEmbedding(nn.Module):
    """Ground-truth latent patches (..., patch_dim) -> unit embeddings (..., D). Nothing in it is
    trained by the optimiser: W is fixed at construction (seeded), mu is an EMA buffer."""

    def __init__(self, patch_dim: int, dim: int, *, decay: float, seed: int = 0):
        super().__init__()
        if dim < patch_dim:
            raise ValueError(f"code_dim={dim} is invalid for the ground-truth embedding: expected at least the "
                             f"latent patch's {patch_dim} values (an orthonormal map needs D >= patch_dim)")
        self.decay = decay
        gen = torch.Generator().manual_seed(seed)
        q, _ = torch.linalg.qr(torch.randn(dim, patch_dim, generator=gen))  # (D, patch_dim), orthonormal columns
        self.register_buffer("projection", q)
        self.register_buffer("patch_mean", torch.zeros(patch_dim))
        self.register_buffer("mean_ready", torch.zeros(()))

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        """(..., patch_dim) -> (..., D) unit vectors; in training, the mean is updated first."""
        flat = patches.detach().float().reshape(-1, patches.shape[-1])  # (N, patch_dim)
        if self.training:
            ema_sync.update_mean(self.patch_mean, self.mean_ready, flat, self.decay)
        y = (flat - self.patch_mean) @ self.projection.t()  # (N, D)
        return F.normalize(y, dim=-1).reshape(*patches.shape[:-1], -1)
