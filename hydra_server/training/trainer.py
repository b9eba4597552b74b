"""Train Hydra on GNM-format data: VAE fit (when needed), latent cache, AdamW loop, validation,
atomic checkpoints with provenance, and exact resume.

What :func:`train` does, in order:

1. Loads every trajectory (:mod:`.gnm`), splits them by trajectory (seeded hash of the folder
   name, ``val_fraction`` 0.1) and builds the training and validation windows.
2. Gets the frozen VAE: from the resumed checkpoint; or ``vae`` (a :class:`VAEAdapter`, a
   hydra-nav checkpoint whose embedded VAE is taken, or a local diffusers folder); or, for a
   preset without a pretrained VAE, fits one on the training frames (:mod:`.vae_fit`), which also
   sets its ``scaling_factor`` from the data. The model config's ``vae`` becomes the VAE's config,
   so a checkpoint rebuilds exactly this VAE.
3. Encodes every frame once into an in-memory :class:`~.gnm.LatentCache` (float16), so the
   training loop never runs the VAE.
4. Trains with :func:`~hydra_server.training.objective.build_optimizer` (AdamW, lr/weight decay from
   the config) and :func:`~hydra_server.training.objective.optimizer_step` (gradient accumulation by
   the config's ``grad_accum_steps`` when > 1), under bf16 autocast on a CUDA device that has it
   (``precision``; a CPU trains the model in fp32, and fits the VAE in bf16 where it runs it
   natively). The curriculum epoch is 1 + (samples seen / training windows) x epochs / ``schedule_epochs``: the curriculum is laid out over the planned run, so its warm-up
   (the config's 10 of 60 epochs) completes however short the run. ``init`` warm-starts a new
   run from a checkpoint's weights. Learning-rate schedule: linear warmup over
   ``warmup_steps`` (default 100), then constant (``schedule="constant"``, the default: a run
   bounded by minutes has no known end) or a cosine decay to 10 % of the peak at the last step
   (``schedule="cosine"``, needs ``steps``; on resume it spans step 0 to the new last step).
5. Every ``val_every`` steps (and before the first and after the last), computes the validation
   losses: :func:`~hydra_server.training.objective.compute_losses` in eval mode (no dropout, no EMA
   codebook updates), under ``no_grad``, on a fixed set of validation windows, with a generator
   reseeded each time and the end-of-curriculum mask distribution, so successive numbers are
   comparable.
6. Saves a checkpoint (:func:`~hydra_server.model.checkpoint.save_checkpoint`, atomic) every
   ``checkpoint_minutes`` and at the end (also on Ctrl-C), with the optimizer state beside it.

Data order: window order in epoch e is a permutation seeded by (seed, e), and the position in it
is the number of samples seen, so a resumed run draws the batches the uninterrupted run would have
drawn. The loss generator (mask states, flow noise, target horizons) and torch's global RNG (VQ
dead-code restarts) are saved with the optimizer state and restored too.

Checkpoint metadata (strings; JSON where structured): ``trained`` = "true", ``preset``,
``command`` (this invocation), ``reproduce`` (the exact command that rebuilds this checkpoint:
this run's settings with ``--steps`` set to the steps actually run and ``--vae-steps`` to the VAE
steps actually fitted, so a run bounded by ``--minutes`` is reproducible; a resumed run's is its
parent's ``reproduce`` joined with `` && ``), ``seed``, ``data`` (directories, trajectories,
windows, frames, dropped backward windows, per split), ``val_losses`` and ``train_losses``
(JSON), ``steps`` (total optimizer steps), ``samples_seen``, ``epochs``, ``wall_time_s``
(cumulative over resumed runs), ``run_wall_time_s``, ``vae`` (JSON: source, fit report), and
``optimizer`` (JSON: lr, schedule, batch size).

Optimizer state: safetensors holds tensors only, so the AdamW state is a second file
``OUT.optim.safetensors`` (:func:`optimizer_path`) — per parameter ``exp_avg``, ``exp_avg_sq`` and
``step`` (a tensor), keyed by parameter name; the param-group hyper-parameters and parameter names
as JSON metadata; RNG states as uint8 tensors. Never a pickle. Resume restores it when present and
written at the same step as the checkpoint (they are written optimizer first, checkpoint second;
a mismatch, e.g. after a crash between the two, is reported and the optimizer starts fresh).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from ..model.checkpoint import atomic_save_safetensors, load_checkpoint, read_checkpoint_metadata, save_checkpoint
from ..model.config import PRESETS, HydraConfig, get_preset
from ..model.geometry import poses_to_deltas
from ..model.hydra import HydraModel
from ..model.loading import resolve_device
from ..model.precision import autocast_context, resolve_precision
from ..model.vae import VAEAdapter
from ..model.vq import VectorQuantizer
from .gnm import GNMDataset, LatentCache, Trajectory, load_frames, load_trajectories, split_trajectories
from .objective import build_optimizer, compute_losses, optimizer_step
from .vae_fit import fit_vae

__all__ = ["TrainResult", "train", "optimizer_path", "save_optimizer_state", "load_optimizer_state",
           "resolve_device", "lr_factor", "DEFAULT_VAE_STEPS", "TrainError"]

log_ = logging.getLogger(__name__)

OPTIM_FORMAT = "hydra-nav-optimizer"
OPTIM_FORMAT_VERSION = "1"
# VAE fit length when neither vae_steps nor vae_minutes is given (small preset: ~1.4 s a step at
# batch 32 on 2 CPU cores, so ~45 min; with a --minutes budget the fit takes at most 20 % of it).
DEFAULT_VAE_STEPS = 2000
VAE_BUDGET_SHARE = 0.2
# Frames used for the VAE fit: evenly spaced over the training frames (neighbours at 4 Hz are
# near-duplicates), at most this many and at most this many bytes of uint8 pixels.
VAE_MAX_FRAMES = 20000
VAE_MAX_FRAME_BYTES = 1 << 30
VAE_VAL_FRAMES = 512
# Validation: this many batches of fixed windows, with this generator seed.
VAL_BATCHES = 8
VAL_SEED = 12345
COSINE_FLOOR = 0.1


class TrainError(ValueError):
    """Bad training input (data, options, resume files); the message says what and where."""


@dataclass
class TrainResult:
    checkpoint: Path
    steps: int  # total optimizer steps in the checkpoint
    start_step: int  # 0, or the resumed checkpoint's steps
    samples_seen: int
    val_losses: dict[str, float] | None
    train_losses: dict[str, float]
    val_history: list[dict[str, Any]] = field(default_factory=list)  # {"step", "losses"}
    train_history: list[dict[str, Any]] = field(default_factory=list)  # {"step", "loss"} per step
    optimizer_restored: bool = False
    interrupted: bool = False
    wall_time_s: float = 0.0
    data: dict[str, Any] = field(default_factory=dict)
    vae: dict[str, Any] = field(default_factory=dict)
    steps_per_second: float = 0.0
    metadata: dict[str, str] = field(default_factory=dict)


# --- small helpers ---------------------------------------------------------------------------------
def optimizer_path(checkpoint: str | os.PathLike[str]) -> Path:
    """``OUT.safetensors`` -> ``OUT.optim.safetensors``."""
    p = Path(checkpoint)
    return p.with_name(p.name[:-len(".safetensors")] + ".optim.safetensors" if p.name.endswith(".safetensors")
                       else p.name + ".optim.safetensors")


def lr_factor(step: int, *, warmup_steps: int, schedule: str, total_steps: int | None) -> float:
    """Multiplier of the peak learning rate for optimizer step ``step`` (0-based)."""
    f = min(1.0, (step + 1) / warmup_steps) if warmup_steps > 0 else 1.0
    if schedule == "cosine":
        if not total_steps:
            raise TrainError("the cosine schedule needs a known number of steps")
        progress = min(1.0, step / max(1, total_steps))
        f *= COSINE_FLOOR + (1 - COSINE_FLOOR) * 0.5 * (1 + math.cos(math.pi * progress))
    elif schedule != "constant":
        raise TrainError(f"schedule={schedule!r} is invalid: expected 'constant' or 'cosine'")
    return f


def _save_checkpoint(model: HydraModel, out: Path, meta: dict[str, str]) -> None:
    """save_checkpoint (atomic: a reader sees the old file or the new one)."""
    save_checkpoint(model, out, meta)


# --- optimizer state (safetensors, never pickle) -----------------------------------------------------
def _param_names(model: torch.nn.Module) -> dict[int, str]:
    return {id(p): name for name, p in model.named_parameters()}


def save_optimizer_state(optimizer: torch.optim.Optimizer, model: torch.nn.Module, path: str | os.PathLike[str],
                         *, metadata: dict[str, str] | None = None,
                         extra_tensors: dict[str, torch.Tensor] | None = None) -> Path:
    """Write the optimizer state as safetensors (tensors + JSON metadata), atomically."""
    path = Path(path)
    names = _param_names(model)
    tensors: dict[str, torch.Tensor] = {}
    groups = []
    for group in optimizer.param_groups:
        hyper = {k: v for k, v in group.items() if k != "params"}
        hyper = {k: (list(v) if isinstance(v, tuple) else v) for k, v in hyper.items()}
        groups.append({"hyper": hyper, "params": [names[id(p)] for p in group["params"]]})
        for p in group["params"]:
            for key, value in optimizer.state.get(p, {}).items():
                if not isinstance(value, torch.Tensor):
                    value = torch.tensor(value)
                tensors[f"state.{names[id(p)]}.{key}"] = value.detach().to("cpu", copy=True).contiguous()
    for key, value in (extra_tensors or {}).items():
        tensors[key] = value.detach().to("cpu", copy=True).contiguous()
    meta = {"format": OPTIM_FORMAT, "format_version": OPTIM_FORMAT_VERSION, "optimizer": type(optimizer).__name__,
            "param_groups": json.dumps(groups)}
    meta.update(metadata or {})
    atomic_save_safetensors(tensors, path, meta)
    return path


def load_optimizer_state(optimizer: torch.optim.Optimizer, model: torch.nn.Module,
                         path: str | os.PathLike[str]) -> tuple[dict[str, str], dict[str, torch.Tensor]]:
    """Restore what :func:`save_optimizer_state` wrote into ``optimizer`` (built over ``model``).
    Returns (metadata, extra tensors). Raises TrainError naming the mismatch."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta = dict(f.metadata() or {})
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError) as e:
        raise TrainError(f"optimizer state {str(path)!r} is not a readable safetensors file: {e}") from None
    if meta.get("format") != OPTIM_FORMAT or meta.get("format_version") != OPTIM_FORMAT_VERSION:
        raise TrainError(f"optimizer state {str(path)!r}: format {meta.get('format')!r} version "
                         f"{meta.get('format_version')!r}, expected {OPTIM_FORMAT!r} {OPTIM_FORMAT_VERSION!r}")
    if meta.get("optimizer") != type(optimizer).__name__:
        raise TrainError(f"optimizer state {str(path)!r} is for {meta.get('optimizer')}, "
                         f"not {type(optimizer).__name__}")
    try:
        groups = json.loads(meta["param_groups"])
    except (KeyError, json.JSONDecodeError) as e:
        raise TrainError(f"optimizer state {str(path)!r}: unreadable param_groups metadata ({e})") from None
    names = _param_names(model)
    if len(groups) != len(optimizer.param_groups):
        raise TrainError(f"optimizer state {str(path)!r}: {len(groups)} parameter groups, the optimizer has "
                         f"{len(optimizer.param_groups)}")
    state_dict: dict[str, Any] = {"state": {}, "param_groups": []}
    index = 0
    for saved, group in zip(groups, optimizer.param_groups):
        current = [names[id(p)] for p in group["params"]]
        if saved["params"] != current:
            diff = sorted(set(saved["params"]) ^ set(current))[:5]
            raise TrainError(f"optimizer state {str(path)!r} was saved for different parameters "
                             f"(e.g. {', '.join(diff) or 'a different order'})")
        hyper = dict(saved["hyper"])
        if "betas" in hyper:
            hyper["betas"] = tuple(hyper["betas"])
        ids = []
        for name, p in zip(current, group["params"]):
            entry = {}
            for key in ("step", "exp_avg", "exp_avg_sq", "max_exp_avg_sq"):
                t = tensors.get(f"state.{name}.{key}")
                if t is None:
                    continue
                if key != "step" and t.shape != p.shape:
                    raise TrainError(f"optimizer state {str(path)!r}: {name}.{key} has shape {tuple(t.shape)}, "
                                     f"the parameter {tuple(p.shape)}")
                entry[key] = t
            if entry:
                state_dict["state"][index] = entry
            ids.append(index)
            index += 1
        state_dict["param_groups"].append({**hyper, "params": ids})
    optimizer.load_state_dict(state_dict)
    extra = {k: v for k, v in tensors.items() if not k.startswith("state.")}
    return meta, extra


# --- data ----------------------------------------------------------------------------------------
class _Sampler:
    """Sample counter -> window index: epoch e's order is a permutation seeded by (seed, e)."""

    def __init__(self, n: int, seed: int) -> None:
        self.n, self.seed = n, seed
        self._epoch, self._perm = -1, None

    def _permutation(self, epoch: int) -> torch.Tensor:
        if epoch != self._epoch:
            g = torch.Generator().manual_seed((self.seed * 1_000_003 + epoch) % (2 ** 63))
            self._epoch, self._perm = epoch, torch.randperm(self.n, generator=g)
        return self._perm

    def indices(self, start: int, count: int) -> torch.Tensor:
        out = torch.empty(count, dtype=torch.long)
        for i in range(count):
            c = start + i
            out[i] = self._permutation(c // self.n)[c % self.n]
        return out


def _vae_frames(trajectories: Sequence[Trajectory], size: int, max_frames: int) -> np.ndarray:
    paths = [p for t in trajectories for p in t.images]
    cap = max(1, min(max_frames, VAE_MAX_FRAME_BYTES // (size * size * 3)))
    if len(paths) > cap:
        keep = np.linspace(0, len(paths) - 1, cap).round().astype(np.int64)
        paths = [paths[i] for i in keep]
    return load_frames(paths, size)


def _get_vae(vae: Any, config: HydraConfig, device: torch.device) -> tuple[VAEAdapter, dict[str, Any]]:
    """A VAEAdapter from an adapter, a hydra-nav checkpoint or a diffusers folder."""
    if isinstance(vae, VAEAdapter):
        return vae, {"source": "given"}
    path = Path(vae)
    if path.is_dir():
        try:
            adapter = VAEAdapter.from_folder(path, config_fallback=config.vae, image_size=config.image_size)
        except ValueError as e:
            raise TrainError(f"--vae {str(path)!r}: {e}") from None
        return adapter, {"source": f"diffusers folder {path.resolve()}"}
    if not path.exists():
        raise TrainError(f"--vae {str(path)!r}: no such file or directory")
    try:
        adapter = load_checkpoint(path).vae
    except ValueError as e:
        raise TrainError(f"--vae {str(path)!r}: {e}") from None
    return adapter, {"source": f"checkpoint {path.resolve()}"}


def _check_vae_fits(vae: VAEAdapter, config: HydraConfig, where: str) -> None:
    if vae.image_size != config.image_size:
        raise TrainError(f"{where}: the VAE is for {vae.image_size}² images, preset {config.name!r} uses "
                         f"{config.image_size}²")
    want = (config.latent_channels, config.latent_size, config.latent_size)
    if tuple(vae.latent_shape) != want:
        raise TrainError(f"{where}: the VAE makes {tuple(vae.latent_shape)} latents, preset {config.name!r} "
                         f"needs {want}")


# --- validation ----------------------------------------------------------------------------------
@torch.no_grad()
def _validate(model: HydraModel, dataset: GNMDataset, windows: torch.Tensor, batch_size: int,
              device: torch.device) -> dict[str, float]:
    was_training = model.training
    model.eval()
    g = torch.Generator().manual_seed(VAL_SEED)
    epoch = 1.0 + model.config.curriculum_warmup_epochs  # end-of-curriculum mask distribution
    sums: dict[str, float] = {}
    count = 0
    for i in range(0, len(windows), batch_size):
        idx = windows[i:i + batch_size]
        batch = dataset.batch(idx, device=device)
        losses = compute_losses(model, batch, epoch=epoch, generator=g)
        for k, v in losses.items():
            if k == "target_horizon":
                continue
            sums[k] = sums.get(k, 0.0) + float(v) * len(idx)
        count += len(idx)
    model.train(was_training)
    return {k: v / count for k, v in sums.items()}


RECENTRE_BATCHES = 8  # 8 x 32 windows x 12 steps x 16 slots = 49k intents for 512 codes


@torch.no_grad()
def recentre_image_codebook(model: HydraModel, dataset: GNMDataset, batch_size: int, device: torch.device,
                            *, seed: int = 0, batches: int = RECENTRE_BATCHES) -> dict[str, float]:
    """Turn on ``image_vq_centering`` for a model trained without it and refit its image codebook.

    Without centring, cosine matching sees the intents' shared offset and the codes collapse onto
    it (the demo: 87 % of every image intent is one vector, code cosine 0.997). Centring alone
    would leave 512 codes fitted to the offset; so the codes are refitted by spherical k-means
    (Eq. skmeans) on the model's own centred image intents, decoded on training windows for both
    ends of the infilling curriculum (goal-masked, and poses and actions given). Returns what was
    done, for the checkpoint's metadata."""
    c = model.config
    if c.image_codebook_fit != "intents":
        raise TrainError(f"--recentre-image-codes: the image codebook is fitted on {c.image_codebook_fit!r} "
                         "(ground-truth futures, centred already); recentring refits a codebook of the model's "
                         "own intents")
    old = model.image_codebook
    perplexity_before = float(old.perplexity())
    was_training = model.training
    model.eval()
    g = torch.Generator().manual_seed(seed)
    windows = torch.randperm(len(dataset), generator=g)[:batches * batch_size]
    zs = []
    for i in range(0, len(windows), batch_size):
        b = dataset.batch(windows[i:i + batch_size], device=device)
        n = len(b["hist_poses"])
        ctx = model.encode_history(b["hist_latents"], b["hist_poses"], b["hist_actions"])  # (n, H*P, d)
        for queries in (model.intent_queries(batch_size=n, horizon=c.horizon),
                        model.intent_queries(b["fut_poses"][:, :c.horizon], b["fut_actions"][:, :c.horizon])):
            tokens = model.decode_intents(ctx, queries).tokens  # (n, h, P, d)
            zs.append(model.image_projection(tokens).reshape(-1, c.code_dim).float().cpu())  # (n*h*P, D)
    model.train(was_training)
    z = torch.cat(zs)  # (N, D)
    mu = z.mean(0)
    fresh = VectorQuantizer(c.image_codebook_size, c.code_dim, decay=old.decay, commitment=old.beta,
                            temperature=old.temperature, dead_threshold=old.dead_threshold, centre=True)
    fresh.initialise(z, usage_total=float(batch_size * c.horizon * c.tokens_per_frame), generator=g)
    model.image_codebook = fresh.to(device)
    model.config = model.config.replace(image_vq_centering=True)
    return {"perplexity_before": perplexity_before, "perplexity_after": float(fresh.perplexity()),
            "mean_share": float(mu.pow(2).sum() / z.pow(2).sum(-1).mean()), "intents": float(len(z)),
            "windows": float(len(windows))}


def _start_from(path: Path, flag: str, config: HydraConfig | None) -> tuple[HydraModel, dict[str, str], HydraConfig]:
    """(model, metadata, config) of the checkpoint a run resumes or starts from."""
    try:
        meta = read_checkpoint_metadata(path)
        model = load_checkpoint(path)
    except ValueError as e:
        raise TrainError(f"{flag}: {e}") from None
    if config is not None and config.name != model.config.name:
        raise TrainError(f"{flag} {str(path)!r} holds preset {model.config.name!r}, not {config.name!r}")
    return model, meta, model.config


# --- the entry point -----------------------------------------------------------------------------
def train(
    config: HydraConfig | str | None,
    data_dirs: Sequence[str | os.PathLike[str]] | str,
    out: str | os.PathLike[str],
    minutes: float | None = None,
    steps: int | None = None,
    resume: str | os.PathLike[str] | None = None,
    vae: VAEAdapter | str | os.PathLike[str] | None = None,
    seed: int = 0,
    device: str | torch.device = "auto",
    batch_size: int | None = None,
    val_every: int = 200,
    *,
    checkpoint_minutes: float = 10.0,
    vae_steps: int | None = None,
    vae_minutes: float | None = None,
    vae_batch_size: int = 32,
    frame_step: int = 1,
    val_fraction: float = 0.1,
    split_seed: int = 0,
    schedule: str = "constant",
    warmup_steps: int = 100,
    lr: float | None = None,
    progress: bool = True,
    command: str | None = None,
    log: Callable[[str], None] | None = None,
    precision: str = "auto",
    schedule_epochs: float | None = None,
    init: str | os.PathLike[str] | None = None,
    recentre_image_codes: bool = False,
    latent_store: str | os.PathLike[str] | None = None,
) -> TrainResult:
    """Train (or continue training) a Hydra model on GNM data and write ``out`` (see the module
    docstring). ``steps`` counts the optimizer steps of *this* call (a resumed run continues the
    step count); ``minutes`` bounds this call's wall time, VAE fit and caching included; give at
    least one. ``config`` is a HydraConfig or preset name (may be None with ``resume``: the
    checkpoint's config is used).

    ``precision``: ``auto`` = bf16 autocast on CUDA with bf16, else fp32 (a CPU trains the model in
    fp32; the VAE fit takes bf16 wherever the device runs it natively). ``schedule_epochs``: the
    length (epochs) the infilling curriculum is laid out over -- its warm-up takes the config's share of it
    (curriculum_warmup_epochs / epochs, the paper's 10 of 60) -- default the end of this run when
    ``steps`` is given (resumed: the parent's), else the config's ``epochs``. ``init``: a
    checkpoint whose weights (model and VAE) start this run; its optimizer, step count and
    curriculum position do not carry over (unlike ``resume``). ``recentre_image_codes`` (with
    ``init``): turn the image quantiser's centring on and refit its codebook by spherical k-means on
    the warm-started model's own centred image intents (see :func:`recentre_image_codebook`).
    ``latent_store``: a directory that keeps each trajectory's latents on disk for later runs with
    the same VAE (:mod:`.latent_store`)."""
    t_start = time.monotonic()
    emit = log or _default_log(progress)
    if steps is None and minutes is None:
        raise TrainError("give a training length: steps or minutes")
    if steps is not None and (not isinstance(steps, int) or steps < 0):
        raise TrainError(f"steps={steps!r} is invalid: expected an integer >= 0")
    if minutes is not None and not minutes > 0:
        raise TrainError(f"minutes={minutes!r} is invalid: expected a positive number")
    if val_every < 1:
        raise TrainError(f"val_every={val_every!r} is invalid: expected an integer >= 1")
    if schedule == "cosine" and steps is None:
        raise TrainError("the cosine schedule needs steps (a run bounded by minutes only has no known end)")
    if schedule_epochs is not None and not (math.isfinite(schedule_epochs) and schedule_epochs > 0):
        raise TrainError(f"schedule_epochs={schedule_epochs!r} is invalid: expected a number of epochs > 0")
    if recentre_image_codes and init is None:
        raise TrainError("--recentre-image-codes needs --init: it refits a warm-started model's image codebook "
                         "(a fresh model's config centres already, a resumed run keeps its codebook)")
    if init is not None and resume is not None:
        raise TrainError("--init cannot be combined with --resume: resume continues a run, init starts one")
    deadline = t_start + 60.0 * minutes if minutes is not None else math.inf
    out = Path(out)
    if out.suffix != ".safetensors":
        raise TrainError(f"out {str(out)!r}: expected a .safetensors file name")
    if not out.parent.is_dir():
        raise TrainError(f"out {str(out)!r}: directory {str(out.parent)!r} does not exist")
    dev = resolve_device(device)
    if isinstance(data_dirs, (str, os.PathLike)):
        data_dirs = [data_dirs]
    data_dirs = [Path(d) for d in data_dirs]
    if not data_dirs:
        raise TrainError("no data directory given")

    # --- configuration, resumed state ----------------------------------------------------------
    resumed_meta: dict[str, str] = {}
    init_meta: dict[str, str] = {}
    model: HydraModel | None = None
    if isinstance(config, str):
        config = get_preset(config)
    if resume is not None:
        if vae is not None:
            raise TrainError("--vae cannot be combined with --resume: a resumed run keeps its checkpoint's VAE")
        resume = Path(resume)
        model, resumed_meta, config = _start_from(resume, "--resume", config)
    if init is not None:
        if vae is not None:
            raise TrainError("--vae cannot be combined with --init: the run starts from the checkpoint's VAE")
        init = Path(init)
        model, init_meta, config = _start_from(init, "--init", config)
    if config is None:
        raise TrainError("give a preset (or resume from a checkpoint)")
    B = batch_size or config.batch_size
    if B < 1:
        raise TrainError(f"batch_size={B!r} is invalid: expected an integer >= 1")

    # --- data ----------------------------------------------------------------------------------
    trajectories = load_trajectories(data_dirs, dt=config.dt, frame_step=frame_step)
    train_trajs, val_trajs = split_trajectories(trajectories, val_fraction, split_seed)
    train_set = GNMDataset(train_trajs, config)
    val_set = GNMDataset(val_trajs, config)
    if len(train_set) == 0:
        raise TrainError(f"no training window in {', '.join(map(str, data_dirs))}: trajectories need more than "
                         f"K + H = {config.context_length + config.horizon} frames of forward motion "
                         f"({train_set.summary()})")
    data_summary = {
        "dirs": [str(d.resolve()) for d in data_dirs], "frame_step": frame_step, "val_fraction": val_fraction,
        "split_seed": split_seed,
        "trajectories": len(trajectories), "frames": train_set.num_frames + val_set.num_frames,
        "windows": len(train_set) + len(val_set),
        "dropped_backward_windows": train_set.dropped_backward + val_set.dropped_backward,
        "dropped_perturbed_windows": train_set.dropped_perturbed + val_set.dropped_perturbed,
        "train": train_set.summary(), "val": val_set.summary(),
        "val_trajectories": [t.name for t in val_trajs][:50],
    }
    emit(f"data: {len(trajectories)} trajectories ({len(train_trajs)} train / {len(val_trajs)} val), "
         f"{data_summary['frames']} frames, {len(train_set)} train / {len(val_set)} val windows, "
         f"{data_summary['dropped_backward_windows']} backward and {data_summary['dropped_perturbed_windows']} "
         f"perturbed windows dropped")

    # --- VAE -----------------------------------------------------------------------------------
    vae_info: dict[str, Any]
    vae_report = None
    torch.manual_seed(seed)
    if model is not None:
        adapter = model.vae
        vae_info = {"source": f"resumed checkpoint {resume.resolve()}" if resume is not None
                    else f"init checkpoint {Path(init).resolve()}"}
        prev_vae = (resumed_meta or init_meta).get("vae")
        if prev_vae:
            try:
                vae_info["parent"] = json.loads(prev_vae)
            except json.JSONDecodeError:
                pass
    elif vae is not None:
        adapter, vae_info = _get_vae(vae, config, dev)
        _check_vae_fits(adapter, config, "--vae")
    else:
        if config.name == "paper":
            emit("warning: the paper preset uses the pretrained SD AutoencoderKL (sd-vae-ft-ema); pass it as "
                 "--vae DIR (a local diffusers folder) rather than fitting an SD-size VAE from scratch")
        if vae_steps is None and vae_minutes is None:
            vae_steps = DEFAULT_VAE_STEPS
            if minutes is not None:
                vae_minutes = VAE_BUDGET_SHARE * minutes
        emit(f"vae: fitting a {config.vae.block_out_channels} AutoencoderKL on the training frames "
             f"({vae_steps if vae_steps is not None else 'no step limit'} steps"
             f"{f', at most {vae_minutes:.1f} min' if vae_minutes else ''})")
        train_frames = _vae_frames(train_trajs, config.image_size, VAE_MAX_FRAMES)
        val_frames = _vae_frames(val_trajs, config.image_size, VAE_VAL_FRAMES) if val_trajs else None
        try:  # auto: bf16 where the device runs it natively (a VAE step is convolutions, where it pays)
            vae_precision = resolve_precision(precision, dev)
        except ValueError as e:
            raise TrainError(f"--precision: {e}") from None
        adapter, vae_report = fit_vae(train_frames, config.vae, config.image_size, val_frames=val_frames,
                                      steps=vae_steps, minutes=vae_minutes, batch_size=vae_batch_size, seed=seed,
                                      device=dev, progress=progress, log=emit, precision=vae_precision)
        del train_frames, val_frames
        vae_info = {"source": "fitted", "precision": vae_precision, **vae_report.to_dict()}
    config = config.replace(vae=adapter.vae_config)

    # --- model, cache, optimizer ---------------------------------------------------------------
    if model is None:
        torch.manual_seed(seed)
        model = HydraModel(config, adapter)
    model = model.to(dev)
    t_cache = time.monotonic()
    cache = LatentCache.build(model.vae, trajectories, device=dev, batch_size=64, store=latent_store)
    train_set.attach_latents(cache)
    val_set.attach_latents(cache)
    emit(f"latent cache: {len(cache)} frames encoded in {time.monotonic() - t_cache:.1f} s "
         f"({cache.latents.numel() * cache.latents.element_size() / 2**20:.1f} MiB on {dev})")
    if resume is None and init is None:  # a resumed or warm-started model keeps the statistics it trained with
        fit_target_statistics(model, train_set)
    recentred: dict[str, float] | None = None
    if recentre_image_codes:
        recentred = recentre_image_codebook(model, train_set, B, dev, seed=seed)
        config = model.config
        emit(f"image codebook refitted on centred intents: perplexity {recentred['perplexity_before']:.1f} -> "
             f"{recentred['perplexity_after']:.1f}, mean-intent share {recentred['mean_share']:.3f}, "
             f"{int(recentred['intents'])} intents")
    target_stats = {name: {"mean": [round(v, 6) for v in t.mean.tolist()], "std": [round(v, 6) for v in t.std.tolist()]}
                    for name, t in (("pose_deltas", model.pose_target), ("actions", model.action_target))}
    emit(f"target statistics: {json.dumps(target_stats)}")

    optimizer = build_optimizer(model)
    base_lr = lr if lr is not None else config.learning_rate
    start_step = int(resumed_meta.get("steps", "0") or 0) if resume is not None else 0
    samples_seen = int(resumed_meta.get("samples_seen", "0") or 0) if resume is not None else 0
    loss_gen = torch.Generator().manual_seed(seed)
    optimizer_restored = False
    if resume is not None:
        opath = optimizer_path(resume)
        if opath.exists():
            ometa, extra = load_optimizer_state(optimizer, model, opath)
            if ometa.get("steps") != resumed_meta.get("steps"):
                emit(f"warning: {opath} is from step {ometa.get('steps')}, the checkpoint from step "
                     f"{resumed_meta.get('steps')}; starting with a fresh optimizer state")
                optimizer = build_optimizer(model)
            else:
                optimizer_restored = True
                if "rng.loss_generator" in extra:
                    loss_gen.set_state(extra["rng.loss_generator"])
                if "rng.torch" in extra:
                    torch.set_rng_state(extra["rng.torch"])
                if "rng.cuda" in extra and dev.type == "cuda":
                    torch.cuda.set_rng_state(extra["rng.cuda"])
        else:
            emit(f"note: no optimizer state beside {resume} ({opath.name}); AdamW starts fresh")
        if not optimizer_restored:
            torch.manual_seed(seed + start_step)
            loss_gen.manual_seed(seed + start_step)
    total_steps = start_step + steps if steps is not None else None
    accum = max(1, config.grad_accum_steps)
    try:
        # auto trains the model in fp32 on a CPU: bf16 autocast ran a small-p4 step at 0.87x on an
        # AMX Xeon (the casts outweigh the faster matmuls at these widths); CUDA takes bf16 where it has it.
        prec = resolve_precision("fp32" if precision == "auto" and dev.type == "cpu" else precision, dev)
    except ValueError as e:
        raise TrainError(f"--precision: {e}") from None
    autocast = autocast_context(prec, dev)
    if schedule_epochs is None:
        if resume is not None and resumed_meta.get("schedule_epochs"):
            schedule_epochs = float(resumed_meta["schedule_epochs"])
        elif total_steps:  # (a 0-step run, e.g. a VAE fit only, keeps the config's layout)
            schedule_epochs = total_steps * B * accum / len(train_set)
        else:
            schedule_epochs = float(config.epochs)
    # The curriculum runs on a clock that reaches the config's last epoch at the schedule's end, so
    # its warm-up completes in a run of any length (3 epochs of a 60-epoch schedule never left it).
    curriculum_scale = config.epochs / schedule_epochs
    emit(f"precision {prec}; curriculum laid out over {schedule_epochs:.3g} epochs (warm-up done at epoch "
         f"{config.curriculum_warmup_epochs / curriculum_scale:.3g})")
    sampler = _Sampler(len(train_set), seed)
    val_windows = (torch.linspace(0, len(val_set) - 1, min(len(val_set), VAL_BATCHES * B)).round().long()
                   if len(val_set) else torch.zeros(0, dtype=torch.long))

    step = start_step
    running: dict[str, float] = {}
    val_history: list[dict[str, Any]] = []
    train_history: list[dict[str, Any]] = []
    val_losses: dict[str, float] | None = None

    def validate() -> None:
        nonlocal val_losses
        if len(val_windows):
            val_losses = _validate(model, val_set, val_windows, B, dev)
            val_history.append({"step": step, "losses": val_losses})

    prev_wall = float(resumed_meta.get("wall_time_s", "0") or 0) if resume is not None else 0.0

    def metadata(interrupted: bool) -> dict[str, str]:
        run_wall = time.monotonic() - t_start
        this = _reproduce_command(config, data_dirs, out, step - start_step, seed, B, frame_step, dev, resume,
                                  vae, vae_report, schedule, warmup_steps, lr, val_fraction, split_seed,
                                  prec, schedule_epochs, init, recentre_image_codes)
        parent = resumed_meta.get("reproduce") if resume is not None else init_meta.get("reproduce")
        meta = {
            "trained": "true", "preset": config.name,
            "command": command or f"(python API) {this}",
            "reproduce": f"{parent} && {this}" if parent else this,
            "seed": str(seed), "data": json.dumps(data_summary, sort_keys=True),
            "val_losses": json.dumps(val_losses, sort_keys=True),
            "train_losses": json.dumps(running, sort_keys=True),
            "steps": str(step), "samples_seen": str(samples_seen),
            "epochs": f"{samples_seen / len(train_set):.6g}",
            "schedule_epochs": f"{schedule_epochs:.9g}", "precision": prec,
            "wall_time_s": f"{prev_wall + run_wall:.3f}", "run_wall_time_s": f"{run_wall:.3f}",
            "vae": json.dumps(vae_info, sort_keys=True),
            "target_statistics": json.dumps(target_stats, sort_keys=True),
            "optimizer": json.dumps({"name": "AdamW", "lr": base_lr, "weight_decay": config.weight_decay,
                                     "schedule": schedule, "warmup_steps": warmup_steps,
                                     "total_steps": total_steps, "batch_size": B, "grad_accum_steps": accum,
                                     "grad_clip": config.grad_clip}, sort_keys=True),
            "device": dev.type, "torch": torch.__version__,
        }
        if resume is not None:
            meta["resumed_from"] = str(Path(resume).resolve())
        if init is not None:
            meta["init_from"] = str(Path(init).resolve())
        if recentred is not None:
            meta["recentred_image_codes"] = json.dumps(recentred, sort_keys=True)
        if interrupted:
            meta["interrupted"] = "true"
        return meta

    def save(interrupted: bool = False) -> None:
        meta = metadata(interrupted)
        extra = {"rng.loss_generator": loss_gen.get_state(), "rng.torch": torch.get_rng_state()}
        if dev.type == "cuda":
            extra["rng.cuda"] = torch.cuda.get_rng_state()
        # Optimizer first, checkpoint second: a checkpoint never points at an older optimizer file.
        save_optimizer_state(optimizer, model, optimizer_path(out),
                             metadata={"steps": meta["steps"], "samples_seen": meta["samples_seen"]},
                             extra_tensors=extra)
        _save_checkpoint(model, out, meta)

    validate()
    if val_losses is not None:
        emit(f"step {step}: val loss {val_losses['loss']:.4f}")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps, initial=0, desc="hydra-train", unit="step", dynamic_ncols=True)
    last_ckpt = time.monotonic()
    interrupted = False
    t_loop = time.monotonic()
    start_samples = samples_seen
    try:
        while (total_steps is None or step < total_steps) and time.monotonic() < deadline:
            epoch = 1.0 + samples_seen / len(train_set) * curriculum_scale  # the curriculum's epoch
            for group in optimizer.param_groups:
                group["lr"] = base_lr * lr_factor(step, warmup_steps=warmup_steps, schedule=schedule,
                                                  total_steps=total_steps)
            if accum == 1:
                batch = train_set.batch(sampler.indices(samples_seen, B), device=dev)
                losses = optimizer_step(model, optimizer, batch, epoch=epoch, generator=loss_gen, autocast=autocast)
                samples_seen += B
            else:
                losses = _accumulated_step(model, optimizer, train_set, sampler, samples_seen, B, accum, epoch,
                                           loss_gen, dev, autocast)
                samples_seen += B * accum
            step += 1
            if not math.isfinite(losses["loss"]):
                raise TrainError(f"step {step}: the training loss is {losses['loss']} (diverged); lower the "
                                 f"learning rate or check the data")
            for k, v in losses.items():
                if k == "target_horizon":
                    continue
                running[k] = v if k not in running else 0.9 * running[k] + 0.1 * v
            train_history.append({"step": step, "loss": losses["loss"]})
            if step % val_every == 0:
                validate()
                if val_losses is not None:  # a line per validation: the run's log (bars are off in the background)
                    rate = (samples_seen - start_samples) / max(time.monotonic() - t_loop, 1e-9)
                    emit(f"step {step}: {samples_seen} samples, {rate:.1f} samples/s; val "
                         + ", ".join(f"{k} {v:.4g}" for k, v in val_losses.items()))
            if bar is not None:
                post = {"loss": f"{running['loss']:.3f}", "img": f"{running['flow_image']:.3f}",
                        "pose": f"{running['flow_pose']:.3f}", "act": f"{running['flow_action']:.3f}"}
                if val_losses is not None:
                    post["val"] = f"{val_losses['loss']:.3f}"
                bar.set_postfix(post, refresh=False)
                bar.update(1)
            if time.monotonic() - last_ckpt >= 60.0 * checkpoint_minutes:
                save()
                last_ckpt = time.monotonic()
    except KeyboardInterrupt:
        interrupted = True
        emit(f"interrupted at step {step}: saving {out}")
    finally:
        if bar is not None:
            bar.close()
    loop_s = time.monotonic() - t_loop
    if not val_history or val_history[-1]["step"] != step:
        validate()
    save(interrupted)
    meta = metadata(interrupted)
    sps = (step - start_step) / loop_s if loop_s > 0 else 0.0
    emit(f"wrote {out} at step {step} ({step - start_step} steps this run, {sps:.3f} steps/s at batch {B}); "
         f"val loss {val_losses['loss']:.4f}" if val_losses else f"wrote {out} at step {step}")
    return TrainResult(checkpoint=out, steps=step, start_step=start_step, samples_seen=samples_seen,
                       val_losses=val_losses, train_losses=dict(running), val_history=val_history,
                       train_history=train_history, optimizer_restored=optimizer_restored, interrupted=interrupted,
                       wall_time_s=time.monotonic() - t_start, data=data_summary, vae=vae_info,
                       steps_per_second=sps, metadata=meta)


def fit_target_statistics(model: HydraModel, dataset: GNMDataset, max_windows: int = 20000) -> None:
    """Fit the model's pose-delta and action standardisation (see ``model.normalizer``) on up
    to ``max_windows`` evenly spaced training windows' future steps."""
    if len(dataset) == 0:
        raise TrainError("no training windows to fit the target statistics on")
    idx = torch.linspace(0, len(dataset) - 1, min(len(dataset), max_windows)).round().long()
    k = dataset.kinematics(idx)  # poses/actions only: no latents gathered
    model.pose_target.fit(poses_to_deltas(k["fut_poses"]).reshape(-1, 3))  # (n*H, 3)
    model.action_target.fit(k["fut_actions"].reshape(-1, 2))  # (n*H, 2)


def _accumulated_step(model: HydraModel, optimizer: torch.optim.Optimizer, dataset: GNMDataset, sampler: _Sampler,
                      samples_seen: int, B: int, accum: int, epoch: float, generator: torch.Generator,
                      device: torch.device, autocast=contextlib.nullcontext) -> dict[str, float]:
    """optimizer_step over ``accum`` micro-batches (the paper's 8 x 32): mean of the gradients."""
    model.train()
    optimizer.zero_grad(set_to_none=True)
    sums: dict[str, float] = {}
    for i in range(accum):
        batch = dataset.batch(sampler.indices(samples_seen + i * B, B), device=device)
        with autocast():
            losses = compute_losses(model, batch, epoch=epoch, generator=generator)
        (losses["loss"] / accum).backward()
        for k, v in losses.items():
            sums[k] = sums.get(k, 0.0) + float(v.detach()) / accum
    torch.nn.utils.clip_grad_norm_([p for p in model.parameters() if p.requires_grad], model.config.grad_clip)
    optimizer.step()
    return sums


def _default_log(progress: bool) -> Callable[[str], None]:
    def emit(message: str) -> None:
        if progress:
            try:
                from tqdm import tqdm

                tqdm.write(f"hydra-train: {message}", file=sys.stderr)
                return
            except ImportError:
                pass
        log_.info(message)

    return emit


def _reproduce_command(config: HydraConfig, data_dirs: Sequence[Path], out: Path, steps: int, seed: int, B: int,
                       frame_step: int, device: torch.device, resume: Any, vae: Any, vae_report: Any, schedule: str,
                       warmup_steps: int, lr: float | None, val_fraction: float, split_seed: int,
                       precision: str = "fp32", schedule_epochs: float | None = None, init: Any = None,
                       recentre_image_codes: bool = False) -> str:
    parts = ["hydra-train", "--data", *[str(d.resolve()) for d in data_dirs], "--preset", config.name,
             "--out", str(out.resolve()), "--steps", str(steps), "--seed", str(seed), "--batch-size", str(B),
             "--frame-step", str(frame_step), "--device", device.type, "--lr-schedule", schedule,
             "--warmup-steps", str(warmup_steps), "--precision", precision]
    if schedule_epochs is not None:
        parts += ["--schedule-epochs", f"{schedule_epochs:.9g}"]
    if lr is not None:
        parts += ["--lr", repr(float(lr))]
    if val_fraction != 0.1:
        parts += ["--val-fraction", repr(float(val_fraction))]
    if split_seed != 0:
        parts += ["--split-seed", str(split_seed)]
    if resume is not None:
        parts += ["--resume", str(Path(resume).resolve())]
    elif init is not None:
        parts += ["--init", str(Path(init).resolve())]
        if recentre_image_codes:
            parts += ["--recentre-image-codes"]
    elif vae_report is not None:
        parts += ["--vae-steps", str(vae_report.steps), "--vae-batch-size", str(vae_report.batch_size)]
    elif isinstance(vae, (str, os.PathLike)):
        parts += ["--vae", str(Path(vae).resolve())]
    preset = PRESETS.get(config.name)
    started = resume is not None or init is not None  # the checkpoint's config: its parent's reproduce made it
    if preset is not None and not started:
        # --set (hydra-train's parse_overrides) for every field that differs from the preset; the vae
        # is the fitted or given VAE's, which the rest of the command rebuilds.
        base = preset.to_dict()
        changed = [f"{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in config.to_dict().items()
                   if k != "vae" and v != base[k]]
        if changed:
            parts += ["--set", *changed]
    text = shlex.join(parts)
    if preset is None or (started and dataclasses.replace(preset, vae=config.vae) != config):
        text += "  # NOTE: the model config differs from the preset; see model_config"
    if isinstance(vae, VAEAdapter):
        text += "  # NOTE: the VAE was passed in from Python"
    return text
