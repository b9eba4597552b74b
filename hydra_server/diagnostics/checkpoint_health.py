"""A checkpoint's health on demonstrations it did not train on: can it see, and does it know?

Training losses do not say whether a checkpoint reads its camera or uses its codebooks, so each
measure is a pure function of the model and a batch of held-out windows: VAE PSNR beside a
thumbnail of at most as many values, codebook usage and spread, image-code variances, det_image error,
offline ADE / FDE, vision sensitivity to grey frames and the image intent offset.
:func:`health_report` runs them all and :data:`RELEASE_GATES` says which a shipped checkpoint must
pass; with the simulator ``hydra-model-info --health`` (:mod:`.cli`) adds :mod:`.obstacle_probes`
and :mod:`.latent_probe`. Each measure's definition: docs/diagnostics.md §1.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Sequence

import numpy as np
import torch

from ..model.geometry import integrate_deltas
from ..model.tokenizer import patchify
from ..planning import Goal, History
from ..planning.costs import visual_entropy, visual_quantisation_error
from ..planning.registry import build_planner
from ..training.gnm import GNMDataset, LatentCache, load_frames, load_trajectories, split_trajectories
from ..training.objective import compute_losses
from .latent_probe import gated_scores, psnr, thumbnail, thumbnail_side

__all__ = ["HealthReport", "RELEASE_GATES", "vae_psnr", "thumbnail_psnr", "ground_truth_image_codes", "code_agreement", "usage_perplexity", "mean_pairwise_cosine",
           "code_variances", "displacement_errors", "health_report", "gate_failures", "gate_values",
           "load_health_data"]

# Thresholds a demo checkpoint must meet (scripts/make_demo.py refuses it otherwise). A threshold
# is a number or the name of another measured value. The VAE's latent must hold as much of a frame
# as an area thumbnail with as many values, both in pixels (PSNR on the held-out frames) and in
# where walls and obstacles are (the latent probe's R^2 on held-out scenes): a fixed 28 dB was out
# of reach at 256 values (benchmarks/results/health.md, "Texture detail"), the thumbnail is what
# the same budget gives without learning. Then at least 64 of the 512 image codes in real use and
# entries that point in different directions (a cosine near 1 means one code in 512 disguises);
# image anchoring that explains at least half the latent variance, so imagined futures differ from
# the mean frame; and a collision signal (.obstacle_probes) that fires on most simulated obstacle
# approaches, the paper's claim that C_vq and C_ent are what keep DLP off obstacles, both on the
# probes and on recorded runs driven into obstacles (rising above the expert's own 95th percentile
# before contact).
RELEASE_GATES: dict[str, tuple[str, float | str]] = {
    "vae_psnr_db": (">=", "thumbnail_psnr_db"),
    "latent_probe_r2": (">=", "thumbnail_probe_r2"),
    "image_perplexity": (">=", 64.0),
    "image_mean_cosine": ("<=", 0.5),
    "det_image_mse_ratio": ("<=", 0.5),
    "collision_signal_fraction": (">", 0.5),
    "collision_run_fraction": (">", 0.5),
    # ... and that is about the obstacle: with nothing ahead, straight on must not look like a
    # collision too (a model that merely prefers turns would pass the probe).
    "collision_signal_control_fraction": ("<=", 0.2),
}


@dataclass
class HealthReport:
    windows: int
    vae_psnr_db: float
    thumbnail_psnr_db: float  # the area thumbnail with at most the latent's values, same frames
    codebooks: dict[str, dict[str, float]]  # name -> perplexity, mean_cosine, size
    image_between_slot_var: float
    image_between_sample_var: float
    det_image_mse_ratio: float
    prior_ade_m: float
    prior_fde_m: float
    dlp_ade_m: float | None
    dlp_fde_m: float | None
    grey_prior_shift_m: float  # mean |end point (real frames) - end point (grey frames)| of the prior
    grey_dlp_shift_m: float | None
    grey_memory_change: float  # |ctx - ctx_grey|^2 / Var(ctx) of the encoder memory
    image_intent_mean_share: float  # |E z|^2 / E|z|^2 of the raw image intents
    # C_vq / C_ent (horizon means) of the expert's own teacher-forced futures: median and 95th
    # percentile over the windows, the reference a collision run's signal must rise above.
    expert_signal: dict[str, float] = field(default_factory=dict)
    # Do the image codes describe real futures? The share of the expert's teacher-forced image
    # slots whose code is the ground-truth future's (:func:`ground_truth_image_codes`), and the
    # share that independent draws from the two code histograms would match (chance).
    image_code_match: float | None = None
    image_code_match_chance: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def image_perplexity(self) -> float:
        return self.codebooks["image"]["perplexity"]

    @property
    def image_mean_cosine(self) -> float:
        return self.codebooks["image"]["mean_cosine"]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def vae_psnr(vae, images: torch.Tensor) -> float:
    """PSNR (dB) of the VAE's reconstruction of images (N, 3, S, S) in [0, 1], over all pixels."""
    with torch.no_grad():
        rec = vae.decode(vae.encode(images)).clamp(0, 1)
    mse = float((rec.float() - images.float()).pow(2).mean())
    return 10 * math.log10(1.0 / max(mse, 1e-12))


def thumbnail_psnr(images: torch.Tensor, values: int) -> float:
    """PSNR (dB) of images (N, 3, S, S) in [0, 1] (uint8 levels) against their area thumbnail of
    side :func:`~.latent_probe.thumbnail_side` (``values``), upsampled back bicubically."""
    frames = (images.permute(0, 2, 3, 1) * 255).round().to(torch.uint8).numpy()
    n = thumbnail_side(values)
    return psnr(frames, np.stack([thumbnail(f, n) for f in frames]))


def usage_perplexity(codes: torch.Tensor, num_codes: int) -> float:
    """exp(H(p)), p the histogram of ``codes`` (any shape) over ``num_codes`` entries."""
    p = torch.bincount(codes.reshape(-1), minlength=num_codes).double()
    p = p / p.sum().clamp_min(1)
    return float(torch.exp(-(p * torch.log(p.clamp_min(1e-300))).sum()))


def mean_pairwise_cosine(codebook: torch.Tensor) -> float:
    """Mean cosine between distinct rows of ``codebook`` (V, D)."""
    u = torch.nn.functional.normalize(codebook.double(), dim=-1)
    g = u @ u.t()  # (V, V)
    V = g.shape[0]
    return float((g.sum() - g.diagonal().sum()) / max(V * (V - 1), 1))


def code_variances(vectors: torch.Tensor) -> tuple[float, float]:
    """(between-slot, between-sample) variance of image code vectors (N, h, P, D)."""
    v = vectors.double()
    between_slot = float(v.var(dim=2, correction=0).sum(-1).mean())  # Var over P, summed over D
    between_sample = float(v.var(dim=0, correction=0).sum(-1).mean())  # Var over N, per (t, p)
    return between_slot, between_sample


def ground_truth_image_codes(model, patches: torch.Tensor) -> torch.Tensor:
    """The image code of each ground-truth future latent patch (..., patch_dim) -> (...): the code
    nearest its embedding for a codebook fitted on ground-truth futures (``model.anchor``); for a
    codebook of the model's own intents, the code whose deterministic decode is nearest the patch."""
    vq = model.image_codebook
    if model.image_target_embedding is not None:
        return vq.fit_targets(model.image_target_embedding(patches))
    decoded = model.image_det_head(vq.codebook())  # (V, patch_dim)
    flat = patches.reshape(-1, patches.shape[-1]).to(decoded)  # (N, patch_dim)
    return torch.cdist(flat, decoded).argmin(-1).reshape(patches.shape[:-1])


def code_agreement(predicted: torch.Tensor, truth: torch.Tensor, num_codes: int) -> tuple[float, float]:
    """(match, chance): the share of positions where ``predicted`` equals ``truth`` (same shape),
    and sum_c p_pred(c) p_true(c), the match of independent draws from the two histograms."""
    match = float((predicted == truth).float().mean())
    p = torch.bincount(predicted.reshape(-1), minlength=num_codes).double()
    q = torch.bincount(truth.reshape(-1), minlength=num_codes).double()
    return match, float((p / p.sum() * q / q.sum()).sum())


def displacement_errors(pred_xy: torch.Tensor, true_xy: torch.Tensor) -> tuple[float, float]:
    """ADE, FDE (m): mean over samples of the mean / final Euclidean error, (N, h, 2) each."""
    d = torch.linalg.vector_norm(pred_xy.double() - true_xy.double(), dim=-1)  # (N, h)
    return float(d.mean()), float(d[:, -1].mean())


def _windows(dataset, limit: int, seed: int) -> torch.Tensor:
    n = len(dataset)
    g = torch.Generator().manual_seed(seed)
    return torch.randperm(n, generator=g)[:min(limit, n)].sort().values


def health_report(model, dataset, *, frames: torch.Tensor, max_windows: int = 64, dlp_windows: int = 8,
                  seed: int = 0, batch_size: int = 16) -> HealthReport:
    """All measures above. ``dataset`` a :class:`~hydra_server.training.gnm.GNMDataset` of
    held-out trajectories with latents attached; ``frames`` (N, 3, S, S) in [0, 1] of the same
    trajectories for the VAE's PSNR."""
    if len(dataset) == 0:
        raise ValueError("data: no window of K history and H future frames in the held-out trajectories")
    model.eval()
    c = model.config
    H = c.horizon
    idx = _windows(dataset, max_windows, seed)
    image_codes, pose_codes, action_codes, image_vecs = [], [], [], []
    prior_xy, true_xy, det_sq, patch_var, prior_shift = [], [], [], [], []
    expert_vq, expert_ent, expert_codes, true_codes = [], [], [], []
    z_sum, z_sq, mem_diff, mem_var = 0.0, 0.0, 0.0, 0.0
    z_count = 0
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        grey_lat = model.encode_images(torch.full((1, c.context_length, 3, c.image_size, c.image_size), 0.5))  # (1, K, C, h, w)
        for i in range(0, len(idx), batch_size):
            b = dataset.batch(idx[i:i + batch_size])
            B = b["hist_poses"].shape[0]
            ctx = model.encode_history(b["hist_latents"], b["hist_poses"], b["hist_actions"])  # (B, H*P, d)
            prior = model.decode_intents(ctx, model.intent_queries(batch_size=B, horizon=H))  # the goal-masked prior
            z = model.image_projection(prior.tokens).reshape(-1, c.code_dim)  # (B*H*P, D) raw image intents
            z_sum = z_sum + z.sum(0)
            z_sq += float(z.pow(2).sum())
            z_count += z.shape[0]
            ctx_grey = model.encode_history(grey_lat.expand(B, -1, -1, -1, -1), b["hist_poses"], b["hist_actions"])
            mem_diff += float((ctx - ctx_grey).pow(2).mean()) * B
            mem_var += float(ctx.var(correction=0)) * B
            prior_grey = model.decode_intents(ctx_grey, model.intent_queries(batch_size=B, horizon=H))
            image_codes.append(prior.image.codes)  # (B, H, P)
            pose_codes.append(prior.pose.codes)
            action_codes.append(prior.action.codes)
            image_vecs.append(model.image_codebook.lookup(prior.image.codes))  # (B, H, P, D)
            det = model.decode_deterministic(prior.pose.quantized, prior.action.quantized)
            xy = integrate_deltas(det.pose_deltas)[..., :2]  # (B, H, 2)
            prior_xy.append(xy)
            det_grey = model.decode_deterministic(prior_grey.pose.quantized, prior_grey.action.quantized)
            prior_shift.append(torch.linalg.vector_norm(xy[:, -1] - integrate_deltas(det_grey.pose_deltas)[:, -1, :2], dim=-1))
            true_xy.append(b["fut_poses"][:, :H, :2])
            expert = model.decode_intents(ctx, model.intent_queries(actions=b["fut_actions"][:, :H]))
            expert_vq.append(visual_quantisation_error(expert.image.error).mean(-1))  # (B,)
            expert_ent.append(visual_entropy(expert.image.logits).mean(-1))
            expert_codes.append(expert.image.codes)  # (B, H, P)
            true_codes.append(ground_truth_image_codes(model, patchify(b["fut_latents"][:, :H], c.patch_size)))
            losses = compute_losses(model, {**b, "target_horizon": H}, epoch=1.0 + c.curriculum_warmup_epochs,
                                    generator=g)
            patches = patchify(b["fut_latents"][:, :H], c.patch_size)
            det_sq.append(float(losses["det_image"]) * B)
            patch_var.append(float(patches.var(correction=0)) * B)
    n = len(idx)
    codebooks = {}
    for name, codes, vq in (("image", image_codes, model.image_codebook), ("pose", pose_codes, model.pose_codebook),
                            ("action", action_codes, model.action_codebook)):
        codebooks[name] = {"size": vq.num_codes, "perplexity": usage_perplexity(torch.cat(codes), vq.num_codes),
                           "mean_cosine": mean_pairwise_cosine(vq.codebook())}
    slot_var, sample_var = code_variances(torch.cat(image_vecs))
    prior_ade, prior_fde = displacement_errors(torch.cat(prior_xy), torch.cat(true_xy))

    # DLP toward the expert's final pose from single histories, with real and with grey frames.
    planner = build_planner("dlp", model)
    dlp_xy, dlp_true, dlp_shift = [], [], []
    for j, w in enumerate(idx[:dlp_windows].tolist()):
        b = dataset.batch([w])
        goal = Goal(position=b["fut_poses"][0, H - 1, :2])
        plans = [planner.plan(History(poses=b["hist_poses"][0], actions=b["hist_actions"][0], latents=latents),
                              goal, generator=torch.Generator().manual_seed(seed + j))
                 for latents in (b["hist_latents"][0], grey_lat[0])]
        dlp_xy.append(torch.as_tensor(plans[0].poses[:, :2]))
        dlp_true.append(b["fut_poses"][0, :plans[0].poses.shape[0], :2])
        dlp_shift.append(float(np.linalg.norm(plans[0].poses[-1, :2] - plans[1].poses[-1, :2])))
    dlp_ade = dlp_fde = None
    if dlp_xy:
        dlp_ade, dlp_fde = displacement_errors(torch.stack(dlp_xy), torch.stack(dlp_true))
    return HealthReport(
        windows=n, vae_psnr_db=vae_psnr(model.vae, frames),
        thumbnail_psnr_db=thumbnail_psnr(frames, math.prod(model.vae.latent_shape)), codebooks=codebooks,
        image_between_slot_var=slot_var, image_between_sample_var=sample_var,
        det_image_mse_ratio=sum(det_sq) / max(sum(patch_var), 1e-12),
        prior_ade_m=prior_ade, prior_fde_m=prior_fde, dlp_ade_m=dlp_ade, dlp_fde_m=dlp_fde,
        grey_prior_shift_m=float(torch.cat(prior_shift).mean()), grey_dlp_shift_m=float(np.mean(dlp_shift)) if dlp_shift else None,
        grey_memory_change=mem_diff / max(mem_var, 1e-12),
        image_intent_mean_share=float((z_sum / z_count).pow(2).sum()) / max(z_sq / z_count, 1e-12),
        expert_signal=_signal_quantiles(torch.cat(expert_vq), torch.cat(expert_ent)),
        **dict(zip(("image_code_match", "image_code_match_chance"),
                   code_agreement(torch.cat(expert_codes), torch.cat(true_codes), model.image_codebook.num_codes))))


def _signal_quantiles(c_vq: torch.Tensor, c_ent: torch.Tensor) -> dict[str, float]:
    out = {}
    for name, v in (("c_vq", c_vq.float()), ("c_ent", c_ent.float())):
        out[f"{name}_median"] = float(v.quantile(0.5))
        out[f"{name}_p95"] = float(v.quantile(0.95))
    return out


_OPS = {">=": lambda v, t: v >= t, ">": lambda v, t: v > t, "<=": lambda v, t: v <= t}


def gate_failures(values: dict[str, float], gates: dict[str, tuple[str, float | str]] = RELEASE_GATES) -> list[str]:
    """The gates ``values`` misses, each as 'name=value (expected op threshold)', a threshold that
    names another value as 'op other=its value'."""
    out = []
    for name, (op, threshold) in gates.items():
        v = values.get(name)
        t = values.get(threshold) if isinstance(threshold, str) else threshold
        ok = v is not None and t is not None and math.isfinite(v) and math.isfinite(t) and _OPS[op](v, t)
        if not ok:
            expected = f"{threshold}={t!r}" if isinstance(threshold, str) else threshold
            out.append(f"{name}={v!r} (expected {op} {expected})")
    return out


def gate_values(report: HealthReport | dict) -> dict[str, float]:
    """The gated numbers of a report (or of its ``to_dict()`` / ``--json`` form), and the measured
    references the gates compare them with."""
    d = report.to_dict() if isinstance(report, HealthReport) else report
    probe = d.get("obstacle_probe")
    runs = d.get("collision_runs")
    latent_r2, thumbnail_r2 = gated_scores(d["latent_probe"]) if d.get("latent_probe") else (None, None)
    return {"vae_psnr_db": d["vae_psnr_db"], "thumbnail_psnr_db": d.get("thumbnail_psnr_db"),
            "latent_probe_r2": latent_r2, "thumbnail_probe_r2": thumbnail_r2,
            "image_perplexity": d["codebooks"]["image"]["perplexity"],
            "image_mean_cosine": d["codebooks"]["image"]["mean_cosine"],
            "det_image_mse_ratio": d["det_image_mse_ratio"],
            "collision_signal_fraction": (probe["collision_signal_fires"] / probe["scenes"]
                                          if probe and probe["scenes"] else None),
            "collision_run_fraction": runs["fires"] / runs["runs"] if runs and runs["runs"] else None,
            "collision_signal_control_fraction": (probe["control_fires"] / probe["control_scenes"]
                                                  if probe and probe.get("control_scenes") else None)}


def load_health_data(model, data_dirs: Sequence[str], *, split: str = "val", max_frames: int = 256,
                     val_fraction: float = 0.1, split_seed: int = 0, latent_store=None):
    """(dataset with latents attached, frames (N, 3, S, S)) of the held-out trajectories in
    ``data_dirs``: the trainer's validation split (``split="val"``) or every trajectory."""
    if split not in ("val", "all"):
        raise ValueError(f"split={split!r} is invalid: expected 'val' or 'all'")
    trajs = load_trajectories(list(data_dirs), dt=model.config.dt)
    if not trajs:
        raise ValueError(f"data: no trajectory found in {', '.join(map(str, data_dirs))}")
    if split == "val":
        trajs = split_trajectories(trajs, val_fraction, split_seed)[1]
    cache = LatentCache.build(model.vae, trajs, dtype=torch.float32, store=latent_store)
    dataset = GNMDataset(trajs, model.config, latent_cache=cache)
    paths = [p for t in trajs for p in t.images]
    step = max(1, len(paths) // max_frames)
    imgs = load_frames(paths[::step][:max_frames], model.config.image_size)  # (N, S, S, 3) uint8
    frames = torch.from_numpy(np.ascontiguousarray(imgs)).permute(0, 3, 1, 2).float() / 255.0
    return dataset, frames
