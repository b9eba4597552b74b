"""Small synthetic GNM-format datasets (tests, smoke runs, throughput measurements).

Each trajectory is a unicycle driven at 4 Hz through a flat world of coloured vertical posts; a
frame is a tiny pinhole rendering of the posts (nearer = taller and wider), so images carry the
robot's motion and a model has something to learn. Poses integrate the commanded (v, w) exactly
(constant over each 0.25 s step), so ``actions.npy`` (when written) and the poses agree — the
actions that :func:`hydra_server.training.gnm.derive_actions` recovers from the poses match.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from .gnm_writer import write_frame, write_poses

__all__ = ["unicycle_rollout", "render_frame", "write_trajectory", "write_synthetic_gnm"]


def unicycle_rollout(actions: np.ndarray, dt: float = 0.25, start=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Poses (N, 3) from actions (N, 2): pose t+1 = pose t moved by a_t for dt along an exact arc."""
    n = len(actions)
    poses = np.zeros((n, 3), np.float64)
    poses[0] = start
    for t in range(n - 1):
        x, y, th = poses[t]
        v, w = actions[t]
        if abs(w) < 1e-9:
            x, y = x + v * dt * math.cos(th), y + v * dt * math.sin(th)
        else:
            x += v / w * (math.sin(th + w * dt) - math.sin(th))
            y -= v / w * (math.cos(th + w * dt) - math.cos(th))
        poses[t + 1] = (x, y, th + w * dt)
    return poses


def _world(seed: int, n_posts: int = 60, extent: float = 10.0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-extent, extent, (n_posts, 2))
    colors = rng.integers(40, 256, (n_posts, 3))
    return xy, colors


def render_frame(pose: np.ndarray, world, width: int = 32, height: int = 24,
                 fov: float = math.radians(90)) -> np.ndarray:
    """uint8 (height, width, 3) BGR rendering of the posts seen from ``pose``."""
    xy, colors = world
    img = np.zeros((height, width, 3), np.uint8)
    img[height // 2:] = (60, 90, 60)  # ground
    img[:height // 2] = (200, 170, 140)  # sky
    x, y, th = pose
    d = xy - (x, y)
    fwd = math.cos(th) * d[:, 0] + math.sin(th) * d[:, 1]
    left = -math.sin(th) * d[:, 0] + math.cos(th) * d[:, 1]
    f = (width / 2) / math.tan(fov / 2)
    order = np.argsort(-fwd)  # far first, near drawn over
    for i in order:
        if fwd[i] < 0.2:
            continue
        u = width / 2 - f * left[i] / fwd[i]
        half_w = max(0.5, f * 0.3 / fwd[i])
        half_h = min(height, f * 1.0 / fwd[i])
        u0, u1 = int(round(u - half_w)), int(round(u + half_w))
        if u1 < 0 or u0 >= width:
            continue
        v0, v1 = int(round(height / 2 - half_h)), int(round(height / 2 + half_h / 2))
        img[max(0, v0):max(0, min(height, v1)), max(0, u0):min(width, max(u1, u0 + 1))] = colors[i]
    return img


def write_trajectory(folder: str | os.PathLike[str], poses: np.ndarray, *, actions: np.ndarray | None = None,
                     world=None, width: int = 32, height: int = 24, pickle_protocol: int = 4) -> Path:
    """Write one GNM trajectory folder: 0.jpg..T.jpg, traj_data.pkl (+ actions.npy when given)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    world = world if world is not None else _world(0)
    for t, pose in enumerate(poses):
        write_frame(folder, t, render_frame(pose, world, width, height))
    write_poses(folder, poses, actions, pickle_protocol)
    return folder


def write_synthetic_gnm(root: str | os.PathLike[str], n_trajectories: int = 6, length: int = 40, *, seed: int = 0,
                        with_actions: bool = True, dt: float = 0.25, width: int = 32, height: int = 24) -> list[Path]:
    """A dataset directory of ``n_trajectories`` folders ``traj_000``.. of ``length`` frames each.
    Commands: v in [0.3, 1.0] m/s, w a slow random sinusoid within +-0.8 rad/s."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    world = _world(seed)
    out = []
    for k in range(n_trajectories):
        t = np.arange(length)
        v = np.clip(0.65 + 0.35 * np.sin(2 * math.pi * t / rng.uniform(15, 40) + rng.uniform(0, 6.3)), 0.3, 1.0)
        w = 0.8 * np.sin(2 * math.pi * t / rng.uniform(10, 30) + rng.uniform(0, 6.3))
        actions = np.stack([v, w], axis=1)
        start = (rng.uniform(-4, 4), rng.uniform(-4, 4), rng.uniform(-math.pi, math.pi))
        poses = unicycle_rollout(actions, dt, start)
        out.append(write_trajectory(root / f"traj_{k:03d}", poses, actions=actions if with_actions else None,
                                    world=world, width=width, height=height))
    return out
