"""A robot's recent frames' VAE latents, so a sliding window of K frames encodes each frame once.

Keyed by a digest of the frame's pixels and by the encoder's scope (which VAE, on which device,
in which precision: everything else that decides the latent); bounded in entries and in bytes,
the least recently used entry dropped first. Thread-safe: the server hands a robot's cache from
the event loop to the model worker. How plans use it: :mod:`.frame_latents`.
"""

from __future__ import annotations

import hashlib
import itertools
import threading
import weakref
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["FrameCache", "FrameCacheConfig", "encoder_scope", "frame_digest"]


@dataclass(frozen=True)
class FrameCacheConfig:
    # Latents kept per robot: a Drive window reuses K - 1 of its K frames (K = 8 in the paper
    # and small presets), and twice that keeps a reconnect's re-sent window too.
    max_frames: int = 16
    # Bytes kept per robot: the paper's latent (4 x 28 x 28 float32) is 12.25 KiB, so 16 of them
    # fit eight times over; the bound only bites for much larger images.
    max_bytes: int = 1 << 20
    # Robots whose unary Plan/FollowPath calls keep a cache (least recently planned dropped first);
    # each Drive session has its own beside these, bounded by the stream limits.
    max_robots: int = 16

    def __post_init__(self) -> None:
        for name in ("max_frames", "max_bytes", "max_robots"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 0):
                raise ValueError(f"frame_cache.{name}={v!r} is invalid: expected an integer >= 0 (0 = no cache)")

    @property
    def enabled(self) -> bool:
        return self.max_frames > 0 and self.max_bytes > 0


def frame_digest(image: torch.Tensor) -> bytes:
    """A digest of one frame's pixels (3, S, S), its dtype and shape included. Computed in numpy,
    so it starts no torch thread team on the server's decode threads (serving.wire)."""
    a = np.ascontiguousarray(image.detach().cpu().numpy())
    h = hashlib.blake2b(f"{a.dtype.str}{a.shape}".encode(), digest_size=16)
    h.update(a.data)
    return h.digest()


_scope_lock = threading.Lock()
_vae_ids: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_next_vae_id = itertools.count()


def encoder_scope(model) -> tuple:
    """What besides the pixels decides a frame's latent: this VAE module (an id that outlives no
    module, unlike ``id()``), its parameters' in-place version (a ``load_state_dict`` into it
    moves it), their device and dtype, and the autocast state the encode runs under."""
    vae = model.vae
    with _scope_lock:
        vid = _vae_ids.setdefault(vae, next(_next_vae_id))
    params = list(vae.parameters())
    dev = params[0].device
    autocast = torch.get_autocast_dtype(dev.type) if torch.is_autocast_enabled(dev.type) else None
    return vid, sum(p._version for p in params), str(dev), str(params[0].dtype), str(autocast)


def _nbytes(t: torch.Tensor) -> int:
    return t.numel() * t.element_size()


class FrameCache:
    """Latents (C, h, w) by key, least recently used first out, within ``config``'s bounds."""

    def __init__(self, config: FrameCacheConfig | None = None):
        self.config = config if config is not None else FrameCacheConfig()
        self._entries: OrderedDict[tuple, torch.Tensor] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def nbytes(self) -> int:
        return self._bytes

    def get(self, key: tuple) -> torch.Tensor | None:
        with self._lock:
            latent = self._entries.get(key)
            if latent is not None:
                self._entries.move_to_end(key)
            return latent

    def put(self, key: tuple, latent: torch.Tensor) -> None:
        """Keep ``latent`` under ``key``, dropping the least recently used entries to stay within
        the bounds; a latent larger than ``max_bytes`` alone is not kept."""
        c = self.config
        latent = latent.detach()
        if latent.untyped_storage().nbytes() > _nbytes(latent):  # a view would pin its whole batch
            latent = latent.clone()
        size = _nbytes(latent)
        if not c.enabled or size > c.max_bytes:
            return
        with self._lock:
            old = self._entries.pop(key, None)
            if old is not None:
                self._bytes -= _nbytes(old)
            self._entries[key] = latent
            self._bytes += size
            while len(self._entries) > c.max_frames or self._bytes > c.max_bytes:
                _, dropped = self._entries.popitem(last=False)
                self._bytes -= _nbytes(dropped)

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()
            self._bytes = 0
