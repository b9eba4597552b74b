"""Train Hydra on GNM-format data: :func:`train` runs one :class:`~.config.TrainConfig` through
its stages (data, VAE, latent cache, model, optimizer and resume, the loop, checkpoints) and
writes a checkpoint with its provenance, from which a later run resumes exactly. Under torchrun
each process trains its share of every step (.step) and rank 0 writes. docs/training.md describes
the stages, the checkpoint metadata, the resume contract and the several-process run.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..model.checkpoint import (
    load_checkpoint,
    read_checkpoint_metadata,
    redact_paths,
    save_checkpoint,
)
from ..model.config import PRESETS, HydraConfig
from ..model.geometry import poses_to_deltas
from ..model.hydra import HydraModel
from ..model.loading import resolve_device
from ..model.precision import autocast_context, resolve_precision
from ..model.vae import VAEAdapter
from ..model.vq import VectorQuantizer
from . import distributed
from .config import AUTO_RESUME, TrainConfig, TrainError
from .distributed import World
from .gnm import (
    GNMDataset,
    LatentCache,
    Trajectory,
    load_frames,
    load_trajectories,
    split_trajectories,
)
from .objective import build_optimizer, compute_losses
from .optimizer_state import load_optimizer_state, optimizer_path, save_optimizer_state
from .provenance import (
    DATA_ROOT,
    RUNS_ROOT,
    dataset_refs,
    digest_of,
    file_ref,
    in_root,
    portable_command,
)
from .step import Share, Stepper, wrap
from .vae_fit import VAEFitReport, fit_vae

__all__ = [
    "DEFAULT_VAE_STEPS",
    "TrainConfig",
    "TrainError",
    "TrainResult",
    "load_optimizer_state",
    "lr_factor",
    "optimizer_path",
    "resolve_device",
    "save_optimizer_state",
    "train",
]

log_ = logging.getLogger(__name__)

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


def _given_vae(vae: Any, config: HydraConfig, device: torch.device) -> tuple[VAEAdapter, dict[str, Any]]:
    """A VAEAdapter from an adapter, a hydra-nav checkpoint or a diffusers folder."""
    if isinstance(vae, VAEAdapter):
        return vae, {"source": "given"}
    path = Path(vae)
    if path.is_dir():
        try:
            adapter = VAEAdapter.from_folder(path, config_fallback=config.vae, image_size=config.image_size)
        except ValueError as e:
            raise TrainError(f"--vae {str(path)!r}: {e}") from None
        return adapter, {"source": f"diffusers folder {in_root(path, RUNS_ROOT)}", "digest": digest_of(path)}
    if not path.exists():
        raise TrainError(f"--vae {str(path)!r}: no such file or directory")
    try:
        adapter = load_checkpoint(path).vae
    except ValueError as e:
        raise TrainError(f"--vae {str(path)!r}: {e}") from None
    return adapter, {"source": f"checkpoint {in_root(path, RUNS_ROOT)}", "digest": digest_of(path)}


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


def fit_target_statistics(model: HydraModel, dataset: GNMDataset, max_windows: int = 20000) -> None:
    """Fit the model's pose-delta and action standardisation (see ``model.normalizer``) on up
    to ``max_windows`` evenly spaced training windows' future steps."""
    if len(dataset) == 0:
        raise TrainError("no training windows to fit the target statistics on")
    idx = torch.linspace(0, len(dataset) - 1, min(len(dataset), max_windows)).round().long()
    k = dataset.kinematics(idx)  # poses/actions only: no latents gathered
    model.pose_target.fit(poses_to_deltas(k["fut_poses"]).reshape(-1, 3))  # (n*H, 3)
    model.action_target.fit(k["fut_actions"].reshape(-1, 2))  # (n*H, 2)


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


# --- what the stages hand on -----------------------------------------------------------------------
@dataclass
class _Origin:
    """The checkpoint this run resumes or starts from; no model = a fresh one."""
    config: HydraConfig  # the given one, or the checkpoint's
    model: HydraModel | None = None
    resumed: dict[str, str] = field(default_factory=dict)  # the resumed checkpoint's metadata
    auto: bool = False  # resumed by --resume auto: continue to the step the parent aimed for
    init: dict[str, str] = field(default_factory=dict)  # the init checkpoint's metadata
    # The resumed or init checkpoint as {"name", "digest"}, taken before this run can overwrite it.
    ref: dict[str, str] = field(default_factory=dict)

    @property
    def parent(self) -> dict[str, str]:
        return self.resumed or self.init


@dataclass
class _Data:
    trajectories: list[Trajectory]
    train_trajs: list[Trajectory]
    val_trajs: list[Trajectory]
    train_set: GNMDataset
    val_set: GNMDataset
    summary: dict[str, Any]  # the checkpoint's "data"


@dataclass
class _VAE:
    adapter: VAEAdapter
    info: dict[str, Any]  # the checkpoint's "vae"
    report: VAEFitReport | None = None  # when fitted here


@dataclass(frozen=True)
class _Schedule:
    """How the run steps: its length, learning rate, precision and curriculum layout."""
    base_lr: float
    total_steps: int | None  # None: bounded by minutes only
    accum: int  # micro-batches per optimizer step
    share: Share  # this process's share of each step's samples
    precision: str  # resolved: fp32 or bf16
    autocast: Any  # a context manager factory for the model calls
    schedule_epochs: float
    # The curriculum runs on a clock that reaches the config's last epoch at the schedule's end, so
    # its warm-up completes in a run of any length (3 epochs of a 60-epoch schedule never left it).
    curriculum_scale: float


@dataclass
class _Run:
    """One run's settings as resolved (config, preset, resumed checkpoint) and the state that the
    loop advances and each checkpoint records."""
    cfg: TrainConfig
    config: HydraConfig  # the model's config, with its VAE's
    device: torch.device
    batch_size: int  # per process and micro-batch
    world: World
    t_start: float
    data: _Data
    origin: _Origin
    vae: _VAE
    model: HydraModel
    target_stats: dict[str, Any]
    recentred: dict[str, float] | None
    optimizer: torch.optim.Optimizer
    stepper: Stepper
    start_step: int
    samples_seen: int
    optimizer_restored: bool
    schedule: _Schedule
    step: int = 0
    running: dict[str, float] = field(default_factory=dict)  # exponential averages of the loss terms
    val_history: list[dict[str, Any]] = field(default_factory=list)
    train_history: list[dict[str, Any]] = field(default_factory=list)
    val_losses: dict[str, float] | None = None


# --- stages ----------------------------------------------------------------------------------------
def _load_origin(cfg: TrainConfig) -> _Origin:
    """The resumed or init checkpoint's model, metadata and config (TrainConfig makes them exclusive)."""
    origin = _Origin(config=cfg.model_config)
    if cfg.resume is not None:
        origin.model, origin.resumed, origin.config = _start_from(cfg.resume, "--resume", origin.config)
        origin.ref = file_ref(cfg.resume)
    if cfg.init is not None:
        origin.model, origin.init, origin.config = _start_from(cfg.init, "--init", origin.config)
        origin.ref = file_ref(cfg.init)
        if cfg.objective:
            try:
                origin.config = origin.config.replace(**cfg.objective)
            except ValueError as e:
                raise TrainError(f"--set: {e}") from None
            origin.model.config = origin.config
    return origin


def _load_data(cfg: TrainConfig, config: HydraConfig, emit: Callable[[str], None]) -> _Data:
    """Every trajectory, split by trajectory, as training and validation windows."""
    trajectories = load_trajectories(cfg.data_dirs, dt=config.dt, frame_step=cfg.frame_step)
    train_trajs, val_trajs = split_trajectories(trajectories, cfg.val_fraction, cfg.split_seed)
    train_set = GNMDataset(train_trajs, config)
    val_set = GNMDataset(val_trajs, config)
    if len(train_set) == 0:
        raise TrainError(f"no training window in {', '.join(map(str, cfg.data_dirs))}: trajectories need more than "
                         f"K + H = {config.context_length + config.horizon} frames of forward motion "
                         f"({train_set.summary()})")
    summary = {
        "dirs": dataset_refs(cfg.data_dirs, trajectories), "frame_step": cfg.frame_step,
        "val_fraction": cfg.val_fraction, "split_seed": cfg.split_seed,
        "trajectories": len(trajectories), "frames": train_set.num_frames + val_set.num_frames,
        "windows": len(train_set) + len(val_set),
        "dropped_backward_windows": train_set.dropped_backward + val_set.dropped_backward,
        "dropped_perturbed_windows": train_set.dropped_perturbed + val_set.dropped_perturbed,
        "train": train_set.summary(), "val": val_set.summary(),
        "val_trajectories": [t.name for t in val_trajs][:50],
    }
    emit(f"data: {len(trajectories)} trajectories ({len(train_trajs)} train / {len(val_trajs)} val), "
         f"{summary['frames']} frames, {len(train_set)} train / {len(val_set)} val windows, "
         f"{summary['dropped_backward_windows']} backward and {summary['dropped_perturbed_windows']} "
         f"perturbed windows dropped")
    return _Data(trajectories, train_trajs, val_trajs, train_set, val_set, summary)


def _check_resumed_data(origin: _Origin, data: _Data, emit: Callable[[str], None]) -> None:
    """Warn when a resumed run reads other data than its parent did: the batches it draws then
    differ from the uninterrupted run's. Resuming reads the data named on the command line, never
    the checkpoint's record of it (which, before digests, held paths: nothing to compare)."""
    try:
        parent = json.loads(origin.resumed.get("data") or "{}").get("dirs")
    except (ValueError, AttributeError, RecursionError):
        return
    if not isinstance(parent, list) or not all(isinstance(d, dict) and "digest" in d for d in parent):
        return
    ours = data.summary["dirs"]
    if [d["digest"] for d in parent] != [d["digest"] for d in ours]:
        emit(f"warning: the data differs from the resumed checkpoint's ({', '.join(d.get('name', '?') for d in parent)}"
             f" then, {', '.join(d['name'] for d in ours)} now, by digest); the run continues on the data given, "
             f"with other batches than an uninterrupted run would draw")


def _check_resumed_batch(origin: _Origin, share: Share, emit: Callable[[str], None]) -> None:
    """Warn when the global batch differs from the resumed checkpoint's. A resume with the same
    global batch continues the curve at any world size; another one is allowed (a single process
    could always resume with another --batch-size, and a larger batch on more GPUs is a choice),
    continuing the data order but not the uninterrupted run's curve."""
    meta = origin.resumed
    try:
        if meta.get("global_batch"):
            parent = int(meta["global_batch"])
        else:  # written by one process: its batch x accumulation
            opt = json.loads(meta.get("optimizer") or "{}")
            parent = int(opt["batch_size"]) * int(opt.get("grad_accum_steps", 1))
    except (ValueError, KeyError, TypeError, AttributeError, RecursionError):
        return
    G = share.global_batch
    if parent == G:
        return
    per = share.world.size * share.accum
    hint = f"; --batch-size {parent // per} keeps it" if parent % per == 0 else ""
    emit(f"warning: global batch {G}, the resumed checkpoint's was {parent}: the run continues the data order at "
         f"sample {meta.get('samples_seen', '0')}, but not the curve of an uninterrupted run{hint}")


def _load_vae(cfg: TrainConfig, config: HydraConfig, origin: _Origin, data: _Data, dev: torch.device,
              emit: Callable[[str], None], progress: bool) -> _VAE:
    """The frozen VAE: the starting checkpoint's, the given one, or one fitted on the training frames."""
    torch.manual_seed(cfg.seed)
    if origin.model is not None:
        info: dict[str, Any] = {"source": f"resumed checkpoint {in_root(cfg.resume, RUNS_ROOT)}"
                                if cfg.resume is not None else f"init checkpoint {in_root(cfg.init, RUNS_ROOT)}",
                                "digest": origin.ref["digest"]}
        if origin.parent.get("vae"):
            try:  # a parent whose metadata holds absolute paths passes none on
                info["parent"] = json.loads(redact_paths(origin.parent["vae"]))
            except (json.JSONDecodeError, RecursionError):
                pass
        return _VAE(origin.model.vae, info)
    if cfg.vae is not None:
        adapter, info = _given_vae(cfg.vae, config, dev)
        _check_vae_fits(adapter, config, "--vae")
        return _VAE(adapter, info)
    if config.name == "paper":
        emit("warning: the paper preset uses the pretrained SD AutoencoderKL (sd-vae-ft-ema); pass it as "
             "--vae DIR (a local diffusers folder) rather than fitting an SD-size VAE from scratch")
    vae_steps, vae_minutes = cfg.vae_steps, cfg.vae_minutes
    if vae_steps is None and vae_minutes is None:
        vae_steps = DEFAULT_VAE_STEPS
        if cfg.minutes is not None:
            vae_minutes = VAE_BUDGET_SHARE * cfg.minutes
    emit(f"vae: fitting a {config.vae.block_out_channels} AutoencoderKL on the training frames "
         f"({vae_steps if vae_steps is not None else 'no step limit'} steps"
         f"{f', at most {vae_minutes:.1f} min' if vae_minutes else ''})")
    W = distributed.world().size
    if cfg.vae_batch_size % W:
        raise TrainError(f"vae_batch_size={cfg.vae_batch_size} is invalid: expected a multiple of the {W} processes "
                         "(each fits the VAE on an equal share of every batch)")
    train_frames = _vae_frames(data.train_trajs, config.image_size, VAE_MAX_FRAMES)
    val_frames = _vae_frames(data.val_trajs, config.image_size, VAE_VAL_FRAMES) if data.val_trajs else None
    try:  # auto: bf16 where the device runs it natively (a VAE step is convolutions, where it pays)
        precision = resolve_precision(cfg.precision, dev)
    except ValueError as e:
        raise TrainError(f"--precision: {e}") from None
    adapter, report = fit_vae(train_frames, config.vae, config.image_size, val_frames=val_frames,
                              steps=vae_steps, minutes=vae_minutes, batch_size=cfg.vae_batch_size, seed=cfg.seed,
                              device=dev, progress=progress, log=emit, precision=precision)
    del train_frames, val_frames
    return _VAE(adapter, {"source": "fitted", "precision": precision, **report.to_dict()}, report)


def _attach_latent_cache(model: HydraModel, data: _Data, dev: torch.device, store: Any,
                         emit: Callable[[str], None]) -> None:
    """Encode every frame once (or read it from ``store``), so the loop never runs the VAE."""
    t_cache = time.monotonic()
    cache = LatentCache.build(model.vae, data.trajectories, device=dev, batch_size=64, store=store)
    data.train_set.attach_latents(cache)
    data.val_set.attach_latents(cache)
    emit(f"latent cache: {len(cache)} frames encoded in {time.monotonic() - t_cache:.1f} s "
         f"({cache.latents.numel() * cache.latents.element_size() / 2**20:.1f} MiB on {dev})")


def _prepare_model(cfg: TrainConfig, config: HydraConfig, origin: _Origin, vae: _VAE, data: _Data,
                   dev: torch.device, batch_size: int, emit: Callable[[str], None]
                   ) -> tuple[HydraModel, dict[str, Any], dict[str, float] | None]:
    """The model on ``dev`` with its latent cache and target statistics: (model, target
    statistics, recentring report)."""
    model = origin.model
    if model is None:
        torch.manual_seed(cfg.seed)
        model = HydraModel(config, vae.adapter)
    model = model.to(dev)
    _attach_latent_cache(model, data, dev, cfg.latent_store, emit)
    if origin.model is None:  # a resumed or warm-started model keeps the statistics it trained with
        fit_target_statistics(model, data.train_set)
    recentred: dict[str, float] | None = None
    if cfg.recentre_image_codes:
        recentred = recentre_image_codebook(model, data.train_set, batch_size, dev, seed=cfg.seed)
        emit(f"image codebook refitted on centred intents: perplexity {recentred['perplexity_before']:.1f} -> "
             f"{recentred['perplexity_after']:.1f}, mean-intent share {recentred['mean_share']:.3f}, "
             f"{int(recentred['intents'])} intents")
    target_stats = {name: {"mean": [round(v, 6) for v in t.mean.tolist()], "std": [round(v, 6) for v in t.std.tolist()]}
                    for name, t in (("pose_deltas", model.pose_target), ("actions", model.action_target))}
    emit(f"target statistics: {json.dumps(target_stats)}")
    return model, target_stats, recentred


def _restore_optimizer(cfg: TrainConfig, origin: _Origin, model: HydraModel, dev: torch.device,
                       emit: Callable[[str], None]) -> tuple[torch.optim.Optimizer, bool]:
    """AdamW over ``model``: with resume, restored from the optimizer file beside the checkpoint
    (with torch's RNG state, which the VQ's dead-code restarts draw from) when it is from the same
    step. The loss's noise needs no state (.noise); an ``rng.loss_generator`` in files written
    before is ignored. Returns (optimizer, whether the state was restored)."""
    optimizer = build_optimizer(model)
    if cfg.resume is None:
        return optimizer, False
    restored = False
    opath = optimizer_path(cfg.resume)
    if opath.exists():
        ometa, extra = load_optimizer_state(optimizer, model, opath)
        if ometa.get("steps") != origin.resumed.get("steps"):
            emit(f"warning: {opath} is from step {ometa.get('steps')}, the checkpoint from step "
                 f"{origin.resumed.get('steps')}; starting with a fresh optimizer state")
            optimizer = build_optimizer(model)
        else:
            restored = True
            if "rng.torch" in extra:
                torch.set_rng_state(extra["rng.torch"])
            if "rng.cuda" in extra and dev.type == "cuda":
                torch.cuda.set_rng_state(extra["rng.cuda"])
    else:
        emit(f"note: no optimizer state beside {cfg.resume} ({opath.name}); AdamW starts fresh")
    if not restored:
        start_step = int(origin.resumed.get("steps", "0") or 0)
        torch.manual_seed(cfg.seed + start_step)
    return optimizer, restored


def _plan_schedule(cfg: TrainConfig, config: HydraConfig, origin: _Origin, start_step: int, batch_size: int,
                   world: World, train_windows: int, dev: torch.device, emit: Callable[[str], None]) -> _Schedule:
    """The run's length, learning rate, precision, this process's share of the steps and the
    curriculum layout (resumed: the parent's)."""
    total_steps = start_step + cfg.steps if cfg.steps is not None else None
    if origin.auto and origin.resumed.get("target_steps"):  # the interrupted attempt's end
        total_steps = int(origin.resumed["target_steps"])
    accum = max(1, config.grad_accum_steps)
    share = Share(batch_size, world, accum)
    G, W = share.global_batch, share.world.size
    emit(f"global batch {G} = {share.batch_size} per rank x {W} ranks x {accum} accumulation")
    if cfg.resume is not None:
        _check_resumed_batch(origin, share, emit)
    try:
        # auto trains the model in fp32 on a CPU: bf16 autocast ran a small-p4 step at 0.87x on an
        # AMX Xeon (the casts outweigh the faster matmuls at these widths); CUDA takes bf16 where it has it.
        precision = resolve_precision("fp32" if cfg.precision == "auto" and dev.type == "cpu" else cfg.precision, dev)
    except ValueError as e:
        raise TrainError(f"--precision: {e}") from None
    schedule_epochs = cfg.schedule_epochs
    if schedule_epochs is None:
        if cfg.resume is not None and origin.resumed.get("schedule_epochs"):
            schedule_epochs = float(origin.resumed["schedule_epochs"])
        elif total_steps:  # (a 0-step run, e.g. a VAE fit only, keeps the config's layout)
            schedule_epochs = total_steps * G / train_windows
        else:
            schedule_epochs = float(config.epochs)
    curriculum_scale = config.epochs / schedule_epochs
    emit(f"precision {precision}; curriculum laid out over {schedule_epochs:.3g} epochs (warm-up done at epoch "
         f"{config.curriculum_warmup_epochs / curriculum_scale:.3g})")
    return _Schedule(base_lr=cfg.lr if cfg.lr is not None else config.learning_rate, total_steps=total_steps,
                     accum=accum, share=share, precision=precision, autocast=autocast_context(precision, dev),
                     schedule_epochs=schedule_epochs, curriculum_scale=curriculum_scale)


def _validate_now(run: _Run, windows: torch.Tensor) -> None:
    """Rank 0 validates, in batches of the micro-batch over all processes (B x W): the windows and
    draws of one process at batch B x W, so the curve continues when a resume changes W."""
    if len(windows) and run.world.is_main:
        run.val_losses = _validate(run.model, run.data.val_set, windows, run.schedule.share.micro_batch, run.device)
        run.val_history.append({"step": run.step, "losses": run.val_losses})


def _train_step(run: _Run) -> None:
    """One optimizer step (``accum`` micro-batches on every process) at the run's position in the data order."""
    plan = run.schedule
    epoch = 1.0 + run.samples_seen / len(run.data.train_set) * plan.curriculum_scale  # the curriculum's epoch
    for group in run.optimizer.param_groups:
        group["lr"] = plan.base_lr * lr_factor(run.step, warmup_steps=run.cfg.warmup_steps, schedule=run.cfg.schedule,
                                               total_steps=plan.total_steps)
    losses = run.stepper.step(run.step, run.samples_seen, epoch)
    run.samples_seen += plan.share.global_batch
    run.step += 1
    if not math.isfinite(losses["loss"]):
        raise TrainError(f"step {run.step}: the training loss is {losses['loss']} (diverged); lower the "
                         f"learning rate or check the data")
    for k, v in losses.items():
        if k == "target_horizon":
            continue
        run.running[k] = v if k not in run.running else 0.9 * run.running[k] + 0.1 * v
    run.train_history.append({"step": run.step, "loss": losses["loss"]})


def _go_on(run: _Run, deadline: float) -> tuple[bool, bool]:
    """(another step?, stopped by a signal?), decided together by every process: one reaching
    the deadline, or asked by a signal to stop, stops them all at the same step."""
    total = run.schedule.total_steps
    if total is not None and run.step >= total:
        return False, False
    late, stop = time.monotonic() >= deadline, distributed.stop_requested()
    if run.world.distributed:
        late, stop = distributed.any_rank(late, stop)
    return not (late or stop), stop


def _loop(run: _Run, emit: Callable[[str], None], progress: bool) -> tuple[bool, float]:
    """Train until the step count or the deadline (or Ctrl-C, or a signal to several processes),
    validating every ``val_every`` steps and checkpointing every ``checkpoint_minutes``.
    Returns (interrupted, loop seconds)."""
    cfg = run.cfg
    deadline = run.t_start + 60.0 * cfg.minutes if cfg.minutes is not None else math.inf
    val_set, micro = run.data.val_set, run.schedule.share.micro_batch
    val_windows = (torch.linspace(0, len(val_set) - 1, min(len(val_set), VAL_BATCHES * micro)).round().long()
                   if len(val_set) else torch.zeros(0, dtype=torch.long))
    _validate_now(run, val_windows)
    if run.val_losses is not None:
        emit(f"step {run.step}: val loss {run.val_losses['loss']:.4f}")
    bar = None
    if progress and run.world.is_main:
        from tqdm import tqdm

        total = run.schedule.total_steps
        bar = tqdm(total=None if total is None else total - run.step, initial=0, desc="hydra-train", unit="step",
                   dynamic_ncols=True)
    last_ckpt = time.monotonic()
    interrupted = False
    t_loop = time.monotonic()
    start_samples = run.samples_seen
    try:
        while True:
            more, interrupted = _go_on(run, deadline)
            if not more:
                break
            _train_step(run)
            if run.step % cfg.val_every == 0:
                _validate_now(run, val_windows)
                if run.val_losses is not None:  # a line per validation: the run's log (bars are off in the background)
                    rate = (run.samples_seen - start_samples) / max(time.monotonic() - t_loop, 1e-9)
                    emit(f"step {run.step}: {run.samples_seen} samples, {rate:.1f} samples/s; val "
                         + ", ".join(f"{k} {v:.4g}" for k, v in run.val_losses.items()))
            if bar is not None:
                post = {"loss": f"{run.running['loss']:.3f}", "img": f"{run.running['flow_image']:.3f}",
                        "pose": f"{run.running['flow_pose']:.3f}", "act": f"{run.running['flow_action']:.3f}"}
                if run.val_losses is not None:
                    post["val"] = f"{run.val_losses['loss']:.3f}"
                bar.set_postfix(post, refresh=False)
                bar.update(1)
            if time.monotonic() - last_ckpt >= 60.0 * cfg.checkpoint_minutes:
                _save(run)
                last_ckpt = time.monotonic()
    except KeyboardInterrupt:
        if run.world.distributed:  # (the signal handler of several processes never raises it)
            raise
        interrupted = True
    finally:
        if bar is not None:
            bar.close()
    if interrupted:
        emit(f"interrupted at step {run.step}: saving {cfg.out}")
    loop_s = time.monotonic() - t_loop
    if not run.val_history or run.val_history[-1]["step"] != run.step:
        _validate_now(run, val_windows)
    return interrupted, loop_s


# --- checkpoints -------------------------------------------------------------------------------------
def _run_metadata(run: _Run, interrupted: bool) -> dict[str, str]:
    """The checkpoint's metadata at the run's current step (docs/training.md lists the keys)."""
    cfg, origin, plan = run.cfg, run.origin, run.schedule
    run_wall = time.monotonic() - run.t_start
    this = _reproduce_command(cfg, run.config, run.step - run.start_step, run.batch_size, run.device, run.vae.report,
                              plan.precision, plan.schedule_epochs)
    if run.world.distributed:  # W processes on one node draw what W over several nodes do
        this = f"torchrun --nproc-per-node {run.world.size} --no-python {this}"
    parent = origin.resumed.get("reproduce") if cfg.resume is not None else origin.init.get("reproduce")
    parent = portable_command(parent) if parent else parent
    prev_wall = float(origin.resumed.get("wall_time_s", "0") or 0) if cfg.resume is not None else 0.0
    train_windows = len(run.data.train_set)
    meta = {
        "trained": "true", "preset": run.config.name,
        "command": portable_command(cfg.command) if cfg.command else f"(python API) {this}",
        "reproduce": f"{parent} && {this}" if parent else this,
        "seed": str(cfg.seed), "data": json.dumps(run.data.summary, sort_keys=True),
        "val_losses": json.dumps(run.val_losses, sort_keys=True),
        "train_losses": json.dumps(run.running, sort_keys=True),
        "steps": str(run.step), "samples_seen": str(run.samples_seen),
        "epochs": f"{run.samples_seen / train_windows:.6g}",
        "schedule_epochs": f"{plan.schedule_epochs:.9g}", "precision": plan.precision,
        "wall_time_s": f"{prev_wall + run_wall:.3f}", "run_wall_time_s": f"{run_wall:.3f}",
        "vae": json.dumps(run.vae.info, sort_keys=True),
        "target_statistics": json.dumps(run.target_stats, sort_keys=True),
        "optimizer": json.dumps({"name": "AdamW", "lr": plan.base_lr, "weight_decay": run.config.weight_decay,
                                 "schedule": cfg.schedule, "warmup_steps": cfg.warmup_steps,
                                 "total_steps": plan.total_steps, "batch_size": run.batch_size,
                                 "grad_accum_steps": plan.accum, "grad_clip": run.config.grad_clip}, sort_keys=True),
        "device": run.device.type, "torch": torch.__version__,
        "world_size": str(run.world.size), "global_batch": str(plan.share.global_batch),
    }
    if plan.total_steps is not None:  # what --resume auto continues to
        meta["target_steps"] = str(plan.total_steps)
    if cfg.resume is not None:
        meta["resumed_from"] = json.dumps(origin.ref, sort_keys=True)
    if cfg.init is not None:
        meta["init_from"] = json.dumps(origin.ref, sort_keys=True)
    if run.recentred is not None:
        meta["recentred_image_codes"] = json.dumps(run.recentred, sort_keys=True)
    if interrupted:
        meta["interrupted"] = "true"
    return meta


def _save(run: _Run, interrupted: bool = False) -> None:
    """The optimizer file (with the RNG state), then the checkpoint (both atomic); rank 0 only."""
    if not run.world.is_main:
        return
    meta = _run_metadata(run, interrupted)
    extra = {"rng.torch": torch.get_rng_state()}
    if run.device.type == "cuda":
        extra["rng.cuda"] = torch.cuda.get_rng_state()
    # Optimizer first, checkpoint second: a checkpoint never points at an older optimizer file.
    save_optimizer_state(run.optimizer, run.model, optimizer_path(run.cfg.out),
                         metadata={"steps": meta["steps"], "samples_seen": meta["samples_seen"]},
                         extra_tensors=extra)
    save_checkpoint(run.model, run.cfg.out, meta)


# --- the entry point -----------------------------------------------------------------------------
def train(config: TrainConfig | HydraConfig | str | None, data_dirs: Any = None, out: Any = None, *,
          log: Callable[[str], None] | None = None, progress: bool = True, **settings: Any) -> TrainResult:
    """Train (or continue training) a Hydra model on GNM data and write its checkpoint.

    ``train(TrainConfig(...))``, or ``train(model_config, data_dirs, out, **settings)`` with
    :class:`TrainConfig`'s field names as keywords (``model_config`` a HydraConfig, a preset name
    or None with ``resume``/``init``). ``log`` takes each progress line (default: the logger, or
    above the tqdm bars with ``progress``); only rank 0 logs.

    Under torchrun (WORLD_SIZE > 1) it joins the process group (unless the caller did) and trains
    this process's share of every step; rank 0 writes the checkpoint, and every process returns
    once it is written."""
    t_start = time.monotonic()
    if isinstance(config, TrainConfig):
        if data_dirs is not None or out is not None or settings:
            raise TypeError("train(TrainConfig) takes no other settings: set them in the TrainConfig")
        cfg = config
    else:
        cfg = TrainConfig(data_dirs=data_dirs, out=out, model_config=config, **settings)
    emit = log or _default_log(progress)
    if not cfg.out.parent.is_dir():
        raise TrainError(f"out {str(cfg.out)!r}: directory {str(cfg.out.parent)!r} does not exist")
    try:
        world, dev, owned = distributed.init(resolve_device(cfg.device))
    except ValueError as e:
        raise TrainError(str(e)) from None
    try:
        return _train(cfg, world, dev, emit if world.is_main else (lambda message: None), progress, t_start)
    finally:
        if owned:
            distributed.teardown()


def _resolve_resume(cfg: TrainConfig, world: World, emit: Callable[[str], None]) -> tuple[TrainConfig, bool]:
    """``resume="auto"``: resume from ``out`` when rank 0 finds it, else start as without resume.
    Returns (the config with resume a file or None, whether it was auto)."""
    if cfg.resume != AUTO_RESUME:
        if world.restart:
            emit(f"warning: torchrun restart {world.restart} without --resume auto: the run starts over")
        return cfg, False
    found = distributed.broadcast_object(cfg.out.is_file())  # rank 0's view: every process decides alike
    if found:
        return dataclasses.replace(cfg, resume=cfg.out, init=None, vae=None, recentre_image_codes=False,
                                   objective=None), True
    if cfg.model_config is None and cfg.init is None:
        raise TrainError(f"--resume auto: {str(cfg.out)!r} does not exist yet, and there is no preset or --init to "
                         "start from")
    return dataclasses.replace(cfg, resume=None), True


def _train(cfg: TrainConfig, world: World, dev: torch.device, emit: Callable[[str], None], progress: bool,
           t_start: float) -> TrainResult:
    """The stages, in this process (one of ``world``), on ``dev``."""
    cfg, auto = _resolve_resume(cfg, world, emit)
    origin = _load_origin(cfg)
    origin.auto = auto and cfg.resume is not None
    if origin.auto:
        emit(f"--resume auto: resuming {cfg.out} at step {origin.resumed.get('steps', '0')}"
             + (f" (torchrun restart {world.restart})" if world.restart else ""))
    data = _load_data(cfg, origin.config, emit)
    if cfg.resume is not None:
        _check_resumed_data(origin, data, emit)
    vae = _load_vae(cfg, origin.config, origin, data, dev, emit, progress and world.is_main)
    model_config = origin.config.replace(vae=vae.adapter.vae_config)
    batch_size = cfg.batch_size or model_config.batch_size
    model, target_stats, recentred = _prepare_model(cfg, model_config, origin, vae, data, dev, batch_size, emit)
    if recentred is not None:
        model_config = model.config
    optimizer, restored = _restore_optimizer(cfg, origin, model, dev, emit)
    resumed = origin.resumed  # (empty without resume)
    start_step = int(resumed.get("steps", "0") or 0)
    schedule = _plan_schedule(cfg, model_config, origin, start_step, batch_size, world, len(data.train_set), dev,
                              emit)
    # (wrapping broadcasts rank 0's weights and buffers: every process starts from the same model)
    stepper = Stepper(module=wrap(model, world, dev), model=model, optimizer=optimizer, dataset=data.train_set,
                      order=_Sampler(len(data.train_set), cfg.seed).indices, share=schedule.share, seed=cfg.seed,
                      device=dev, autocast=schedule.autocast)
    run = _Run(cfg=cfg, config=model_config, device=dev, batch_size=batch_size, world=world, t_start=t_start,
               data=data, origin=origin, vae=vae, model=model, target_stats=target_stats, recentred=recentred,
               optimizer=optimizer, stepper=stepper, optimizer_restored=restored, schedule=schedule,
               start_step=start_step, step=start_step, samples_seen=int(resumed.get("samples_seen", "0") or 0))
    interrupted, loop_s = _loop(run, emit, progress)
    _save(run, interrupted)
    distributed.barrier()  # every process returns once the checkpoint is written
    meta = _run_metadata(run, interrupted)
    steps = run.step - run.start_step
    sps = steps / loop_s if loop_s > 0 else 0.0
    emit(f"wrote {cfg.out} at step {run.step} ({steps} steps this run, {sps:.3f} steps/s at batch "
         f"{schedule.share.global_batch}); val loss {run.val_losses['loss']:.4f}" if run.val_losses
         else f"wrote {cfg.out} at step {run.step}")
    return TrainResult(checkpoint=cfg.out, steps=run.step, start_step=run.start_step, samples_seen=run.samples_seen,
                       val_losses=run.val_losses, train_losses=dict(run.running), val_history=run.val_history,
                       train_history=run.train_history, optimizer_restored=restored, interrupted=interrupted,
                       wall_time_s=time.monotonic() - t_start, data=data.summary, vae=vae.info,
                       steps_per_second=sps, metadata=meta)


def _reproduce_command(cfg: TrainConfig, config: HydraConfig, steps: int, B: int, device: torch.device,
                       vae_report: VAEFitReport | None, precision: str, schedule_epochs: float | None) -> str:
    """The hydra-train command that rebuilds this run's checkpoint: its settings with ``--steps``
    the steps actually run and, for a fitted VAE, ``--vae-steps`` the steps actually fitted."""
    parts = ["hydra-train", "--data", *[in_root(d, DATA_ROOT) for d in cfg.data_dirs], "--preset", config.name,
             "--out", in_root(cfg.out, RUNS_ROOT), "--steps", str(steps), "--seed", str(cfg.seed), "--batch-size", str(B),
             "--frame-step", str(cfg.frame_step), "--device", device.type, "--lr-schedule", cfg.schedule,
             "--warmup-steps", str(cfg.warmup_steps), "--precision", precision]
    if schedule_epochs is not None:
        parts += ["--schedule-epochs", f"{schedule_epochs:.9g}"]
    if cfg.lr is not None:
        parts += ["--lr", repr(float(cfg.lr))]
    if cfg.val_fraction != 0.1:
        parts += ["--val-fraction", repr(float(cfg.val_fraction))]
    if cfg.split_seed != 0:
        parts += ["--split-seed", str(cfg.split_seed)]
    if cfg.resume is not None:
        parts += ["--resume", in_root(cfg.resume, RUNS_ROOT)]
    elif cfg.init is not None:
        parts += ["--init", in_root(cfg.init, RUNS_ROOT)]
        if cfg.objective:
            parts += ["--set", *(f"{k}={v!r}" for k, v in sorted(cfg.objective.items()))]
        if cfg.recentre_image_codes:
            parts += ["--recentre-image-codes"]
    elif vae_report is not None:
        parts += ["--vae-steps", str(vae_report.steps), "--vae-batch-size", str(vae_report.batch_size)]
    elif isinstance(cfg.vae, (str, os.PathLike)):
        parts += ["--vae", in_root(cfg.vae, RUNS_ROOT)]
    preset = PRESETS.get(config.name)
    started = cfg.resume is not None or cfg.init is not None  # the checkpoint's config: its parent's reproduce made it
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
    if isinstance(cfg.vae, VAEAdapter):
        text += "  # NOTE: the VAE was passed in from Python"
    return text
