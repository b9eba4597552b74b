"""One optimizer step of a run, in one process or in each of W under DistributedDataParallel.

Step s covers the data order's samples [base, base + G), G = B per rank x W ranks x A micro-batches;
micro-batch i on rank r takes the B samples from base + i*B*W + r*B: disjoint shares whose union is
what one process at batch B*W draws, with the same noise (:class:`~.noise.SampleNoise`), so the
two runs take the same step up to the order of float sums.
"""

from __future__ import annotations

import contextlib
import inspect
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from . import distributed
from .distributed import World
from .noise import SampleNoise
from .objective import compute_losses

__all__ = ["LossModule", "Share", "Stepper", "wrap"]


class LossModule(nn.Module):
    """compute_losses as a module's forward: it calls the model's parts, not model.forward, and
    DistributedDataParallel synchronises the gradients of what its wrapped forward runs."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: dict[str, torch.Tensor], epoch: float, noise: SampleNoise) -> dict[str, torch.Tensor]:
        return compute_losses(self.model, batch, epoch=epoch, generator=noise)


def wrap(model: nn.Module, world: World, device: torch.device) -> nn.Module:
    """The module the loop calls: LossModule, inside DistributedDataParallel with several processes.

    No buffer broadcast before each forward: the buffers that change in training are EMA
    statistics (the VQ codebooks', the ground-truth embedding's mean), which model.ema_sync keeps
    equal everywhere. find_unused_parameters=False: every trainable parameter of the tiny and small
    presets reaches the loss in every draw of the mask states (tests/test_distributed_training.py
    checks it), and the search would cost a walk of the autograd graph every step."""
    module = LossModule(model)
    if not world.distributed:
        return module
    # (newer torch calls it forward_sync_buffers; either way rank 0's buffers are copied at the start)
    no_sync = ({"forward_sync_buffers": False} if "forward_sync_buffers" in _ddp_parameters()
               else {"broadcast_buffers": False})
    return DistributedDataParallel(module, device_ids=[device.index] if device.type == "cuda" else None,
                                   find_unused_parameters=False, **no_sync)


def _ddp_parameters() -> set[str]:
    return set(inspect.signature(DistributedDataParallel.__init__).parameters)


@dataclass(frozen=True)
class Share:
    """This process's share of every optimizer step's samples (module docstring)."""
    batch_size: int  # B, per process and micro-batch
    world: World
    accum: int  # A, micro-batches per optimizer step

    def __post_init__(self):
        for name in ("batch_size", "accum"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}={v!r} is invalid: expected an integer >= 1")

    @property
    def micro_batch(self) -> int:
        """Samples of one micro-batch over all processes (B x W)."""
        return self.batch_size * self.world.size

    @property
    def global_batch(self) -> int:
        """Samples of one optimizer step over all processes (B x W x A)."""
        return self.micro_batch * self.accum

    def first(self, base: int, micro: int) -> int:
        """Data-order position of this process's first sample in micro-batch ``micro`` of the step at ``base``."""
        return base + micro * self.micro_batch + self.world.rank * self.batch_size


@dataclass
class Stepper:
    """What a step needs besides its position: the module (wrapped or not), the model, its optimizer
    and the data."""
    module: nn.Module
    model: Any  # the HydraModel inside module
    optimizer: torch.optim.Optimizer
    dataset: Any  # GNMDataset: .batch(indices, device=)
    order: Callable[[int, int], torch.Tensor]  # (first, count) -> window indices in the data order
    share: Share
    seed: int
    device: torch.device
    autocast: Any = contextlib.nullcontext

    def step(self, step: int, base: int, epoch: float) -> dict[str, float]:
        """Optimizer step ``step`` over the samples from ``base``: the mean of the micro-batches'
        gradients, clipped, then AdamW. Returns the losses averaged over micro-batches and processes."""
        B, A = self.share.batch_size, self.share.accum
        self.model.train()
        self.optimizer.zero_grad(set_to_none=True)
        sums: dict[str, float] = {}
        for i in range(A):
            first = self.share.first(base, i)
            batch = self.dataset.batch(self.order(first, B), device=self.device)
            noise = SampleNoise(self.seed, first, B, step, i)
            # Gradients are all-reduced once, on the last micro-batch.
            sync = (self.module.no_sync() if isinstance(self.module, DistributedDataParallel) and i < A - 1
                    else contextlib.nullcontext())
            with sync:
                with self.autocast():
                    losses = self.module(batch, epoch, noise)
                (losses["loss"] / A).backward()
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach()) / A
        torch.nn.utils.clip_grad_norm_([p for p in self.model.parameters() if p.requires_grad],
                                       self.model.config.grad_clip)
        self.optimizer.step()
        if self.share.world.distributed:
            keys = list(sums)
            W = self.share.world.size
            sums = dict(zip(keys, (v / W for v in distributed.all_sum([sums[k] for k in keys]))))
        return sums
