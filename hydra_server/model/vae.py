"""Frozen visual backbone: a thin adapter around ``diffusers.AutoencoderKL``.

Hydra never trains the VAE (paper App. "Architecture and Implementation Details": the SD
AutoencoderKL is kept frozen), so the adapter pins it in eval mode with gradients off, and gives
the rest of the model one convention: images are float ``(N, 3, H, W)`` in ``[0, 1]``, latents are
the posterior mean times the scaling factor (so they have roughly unit variance).

Weights come from a hydra-nav checkpoint (embedded under the ``vae.`` prefix) or from a local
diffusers folder (:meth:`VAEAdapter.from_folder`); never from a model hub.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from diffusers import AutoencoderKL

from .config import VAEConfig

__all__ = ["VAEAdapter"]

# AutoencoderKL constructor arguments that VAEConfig does not describe, with the only value it
# supports. A folder whose config differs here could not be rebuilt from its VAEConfig (which is
# what an embedded checkpoint does), or would need latent conventions encode() does not apply.
_FIXED_DIFFUSERS_ARGS: dict[str, Any] = {
    "act_fn": "silu",
    "shift_factor": None,
    "latents_mean": None,
    "latents_std": None,
    "use_quant_conv": True,
    "use_post_quant_conv": True,
}


class _OneKernelConv2d(torch.nn.Conv2d):
    """An encoder convolution that runs through oneDNN for any batch on the CPU.

    For a batch of one torch's CPU convolution picks its own im2col kernel, for larger batches
    oneDNN, and the two differ in the last bits: a frame's latent would depend on the batch it was
    encoded in. Always on oneDNN a frame gets the same bits alone as beside others, so frames can
    be encoded in batches and cached one by one (``planning.frame_latents`` checks the whole VAE
    for that before relying on it). Elsewhere (CUDA, autocast, autograd, mkldnn off) it is a
    plain Conv2d.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.weight
        if (x.device.type == "cpu" and torch.backends.mkldnn.is_available() and torch.backends.mkldnn.enabled
                and x.dtype == w.dtype == torch.float32 and self.padding_mode == "zeros"
                and not isinstance(self.padding, str) and not torch.is_autocast_enabled("cpu")
                and not (torch.is_grad_enabled() and (x.requires_grad or w.requires_grad))):
            return torch.ops.aten.mkldnn_convolution(x, w, self.bias, self.padding, self.stride, self.dilation,
                                                     self.groups)
        return super().forward(x)


def _plain(value: Any) -> Any:
    """JSON lists and config tuples compare equal."""
    return tuple(value) if isinstance(value, (list, tuple)) else value


class VAEAdapter(torch.nn.Module):
    """Frozen AutoencoderKL with Hydra's image/latent conventions.

    Args:
        config: the VAE architecture.
        image_size: side of the square images the model sees; encode/decode check it, because
            the transformer's token grid is sized for exactly this latent.
        autoencoder: an already-built AutoencoderKL matching ``config`` (used by
            :meth:`from_folder`); by default one is built with fresh weights, to be overwritten by
            a checkpoint.
    """

    def __init__(self, config: VAEConfig, image_size: int, *, autoencoder: AutoencoderKL | None = None) -> None:
        super().__init__()
        if not isinstance(config, VAEConfig):
            raise ValueError(f"config: expected a VAEConfig, got {type(config).__name__}")
        if not isinstance(image_size, int) or image_size < 1 or image_size % config.downsample != 0:
            raise ValueError(
                f"image_size={image_size!r} is invalid: expected a positive multiple of the VAE "
                f"downsampling factor {config.downsample}"
            )
        self.vae_config = config
        self.image_size = image_size
        self.autoencoder = autoencoder if autoencoder is not None else AutoencoderKL(
            **config.diffusers_kwargs(image_size)
        )
        self.autoencoder.requires_grad_(False)
        self.autoencoder.eval()
        for part in (self.autoencoder.encoder, self.autoencoder.quant_conv):
            for conv in part.modules():
                if type(conv) is torch.nn.Conv2d:  # same parameters and state-dict keys, another forward
                    conv.__class__ = _OneKernelConv2d

    def train(self, mode: bool = True) -> "VAEAdapter":
        # Frozen: model.train() on the parent must not switch the VAE to training behaviour.
        super().train(mode)
        self.autoencoder.eval()
        return self

    # --- construction from a local diffusers folder ---------------------------------------
    @classmethod
    def from_folder(
        cls,
        path: str | os.PathLike[str],
        config_fallback: VAEConfig | None = None,
        image_size: int | None = None,
    ) -> "VAEAdapter":
        """Load a local diffusers ``AutoencoderKL`` folder (``save_pretrained`` layout).

        Only local files are read (``local_files_only``) and only safetensors weights are accepted,
        so nothing is fetched and nothing is unpickled.

        Args:
            path: the folder, holding ``config.json`` and ``diffusion_pytorch_model.safetensors``.
            config_fallback: values for :class:`VAEConfig` fields that the folder's
                ``config.json`` leaves out; without it diffusers' own defaults apply, which for
                ``block_out_channels`` (64,) are not Stable Diffusion's.
            image_size: model image side; defaults to the folder's ``sample_size``.

        Raises:
            ValueError: the folder or its config is missing, the weights do not load, or the
                architecture is one :class:`VAEConfig` cannot describe.
        """
        folder = Path(path)
        if not folder.is_dir():
            raise ValueError(f"VAE folder {str(folder)!r} does not exist or is not a directory")
        config_file = folder / "config.json"
        if not config_file.is_file():
            raise ValueError(f"VAE folder {str(folder)!r} has no config.json: expected a diffusers "
                             f"AutoencoderKL folder (written by save_pretrained)")
        try:
            raw = json.loads(config_file.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"VAE folder {str(folder)!r}: config.json is not readable JSON: {e}") from None
        if not isinstance(raw, dict):
            raise ValueError(f"VAE folder {str(folder)!r}: config.json must hold a JSON object")

        overrides: dict[str, Any] = {}
        if config_fallback is not None:
            for f in dataclasses.fields(VAEConfig):
                if f.name not in raw:
                    overrides[f.name] = getattr(config_fallback, f.name)
        try:
            autoencoder, info = AutoencoderKL.from_pretrained(
                str(folder), local_files_only=True, use_safetensors=True, low_cpu_mem_usage=False,
                output_loading_info=True, **overrides
            )
        except (OSError, ValueError, RuntimeError, TypeError, KeyError) as e:
            raise ValueError(f"cannot load the VAE from {str(folder)!r}: {e}") from None
        # diffusers only warns about missing weights and initialises them randomly; a frozen VAE
        # with random layers would corrupt every latent without any error, so refuse instead.
        for kind in ("missing_keys", "unexpected_keys", "mismatched_keys"):
            if info.get(kind):
                keys = [str(k[0] if isinstance(k, tuple) else k) for k in info[kind]]
                raise ValueError(f"cannot load the VAE from {str(folder)!r}: {len(keys)} {kind.replace('_', ' ')}: "
                                 f"{', '.join(keys[:10])}" + (", ..." if len(keys) > 10 else ""))

        ae_config = autoencoder.config
        config = cls._config_from_diffusers(ae_config, str(folder))
        if image_size is None:
            sample_size = ae_config.get("sample_size")
            if not isinstance(sample_size, int):
                raise ValueError(f"VAE folder {str(folder)!r}: sample_size={sample_size!r} is not one integer; "
                                 f"pass image_size explicitly")
            image_size = sample_size
        return cls(config, image_size, autoencoder=autoencoder)

    @staticmethod
    def _config_from_diffusers(ae_config: Any, where: str) -> VAEConfig:
        """The VAEConfig that rebuilds this AutoencoderKL, or ValueError naming what differs."""
        try:
            config = VAEConfig(**{f.name: ae_config[f.name] for f in dataclasses.fields(VAEConfig)})
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"VAE folder {where!r}: config does not describe a supported VAE: {e}") from None
        expected = dict(config.diffusers_kwargs(ae_config.get("sample_size", 0)), **_FIXED_DIFFUSERS_ARGS)
        expected.pop("sample_size")  # only used for tiling; the model's image_size is what counts
        for name, value in expected.items():
            found = ae_config.get(name)
            if _plain(found) != _plain(value):
                raise ValueError(f"VAE folder {where!r}: {name}={found!r} is not supported: expected {value!r}")
        return config

    # --- conventions ----------------------------------------------------------------------
    @property
    def scaling_factor(self) -> float:
        """Latent scale (SD: 0.18215), as stored with the weights."""
        return float(self.autoencoder.config.scaling_factor)

    @property
    def latent_size(self) -> int:
        return self.image_size // self.vae_config.downsample

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        """(C, h, w) of one frame's latent."""
        return (self.vae_config.latent_channels, self.latent_size, self.latent_size)

    def _param(self) -> torch.Tensor:
        return next(self.autoencoder.parameters())

    @torch.no_grad()
    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """Images ``(N, 3, H, W)`` float in ``[0, 1]`` -> latents ``(N, C, h, w)``.

        Uses the posterior mode (its mean), not a sample: planning compares latents against goal
        latents, and a sampled latent would add noise the model never needs.
        """
        _check_tensor(images, "images", (3, self.image_size, self.image_size), "float images in [0, 1]")
        lo, hi = torch.aminmax(images.detach())
        if lo.item() < -1e-3 or hi.item() > 1.0 + 1e-3:
            raise ValueError(f"images: expected values in [0, 1], got range [{lo.item():.3g}, {hi.item():.3g}]"
                             f" (uint8 frames go through VAEAdapter.images_from_uint8)")
        p = self._param()
        x = images.to(device=p.device, dtype=p.dtype) * 2.0 - 1.0  # diffusers VAEs expect [-1, 1]
        posterior = self.autoencoder.encode(x).latent_dist
        return posterior.mode() * self.scaling_factor

    @torch.no_grad()
    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Latents ``(N, C, h, w)`` (scaled as :meth:`encode` returns them) -> images in ``[0, 1]``."""
        _check_tensor(latents, "latents", self.latent_shape, "float latents")
        p = self._param()
        z = latents.to(device=p.device, dtype=p.dtype) / self.scaling_factor
        x = self.autoencoder.decode(z).sample
        return ((x + 1.0) / 2.0).clamp_(0.0, 1.0)

    @staticmethod
    def images_from_uint8(array: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Camera frames uint8 ``(N, H, W, 3)`` (numpy or torch) -> float32 ``(N, 3, H, W)`` in [0, 1]."""
        if isinstance(array, np.ndarray):
            tensor = torch.from_numpy(np.ascontiguousarray(array))
        elif isinstance(array, torch.Tensor):
            tensor = array
        else:
            raise ValueError(f"array: expected a uint8 numpy array or tensor of shape (N, H, W, 3), "
                             f"got {type(array).__name__}")
        if tensor.dtype != torch.uint8 or tensor.ndim != 4 or tensor.shape[-1] != 3:
            dtype = str(tensor.dtype).removeprefix("torch.")
            raise ValueError(f"array: expected uint8 of shape (N, H, W, 3), got {dtype} of shape {tuple(tensor.shape)}")
        return tensor.permute(0, 3, 1, 2).to(torch.float32).div_(255.0)


def _check_tensor(x: Any, name: str, trailing: tuple[int, ...], what: str) -> None:
    expected = "(N, " + ", ".join(str(s) for s in trailing) + ")"
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor of shape {expected} ({what}), got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name}: expected a floating-point tensor of shape {expected} ({what}), got {x.dtype}")
    if x.ndim != len(trailing) + 1 or tuple(x.shape[1:]) != trailing or x.shape[0] < 1:
        raise ValueError(f"{name}: expected shape {expected} ({what}), got {tuple(x.shape)}")
