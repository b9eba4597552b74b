"""Does a frame's representation hold where the obstacles are? A linear probe per latent cell.

The collision signal (C_vq / C_ent before contact) can only fire if the VAE latent encodes what
the robot can touch, so this measures it: each latent cell's share of pixels that pybullet's
segmentation labels obstacle (``obstacle``), or obstacle or wall (``solid``, what the release gate
reads), predicted by a closed-form ridge regression from the latent, from a thumbnail with as many
values (the reference the latent must match), optionally from the raw pixels, and from no frame
at all (the cell prior). Fitted on frames of training scenes, scored on other scenes; the gate
reads R^2 against each cell's own mean, which credits only what the frame tells beyond where
occupied cells usually are. Targets, frames, probe and scores: docs/diagnostics.md §3;
``benchmarks/bench_latent_probe.py`` prints the table, the health report (:mod:`.checkpoint_health`)
runs a small one for its release gates.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cv2
import numpy as np
import torch

__all__ = ["OCCUPIED", "TARGETS", "GATED_TARGET", "GATED_SCORE", "TRAIN_SEEDS", "TEST_SEEDS", "ProbeFrames", "expert_routes",
           "approach_routes", "pick_poses", "render_frames", "probe_frames", "cell_occupancy", "thumbnail_side",
           "thumbnail", "thumbnail_values", "psnr", "fit_ridge", "r2_score", "roc_auc", "balanced_accuracy",
           "probe_scores", "latent_probe", "gated_scores", "latent_probe_report"]

OCCUPIED = 0.25
TARGETS = {"obstacle": ("obstacle",), "solid": ("obstacle", "wall")}
GATED_TARGET = "solid"
GATED_SCORE = "r2"
ALPHAS = tuple(float(10.0 ** k) for k in np.arange(-4.0, 4.01, 0.5))  # lambda / n, 1e-4 .. 1e4
VAL_EVERY = 4
FRAMES_PER_SCENE = 4  # scenes per split = frames / this: many scenes, a few poses each


@dataclass(frozen=True)
class FrameSeeds:
    routes: int  # base seed of the training-family expert episodes (hydra-sim record --seed)
    approaches: int  # first obstructed scene seed of the straight drives


TRAIN_SEEDS = FrameSeeds(routes=1000, approaches=8100)
TEST_SEEDS = FrameSeeds(routes=7000, approaches=9100)


@dataclass
class ProbeFrames:
    frames: np.ndarray  # (N, S, S, 3) uint8
    labels: np.ndarray  # (N, S, S) int8, hydra_sim.world LABEL_*
    scenes: np.ndarray  # (N,) int: which scene (route) each frame shows, for splits by scene
    sources: np.ndarray  # (N,) str: "route" or "approach"


# ---- frames ---------------------------------------------------------------------------------------

def expert_routes(episodes: int, seed: int, family: str = "training", max_attempts: int = 5):
    """[(scenario, world poses (T+1, 3))] of the episodes ``hydra-sim record`` keeps (see
    ``record_episode``: the same seeds, expert parameters and retries), without rendering."""
    from hydra_sim.expert import ExpertParams, run_episode
    from hydra_sim.record import EVAL_DEMO_YAW_RANGE, episode_seeds
    from hydra_sim.scene import generate_scenario
    from hydra_sim.world import SimWorld

    out = []
    for i in range(episodes):
        for attempt in range(max_attempts):
            sc_seed, ex_seed = episode_seeds(seed, i, attempt)
            sc = generate_scenario(family, sc_seed)
            rng = np.random.default_rng(ex_seed)
            params = ExpertParams.sample(rng)
            if family != "training":
                sc = sc.with_start_yaw_offset(float(rng.uniform(-EVAL_DEMO_YAW_RANGE, EVAL_DEMO_YAW_RANGE)))
            with SimWorld(sc) as world:
                ep = run_episode(world, params, render=False)
            if ep.success:
                sx, sy, syaw = sc.start
                c, s = math.cos(syaw), math.sin(syaw)
                ox, oy, oyaw = ep.poses.T
                out.append((sc, np.stack([sx + c * ox - s * oy, sy + s * ox + c * oy, oyaw + syaw], 1)))
                break
    return out


def approach_routes(runs: int, seed: int, *, max_seconds: float = 15.0, max_seeds: int = 200):
    """[(scenario, world poses (T, 3))] of ``runs`` obstructed scenes (seeds from ``seed``) driven
    straight on at the probes' SPEED from the start pose until the robot touches something, as
    :func:`.obstacle_probes.collision_runs` drives them (scenes reaching nothing within
    ``max_seconds`` are skipped), without rendering."""
    from .obstacle_probes import SPEED
    from hydra_sim.scene import generate_scenario
    from hydra_sim.world import SimWorld

    out = []
    for s in range(seed, seed + max_seeds):
        if len(out) >= runs:
            break
        sc = generate_scenario("obstructed", s, start_yaw_offset=0.0)
        with SimWorld(sc) as world:
            poses, hit = [], False
            for _ in range(int(max_seconds / world.dt)):
                poses.append(world.world_pose())
                if world.step(SPEED, 0.0).collided:
                    hit = True
                    break
        if hit:
            out.append((sc, np.stack(poses)))
    return out


def pick_poses(routes, n: int):
    """[(scenario, poses)] of ``n`` poses taken evenly over all poses of ``routes`` (every
    len // n-th), routes left without a pose dropped."""
    flat = [(j, t) for j, (_, poses) in enumerate(routes) for t in range(len(poses))]
    chosen = flat[::max(1, len(flat) // max(n, 1))][:n]
    picks = [(sc, poses[[t for j2, t in chosen if j2 == j]]) for j, (sc, poses) in enumerate(routes)]
    return [(sc, p) for sc, p in picks if len(p)]


def render_frames(picks, jpeg_quality: int | None = None, supersample: int = 2, image_size: int = 64):
    """(frames (N, S, S, 3) uint8, labels (N, S, S) int8) of the picked poses, each frame through
    JPEG at ``jpeg_quality`` (0: none; default the recorder's, ``hydra_sim.record.JPEG_QUALITY``)."""
    from hydra_sim.record import JPEG_QUALITY
    from hydra_sim.world import SimWorld

    jpeg_quality = JPEG_QUALITY if jpeg_quality is None else jpeg_quality

    frames, labels = [], []
    for sc, poses in picks:
        with SimWorld(sc, image_size=image_size, supersample=supersample) as world:
            for x, y, yaw in poses:
                img, lab = world.render_labels_at(float(x), float(y), float(yaw))
                if jpeg_quality > 0:
                    _, buf = cv2.imencode(".jpg", img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
                    img = cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1]
                frames.append(img)
                labels.append(lab)
    return np.stack(frames), np.stack(labels)


def probe_frames(n: int, seeds: FrameSeeds, image_size: int = 64) -> ProbeFrames:
    """``n`` frames, half of expert routes and half of straight approaches (see the module doc),
    from about n / FRAMES_PER_SCENE scenes."""
    n_routes = n // 2
    sources = {"route": (n_routes, expert_routes(math.ceil(n_routes / FRAMES_PER_SCENE), seeds.routes)),
               "approach": (n - n_routes, approach_routes(math.ceil((n - n_routes) / FRAMES_PER_SCENE),
                                                          seeds.approaches))}
    frames, labels, scenes, names = [], [], [], []
    next_scene = 0  # scene ids unique across the sources
    for name, (count, routes) in sources.items():
        picks = pick_poses(routes, count)
        f, lab = render_frames(picks, image_size=image_size)
        frames.append(f)
        labels.append(lab)
        scenes.append(next_scene + np.repeat(np.arange(len(picks)), [len(p) for _, p in picks]))
        names.append(np.full(len(f), name))
        next_scene += len(picks)
    return ProbeFrames(*(np.concatenate(x) for x in (frames, labels, scenes, names)))


# ---- targets and representations ------------------------------------------------------------------

def cell_occupancy(labels: np.ndarray, grid: int, classes=("obstacle",)) -> np.ndarray:
    """(N, grid * grid) share of each cell's single-label pixels whose label is in ``classes``
    ("obstacle", "wall"); row-major cells, edge pixels (LABEL_MIXED) in neither count."""
    from hydra_sim.world import LABEL_MIXED, LABEL_OBSTACLE, LABEL_WALL

    codes = [{"obstacle": LABEL_OBSTACLE, "wall": LABEL_WALL}[c] for c in classes]
    N, S, _ = labels.shape
    k = S // grid
    cells = labels.reshape(N, grid, k, grid, k).transpose(0, 1, 3, 2, 4).reshape(N, grid * grid, k * k)
    hit = np.isin(cells, codes).sum(-1)
    solid = (cells != LABEL_MIXED).sum(-1)
    return hit / np.maximum(solid, 1)


def thumbnail_side(values: int) -> int:
    """The largest n with 3 n^2 <= ``values``: an RGB thumbnail with at most as many values."""
    n = math.isqrt(values // 3)
    if n < 1:
        raise ValueError(f"values={values}: an RGB thumbnail needs at least 3")
    return n


def thumbnail(img: np.ndarray, n: int) -> np.ndarray:
    """``img`` (S, S, 3) uint8 resized to n x n by area averaging and back to S bicubically; n = 1
    is the mean colour."""
    S = img.shape[0]
    small = cv2.resize(img, (n, n), interpolation=cv2.INTER_AREA)
    if n == 1:
        return np.broadcast_to(small.reshape(1, 1, 3), img.shape).copy()
    return cv2.resize(small, (S, S), interpolation=cv2.INTER_CUBIC)


def thumbnail_values(frames: np.ndarray, n: int) -> np.ndarray:
    """(N, 3 n^2) float: each frame's n x n area thumbnail (the values :func:`thumbnail` upsamples)."""
    return np.stack([cv2.resize(f, (n, n), interpolation=cv2.INTER_AREA).reshape(-1) for f in frames]).astype(np.float64)


def psnr(a: np.ndarray, b: np.ndarray, peak: float = 255.0) -> float:
    """10 log10(peak^2 / MSE), the MSE pooled over every value of ``a`` against ``b``."""
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return 10 * math.log10(peak ** 2 / max(mse, 1e-12))


def _to_unit(frames: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float() / 255.0


@torch.no_grad()
def _latents(vae, frames: np.ndarray, batch: int = 64) -> torch.Tensor:
    return torch.cat([vae.encode(_to_unit(frames[i:i + batch])) for i in range(0, len(frames), batch)])


@torch.no_grad()
def _vae_psnr(vae, frames: np.ndarray, latents: torch.Tensor, batch: int = 64) -> float:
    rec = torch.cat([vae.decode(latents[i:i + batch]) for i in range(0, len(latents), batch)])
    return psnr(rec.float().numpy(), _to_unit(frames).numpy(), peak=1.0)


# ---- probe ----------------------------------------------------------------------------------------

@dataclass
class _Ridge:
    mean: np.ndarray  # (d,) feature means
    std: np.ndarray  # (d,)
    y_mean: np.ndarray  # (k,)
    weights: np.ndarray  # (d, k)

    def predict(self, X: np.ndarray) -> np.ndarray:
        return ((X - self.mean) / self.std) @ self.weights + self.y_mean


def _ridge_path(X: np.ndarray, Y: np.ndarray, lambdas):
    """[_Ridge] for each lambda from one SVD of the standardised X (see the module doc)."""
    mean, std = X.mean(0), X.std(0)
    std = np.where(std > 1e-12, std, 1.0)  # constant features: left at zero after centring
    y_mean = Y.mean(0)
    U, s, Vt = np.linalg.svd((X - mean) / std, full_matrices=False)
    UtY = U.T @ (Y - y_mean)
    return [_Ridge(mean, std, y_mean, Vt.T @ ((s / (s ** 2 + lam))[:, None] * UtY)) for lam in lambdas]


def fit_ridge(X: np.ndarray, Y: np.ndarray, groups: np.ndarray) -> tuple[_Ridge, float]:
    """(ridge fitted on all rows, its alpha): alpha from :data:`ALPHAS` minimising the validation
    error, the validation rows those whose group g has g % VAL_EVERY == VAL_EVERY - 1."""
    val = groups % VAL_EVERY == VAL_EVERY - 1
    if val.all() or not val.any():
        raise ValueError(f"fit_ridge: {int(val.sum())} of {len(val)} rows in the validation split; "
                         f"expected some, from at least {VAL_EVERY} groups")
    n_fit = int((~val).sum())
    path = _ridge_path(X[~val], Y[~val], [a * n_fit for a in ALPHAS])
    errors = [float(((m.predict(X[val]) - Y[val]) ** 2).sum()) for m in path]
    alpha = ALPHAS[int(np.argmin(errors))]
    (model,) = _ridge_path(X, Y, [alpha * len(X)])
    return model, alpha


def r2_score(Y: np.ndarray, P: np.ndarray) -> float:
    """1 - sum (Y - P)^2 / sum (Y - column mean of Y)^2 over all entries of (N, k) arrays."""
    sst = float(((Y - Y.mean(0)) ** 2).sum())
    return 1.0 - float(((Y - P) ** 2).sum()) / sst if sst > 0 else float("nan")


def roc_auc(positive: np.ndarray, score: np.ndarray) -> float:
    """P(score of a positive > score of a negative) + P(tie) / 2 over all pairs (Mann-Whitney)."""
    positive, score = positive.reshape(-1).astype(bool), score.reshape(-1)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(score, kind="mergesort")
    ranks = np.empty(len(score))
    ranks[order] = np.arange(1, len(score) + 1)
    _, inverse, counts = np.unique(score, return_inverse=True, return_counts=True)
    # tied scores share their mean rank: sum of the tied ranks / how many
    ranks = (np.bincount(inverse, weights=ranks) / counts)[inverse]
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def balanced_accuracy(positive: np.ndarray, predicted: np.ndarray) -> float:
    """(TPR + TNR) / 2 of boolean predictions."""
    positive, predicted = positive.reshape(-1).astype(bool), predicted.reshape(-1).astype(bool)
    if positive.all() or not positive.any():
        return float("nan")
    return float((predicted[positive].mean() + (~predicted[~positive]).mean()) / 2)


def probe_scores(Y: np.ndarray, P: np.ndarray) -> dict[str, float]:
    """R^2, ROC AUC and balanced accuracy (occupied: >= OCCUPIED) of predictions P of Y (N, cells)."""
    occupied = Y >= OCCUPIED
    return {"r2": r2_score(Y, P), "auc": roc_auc(occupied, P),
            "balanced_accuracy": balanced_accuracy(occupied, P >= OCCUPIED),
            "occupied_share": float(occupied.mean())}


def _representations(vae, train: ProbeFrames, test: ProbeFrames, raw: bool, psnr_db: bool) -> dict:
    """name -> (training rows, held-out rows, PSNR of the held-out frames or None)."""
    n = thumbnail_side(math.prod(vae.latent_shape))
    lat_train, lat_test = _latents(vae, train.frames), _latents(vae, test.frames)
    reps = {"latent": (lat_train.flatten(1).double().numpy(), lat_test.flatten(1).double().numpy(),
                       _vae_psnr(vae, test.frames, lat_test) if psnr_db else None),
            "thumbnail": (thumbnail_values(train.frames, n), thumbnail_values(test.frames, n),
                          psnr(test.frames, np.stack([thumbnail(f, n) for f in test.frames])) if psnr_db else None),
            "cell prior": (np.zeros((len(train.frames), 0)), np.zeros((len(test.frames), 0)), None)}
    if raw:
        reps["raw"] = (train.frames.reshape(len(train.frames), -1).astype(np.float64),
                       test.frames.reshape(len(test.frames), -1).astype(np.float64),
                       float("inf") if psnr_db else None)
    return reps


def latent_probe(vae, train: ProbeFrames, test: ProbeFrames, *, raw: bool = False, psnr_db: bool = True) -> dict:
    """The probe of every representation and target (module doc): {"grid", "thumbnail_side",
    "rows": [{"representation", "values", "psnr_db", <target>: {"r2", "auc", "balanced_accuracy",
    "occupied_share", "alpha", "by_source": {"route" | "approach": the same scores}}}]}.
    ``psnr_db=False`` skips the PSNRs (and the VAE's decode)."""
    C, h, w = vae.latent_shape
    S = train.frames.shape[1]
    if h != w or S % h:
        raise ValueError(f"latent grid {h} x {w}: expected a square grid dividing the {S} px frames")
    targets = {t: (cell_occupancy(train.labels, h, c), cell_occupancy(test.labels, h, c)) for t, c in TARGETS.items()}
    rows = []
    for name, (X_train, X_test, db) in _representations(vae, train, test, raw, psnr_db).items():
        row = {"representation": name, "values": X_train.shape[1], "psnr_db": db}
        for target, (Y_train, Y_test) in targets.items():
            if X_train.shape[1]:
                model, alpha = fit_ridge(X_train, Y_train, train.scenes)
                P = model.predict(X_test)
            else:  # the cell prior: each cell's training mean
                alpha, P = None, np.broadcast_to(Y_train.mean(0), Y_test.shape)
            by_source = {src: probe_scores(Y_test[test.sources == src], P[test.sources == src])
                         for src in np.unique(test.sources).tolist()}
            row[target] = {**probe_scores(Y_test, P), "alpha": alpha, "by_source": by_source}
        rows.append(row)
    return {"grid": h, "thumbnail_side": thumbnail_side(C * h * w), "rows": rows}


def gated_scores(probe: dict) -> tuple[float, float]:
    """(latent, thumbnail) :data:`GATED_SCORE` of :data:`GATED_TARGET` in a :func:`latent_probe` result."""
    by_name = {r["representation"]: r for r in probe["rows"]}
    return tuple(float(by_name[name][GATED_TARGET][GATED_SCORE]) for name in ("latent", "thumbnail"))


def latent_probe_report(vae, *, train_frames: int = 512, test_frames: int = 192, raw: bool = False,
                        psnr_db: bool = True) -> dict:
    """:func:`latent_probe` on ``train_frames`` frames of :data:`TRAIN_SEEDS` scenes and
    ``test_frames`` of :data:`TEST_SEEDS` scenes, with their counts, seeds and seconds."""
    t0 = time.perf_counter()
    S = vae.image_size
    train, test = probe_frames(train_frames, TRAIN_SEEDS, S), probe_frames(test_frames, TEST_SEEDS, S)
    t1 = time.perf_counter()
    out = latent_probe(vae, train, test, raw=raw, psnr_db=psnr_db)
    return {**out, "train_frames": len(train.frames), "test_frames": len(test.frames),
            "train_scenes": int(len(np.unique(train.scenes))), "test_scenes": int(len(np.unique(test.scenes))),
            "occupied": OCCUPIED, "gated": {"target": GATED_TARGET, "score": GATED_SCORE},
            "seeds": {"train": vars(TRAIN_SEEDS), "test": vars(TEST_SEEDS)},
            "seconds": {"frames": t1 - t0, "probe": time.perf_counter() - t1}}
