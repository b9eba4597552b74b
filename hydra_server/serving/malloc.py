"""glibc malloc kept from handing a plan's activations back to the kernel between plans.

Every plan allocates the same large CPU tensors (a small-preset decoder pass: 18 candidates x 192
tokens x 512 = 7 MB per activation) and frees them again. glibc's defaults serve blocks over its
(dynamic) mmap threshold with fresh mappings and trim freed memory at the top of a heap, so the
next plan touches brand-new pages: tens of thousands of minor page faults per plan, each paid
inside the op that first writes the page (the bias copy of a linear layer, a GELU's output).
Raising the mmap threshold to its maximum and not trimming keeps those pages mapped and reused
(``hydra-bench --no-tune-malloc`` measures the difference; benchmarks/results/runtime_options.md).

The cost is that the process keeps its high-water mark of freed memory (bounded by one plan's
peak working set, which the server repeats anyway). CUDA tensors are unaffected: they come from
torch's own caching allocator. Only glibc is tuned; elsewhere :func:`tune_malloc` does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import platform
from dataclasses import dataclass

__all__ = ["MallocTuning", "tune_malloc"]

log = logging.getLogger(__name__)

# mallopt(3) parameter numbers (malloc.h).
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
_MMAP_THRESHOLD_MAX = 32 << 20  # glibc refuses more on 64-bit (HEAP_MAX_SIZE / 2)


@dataclass(frozen=True)
class MallocTuning:
    # Blocks up to this size come from the heap, not fresh mmaps: glibc's maximum, above the
    # small preset's largest activation (the paper preset's larger ones stay mmapped on CPU).
    mmap_threshold: int = _MMAP_THRESHOLD_MAX
    # Free memory at a heap's top kept instead of trimmed, up to well above one plan's working set.
    trim_threshold: int = 1 << 30
    # Extra grown per heap extension, so a plan's allocations do not grow the heap piecemeal.
    top_pad: int = 64 << 20

    def __post_init__(self) -> None:
        if not 0 < self.mmap_threshold <= _MMAP_THRESHOLD_MAX:
            raise ValueError(f"mmap_threshold={self.mmap_threshold!r} is invalid: expected 1..{_MMAP_THRESHOLD_MAX}")
        for name in ("trim_threshold", "top_pad"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 0 <= v < 1 << 62):
                raise ValueError(f"{name}={v!r} is invalid: expected a byte count >= 0")


def tune_malloc(tuning: MallocTuning | None = None) -> dict[str, int] | None:
    """Apply ``tuning`` to this process's glibc malloc; returns what was set, or None where the C
    library is not glibc (nothing changed). Call it before the model loads."""
    tuning = tuning or MallocTuning()
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return None
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    applied = {}
    for param, name in ((_M_MMAP_THRESHOLD, "mmap_threshold"), (_M_TRIM_THRESHOLD, "trim_threshold"),
                        (_M_TOP_PAD, "top_pad")):
        value = min(getattr(tuning, name), 2**31 - 1)  # mallopt takes an int
        if mallopt(param, value) == 1:
            applied[name] = value
        else:
            log.warning("mallopt refused %s=%d", name, value)
    log.debug("malloc tuned: %s", applied)
    return applied
