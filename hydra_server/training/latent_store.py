"""Latents on disk: each trajectory's VAE latents encoded once, reused by every later run.

Encoding the frames is the slowest part of starting a CPU run (the 38.6k frames of the demo's data
take longer than many training minutes), and it gives the same answer every time for the same VAE
and frames. So a store directory keeps one safetensors file per (VAE, trajectory):

    STORE/<vae digest>/<trajectory key, hashed>.safetensors     {"latents": (N, C, h, w)}

The VAE digest hashes the VAE's weights, image size and scaling factor; a trajectory's key is its
content digest (so the data may move or be reached through another path), or its folder path for
files written before, and the file's metadata records the frames' names, sizes and modification
times, so an edited frame is re-encoded rather than served stale. Files are safetensors (no
pickle); a file that does not parse, or whose shape or frames do not match, is encoded again.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Sequence

import torch
from safetensors import SafetensorError, safe_open

from ..model.checkpoint import atomic_save_safetensors

__all__ = ["vae_digest", "frames_signature", "store_key", "LatentStore"]


def vae_digest(vae) -> str:
    """A hex digest of what decides a frame's latent: the VAE's weights, image size, scale."""
    h = hashlib.sha256()
    h.update(f"{vae.image_size}:{float(vae.scaling_factor)!r}".encode())
    for name, t in sorted(vae.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    return h.hexdigest()[:24]


def frames_signature(paths: Sequence[Path]) -> str:
    """The frames' names, sizes and modification times, hashed: changes when any frame does."""
    h = hashlib.sha256()
    for p in paths:
        st = os.stat(p)
        h.update(f"{Path(p).name}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()


def store_key(trajectory) -> str:
    """A trajectory's key in a store: its content digest (gnm.Trajectory.digest), else its folder."""
    return f"sha256:{trajectory.digest}" if trajectory.digest else trajectory.key


class LatentStore:
    """One VAE's latents of many trajectories under ``root`` (see the module docstring)."""

    def __init__(self, root: str | os.PathLike[str], vae) -> None:
        self.root = Path(root) / vae_digest(vae)
        self.latent_shape = tuple(vae.latent_shape)

    def _file(self, key: str) -> Path:
        return self.root / f"{hashlib.sha256(key.encode()).hexdigest()[:32]}.safetensors"

    def get(self, key: str, paths: Sequence[Path]) -> torch.Tensor | None:
        """The stored latents (N, C, h, w) of the trajectory ``key`` with frames ``paths``, or None."""
        f = self._file(key)
        if not f.is_file():
            return None
        try:
            with safe_open(str(f), framework="pt") as handle:
                meta = handle.metadata() or {}
                if meta.get("key") != key or meta.get("frames") != frames_signature(paths):
                    return None
                lat = handle.get_tensor("latents")
        except (SafetensorError, OSError, KeyError, ValueError):
            return None
        if tuple(lat.shape) != (len(paths), *self.latent_shape):
            return None
        return lat

    def get_for(self, trajectory) -> torch.Tensor | None:
        """:meth:`get` by :func:`store_key`, falling back to a file stored under the folder's path."""
        got = self.get(store_key(trajectory), trajectory.images)
        if got is None and trajectory.digest:
            got = self.get(trajectory.key, trajectory.images)
        return got

    def put_for(self, trajectory, latents: torch.Tensor) -> None:
        """:meth:`put` by :func:`store_key`."""
        self.put(store_key(trajectory), trajectory.images, latents)

    def put(self, key: str, paths: Sequence[Path], latents: torch.Tensor) -> None:
        """Store a trajectory's latents (atomically: a reader sees the old file or the new one)."""
        self.root.mkdir(parents=True, exist_ok=True)
        atomic_save_safetensors({"latents": latents.detach().to("cpu").contiguous()}, self._file(key),
                                metadata={"key": key, "frames": frames_signature(paths),
                                          "shape": json.dumps(list(latents.shape))})
