"""Where a Hydra training step's time goes: per-component forward and backward milliseconds of one
optimizer step on CPU, the same for a VAE fit step, and (``--compare``) interleaved step times of
several configurations.

    python benchmarks/bench_train_step.py [--preset small] [--override key=value ...] [--batch-size 32]
        [--steps 5] [--warmup 2] [--threads T] [--precision fp32|bf16] [--no-vae] [--vae-batch-size 32]
        [--compare "patch_size=4" "patch_size=4 context_length=4 ..."] [--rounds 3] [--json FILE]

How (weights random; times do not depend on them):

- Batches come from the trainer's own path: a GNMDataset over synthetic unicycle trajectories
  (~0.15 m forward per 0.25 s step, slowly varying turns) with an in-memory float16 LatentCache of
  ``--cache-frames`` random latents attached; ``GNMDataset.batch`` is the "latent fetch" row. The
  VAE never runs inside the step. The target horizon is fixed at the config's horizon, so every
  step has the same size, and the pose/action normalisers are fitted as the trainer does.
- Forward rows: a step that mirrors ``objective.compute_losses`` (the same model calls and random
  draws in the same order; tests/test_bench_train_step.py checks that its losses, EMA updates and
  gradients equal compute_losses'), each part timed with perf_counter (CPU ops are synchronous).
  "quantisers" holds the three VectorQuantizer calls and the EMA codebook updates (the image
  codebook's on the ground-truth embedding when it is fitted on targets).
- Backward rows: one full ``loss.backward()`` per step, timed whole; its split comes from
  ``--profile-steps`` extra steps, each under torch.profiler, where each backward node
  (``autograd::engine::evaluate_function``) is charged to the forward part that created it by its
  autograd sequence number; the median shares are scaled to the unprofiled backward time. The
  profiler's overhead falls mostly between nodes, so the "engine" row is an upper bound.
- Ground truth: ``objective.optimizer_step`` timed whole, interleaved step by step with the
  mirrored steps; samples/s = batch / (latent fetch + optimizer_step).
- VAE fit step: mirrors ``vae_fit.fit_vae``'s loop body (which has no step function of its own),
  fp32 as fit_vae runs; ``fit_vae(steps=...)`` itself is timed too, its loop time per step.
- Each row is the median over ``--steps`` timed steps after ``--warmup`` untimed ones.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import sys
import time
import typing
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.profiler import ProfilerActivity, profile, record_function

from hydra_server.model.anchor import anchor_loss
from hydra_server.model.config import HydraConfig, get_preset, parse_overrides, preset_names
from hydra_server.model.flow import flow_matching_loss, flow_path
from hydra_server.model.geometry import poses_to_deltas
from hydra_server.model.hydra import HydraModel, Intents
from hydra_server.model.precision import autocast_context, fast_bf16
from hydra_server.model.tokenizer import patchify
from hydra_server.training.gnm import GNMDataset, LatentCache, Trajectory
from hydra_server.training.objective import (_rand, _randn, build_optimizer, curriculum_probabilities,
                                             optimizer_step, sample_mask_states)
from hydra_server.training.trainer import fit_target_statistics
from hydra_server.training.vae_fit import _frames_to_tensor, _shift, fit_vae

PROG = "bench_train_step"
RANGE_PREFIX = "bench::"  # record_function names of the timed parts
EVAL_PREFIX = "autograd::engine::evaluate_function: "  # the profiler's name for one backward node
ACCUMULATE = "backward: param grad accumulation"
ENGINE = "backward: engine, unattributed"
FETCH = "latent fetch"
MODEL_FORWARD = ("inputs (masks, targets)", "encoder", "decoder", "quantisers", "det heads + loss sum",
                 "image anchor + code CE", "pose flow head", "action flow head", "visual flow head")
VAE_FORWARD = ("data (frames, shift)", "encoder", "sample + decoder", "loss")
CLIP, ADAMW = "optimizer: clip_grad_norm_", "optimizer: zero_grad + AdamW"
BETWEEN = "between parts (Python)"
# GNM-like trajectories: a few minutes each at 4 Hz.
TRAJECTORY_FRAMES = 500
# fit_vae's defaults, which its loop body (mirrored below) uses.
VAE_LR, VAE_WARMUP_STEPS, VAE_KL_WEIGHT = 1e-3, 50, 1e-6


class UsageError(ValueError):
    """A bad command line: an override or option that cannot work; the message names it."""


# --- data: the trainer's batch path over synthetic trajectories ----------------------------------
def synthetic_trajectories(frames: int, dt: float, seed: int = 0) -> list[Trajectory]:
    """Unicycle trajectories totalling about ``frames`` frames: v ~ 0.6 m/s (0.15 m a 0.25 s step),
    w a moving average of noise (std ~0.35 rad/s), poses Euler-integrated from the actions. The
    image paths are never read: latents come from the cache."""
    rng = np.random.default_rng(seed)
    n = min(TRAJECTORY_FRAMES, frames)
    out = []
    for i in range(max(1, round(frames / n))):
        v = np.clip(0.6 + 0.1 * rng.standard_normal(n), 0.2, 1.0)
        w = np.convolve(rng.standard_normal(n + 7), np.ones(8) / 8, mode="valid")
        yaw = np.concatenate([[0.0], np.cumsum(w[:-1] * dt)])
        step = v[:-1, None] * dt * np.stack([np.cos(yaw[:-1]), np.sin(yaw[:-1])], axis=1)
        positions = np.concatenate([np.zeros((1, 2)), np.cumsum(step, axis=0)])
        folder = Path(f"synthetic/{i:05d}")
        out.append(Trajectory(folder=folder, name=folder.name, positions=positions, yaw=yaw,
                              actions=np.stack([v, w], axis=1), actions_source="actions.npy",
                              images=[folder / f"{t}.jpg" for t in range(n)]))
    return out


def latent_dataset(config: HydraConfig, trajectories: list[Trajectory], seed: int = 0) -> GNMDataset:
    """A GNMDataset serving random float16 latents from a LatentCache, as the trainer attaches one."""
    offsets, lengths, total = {}, {}, 0
    for t in trajectories:
        offsets[t.key], lengths[t.key] = total, len(t)
        total += len(t)
    C, s = config.latent_channels, config.latent_size
    latents = torch.randn((total, C, s, s), generator=torch.Generator().manual_seed(seed)).to(torch.float16)
    return GNMDataset(trajectories, config, latent_cache=LatentCache(latents, offsets, lengths))


def check_windows(config: HydraConfig, frames: int) -> None:
    """A synthetic trajectory must be longer than a window's K + H steps (GNMDataset's t runs K..n-H-1)."""
    n, window = min(TRAJECTORY_FRAMES, frames), config.context_length + config.horizon
    if n <= window:
        raise UsageError(f"--cache-frames {frames}: trajectories of {n} frames hold no window of K + H = {window} "
                         f"steps (context_length={config.context_length}, horizon={config.horizon})")


@dataclass
class Rig:
    """One configuration ready to step: model, optimizer, data, and the loss generator."""

    config: HydraConfig
    model: HydraModel
    optimizer: torch.optim.Optimizer
    dataset: GNMDataset
    batch_size: int
    autocast: typing.Callable
    loss_gen: torch.Generator = field(default_factory=lambda: torch.Generator().manual_seed(0))
    index_gen: torch.Generator = field(default_factory=lambda: torch.Generator().manual_seed(1))

    def fetch(self) -> dict[str, torch.Tensor]:
        idx = torch.randint(len(self.dataset), (self.batch_size,), generator=self.index_gen)
        batch = self.dataset.batch(idx)
        batch["target_horizon"] = self.config.horizon  # every step the same size
        return batch


def build_rig(config: HydraConfig, trajectories: list[Trajectory], batch_size: int, precision: str) -> Rig:
    torch.manual_seed(0)
    model = HydraModel(config)
    dataset = latent_dataset(config, trajectories)
    fit_target_statistics(model, dataset)
    return Rig(config, model, build_optimizer(model), dataset, batch_size, autocast_context(precision, "cpu"))


# --- timing ---------------------------------------------------------------------------------------
class Parts:
    """Milliseconds per named part of one step; each part is also a profiler range. ``close()``
    books the rest of the step's wall time (Python between the parts) as BETWEEN."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = defaultdict(float)
        self._start = time.perf_counter()

    def close(self) -> "Parts":
        self.ms[BETWEEN] = (time.perf_counter() - self._start) * 1e3 - sum(self.ms.values())
        return self

    @contextlib.contextmanager
    def __call__(self, name: str):
        t0 = time.perf_counter()
        with record_function(RANGE_PREFIX + name):
            yield
        self.ms[name] += (time.perf_counter() - t0) * 1e3


def mirrored_losses(model: HydraModel, batch: dict[str, torch.Tensor], generator: torch.Generator,
                    part: Parts) -> dict[str, torch.Tensor]:
    """``compute_losses(model, batch, epoch=1.0, generator)``, part by part (batch with latents and
    a target_horizon): the same calls and draws in the same order, decode_intents split before its
    quantisation."""
    c = model.config
    K, P, D, d = c.context_length, c.tokens_per_frame, c.code_dim, c.d_model
    hist_lat, fut_lat = batch["hist_latents"], batch["fut_latents"]
    B, device, h = hist_lat.shape[0], hist_lat.device, int(batch["target_horizon"])
    with part("inputs (masks, targets)"):
        ones = torch.ones(B, K, dtype=torch.bool, device=device)
        pose_valid = batch.get("hist_pose_valid", ones) & (_rand((B, K), generator, device) >= c.history_pose_dropout)
        action_valid = batch.get("hist_action_valid", ones) & (
            _rand((B, K), generator, device) >= c.history_action_dropout)
    with part("encoder"):
        ctx = model.encode_history(hist_lat, batch["hist_poses"], batch["hist_actions"],
                                   batch.get("hist_image_valid"), pose_valid, action_valid)
    with part("inputs (masks, targets)"):
        fut_poses, fut_actions = batch["fut_poses"][:, :h], batch["fut_actions"][:, :h]
        pose_given, action_given = sample_mask_states(B, curriculum_probabilities(1.0, c), generator, device)
    with part("decoder"):
        queries = model.intent_queries(fut_poses, fut_actions, pose_given[:, None].expand(B, h),
                                       action_given[:, None].expand(B, h))
        kv = model.memory_kv(ctx)
        pos = model.tokenizer.positional_encoding(model._step_times(1, h, device))
        tokens = model.decoder((queries[:, :, None, :] + pos).reshape(B, h * P, d), kv).reshape(B, h, P, d)
    with part("quantisers"):
        intents = Intents(tokens=tokens, **model.quantize_tokens(tokens))
    with part("inputs (masks, targets)"):
        deltas = model.pose_target.normalize(poses_to_deltas(fut_poses))
        fut_actions_n = model.action_target.normalize(fut_actions)
        patches = patchify(fut_lat[:, :h], c.patch_size)
    with part("det heads + loss sum"):
        det_pose = F.mse_loss(model.pose_det_head(intents.pose.quantized), deltas)
        det_action = F.mse_loss(model.action_det_head(intents.action.quantized), fut_actions_n)
        det_image = F.mse_loss(model.image_det_head(intents.image.quantized), patches)
    slots = (lambda x: x.sum(-1).mean()) if c.flow_loss_reduction == "sum" else (lambda x: x.mean())
    anchor = code_ce = code_match = torch.zeros((), device=device)
    if model.image_target_embedding is not None:
        with part("quantisers"):  # the image codebook's EMA update, here on the ground-truth futures
            targets = model.image_target_embedding(patches)
            gt_codes = model.image_codebook.fit_targets(targets)
        with part("image anchor + code CE"):
            anchor = slots(anchor_loss(intents.image.z, targets))
            V = intents.image.logits.shape[-1]
            code_ce = slots(F.cross_entropy(intents.image.logits.reshape(-1, V).float(), gt_codes.reshape(-1),
                                            reduction="none").reshape(B, h, P))
            code_match = (intents.image.codes == gt_codes).float().mean()
    red, n = c.flow_loss_reduction, B * h
    with part("pose flow head"):
        s, x1, x0 = _rand((n,), generator, device), deltas.reshape(n, 3), _randn((n, 3), generator, device)
        flow_pose = flow_matching_loss(
            model.pose_flow_head(flow_path(x0, x1, s[:, None]), s, intents.pose.quantized.reshape(n, D)), x0, x1, red)
    with part("action flow head"):
        s, x1, x0 = _rand((n,), generator, device), fut_actions_n.reshape(n, 2), _randn((n, 2), generator, device)
        flow_action = flow_matching_loss(
            model.action_flow_head(flow_path(x0, x1, s[:, None]), s, intents.action.quantized.reshape(n, D)),
            x0, x1, red)
    with part("visual flow head"):
        s, x1 = _rand((n,), generator, device), patches.reshape(n, P, c.patch_dim)
        x0 = _randn((n, P, c.patch_dim), generator, device)
        flow_image = flow_matching_loss(
            model.visual_flow_head(flow_path(x0, x1, s[:, None, None]), s, intents.image.quantized.reshape(n, P, D)),
            x0, x1, red)
    with part("det heads + loss sum"):
        commit = intents.image.commitment + intents.pose.commitment + intents.action.commitment
        det_total = det_pose + det_action + det_image
        loss = (flow_image + flow_pose + flow_action + commit + c.det_loss_weight * det_total
                + c.anchor_weight * anchor + c.image_code_ce_weight * code_ce)
    return {"loss": loss, "flow_image": flow_image, "flow_pose": flow_pose, "flow_action": flow_action,
            "commitment": commit, "det_pose": det_pose, "det_action": det_action, "det_image": det_image,
            "anchor_image": anchor, "code_ce_image": code_ce, "code_match_image": code_match}


def mirrored_step(rig: Rig) -> Parts:
    """One training step as the trainer runs it (fetch, then optimizer_step's sequence), timed by part."""
    part = Parts()
    with part(FETCH):
        batch = rig.fetch()
    rig.model.train()
    with part(ADAMW):
        rig.optimizer.zero_grad(set_to_none=True)
    with rig.autocast():
        losses = mirrored_losses(rig.model, batch, rig.loss_gen, part)
    with part("backward"):
        losses["loss"].backward()
    with part(CLIP):
        torch.nn.utils.clip_grad_norm_([p for p in rig.model.parameters() if p.requires_grad],
                                       rig.config.grad_clip)
    with part(ADAMW):
        rig.optimizer.step()
    return part.close()


def direct_step(rig: Rig) -> tuple[float, float]:
    """(latent fetch ms, optimizer_step ms): the real code, timed whole."""
    t0 = time.perf_counter()
    batch = rig.fetch()
    t1 = time.perf_counter()
    optimizer_step(rig.model, rig.optimizer, batch, generator=rig.loss_gen, autocast=rig.autocast)
    return (t1 - t0) * 1e3, (time.perf_counter() - t1) * 1e3


def backward_shares(step: typing.Callable[[], Parts], forward_parts: tuple[str, ...],
                    steps: int) -> tuple[dict[str, float], float]:
    """(fraction of the backward spent in each forward part's nodes, profiled backward ms): the
    median of ``steps`` profiled steps, each profiled alone so that one preempted step cannot skew it."""
    split = [_profiled_split(step, forward_parts) for _ in range(steps)]
    names = {name for us, _ in split for name in us}
    median = {name: statistics.median(us.get(name, 0.0) / total for us, total in split) for name in names}
    norm = sum(median.values())
    return {name: v / norm for name, v in median.items()}, statistics.median(total for _, total in split) / 1e3


def _profiled_split(step: typing.Callable[[], Parts],
                    forward_parts: tuple[str, ...]) -> tuple[dict[str, float], float]:
    """One profiled step: (backward µs per forward part, backward µs in all).

    A forward op and the backward node it creates share an autograd sequence number; the
    profiler records it on both, so each node is charged to the part whose range ran its op.
    """
    with profile(activities=[ProfilerActivity.CPU], record_shapes=False) as prof:
        step()
    events = sorted(prof.events(), key=lambda e: e.time_range.start)
    owner: dict[int, str] = {}
    for e in events:
        part = _enclosing_part(e) if e.sequence_nr >= 0 else None
        # An op that creates no node records the number the next node will get, so a number's
        # last forward op (in time) is the one that created its node.
        if part in forward_parts:
            owner[e.sequence_nr] = part
    spent: dict[str, float] = defaultdict(float)
    backward_us = 0.0
    for e in events:
        if e.name == RANGE_PREFIX + "backward":
            backward_us += e.time_range.elapsed_us()
        elif e.name.startswith(EVAL_PREFIX):
            name = owner.get(e.sequence_nr, ACCUMULATE if "AccumulateGrad" in e.name else ENGINE)
            spent[name] += e.time_range.elapsed_us()
    spent[ENGINE] += backward_us - sum(spent.values())  # between nodes: the engine's own work
    return spent, backward_us


def _enclosing_part(event) -> str | None:
    """The innermost timed part around a profiler event (None outside every part)."""
    while event is not None:
        if event.name.startswith(RANGE_PREFIX):
            return event.name[len(RANGE_PREFIX):]
        if event.name.startswith(EVAL_PREFIX):  # ops run by a backward node are not forward ops
            return None
        event = event.cpu_parent
    return None


# --- breakdowns -----------------------------------------------------------------------------------
def _median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def breakdown(parts: list[Parts], shares: dict[str, float], autograd_parts: tuple[str, ...],
              before: tuple[str, ...], after: tuple[str, ...]) -> dict:
    """Table rows, median ms per step: ``before`` and ``after`` are parts outside the autograd
    graph; each autograd part has its forward time and its share of the median backward (none
    when it created no backward node, as the loss targets)."""
    backward = _median([p.ms["backward"] for p in parts])
    graph = (*autograd_parts, ACCUMULATE, ENGINE)
    rows = []
    for name in (*before, *graph, *after, BETWEEN):
        fwd = bwd = None
        if name in graph:
            fwd = _median([p.ms[name] for p in parts]) if name in autograd_parts else None
            bwd = shares[name] * backward if name in shares else None
            total = (fwd or 0.0) + (bwd or 0.0)
        else:
            total = _median([p.ms[name] for p in parts])
        rows.append({"component": name, "forward_ms": fwd, "backward_ms": bwd, "total_ms": total})
    return {"rows": rows, "backward_ms": backward, "sum_ms": sum(r["total_ms"] for r in rows),
            "backward_shares": shares}


def model_breakdown(rig: Rig, steps: int, warmup: int, profile_steps: int) -> dict:
    """The model table's numbers: mirrored and direct steps interleaved, then profiled steps."""
    parts, fetch_ms, direct_ms = [], [], []
    for i in range(warmup + steps):
        f, d = direct_step(rig)
        p = mirrored_step(rig)
        if i >= warmup:
            fetch_ms.append(f)
            direct_ms.append(d)
            parts.append(p)
    shares, profiled_ms = backward_shares(lambda: mirrored_step(rig), MODEL_FORWARD, profile_steps)
    out = breakdown(parts, shares, MODEL_FORWARD, before=(FETCH,), after=(CLIP, ADAMW))
    direct, fetch = _median(direct_ms), _median(fetch_ms)
    return {**out, "profiled_backward_ms": profiled_ms, "sum_excl_fetch_ms": out["sum_ms"] - out["rows"][0]["total_ms"],
            "optimizer_step_ms": direct, "direct_fetch_ms": fetch, "train_step_ms": fetch + direct,
            "samples_per_s": rig.batch_size / ((fetch + direct) / 1e3)}


@dataclass
class VAERig:
    """fit_vae's model and optimizer, on random uint8 frames at the preset's image size."""

    autoencoder: torch.nn.Module
    optimizer: torch.optim.Optimizer
    frames: np.ndarray
    batch_size: int
    max_shift: int
    gen: torch.Generator = field(default_factory=lambda: torch.Generator().manual_seed(0))
    step: int = 0


def build_vae_rig(config: HydraConfig, batch_size: int) -> VAERig:
    from diffusers import AutoencoderKL

    torch.manual_seed(0)
    ae = AutoencoderKL(**config.vae.diffusers_kwargs(config.image_size)).train()
    S = config.image_size
    frames = np.random.default_rng(0).integers(0, 256, (max(4 * batch_size, 64), S, S, 3), dtype=np.uint8)
    return VAERig(ae, torch.optim.AdamW(ae.parameters(), lr=VAE_LR, weight_decay=0.0), frames, batch_size,
                  S // 32)  # fit_vae's default max_shift


def vae_step(rig: VAERig) -> Parts:
    """One iteration of fit_vae's loop body, timed by part."""
    part, ae, opt = Parts(), rig.autoencoder, rig.optimizer
    with part("data (frames, shift)"):  # fit_vae slices one permutation an epoch: the same gather
        idx = torch.randperm(len(rig.frames), generator=rig.gen)[:rig.batch_size].numpy()
        x = _shift(_frames_to_tensor(rig.frames[np.sort(idx)], torch.device("cpu")), rig.max_shift, rig.gen) * 2 - 1
    with part(ADAMW):
        for group in opt.param_groups:
            group["lr"] = VAE_LR * min(1.0, (rig.step + 1) / VAE_WARMUP_STEPS)
    with part("encoder"):
        posterior = ae.encode(x).latent_dist
    with part("sample + decoder"):
        rec = ae.decode(posterior.sample(generator=None)).sample
    with part("loss"):
        loss = F.l1_loss(rec, x) + F.mse_loss(rec, x) + VAE_KL_WEIGHT * posterior.kl().mean()
    with part(ADAMW):
        opt.zero_grad(set_to_none=True)
    with part("backward"):
        loss.backward()
    with part(CLIP):
        torch.nn.utils.clip_grad_norm_(ae.parameters(), 1.0)
    with part(ADAMW):
        opt.step()
    rig.step += 1
    return part.close()


def vae_breakdown(config: HydraConfig, batch_size: int, steps: int, warmup: int, profile_steps: int) -> dict:
    rig = build_vae_rig(config, batch_size)
    parts = [vae_step(rig) for _ in range(warmup + steps)][warmup:]
    shares, profiled_ms = backward_shares(lambda: vae_step(rig), VAE_FORWARD[1:], profile_steps)
    out = breakdown(parts, shares, VAE_FORWARD[1:], before=VAE_FORWARD[:1], after=(CLIP, ADAMW))
    # The real loop, timed by fit_vae itself; its mean includes its first step.
    _, report = fit_vae(rig.frames, config.vae, config.image_size, steps=warmup + steps, batch_size=batch_size)
    return {**out, "profiled_backward_ms": profiled_ms, "fit_vae_ms_per_step": report.seconds / report.steps * 1e3,
            "fit_vae_steps": report.steps, "samples_per_s": batch_size / (out["sum_ms"] / 1e3)}


def compare(rigs: list[tuple[str, Rig]], steps: int, warmup: int, rounds: int) -> list[dict]:
    """Median train step (latent fetch + optimizer_step) per configuration, run round-robin so
    that the machine's drifting speed affects them all alike."""
    for _, rig in rigs:
        for _ in range(warmup):
            direct_step(rig)
    times: list[list[float]] = [[] for _ in rigs]
    for _ in range(rounds):
        for i, (_, rig) in enumerate(rigs):
            times[i] += [sum(direct_step(rig)) for _ in range(steps)]
    medians = [_median(t) for t in times]
    return [{"config": label, "step_ms": ms, "samples_per_s": rig.batch_size / (ms / 1e3), "ratio": ms / medians[0],
             "trainable_params": rig.model.trainable_parameters(), "steps_timed": len(t)}
            for (label, rig), ms, t in zip(rigs, medians, times)]


# --- output ---------------------------------------------------------------------------------------
def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def _ms(value: float | None) -> str:
    return "–" if value is None else f"{value:.1f}"


def print_breakdown(title: str, result: dict, profile_steps: int) -> None:
    total = result["sum_ms"]
    print(f"\n## {title}\n")
    print("| component | forward ms | backward ms | total ms | share |")
    print("|---|---:|---:|---:|---:|")
    for r in result["rows"]:
        print(f"| {r['component']} | {_ms(r['forward_ms'])} | {_ms(r['backward_ms'])} | {r['total_ms']:.1f} | "
              f"{r['total_ms'] / total:.1%} |")
    forward = sum(r["forward_ms"] for r in result["rows"] if r["forward_ms"] is not None)
    print(f"| **sum of components** | {forward:.1f} | {result['backward_ms']:.1f} | {total:.1f} | 100% |")
    print(f"\nbackward split: median shares of {profile_steps} separately profiled step(s) (torch.profiler; each "
          f"backward node charged to the forward part that created it, by autograd sequence number), scaled to "
          f"the unprofiled backward of {result['backward_ms']:.1f} ms (profiled: {result['profiled_backward_ms']:.1f} "
          f"ms; the profiler's overhead lands mostly in the engine row)  ")


def print_compare(rows: list[dict], rounds: int) -> None:
    print(f"\n## Compare: train step (latent fetch + optimizer_step), median of {rows[0]['steps_timed']} steps "
          f"over {rounds} interleaved rounds\n")
    print("| config | step ms | samples/s | ratio | trainable params |")
    print("|---|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['config']} | {r['step_ms']:.1f} | {r['samples_per_s']:.1f} | {r['ratio']:.2f} | "
              f"{r['trainable_params'] / 1e6:.2f} M |")


def describe(config: HydraConfig, overrides: dict) -> str:
    changes = " ".join(f"{k}={v}" for k, v in overrides.items()) or "none"
    return (f"{config.name} (overrides: {changes}): image {config.image_size}, latents {config.latent_channels}x"
            f"{config.latent_size}x{config.latent_size}, K={config.context_length}, H={config.horizon}, "
            f"P={config.tokens_per_frame}, d_model {config.d_model}")


# --- main -----------------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small", choices=preset_names())
    ap.add_argument("--override", nargs="*", default=[], metavar="KEY=VALUE", help="HydraConfig fields to change")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--steps", type=int, default=5, help="timed steps (per round with --compare)")
    ap.add_argument("--warmup", type=int, default=2, help="untimed steps first")
    ap.add_argument("--profile-steps", type=int, default=3, help="profiled steps for the backward split")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    ap.add_argument("--precision", choices=("fp32", "bf16"), default="fp32", help="autocast of the model forward")
    ap.add_argument("--cache-frames", type=int, default=100_000, help="frames in the float16 latent cache")
    ap.add_argument("--no-vae", action="store_true", help="skip the VAE fit step")
    ap.add_argument("--vae-batch-size", type=int, default=32)
    ap.add_argument("--compare", nargs="*", default=[], metavar="OVERRIDES",
                    help="configurations to compare with the baseline (preset + --override), each a quoted "
                         "list of key=value applied on top of it")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds of --compare")
    ap.add_argument("--json", type=Path, default=None, help="write every number to this file")
    return ap


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    for name in ("batch_size", "steps", "warmup", "profile_steps", "vae_batch_size", "rounds", "cache_frames"):
        if getattr(args, name) < (0 if name == "warmup" else 1):
            print(f"{PROG}: error: --{name.replace('_', '-')} must be >= {0 if name == 'warmup' else 1}",
                  file=sys.stderr)
            return 2
    option = "--override"  # the option whose overrides are being read, for the error message
    try:  # every configuration is checked before any is built
        overrides = parse_overrides(args.override)
        config = get_preset(args.preset).replace(**overrides)
        variants = []
        for text in args.compare:
            option = f"--compare {text!r}"
            variants.append((text, config.replace(**parse_overrides(text.split()))))
        for c in (config, *(c for _, c in variants)):
            check_windows(c, args.cache_frames)
    except UsageError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # parse_overrides' or HydraConfig's: names the item or field
        print(f"{PROG}: error: {option}: {e}", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    trajectories = synthetic_trajectories(args.cache_frames, config.dt)
    rig = build_rig(config, trajectories, args.batch_size, args.precision)
    cache = rig.dataset.latent_cache.latents
    meta = {"torch": torch.__version__, "threads": torch.get_num_threads(), "cpu": cpu_model(),
            "native_bf16": fast_bf16("cpu"), "preset": args.preset, "overrides": overrides,
            "config": config.to_dict(), "trainable_params": rig.model.trainable_parameters(),
            "batch_size": args.batch_size, "precision": args.precision, "steps": args.steps, "warmup": args.warmup,
            "profile_steps": args.profile_steps, "cache_frames": len(cache),
            "cache_mib": cache.numel() * cache.element_size() / 2 ** 20}
    print(f"# {PROG}\n\ntorch {meta['torch']}, {meta['threads']} threads, CPU: {meta['cpu']} "
          f"(native bf16: {'yes' if meta['native_bf16'] else 'no'})  ")
    print(f"config: {describe(config, overrides)}, {meta['trainable_params'] / 1e6:.2f} M trainable params  ")
    print(f"batch {args.batch_size}, {args.precision}, median of {args.steps} steps after {args.warmup} warm-up; "
          f"latent cache {meta['cache_frames']} frames ({meta['cache_mib']:.0f} MiB float16)")
    report: dict = {"meta": meta}

    model = report["model"] = model_breakdown(rig, args.steps, args.warmup, args.profile_steps)
    print_breakdown(f"Hydra training step ({args.precision}, batch {args.batch_size}), ms per step", model,
                    args.profile_steps)
    diff = model["sum_excl_fetch_ms"] / model["optimizer_step_ms"] - 1
    print(f"optimizer_step (direct, ground truth): {model['optimizer_step_ms']:.1f} ms; components excluding "
          f"the latent fetch: {model['sum_excl_fetch_ms']:.1f} ms ({diff:+.1%})  ")
    print(f"train step = latent fetch + optimizer_step: {model['train_step_ms']:.1f} ms -> "
          f"{model['samples_per_s']:.1f} samples/s  ")

    if not args.no_vae:
        vae = report["vae"] = vae_breakdown(config, args.vae_batch_size, args.steps, args.warmup, args.profile_steps)
        print_breakdown(f"VAE fit step (fp32, batch {args.vae_batch_size}, {config.image_size}² images), "
                        f"ms per step", vae, args.profile_steps)
        print(f"fit_vae itself: {vae['fit_vae_ms_per_step']:.1f} ms per step (mean of its {vae['fit_vae_steps']} "
              f"steps, first included); mirrored: {vae['sum_ms']:.1f} ms -> {vae['samples_per_s']:.1f} samples/s")

    if variants:
        rigs = [(f"{config.name} (baseline)", rig)]
        rigs += [(text, build_rig(c, trajectories, args.batch_size, args.precision)) for text, c in variants]
        report["compare"] = compare(rigs, args.steps, args.warmup, args.rounds)
        print_compare(report["compare"], args.rounds)

    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
