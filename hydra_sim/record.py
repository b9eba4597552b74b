"""Record expert demonstrations in the GNM dataset layout.

One folder per trajectory (``<family>_<index:06d>/``: frames, ``traj_data.pkl``, ``actions.npy``,
``meta.json``, and ``perturbed.npy`` when perturbation is on), so ``hydra-train`` reads simulated
and real datasets alike. Every episode is reproducible from the base seed (episode ``i`` tries
seeds derived from ``SeedSequence([S, i, attempt])``; a failed attempt is discarded and counted),
so the output does not depend on ``workers``, and each folder appears only when complete. With
perturbation off the recording is bit-identical to one made without the option. The layout, the
perturbation flags and what ``meta.json`` and ``dataset.json`` hold: docs/simulator.md §4.
"""
from __future__ import annotations

import json
import math
import os
import pickle
import shutil
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context

import cv2
import numpy as np

from hydra_sim.expert import ExpertParams, PerturbParams, clearance, perturb_seed, run_episode
from hydra_sim.scene import ALL_FAMILIES, generate_scenario

JPEG_QUALITY = 95
EVAL_DEMO_YAW_RANGE = math.radians(40.0)


def episode_seeds(base_seed: int, index: int, attempt: int) -> tuple[int, int]:
    """(scenario seed, expert seed) of an attempt; both plain ints."""
    a, b = np.random.SeedSequence([int(base_seed), int(index), int(attempt)]).generate_state(2, dtype=np.uint32)
    return int(a), int(b)


def write_gnm(folder: str, frames, poses: np.ndarray, actions: np.ndarray, meta: dict,
              perturbed: np.ndarray | None = None) -> None:
    """Write one trajectory folder (see module doc); ``poses`` (T+1, 3), ``actions`` (T+1, 2),
    ``perturbed`` (T+1,) bool or None (no ``perturbed.npy``)."""
    poses = np.asarray(poses, np.float64)
    actions = np.asarray(actions, np.float32)
    n = len(poses)
    if len(frames) != n or actions.shape != (n, 2) or poses.shape != (n, 3):
        raise ValueError(f"inconsistent episode: {len(frames)} frames, poses {poses.shape}, actions {actions.shape}")
    if perturbed is not None:
        perturbed = np.asarray(perturbed)
        if perturbed.dtype != np.bool_ or perturbed.shape != (n,):
            raise ValueError(f"inconsistent episode: perturbed {perturbed.dtype} {perturbed.shape}, "
                             f"expected bool ({n},)")
    os.makedirs(folder, exist_ok=True)
    for t, img in enumerate(frames):
        ok = cv2.imwrite(os.path.join(folder, f"{t}.jpg"), np.ascontiguousarray(img[:, :, ::-1]),
                         [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            raise OSError(f"could not write {folder}/{t}.jpg")
    traj = {"position": np.ascontiguousarray(poses[:, :2]), "yaw": np.ascontiguousarray(poses[:, 2])}
    with open(os.path.join(folder, "traj_data.pkl"), "wb") as f:
        pickle.dump(traj, f, protocol=4)
    np.save(os.path.join(folder, "actions.npy"), actions, allow_pickle=False)
    if perturbed is not None:
        np.save(os.path.join(folder, "perturbed.npy"), perturbed, allow_pickle=False)
    with open(os.path.join(folder, "meta.json"), "w") as f:
        json.dump(meta, f, indent=1)


@dataclass
class EpisodeResult:
    index: int
    family: str
    kept: bool
    name: str | None
    frames: int
    discarded: Counter = field(default_factory=Counter)
    seconds: float = 0.0
    perturbed_frames: int = 0
    bursts: int = 0


def record_episode(out: str, index: int, family: str, base_seed: int, image_size: int = 64,
                   max_attempts: int = 5, supersample: int = 2,
                   perturb: PerturbParams | None = None) -> EpisodeResult:
    """Record episode ``index`` into ``out`` (retrying failed attempts); see module doc.
    ``perturb``: perturbed demonstrations when given and enabled (see module doc)."""
    if perturb is not None and not perturb.enabled:
        perturb = None
    from hydra_sim.world import SimWorld  # pybullet only where it is needed

    t0 = time.perf_counter()
    discarded: Counter = Counter()
    for attempt in range(max_attempts):
        sc_seed, ex_seed = episode_seeds(base_seed, index, attempt)
        sc = generate_scenario(family, sc_seed)
        rng = np.random.default_rng(ex_seed)
        params = ExpertParams.sample(rng)
        if family != "training":  # demonstrations of the evaluation families: any heading in +-40 deg
            sc = sc.with_start_yaw_offset(float(rng.uniform(-EVAL_DEMO_YAW_RANGE, EVAL_DEMO_YAW_RANGE)))
        with SimWorld(sc, image_size=image_size, supersample=supersample) as world:
            p_seed = perturb_seed(ex_seed) if perturb is not None else None
            ep = run_episode(world, params, render=True, perturb=perturb, perturb_seed=p_seed)
            goal_odom = world.goal_odom().tolist()
            limits = dict(dt=world.dt, max_speed=world.max_speed, max_yaw_rate=world.max_yaw_rate,
                          max_accel=world.max_accel, max_yaw_accel=world.max_yaw_accel)
        if not ep.success:
            discarded[ep.reason] += 1
            continue
        name = f"{family}_{index:06d}"
        steps = np.diff(ep.poses[:, :2], axis=0)
        meta = {
            "family": family, "layout": sc.layout, "seed": sc_seed, "episode": index, "attempt": attempt,
            "base_seed": int(base_seed), "start_yaw_offset": sc.start_yaw_offset,
            "start_yaw_offset_deg": math.degrees(sc.start_yaw_offset),
            "expert": params.to_dict(), "expert_seed": ex_seed,
            "success": bool(ep.success), "reason": ep.reason, "collided": bool(ep.collided),
            "frames": len(ep.poses), "steps": ep.steps, "duration_s": ep.duration,
            "final_distance_m": ep.final_distance,
            "path_length_m": float(np.linalg.norm(steps, axis=1).sum()),
            "goal_odom": goal_odom, "start_world": list(sc.start), "goal_world": list(sc.goal),
            "image_size": image_size, "frame": "odometry (start pose = origin)",
            "actions": "commanded (v m/s, w rad/s) after frame t; last row repeats",
            "max_command_limit_gap": float(np.abs(ep.actions - ep.applied).max()),
            **limits,
        }
        if perturb is not None:
            meta["perturbation"] = {
                **perturb.to_dict(), "seed": p_seed, "bursts": [[int(k), int(n)] for k, n in ep.bursts],
                "perturbed_steps": int(ep.perturbed[:-1].sum()), "replans": int(ep.replans),
                "min_clearance_m": float(clearance(sc, ep.poses).min()),
                "file": "perturbed.npy: (T+1,) bool, row t True when action t was perturbed; last row repeats",
            }
        tmp = os.path.join(out, f".tmp-{name}-{os.getpid()}")
        final = os.path.join(out, name)
        if os.path.exists(tmp):
            shutil.rmtree(tmp)
        write_gnm(tmp, ep.frames, ep.poses, ep.actions, meta, perturbed=ep.perturbed)
        if os.path.exists(final):
            shutil.rmtree(final)
        os.replace(tmp, final)
        n_pert = int(ep.perturbed[:-1].sum()) if ep.perturbed is not None else 0
        return EpisodeResult(index, family, True, name, len(ep.poses), discarded, time.perf_counter() - t0,
                             n_pert, len(ep.bursts))
    return EpisodeResult(index, family, False, None, 0, discarded, time.perf_counter() - t0)


def _record_star(args):
    return record_episode(*args)


def record_dataset(out: str, episodes: int, seed: int, families=("training",), image_size: int = 64,
                   workers: int = 1, max_attempts: int = 5, supersample: int = 2, overwrite: bool = False,
                   progress=None, perturb: PerturbParams | None = None) -> dict:
    """Record ``episodes`` trajectories into ``out``; returns (and writes ``dataset.json``) a summary.
    ``perturb``: perturbed demonstrations (see module doc); None or disabled: off."""
    families = tuple(families)
    if perturb is not None and not perturb.enabled:
        perturb = None
    bad = [f for f in families if f not in ALL_FAMILIES]
    if bad or not families:
        raise ValueError(f"unknown families {bad}; expected some of {ALL_FAMILIES}")
    os.makedirs(out, exist_ok=True)
    existing = [e for e in os.listdir(out) if not e.startswith(".")]
    if existing and not overwrite:
        raise FileExistsError(f"{out} is not empty ({len(existing)} entries); pass overwrite=True (--overwrite)")
    jobs = [(out, i, families[i % len(families)], seed, image_size, max_attempts, supersample, perturb)
            for i in range(episodes)]
    t0 = time.perf_counter()
    results: list[EpisodeResult] = []
    if workers <= 1:
        for j in jobs:
            results.append(record_episode(*j))
            if progress:
                progress(results[-1], len(results), len(jobs))
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as ex:
            for r in ex.map(_record_star, jobs, chunksize=1):
                results.append(r)
                if progress:
                    progress(r, len(results), len(jobs))
    wall = time.perf_counter() - t0
    per_family = {}
    for f in families:
        rs = [r for r in results if r.family == f]
        disc = sum((r.discarded for r in rs), Counter())
        n_disc = sum(disc.values())
        kept = sum(r.kept for r in rs)
        per_family[f] = {"kept": kept, "discarded": n_disc, "discarded_by_reason": dict(disc),
                         "failed_indices": [r.index for r in rs if not r.kept],
                         "discard_rate": n_disc / max(1, kept + n_disc)}
    frames = sum(r.frames for r in results)
    summary = {
        # The folder's name, not its path: a dataset.json travels, this machine's folders do not.
        "out": os.path.basename(os.path.abspath(out)),
        "episodes_requested": episodes, "seed": seed, "families": list(families),
        "image_size": image_size, "workers": workers, "max_attempts": max_attempts, "supersample": supersample,
        "kept": sum(r.kept for r in results),
        "discarded": sum(v["discarded"] for v in per_family.values()),
        "frames": frames, "seconds": wall, "frames_per_second": frames / max(wall, 1e-9),
        "per_family": per_family, "trajectories": [r.name for r in results if r.kept],
    }
    if perturb is not None:
        kept_results = [r for r in results if r.kept]
        steps = sum(r.frames - 1 for r in kept_results)
        summary["perturbation"] = {
            **perturb.to_dict(), "bursts": sum(r.bursts for r in kept_results),
            "perturbed_steps": sum(r.perturbed_frames for r in kept_results),
            "perturbed_share": sum(r.perturbed_frames for r in kept_results) / max(1, steps),
        }
    with open(os.path.join(out, "dataset.json"), "w") as f:
        json.dump(summary, f, indent=1)
    return summary


def load_gnm_trajectory(folder: str) -> dict:
    """Read one recorded folder back (images, positions, yaws, actions, meta, and ``perturbed``
    when recorded) -- for tests/tools.

    ``traj_data.pkl`` is unpickled with a restricted unpickler that only admits numpy array
    reconstruction (the GNM format forces pickle; nothing else is allowed to load).
    """
    with open(os.path.join(folder, "traj_data.pkl"), "rb") as f:
        traj = _SafeUnpickler(f).load()
    n = len(traj["position"])
    frames = [cv2.imread(os.path.join(folder, f"{t}.jpg"))[:, :, ::-1] for t in range(n)]
    with open(os.path.join(folder, "meta.json")) as f:
        meta = json.load(f)
    out = {"frames": frames, "position": traj["position"], "yaw": traj["yaw"],
           "actions": np.load(os.path.join(folder, "actions.npy"), allow_pickle=False), "meta": meta}
    if os.path.exists(os.path.join(folder, "perturbed.npy")):
        out["perturbed"] = np.load(os.path.join(folder, "perturbed.npy"), allow_pickle=False)
    return out


class _SafeUnpickler(pickle.Unpickler):
    _ALLOWED = {
        ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
        ("numpy", "ndarray"), ("numpy", "dtype"),
        ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    }

    def find_class(self, module, name):
        if (module, name) in self._ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"traj_data.pkl: refusing to load {module}.{name}")
