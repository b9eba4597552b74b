"""torch.compile for the search loop's fixed-shape pass: the intent decoder.

Every DLP iteration is one decoder pass of the same shape, which is what a compiled graph (CUDA
graphs on a GPU) can speed up. :class:`CompiledDecoder` serves compiled graphs **only for the
shapes compiled during :meth:`CompiledDecoder.warm`** at start-up, so a request with other options
runs the eager decoder instead of stalling for a compile on a robot's clock. It does not pay on a
CPU (benchmarks/results/runtime_options.md), so it is off by default (``hydra-server
--compile``); the eager decoder stays the reference (tests/test_compile.py). Modes and the output
cloning that CUDA graphs need: docs/serving.md §4.
"""

from __future__ import annotations

import contextlib
import logging
from typing import Callable

import torch

__all__ = ["CompiledDecoder", "compile_decoder"]

log = logging.getLogger(__name__)


def _key(x: torch.Tensor, kv) -> tuple:
    """What a compiled graph is specialised on: shapes, dtypes, device, autocast and grad mode."""
    autocast = (torch.is_autocast_enabled(x.device.type), torch.get_autocast_dtype(x.device.type)
                if torch.is_autocast_enabled(x.device.type) else None)
    return (tuple(x.shape), x.dtype, str(x.device), autocast, torch.is_grad_enabled(), torch.is_inference_mode_enabled(),
            tuple((tuple(k.shape), k.dtype) for k, _ in kv))


class CompiledDecoder:
    """Installs a compiled forward on ``decoder`` (in place: parameters, state dict and
    ``memory_kv`` are untouched) that runs compiled for warmed shapes and eager for the rest."""

    def __init__(self, decoder: torch.nn.Module, mode: str | None = None):
        self.decoder = decoder
        self._eager = decoder.forward  # the bound method of the module's class
        device = next(decoder.parameters()).device
        self.mode = mode or ("reduce-overhead" if device.type == "cuda" else "default")
        self._clone = self.mode == "reduce-overhead"
        self._compiled = torch.compile(self._eager, dynamic=False, mode=self.mode)
        self._warm: set[tuple] = set()
        self._warming = False
        self.failed: str | None = None  # why compiling failed, when it did (then eager only)
        decoder.forward = self._forward

    @property
    def graphs(self) -> int:
        """Shapes with a compiled graph (served compiled)."""
        return len(self._warm)

    def _forward(self, queries: torch.Tensor, memory_kv) -> torch.Tensor:
        if self.failed is None:
            key = _key(queries, memory_kv)
            if key in self._warm or self._warming:
                try:
                    out = self._compiled(queries, memory_kv)
                except Exception as e:  # noqa: BLE001 -- no compiler, unsupported op: stay eager
                    self.failed = f"{type(e).__name__}: {e}"
                    log.warning("torch.compile of the intent decoder failed; serving eager (%s)", self.failed)
                    return self._eager(queries, memory_kv)
                self._warm.add(key)
                return out.clone() if self._clone else out
        return self._eager(queries, memory_kv)

    @contextlib.contextmanager
    def warming(self):
        """Inside, every decoder shape reached is compiled and from then on served compiled.
        Run the plans to serve compiled twice in it: CUDA graphs record on a second run."""
        self._warming = True
        try:
            yield self
        finally:
            self._warming = False

    def warm(self, fn: Callable[[], object], repeats: int = 2):
        """``fn()`` ``repeats`` times inside :meth:`warming`; returns its last value."""
        with self.warming():
            out = None
            for _ in range(repeats):
                out = fn()
            return out

    def remove(self) -> None:
        """Back to the plain eager decoder."""
        if self.decoder.__dict__.get("forward") == self._forward:
            del self.decoder.forward


def compile_decoder(model, mode: str | None = None) -> CompiledDecoder:
    """Compile ``model.decoder`` (see :class:`CompiledDecoder`); warm it before serving."""
    return CompiledDecoder(model.decoder, mode)
