"""A history's VAE latents, each frame encoded once: what the robot's :class:`~.frame_cache.FrameCache`
holds is looked up, every other valid frame is encoded and kept there.

Always one frame per VAE call, cache or none. The VAE's bits depend on the batch it runs in
(oneDNN picks another convolution kernel for a batch of one than for K, and the latents then
differ in the last bits), so a latent encoded in one plan's batch of K and reused beside a frame
encoded alone would make a cached plan differ from an uncached one. Encoded alone, a frame's
latent is the same whatever arrives with it, so cached plans are bit-identical to uncached ones.
A frame marked missing (``image_valid`` False) is not encoded at all: the tokenizer replaces its
tokens with the mask embedding, and each token's patch embedding reads its own latent only.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .frame_cache import FrameCache, encoder_scope, frame_digest
from .types import pixels

__all__ = ["FrameCounts", "frame_latent", "history_latents"]


@dataclass
class FrameCounts:
    """Where one plan's frame latents came from."""

    encoded: int = 0  # VAE-encoded for this plan (cache misses, or no cache)
    cached: int = 0  # found in the robot's cache


def frame_latent(model, image: torch.Tensor, device, cache: FrameCache | None = None,
                 digest: bytes | None = None, scope: tuple | None = None) -> tuple[torch.Tensor, bool]:
    """One frame (3, S, S) -> (its latent (C, h, w) on ``device``, whether the cache had it).
    ``digest``: the frame's :func:`.frame_cache.frame_digest` if known; ``scope``: this encode's
    :func:`.frame_cache.encoder_scope` if known (both computed here otherwise, with a cache)."""
    key = None
    if cache is not None:
        key = (scope if scope is not None else encoder_scope(model),
               digest if digest is not None else frame_digest(image))
        latent = cache.get(key)
        if latent is not None:
            return latent, True
    latent = model.encode_images(pixels(image, device)[None, None])[0, 0]
    if key is not None and bool(torch.isfinite(latent).all()):  # a fault is not kept for later plans
        cache.put(key, latent)
    return latent, False


def history_latents(model, images: torch.Tensor, image_valid: torch.Tensor | None, device,
                    digests: tuple | None = None, cache: FrameCache | None = None
                    ) -> tuple[torch.Tensor, FrameCounts]:
    """images (K, 3, S, S) (uint8 or float, see :func:`.types.pixels`) -> latents (K, C, h, w) on
    ``device``, zeros where ``image_valid`` (K,) is False; ``digests`` (K,) as for
    :func:`frame_latent`, None entries unknown."""
    K = images.shape[0]
    valid = [True] * K if image_valid is None else [bool(v) for v in image_valid.tolist()]
    scope = encoder_scope(model) if cache is not None else None
    counts = FrameCounts()
    out: list[torch.Tensor | None] = [None] * K
    for k in range(K):
        if valid[k]:
            out[k], hit = frame_latent(model, images[k], device, cache, None if digests is None else digests[k],
                                       scope)
            counts.cached += hit
            counts.encoded += not hit
    ref = next((x for x in out if x is not None), None)
    if ref is None:  # every frame missing: nothing to encode, the mask embedding stands for them all
        c = model.config
        ref = torch.zeros(c.latent_channels, c.latent_size, c.latent_size, device=device)
    return torch.stack([x if x is not None else torch.zeros_like(ref) for x in out]), counts
