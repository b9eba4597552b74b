"""Fit a small ``diffusers.AutoencoderKL`` on a dataset's own frames (presets without a pretrained VAE).

The small presets (64², 8x downsampling) cannot use the paper's frozen Stable Diffusion VAE at
224², so they get one of their own, fitted once on the same images and then frozen inside the
model like SD's (docs/DESIGN.md §3). The recipe is SD's autoencoder objective (L1 + MSE + a small
KL) without the perceptual and GAN terms, which a CPU budget cannot afford; translations but no
horizontal flips (navigation data attaches left/right meaning to the image); and
``scaling_factor`` set from the data as SD did, so the latents the model sees have about unit
variance. The loss, augmentation, latent scale and quality report: docs/training.md §5.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch.nn.parallel import DistributedDataParallel

from ..model.config import VAEConfig
from ..model.precision import autocast_context
from ..model.vae import VAEAdapter
from . import distributed

__all__ = ["VAEFitReport", "fit_vae", "latent_std", "reconstruction_psnr"]


@dataclass
class VAEFitReport:
    steps: int
    seconds: float
    train_frames: int
    val_frames: int
    batch_size: int
    final_loss: float  # running mean of the last steps' training loss
    val_psnr_db: float | None  # posterior-mean reconstruction PSNR on validation frames
    train_psnr_db: float  # the same on (up to 256) training frames
    scaling_factor: float
    steps_per_second: float

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _frames_to_tensor(frames: np.ndarray, device: torch.device) -> torch.Tensor:
    """uint8 (N, S, S, 3) -> float (N, 3, S, S) in [0, 1] on device."""
    return torch.from_numpy(np.ascontiguousarray(frames)).to(device).permute(0, 3, 1, 2).float().div_(255.0)


def _shift(x: torch.Tensor, max_shift: int, generator: torch.Generator) -> torch.Tensor:
    """Random per-batch translation by up to max_shift px with reflect padding (no flips)."""
    if max_shift <= 0:
        return x
    dx, dy = (int(v) for v in torch.randint(-max_shift, max_shift + 1, (2,), generator=generator))
    if dx == 0 and dy == 0:
        return x
    S = x.shape[-1]
    p = max_shift
    padded = F.pad(x, (p, p, p, p), mode="reflect")
    return padded[..., p + dy:p + dy + S, p + dx:p + dx + S]


@torch.no_grad()
def reconstruction_psnr(vae: VAEAdapter, frames: np.ndarray, batch_size: int = 64) -> float:
    """Mean per-image PSNR (dB) of ``vae.decode(vae.encode(x))`` on uint8 frames (N, S, S, 3)."""
    if len(frames) == 0:
        raise ValueError("reconstruction_psnr: no frames")
    device = next(vae.parameters()).device
    psnrs = []
    for i in range(0, len(frames), batch_size):
        x = _frames_to_tensor(frames[i:i + batch_size], device)
        rec = vae.decode(vae.encode(x))
        mse = ((rec - x) ** 2).flatten(1).mean(1).clamp_min(1e-10)
        psnrs.append(10.0 * torch.log10(1.0 / mse))
    return float(torch.cat(psnrs).mean())


@torch.no_grad()
def latent_std(autoencoder: torch.nn.Module, frames: np.ndarray, batch_size: int = 64) -> float:
    """Std of the (unscaled) posterior means over frames — SD's scaling factor is its inverse."""
    device = next(autoencoder.parameters()).device
    was_training = autoencoder.training
    autoencoder.eval()
    total, total_sq, count = 0.0, 0.0, 0
    for i in range(0, len(frames), batch_size):
        x = _frames_to_tensor(frames[i:i + batch_size], device) * 2.0 - 1.0
        mean = autoencoder.encode(x).latent_dist.mean.double()
        total += float(mean.sum())
        total_sq += float((mean ** 2).sum())
        count += mean.numel()
    autoencoder.train(was_training)
    var = total_sq / count - (total / count) ** 2
    return math.sqrt(max(var, 1e-12))


class _Autoencode(torch.nn.Module):
    """One fit step's forward (encode, sample the posterior, decode) as a module's forward, so
    DistributedDataParallel can wrap it: (reconstruction in fp32, the posterior)."""

    def __init__(self, autoencoder: torch.nn.Module) -> None:
        super().__init__()
        self.autoencoder = autoencoder

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, Any]:
        posterior = self.autoencoder.encode(x).latent_dist
        z = posterior.sample(generator=None)
        return self.autoencoder.decode(z).sample.float(), posterior


def _check_fit_inputs(train_frames: np.ndarray, image_size: int, steps: int | None, minutes: float | None,
                      precision: str, batch_size: int, world_size: int) -> None:
    if steps is None and minutes is None:
        raise ValueError("fit_vae: give steps or minutes")
    if precision not in ("fp32", "bf16"):
        raise ValueError(f"fit_vae: precision={precision!r} is invalid: expected 'fp32' or 'bf16'")
    if steps is not None and steps < 1:
        raise ValueError(f"fit_vae: steps={steps!r} is invalid: expected an integer >= 1")
    if minutes is not None and not minutes > 0:
        raise ValueError(f"fit_vae: minutes={minutes!r} is invalid: expected a positive number")
    if (train_frames.ndim != 4 or train_frames.shape[1:] != (image_size, image_size, 3)
            or train_frames.dtype != np.uint8):
        raise ValueError(f"fit_vae: train_frames: expected uint8 (N, {image_size}, {image_size}, 3), got "
                         f"{train_frames.dtype} {train_frames.shape}")
    if len(train_frames) == 0:
        raise ValueError("fit_vae: no training frames")
    if batch_size % world_size:
        raise ValueError(f"fit_vae: batch_size={batch_size!r} is invalid: expected a multiple of the {world_size} "
                         "processes")


def _frozen(ae: torch.nn.Module, vae_config: VAEConfig, image_size: int, train_frames: np.ndarray,
            val_frames: np.ndarray | None, scale_frames: int) -> tuple[VAEAdapter, float, float | None]:
    """The fitted autoencoder as a VAEAdapter with its data-derived scaling factor, and its (train,
    val) PSNR. Rank 0 measures; every process gets its numbers (one scaling factor everywhere,
    however each GPU rounds)."""
    ae.eval()
    numbers = vae = None
    if distributed.world().is_main:
        n = len(train_frames)
        scale_idx = np.linspace(0, n - 1, min(n, scale_frames)).astype(np.int64)
        std = latent_std(ae, train_frames[scale_idx])
        scaling_factor = float(f"{1.0 / std:.6g}")
        ae.register_to_config(scaling_factor=scaling_factor)
        vae = VAEAdapter(dataclasses.replace(vae_config, scaling_factor=scaling_factor), image_size, autoencoder=ae)
        train_psnr = reconstruction_psnr(vae, train_frames[np.linspace(0, n - 1, min(n, 256)).astype(np.int64)])
        val_psnr = reconstruction_psnr(vae, val_frames) if val_frames is not None and len(val_frames) else None
        numbers = (scaling_factor, train_psnr, val_psnr)
    scaling_factor, train_psnr, val_psnr = distributed.broadcast_object(numbers)
    if vae is None:
        ae.register_to_config(scaling_factor=scaling_factor)
        vae = VAEAdapter(dataclasses.replace(vae_config, scaling_factor=scaling_factor), image_size, autoencoder=ae)
    return vae, train_psnr, val_psnr


def fit_vae(
    train_frames: np.ndarray,
    vae_config: VAEConfig,
    image_size: int,
    *,
    val_frames: np.ndarray | None = None,
    steps: int | None = None,
    minutes: float | None = None,
    batch_size: int = 32,
    lr: float = 1e-3,
    warmup_steps: int = 50,
    kl_weight: float = 1e-6,
    max_shift: int | None = None,
    scale_frames: int = 2048,
    seed: int = 0,
    device: str | torch.device = "cpu",
    progress: bool = False,
    log: Callable[[str], None] | None = None,
    precision: str = "fp32",
) -> tuple[VAEAdapter, VAEFitReport]:
    """Train an AutoencoderKL of architecture ``vae_config`` on uint8 frames (N, S, S, 3).

    Stops after ``steps`` updates or ``minutes`` of wall time, whichever comes first (at least one
    must be given). ``max_shift`` defaults to S / 32 px. ``precision`` (resolved: fp32 or bf16):
    the forward under bf16 autocast, weights and AdamW state in fp32 (convolutions are where bf16
    pays: 2.5x a step on an AMX CPU). Returns the frozen :class:`VAEAdapter`
    (its ``vae_config.scaling_factor`` set from the data, see the module docstring) and a report.

    In a process group of W > 1 (torchrun) every process calls it with the same frames: each step's
    batch is drawn alike everywhere and each process fits on its 1/W of it, under
    DistributedDataParallel (``batch_size`` must be a multiple of W); rank 0 measures the result.
    """
    world = distributed.world()
    _check_fit_inputs(train_frames, image_size, steps, minutes, precision, batch_size, world.size)
    from diffusers import AutoencoderKL

    device = torch.device(device)
    max_shift = image_size // 32 if max_shift is None else max_shift
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    ae = AutoencoderKL(**vae_config.diffusers_kwargs(image_size)).to(device)
    ae.train()
    step_module = _Autoencode(ae)
    if world.distributed:
        step_module = DistributedDataParallel(step_module, device_ids=[device.index] if device.type == "cuda" else None)
    share = batch_size // world.size  # this process's frames of every batch
    optimizer = torch.optim.AdamW(ae.parameters(), lr=lr, weight_decay=0.0)
    autocast = autocast_context(precision, device)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps, desc="vae fit", unit="step", dynamic_ncols=True)
    deadline = time.monotonic() + 60.0 * minutes if minutes is not None else math.inf
    start = time.monotonic()
    n, step, running = len(train_frames), 0, None
    perm, pos = torch.randperm(n, generator=g), 0
    while steps is None or step < steps:
        late, stop = time.monotonic() >= deadline, distributed.stop_requested()
        if world.distributed:  # every process ends the fit at the same step
            late, stop = distributed.any_rank(late, stop)
        if stop:  # a signal to several processes: stop them all, as Ctrl-C stops one
            raise KeyboardInterrupt
        if late:
            break
        if pos + batch_size > n:
            perm, pos = torch.randperm(n, generator=g), 0
        idx = np.sort(perm[pos:pos + batch_size].numpy())[world.rank * share:(world.rank + 1) * share]
        pos += batch_size
        x = _shift(_frames_to_tensor(train_frames[idx], device), max_shift, g) * 2.0 - 1.0
        for group in optimizer.param_groups:
            group["lr"] = lr * min(1.0, (step + 1) / max(1, warmup_steps))
        with autocast():
            rec, posterior = step_module(x)
        loss = F.l1_loss(rec, x) + F.mse_loss(rec, x) + kl_weight * posterior.kl().float().mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(ae.parameters(), 1.0)
        optimizer.step()
        step += 1
        value = float(loss.detach())
        if world.distributed:
            value = distributed.all_sum([value])[0] / world.size
        running = value if running is None else 0.95 * running + 0.05 * value
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{running:.4f}")
    if bar is not None:
        bar.close()
    seconds = time.monotonic() - start
    if step == 0:
        raise ValueError("fit_vae: the time budget ended before the first step")

    vae, train_psnr, val_psnr = _frozen(ae, vae_config, image_size, train_frames, val_frames, scale_frames)
    scaling_factor = vae.vae_config.scaling_factor
    report = VAEFitReport(steps=step, seconds=seconds, train_frames=n,
                          val_frames=0 if val_frames is None else len(val_frames), batch_size=batch_size,
                          final_loss=float(running), val_psnr_db=val_psnr, train_psnr_db=train_psnr,
                          scaling_factor=scaling_factor, steps_per_second=step / max(seconds, 1e-9))
    if log is not None:
        val_text = f"{val_psnr:.2f} dB" if val_psnr is not None else "n/a (no validation frames)"
        log(f"vae fit: {step} steps in {seconds:.1f} s ({report.steps_per_second:.2f} steps/s, batch {batch_size}); "
            f"PSNR train {train_psnr:.2f} dB, val {val_text}; scaling_factor {scaling_factor}")
    return vae, report
