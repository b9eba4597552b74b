"""Reduced precision for every model call (serving, training, benchmarks): bf16 autocast where
the hardware runs it fast.

``--precision`` ``fp32`` (the reference), ``bf16`` (autocast to bfloat16: matmuls and attention in
bf16, reductions and the VQ/cost arithmetic that autocast keeps in fp32 stay fp32, and the
winner's flow decode into executed commands runs fp32 regardless), or ``auto``
(default): bf16 on CUDA devices with bf16 support and on CPUs with AMX or AVX512-BF16, else fp32.

Speed-ups are measured by benchmarks/bench_precision.py (benchmarks/results/runtime_options.md).
Tolerance against fp32 (tests/test_precision.py):
context tokens, pose logits and decoded poses/actions agree within 5 % of their scale. A code
choice can still flip where two candidates' costs lie within bf16 rounding of each other.
"""

from __future__ import annotations

import contextlib

import torch

__all__ = ["PRECISIONS", "autocast_context", "fast_bf16", "resolve_precision"]

PRECISIONS = ("auto", "fp32", "bf16")


def fast_bf16(device: str | torch.device) -> bool:
    """Whether ``device`` runs bf16 matmuls natively (not emulated: then bf16 would be slower)."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if dev.type == "cpu":
        cpu = torch.cpu
        return bool(getattr(cpu, "_is_amx_tile_supported", lambda: False)()
                    or getattr(cpu, "_is_avx512_bf16_supported", lambda: False)())
    return False


def resolve_precision(precision: str, device: str | torch.device) -> str:
    """``auto`` -> ``bf16`` or ``fp32`` for ``device``; ``bf16`` on a device without it is an error."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision={precision!r} is invalid: expected one of {', '.join(PRECISIONS)}")
    if precision == "auto":
        return "bf16" if fast_bf16(device) else "fp32"
    if precision == "bf16" and torch.device(device).type == "cuda" and not fast_bf16(device):
        raise ValueError(f"precision=bf16: the CUDA device {device} has no bf16 support")
    return precision


def autocast_context(precision: str, device: str | torch.device):
    """A context manager factory for model calls at ``precision`` (resolved: fp32 or bf16)."""
    dev_type = torch.device(device).type
    if precision == "bf16":
        return lambda: torch.autocast(dev_type, dtype=torch.bfloat16)
    return contextlib.nullcontext
