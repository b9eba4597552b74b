"""A history's VAE latents, each frame encoded once: what the robot's :class:`~.frame_cache.FrameCache`
holds is looked up, the other valid frames are encoded together and kept there.

A cached plan must be bit-identical to an uncached one, so a frame's latent must not depend on
the batch it was encoded in. The VAE's encoder convolutions run on one kernel for any batch
(``model.vae``), and :func:`batch_invariant` checks the whole VAE for it once per encoder scope
(probe frames at the first and last place of every batch of 1..K): where it holds, a plan's
missing frames go through the VAE in one batch, where not, one frame per call (encoded alone, a
frame's latent is the same whatever arrives with it). A frame marked missing (``image_valid``
False) is not encoded at all: the tokenizer replaces its tokens with the mask embedding, and each
token's patch embedding reads its own latent only.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

import torch

from .frame_cache import FrameCache, encoder_scope, frame_digest
from .types import pixels

__all__ = ["FrameCounts", "batch_invariant", "frame_latent", "history_latents"]


@dataclass
class FrameCounts:
    """Where one plan's frame latents came from."""

    encoded: int = 0  # VAE-encoded for this plan (cache misses, or no cache)
    cached: int = 0  # found in the robot's cache


def _key(image: torch.Tensor, scope: tuple, digest: bytes | None) -> tuple:
    """A frame's cache key: the encoder's scope and the pixels' digest (computed if not known)."""
    return scope, digest if digest is not None else frame_digest(image)


def _encode_alone(model, image: torch.Tensor, device) -> torch.Tensor:
    """One frame (3, S, S) -> its latent (C, h, w), in a VAE call of its own."""
    return model.encode_images(pixels(image, device)[None, None])[0, 0]


def _keep(cache: FrameCache | None, key, latent: torch.Tensor) -> None:
    if cache is not None and bool(torch.isfinite(latent).all()):  # a fault is not kept for later plans
        cache.put(key, latent)


def frame_latent(model, image: torch.Tensor, device, cache: FrameCache | None = None,
                 digest: bytes | None = None, scope: tuple | None = None) -> tuple[torch.Tensor, bool]:
    """One frame (3, S, S) -> (its latent (C, h, w) on ``device``, whether the cache had it).
    ``digest``: the frame's :func:`.frame_cache.frame_digest` if known; ``scope``: this encode's
    :func:`.frame_cache.encoder_scope` if known (both computed here otherwise, with a cache)."""
    key = None
    if cache is not None:
        key = _key(image, scope if scope is not None else encoder_scope(model), digest)
        latent = cache.get(key)
        if latent is not None:
            return latent, True
    latent = _encode_alone(model, image, device)
    _keep(cache, key, latent)
    return latent, False


# Checked (encoder scope, torch threads) -> invariant: a few per process (a model, a precision).
_CHECKED: OrderedDict[tuple, bool] = OrderedDict()
_CHECKED_MAX = 16
_checked_lock = threading.Lock()


def batch_invariant(model, device, scope: tuple | None = None) -> bool:
    """Whether the model's VAE gives a frame the same latent bits in a batch of any size 1..K and
    at any place in it, under the current autocast state and torch thread count: checked once per
    :func:`.frame_cache.encoder_scope` (``scope`` if already known) on K seeded probe frames (each
    alone, each at its place in every batch 2..K, and the batch of K reversed)."""
    key = (scope if scope is not None else encoder_scope(model), torch.get_num_threads())
    with _checked_lock:
        if key in _CHECKED:
            _CHECKED.move_to_end(key)
            return _CHECKED[key]
    c = model.config
    K, S = c.context_length, c.image_size
    probe = torch.rand(1, K, 3, S, S, generator=torch.Generator().manual_seed(0)).to(device)
    alone = [model.encode_images(probe[:, j:j + 1])[0, 0] for j in range(K)]
    ok = True
    for n in range(2, K + 1):
        together = model.encode_images(probe[:, :n])[0]  # (n, C, h, w)
        ok = ok and all(torch.equal(together[j], alone[j]) for j in range(n))
    reversed_ = model.encode_images(probe.flip(1))[0].flip(0)
    ok = ok and all(torch.equal(reversed_[j], alone[j]) for j in range(K))
    with _checked_lock:
        _CHECKED[key] = ok
        while len(_CHECKED) > _CHECKED_MAX:
            _CHECKED.popitem(last=False)
    return ok


def history_latents(model, images: torch.Tensor, image_valid: torch.Tensor | None, device,
                    digests: tuple | None = None, cache: FrameCache | None = None
                    ) -> tuple[torch.Tensor, FrameCounts]:
    """images (K, 3, S, S) (uint8 or float, see :func:`.types.pixels`) -> latents (K, C, h, w) on
    ``device``, zeros where ``image_valid`` (K,) is False; ``digests`` (K,) as for
    :func:`frame_latent`, None entries unknown. A frame repeated in the history is encoded once
    (with a cache: the repeats count as cached)."""
    K = images.shape[0]
    valid = [True] * K if image_valid is None else [bool(v) for v in image_valid.tolist()]
    scope = encoder_scope(model)
    counts = FrameCounts()
    out: list[torch.Tensor | None] = [None] * K
    todo: dict = {}  # what to encode: cache key (or place, without a cache) -> the places showing it
    for k in range(K):
        if not valid[k]:
            continue
        key = k
        if cache is not None:
            key = _key(images[k], scope, None if digests is None else digests[k])
            if key in todo:  # the same frame earlier in this history: encoded once, then found
                todo[key].append(k)
                counts.cached += 1
                continue
            out[k] = cache.get(key)
            if out[k] is not None:
                counts.cached += 1
                continue
        todo[key] = [k]
        counts.encoded += 1
    firsts = [places[0] for places in todo.values()]
    if len(firsts) > 1 and batch_invariant(model, device, scope):
        batch = model.encode_images(torch.stack([pixels(images[k], device) for k in firsts])[None])[0]  # (n, C, h, w)
        lat = [x.clone() for x in batch]  # each its own storage: the cache's byte bound counts what it holds
    else:
        lat = [_encode_alone(model, images[k], device) for k in firsts]
    for (key, places), latent in zip(todo.items(), lat):
        for k in places:
            out[k] = latent
        _keep(cache, key, latent)
    ref = next((x for x in out if x is not None), None)
    if ref is None:  # every frame missing: nothing to encode, the mask embedding stands for them all
        c = model.config
        ref = torch.zeros(c.latent_channels, c.latent_size, c.latent_size, device=device)
    return torch.stack([x if x is not None else torch.zeros_like(ref) for x in out]), counts
