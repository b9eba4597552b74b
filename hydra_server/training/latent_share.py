"""The latent cache's encoding shared out over the processes of a data-parallel run.

Rank 0 reads the latent store (the one file system it writes); the trajectories it lacks are
dealt out, trajectory j to rank j mod W; then each rank broadcasts what it holds, so every process
ends with every latent, and rank 0 adds the encoded ones to the store.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch

from . import distributed

__all__ = ["share_latents"]

# encode(trajectories, sink): sink(first, z) for the latents z of their frames [first, first + n)
Encode = Callable[[Sequence[Any], Callable[[int, torch.Tensor], None]], None]


def share_latents(trajectories: Sequence[Any], latents: torch.Tensor, offsets: dict[str, int], store: Any,
                  encode: Encode) -> None:
    """Fill ``latents`` (F, C, h, w), trajectory t at rows offsets[t.key]:+len(t), on every process.
    ``store``: a LatentStore or None; ``encode`` as above. Every process calls it alike."""
    w = distributed.world()
    stored: dict[str, torch.Tensor] = {}
    if w.is_main and store is not None:
        for t in trajectories:
            got = store.get_for(t)
            if got is not None:
                stored[t.key] = got
    have = set(distributed.broadcast_object(sorted(stored)))
    missing = [t for t in trajectories if t.key not in have]
    for owner in range(w.size):
        mine = ([t for t in trajectories if t.key in have] if owner == 0 else []) + missing[owner::w.size]
        frames = sum(len(t) for t in mine)
        if frames == 0:
            continue
        buf = torch.empty((frames, *latents.shape[1:]), dtype=torch.float32)
        if owner == w.rank:
            _fill(buf, mine, stored, encode)
        buf = distributed.broadcast(buf, owner)
        start = 0
        for t in mine:
            part = buf[start:start + len(t)]
            latents[offsets[t.key]:offsets[t.key] + len(t)] = part.to(device=latents.device, dtype=latents.dtype)
            if w.is_main and store is not None and t.key not in have:
                store.put_for(t, part)
            start += len(t)


def _fill(buf: torch.Tensor, mine: Sequence[Any], stored: dict[str, torch.Tensor], encode: Encode) -> None:
    """This process's trajectories' latents into buf (fp32, in the order of ``mine``, which lists
    the stored ones first)."""
    start = 0
    for t in mine:
        if t.key in stored:
            buf[start:start + len(t)] = stored[t.key].float()
            start += len(t)
    todo = [t for t in mine if t.key not in stored]

    def sink(first: int, z: torch.Tensor) -> None:
        buf[start + first:start + first + len(z)] = z.float().cpu()

    if todo:
        encode(todo, sink)
