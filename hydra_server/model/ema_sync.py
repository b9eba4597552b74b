"""The model's EMA statistics over every process of a data-parallel run.

Under DistributedDataParallel each process sees its own share of the micro-batch. The VQ
codebooks' counts, sums and centring mean, and the ground-truth embedding's patch mean, are taken
over all processes before the update, and dead codes restart on rows that every process picks
alike, so each process's buffers move as one process's would over the whole micro-batch and never
diverge (no buffer broadcasts needed). With one process (torch.distributed not initialised) every
function here is the local operation.
"""

from __future__ import annotations

import torch
import torch.distributed as dist

__all__ = ["active", "batch_mean", "pick_rows", "sum_over_ranks", "update_mean"]


def active() -> bool:
    """Whether the statistics are shared: a process group of more than one process."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def sum_over_ranks(*tensors: torch.Tensor) -> None:
    """Sum each tensor over the processes, in place (one all-reduce for all of them)."""
    flat = torch.cat([t.reshape(-1).to(torch.float64) for t in tensors])
    dist.all_reduce(flat)
    start = 0
    for t in tensors:
        n = t.numel()
        t.copy_(flat[start:start + n].reshape(t.shape).to(t.dtype))
        start += n


def batch_mean(flat: torch.Tensor) -> torch.Tensor | None:
    """The float32 mean of the rows of every process's ``flat`` (N_r, D) taken together (one
    process: ``flat.float().mean(0)``); None when there are no rows at all."""
    if not active():
        return flat.float().mean(0) if flat.shape[0] else None
    total = flat.float().sum(0)
    count = torch.tensor([float(flat.shape[0])], device=flat.device)
    sum_over_ranks(total, count)
    return total / count if float(count) > 0 else None


@torch.no_grad()
def update_mean(mean: torch.Tensor, ready: torch.Tensor, flat: torch.Tensor, decay: float) -> None:
    """An EMA of the rows' mean (:func:`batch_mean`), in place; the first batch (``ready`` 0) sets
    it outright rather than averaging it in from zero, and sets ``ready`` to 1."""
    batch = batch_mean(flat)
    if batch is None:
        return
    if float(ready) == 0.0:
        mean.copy_(batch)
        ready.fill_(1.0)
    else:
        mean.mul_(decay).add_(batch, alpha=1 - decay)


def pick_rows(flat: torch.Tensor, n: int) -> torch.Tensor | None:
    """``n`` rows drawn uniformly, with replacement, from every process's ``flat`` (N_r, D) taken
    together in rank order, from torch's global generator (rank 0's, with several processes): with
    one process ``flat[torch.randint(0, N, (n,))]``, and the same rows when the micro-batch is
    split over processes. None when there are no rows at all."""
    if not active():
        if flat.shape[0] == 0:
            return None
        return flat[torch.randint(0, flat.shape[0], (n,), device=flat.device)]
    sizes = [torch.zeros(1, dtype=torch.long, device=flat.device) for _ in range(dist.get_world_size())]
    dist.all_gather(sizes, torch.tensor([flat.shape[0]], dtype=torch.long, device=flat.device))
    sizes = [int(s) for s in sizes]
    total, rank = sum(sizes), dist.get_rank()
    if total == 0:
        return None
    pick = (torch.randint(0, total, (n,), device=flat.device) if rank == 0
            else torch.zeros(n, dtype=torch.long, device=flat.device))
    dist.broadcast(pick, 0)
    # Each process fills the rows it holds; the others are zeros, so the sum is exact.
    offset = sum(sizes[:rank])
    mine = (pick >= offset) & (pick < offset + flat.shape[0])
    rows = torch.zeros(n, flat.shape[1], dtype=flat.dtype, device=flat.device)
    rows[mine] = flat[pick[mine] - offset]
    dist.all_reduce(rows)
    return rows
