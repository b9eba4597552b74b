"""The random draws of one training micro-batch, by sample rather than by process.

Each sample's rows come from its own generator, seeded by (run seed, the sample's position in the
data order); the batch-level draw (the target horizon) from one seeded by (run seed, optimizer
step, micro-batch). So a micro-batch split over W processes draws what one process drawing all of
it draws, and a resumed run needs no generator state (docs/training.md, "The noise contract").
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import torch

__all__ = ["SampleNoise", "seed_of"]

# Kept apart so a sample's generator and a batch's never share a seed.
_SAMPLE, _BATCH = 1, 2


def seed_of(*parts: int) -> int:
    """A 63-bit generator seed that is a hash of ``parts`` (neighbouring parts give unrelated seeds)."""
    h = hashlib.blake2b(digest_size=8)
    for p in parts:
        h.update(int(p).to_bytes(16, "little", signed=True))
    return int.from_bytes(h.digest(), "little") >> 1


def _non_negative(name: str, value) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise ValueError(f"{name}={value!r} is invalid: expected an integer >= 0")
    return value


class SampleNoise:
    """The noise of ``count`` consecutive samples starting at data-order position ``first``.

    A draw of shape (count * k, ...) gives each sample k rows of its own stream, sample-major (rows
    [i*k, (i+1)*k) are sample i's), the layout one batched draw over the micro-batch has."""

    def __init__(self, seed: int, first: int, count: int, step: int, micro: int) -> None:
        for name, value in (("seed", seed), ("first", first), ("step", step), ("micro", micro)):
            _non_negative(name, value)
        if _non_negative("count", count) == 0:
            raise ValueError("count=0 is invalid: expected at least one sample")
        self.seed, self.first, self.count = seed, first, count
        self._samples = [torch.Generator().manual_seed(seed_of(_SAMPLE, seed, first + i)) for i in range(count)]
        self._batch = torch.Generator().manual_seed(seed_of(_BATCH, seed, step, micro))

    def __len__(self) -> int:
        return self.count

    def _per_sample(self, shape: Sequence[int]) -> tuple[int, ...]:
        shape = tuple(shape)
        if not shape or shape[0] % self.count:
            raise ValueError(f"shape={shape!r} is invalid: expected a leading dimension that is a multiple of "
                             f"the {self.count} samples")
        return (shape[0] // self.count, *shape[1:])

    def rand(self, shape: Sequence[int]) -> torch.Tensor:
        """U[0, 1) of ``shape``, each sample's rows from its own generator (on the CPU)."""
        each = self._per_sample(shape)
        return torch.cat([torch.rand(each, generator=g) for g in self._samples])

    def randn(self, shape: Sequence[int]) -> torch.Tensor:
        """N(0, 1) of ``shape``, as :meth:`rand`."""
        each = self._per_sample(shape)
        return torch.cat([torch.randn(each, generator=g) for g in self._samples])

    def multinomial(self, probs: torch.Tensor, count: int) -> torch.Tensor:
        """One category per sample (``count`` must be the number of samples): (count,) long."""
        if count != self.count:
            raise ValueError(f"count={count!r} is invalid: expected one draw per sample ({self.count})")
        return torch.cat([torch.multinomial(probs, 1, replacement=True, generator=g) for g in self._samples])

    def randint(self, low: int, high: int) -> int:
        """One integer in [low, high) for the whole micro-batch (the same on every process)."""
        return int(torch.randint(low, high, (1,), generator=self._batch))
