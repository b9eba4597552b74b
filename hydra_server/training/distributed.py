"""The processes of a data-parallel run under torchrun: who this process is, and what they share.

torchrun sets WORLD_SIZE, RANK, LOCAL_RANK and MASTER_ADDR/MASTER_PORT; :func:`init` joins the
process group from them (NCCL on CUDA, one GPU per process at cuda:LOCAL_RANK; gloo on a CPU).
Without them, or with WORLD_SIZE=1, nothing is initialised and every helper here is the
one-process identity. What is shared and who writes what: docs/training.md, "Several processes".
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch.distributed.constants import default_pg_timeout

__all__ = ["World", "all_sum", "any_rank", "barrier", "broadcast", "broadcast_object", "from_env", "init",
           "request_stop", "stop_requested", "teardown", "world"]

# The variables torchrun sets for every process (the elastic agent's restart count with them).
_ENV_INTS = ("WORLD_SIZE", "RANK", "LOCAL_RANK", "TORCHELASTIC_RESTART_COUNT")


@dataclass(frozen=True)
class World:
    """This process's place among the run's processes."""
    rank: int = 0
    size: int = 1
    local_rank: int = 0  # its GPU on this node
    restart: int = 0  # how often torchrun's elastic agent has restarted the processes

    def __post_init__(self):
        for name in ("rank", "local_rank", "restart"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                raise ValueError(f"{name}={v!r} is invalid: expected an integer >= 0")
        if not isinstance(self.size, int) or self.size < 1:
            raise ValueError(f"size={self.size!r} is invalid: expected an integer >= 1")
        if self.rank >= self.size:
            raise ValueError(f"rank={self.rank!r} is invalid: expected 0..{self.size - 1} (world size {self.size})")

    @property
    def is_main(self) -> bool:
        """Rank 0: the process that writes checkpoints, logs and the latent store."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.size > 1


def from_env(environ: Mapping[str, str] | None = None) -> World:
    """The World torchrun's variables describe (none set: one process)."""
    env = os.environ if environ is None else environ
    values: dict[str, int] = {}
    for name in _ENV_INTS:
        text = env.get(name, "")
        try:
            values[name] = int(text) if text.strip() else (1 if name == "WORLD_SIZE" else 0)
        except ValueError:
            raise ValueError(f"environment variable {name}={text!r} is invalid: expected an integer") from None
    return World(rank=values["RANK"], size=values["WORLD_SIZE"], local_rank=values["LOCAL_RANK"],
                 restart=values["TORCHELASTIC_RESTART_COUNT"])


def init(device: torch.device) -> tuple[World, torch.device, bool]:
    """Join the process group torchrun describes: (world, this process's device, whether this call
    initialised the group, so the caller tears it down). A group the caller initialised is used
    as it is."""
    w = from_env()
    if dist.is_available() and dist.is_initialized():
        w = World(rank=dist.get_rank(), size=dist.get_world_size(), local_rank=w.local_rank, restart=w.restart)
        owned = False
    elif not w.distributed:
        return w, device, False
    else:
        for name in ("MASTER_ADDR", "MASTER_PORT"):
            if not os.environ.get(name):
                raise ValueError(f"WORLD_SIZE={w.size} but {name} is not set: start the processes with torchrun")
        owned = True
    if device.type == "cuda":
        device = torch.device("cuda", w.local_rank)
        torch.cuda.set_device(device)
    if owned:
        store, _, _ = next(dist.rendezvous("env://", rank=w.rank, world_size=w.size, timeout=default_pg_timeout))
        store.set_timeout(default_pg_timeout)
        # Keys of their own for each attempt of an elastic run: torchrun's store outlives the
        # processes, and a restarted one could read a dead peer's address from the last attempt.
        store = dist.PrefixStore(f"hydra-train/attempt-{w.restart}", store)
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo", store=store, rank=w.rank,
                                world_size=w.size)
    return w, device, owned


def world() -> World:
    """The World of the initialised process group (one process when there is none)."""
    if not (dist.is_available() and dist.is_initialized()):
        return World()
    env = from_env()
    return World(rank=dist.get_rank(), size=dist.get_world_size(), local_rank=env.local_rank, restart=env.restart)


def _active() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def _comm_device() -> torch.device:
    """Where a collective's tensors live: this process's GPU for NCCL, else the CPU."""
    if dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def barrier() -> None:
    if _active():
        dist.barrier()


def broadcast(tensor: torch.Tensor, src: int = 0) -> torch.Tensor:
    """``src``'s tensor on every process (the same shape and dtype everywhere), on ``tensor``'s device."""
    if not _active():
        return tensor
    t = tensor.detach().to(_comm_device()).contiguous()
    dist.broadcast(t, src)
    return t.to(tensor.device)


def broadcast_object(obj: Any, src: int = 0) -> Any:
    """``src``'s picklable object on every process (small things: decisions, lists of names)."""
    if not _active():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src, device=_comm_device() if dist.get_backend() == "nccl" else None)
    return box[0]


def all_sum(values: Sequence[float]) -> list[float]:
    """Each value summed over the processes (float64)."""
    if not _active():
        return [float(v) for v in values]
    t = torch.tensor([float(v) for v in values], dtype=torch.float64, device=_comm_device())
    dist.all_reduce(t)
    return t.cpu().tolist()


def any_rank(*flags: bool) -> tuple[bool, ...]:
    """Each flag, true when it is true on any process: a decision every process takes together."""
    return tuple(v > 0 for v in all_sum([float(bool(f)) for f in flags]))


def teardown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


# A stop asked for by a signal. Under several processes the signal handler only sets this (raising
# inside a collective would leave the others waiting in it); the training loop then stops every
# process at the same step, and rank 0 saves.
_stop = {"requested": False}


def request_stop() -> None:
    _stop["requested"] = True


def stop_requested() -> bool:
    return _stop["requested"]
