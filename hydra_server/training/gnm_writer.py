"""Writing GNM trajectory folders (the layout :mod:`hydra_server.training.gnm` reads).

Shared by the synthetic datasets and the bag converter so the layout is written in one place:
``<t>.jpg`` frames, ``traj_data.pkl`` ({"position": (T+1, 2), "yaw": (T+1,)} float64) and an
optional ``actions.npy`` (T+1, 2). No torch: the converter runs without the server extra.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import cv2
import numpy as np

__all__ = ["write_frame", "write_poses"]


def write_frame(folder: str | os.PathLike[str], t: int, bgr: np.ndarray, quality: int = 95) -> Path:
    """Write frame ``t`` (uint8 BGR or grey image) of a trajectory folder as ``<t>.jpg``."""
    path = Path(folder) / f"{t}.jpg"
    if not cv2.imwrite(str(path), bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)]):
        raise OSError(f"{path}: could not write the JPEG frame")
    return path


def write_poses(folder: str | os.PathLike[str], poses: np.ndarray, actions: np.ndarray | None = None,
                pickle_protocol: int = 4) -> None:
    """Write ``traj_data.pkl`` from poses (T+1, 3) = (x, y, yaw), and ``actions.npy`` when given."""
    folder = Path(folder)
    poses = np.asarray(poses, np.float64)
    with open(folder / "traj_data.pkl", "wb") as f:
        pickle.dump({"position": np.ascontiguousarray(poses[:, :2]), "yaw": np.ascontiguousarray(poses[:, 2])}, f,
                    protocol=pickle_protocol)
    if actions is not None:
        np.save(folder / "actions.npy", np.asarray(actions, np.float64))
