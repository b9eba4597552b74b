"""Per-dimension standardisation of the kinodynamic targets (pose deltas, actions).

Why: a per-step pose delta at 4 Hz is ~0.15 m forward, ~0.01 m sideways and ~0.05 rad of yaw,
while the flow heads start from N(0, I) noise and the anchoring MSE is weighted 0.1. In raw units
the turning signal is buried under the noise, no gradient asks the pose/action tokens to encode
it, and the pose and action codebooks collapse onto "straight ahead" (measured: 64 pose codes
decoding to a yaw spread of 0.006 rad/step). The heads therefore predict standardised values
z = (x - mean) / std and the model de-standardises them; the statistics are fit on the training
data (``hydra-train`` sets them before the first step) and saved with the checkpoint as buffers.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["TargetNormalizer"]


class TargetNormalizer(nn.Module):
    """z = (x - mean) / std per last dimension; identity until :meth:`fit` or :meth:`set`."""

    def __init__(self, dim: int, min_std: float = 1e-3):
        super().__init__()
        self.min_std = min_std
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def denormalize(self, z: torch.Tensor) -> torch.Tensor:
        return z * self.std + self.mean

    @torch.no_grad()
    def set(self, mean, std) -> None:
        mean = torch.as_tensor(mean, dtype=self.mean.dtype).reshape(self.mean.shape)
        std = torch.as_tensor(std, dtype=self.std.dtype).reshape(self.std.shape)
        if not (torch.isfinite(mean).all() and torch.isfinite(std).all() and (std > 0).all()):
            raise ValueError(f"target statistics: expected finite mean and std > 0, got mean {mean.tolist()}, "
                             f"std {std.tolist()}")
        self.mean.copy_(mean)
        self.std.copy_(std)

    @torch.no_grad()
    def fit(self, samples: torch.Tensor) -> None:
        """Fit on samples (N, dim); a near-constant dimension keeps std >= ``min_std``."""
        flat = samples.reshape(-1, self.mean.shape[0]).double()
        if flat.shape[0] < 2:
            raise ValueError(f"target statistics: need at least 2 samples, got {flat.shape[0]}")
        self.set(flat.mean(0), flat.std(0).clamp_min(self.min_std))

    def extra_repr(self) -> str:
        return f"mean={self.mean.tolist()}, std={self.std.tolist()}"
