"""Timing helpers every measurement shares (hydra-bench, benchmarks/, hydra-replay's plan time): a
device barrier and a percentile.

CUDA runs asynchronously, so a wall-clock interval means something only between two barriers;
on CPU the barrier is free. Outside the layers and importing none of them, so any layer may use it.
"""

from __future__ import annotations

import numpy as np

__all__ = ["sync", "percentile"]


def sync(device) -> None:
    """Wait for the work queued on ``device`` (a ``torch.device``); nothing to wait for on CPU."""
    if device.type == "cuda":
        import torch

        torch.cuda.synchronize(device)


def percentile(xs, q: float) -> float:
    """The ``q``-th percentile of ``xs`` as a float; NaN for no samples (a section that ran none)."""
    return float(np.percentile(np.asarray(xs, dtype=float), q)) if len(xs) else float("nan")
