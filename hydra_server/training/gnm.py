"""GNM-format navigation datasets (the GNM / ViNT / NoMaD corpus layout) as Hydra training windows.

Reads trajectory folders (``traj_data.pkl`` with a restricted unpickler, never ``pickle.load``),
derives actions, builds the windows, splits by trajectory and caches the frames' VAE latents
(:class:`LatentCache`). docs/training.md §1 describes the layout, the allowed pickle globals, the
windows and the split.
"""

from __future__ import annotations

import hashlib
import io
import logging
import math
import os
import pickle
import stat
import tokenize
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import torch

from ..model.geometry import to_frame
from ..model.images import (
    MAX_ASPECT,
    MAX_FRAME_PIXELS,
    centre_crop,
    encoded_size,
    to_model_size,
)

if TYPE_CHECKING:
    from ..model.config import HydraConfig
    from ..model.vae import VAEAdapter

__all__ = [
    "BACKWARD_THRESHOLD_M", "MAX_ASPECT", "MAX_PKL_BYTES", "GNMDataset", "GNMError", "LatentCache",
    "RestrictedUnpickler", "Trajectory", "UnsafePickleError", "derive_actions", "find_trajectories",
    "load_frames", "load_image", "load_traj_data", "load_trajectories", "load_trajectory", "split_fraction",
    "split_trajectories"
]

log = logging.getLogger(__name__)

# A traj_data.pkl holds 3 float64 numbers a frame (24 bytes): 16 MiB is ~700 000 frames, 48 hours
# at 4 Hz, far beyond any GNM trajectory (minutes). A bigger file is not a trajectory.
MAX_PKL_BYTES = 16 * 1024 * 1024
# actions.npy: 2 float64 a frame; the same frame bound.
MAX_ACTIONS_BYTES = 16 * 1024 * 1024
# perturbed.npy: 1 byte a frame; the same frame bound.
MAX_PERTURBED_BYTES = 1024 * 1024
# One frame file: GNM's JPEGs are tens of kB; a bigger file is no camera frame.
MAX_FRAME_BYTES = 64 * 1024 * 1024
# GNM's filter: a window is dropped when any future step moves backwards by more than 5 cm.
BACKWARD_THRESHOLD_M = 0.05
# Largest |yaw change| per step used in the arc correction (beyond it the factor is capped).
_MAX_ARC_THETA = math.pi / 2


class GNMError(ValueError):
    """A GNM dataset file is missing, unsafe, corrupt or malformed (the message names the file)."""


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle asks for something a dict of numeric numpy arrays does not need (refused unrun)."""


# --- restricted unpickling -----------------------------------------------------------------------
def _np_core_module(name: str):
    """numpy's own ``_core.<name>`` (numpy >= 2) or ``core.<name>`` (numpy 1.x), imported normally."""
    import importlib

    for base in ("numpy._core", "numpy.core"):
        try:
            return importlib.import_module(f"{base}.{name}")
        except ImportError:
            continue
    raise ImportError(f"numpy has no _core.{name} / core.{name}")


class _NdarrayToken:
    """Stands for ``numpy.ndarray`` inside a pickle: only :func:`_safe_reconstruct` accepts it, so
    the file can never call the ndarray constructor itself (which allocates any shape it is given)."""

    def __repr__(self) -> str:
        return "numpy.ndarray"

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        raise UnsafePickleError("calling numpy.ndarray(...) directly is not allowed (it allocates any shape "
                                     "it is given; numpy's own pickles only pass it to _reconstruct)")


_NDARRAY = _NdarrayToken()


def _check_dtype(dt: np.dtype) -> np.dtype:
    if dt.hasobject:
        raise UnsafePickleError(f"object dtype {dt} is not allowed (it would let the file embed arbitrary "
                                     f"objects); traj_data.pkl holds numeric arrays only")
    return dt


def _safe_reconstruct(subtype: Any, shape: Any, dtype: Any) -> np.ndarray:
    # numpy writes exactly _reconstruct(ndarray, (0,), b'b') and fills the array with BUILD
    # (ndarray.__setstate__, which checks the data length against the shape).
    if subtype is not _NDARRAY:
        raise UnsafePickleError(f"_reconstruct of {subtype!r} is not allowed (only numpy.ndarray)")
    if not isinstance(shape, tuple) or not all(isinstance(s, int) for s in shape) or math.prod(shape) != 0:
        raise UnsafePickleError(f"_reconstruct with shape {shape!r} is not allowed (numpy writes an empty "
                                     f"array and fills it from its pickled state)")
    return _np_core_module("multiarray")._reconstruct(np.ndarray, shape, dtype)


def _safe_dtype(obj: Any, align: Any = False, copy: Any = False) -> np.dtype:
    if not isinstance(obj, str) or not isinstance(align, bool) or not isinstance(copy, bool):
        raise UnsafePickleError(f"numpy.dtype({obj!r}, {align!r}, {copy!r}) is not allowed (numpy pickles "
                                     f"dtypes by their type string)")
    return _check_dtype(np.dtype(obj, align, copy))


def _safe_scalar(dtype: Any, data: Any = None) -> Any:
    if not isinstance(dtype, np.dtype) or not isinstance(data, (bytes, bytearray)):
        raise UnsafePickleError("numpy scalar: expected (dtype, bytes) arguments")
    return _np_core_module("multiarray").scalar(_check_dtype(dtype), data)


def _safe_frombuffer(buf: Any, dtype: Any, shape: Any, order: Any) -> np.ndarray:
    if not isinstance(buf, (bytes, bytearray, pickle.PickleBuffer)) or not isinstance(dtype, np.dtype):
        raise UnsafePickleError("numpy _frombuffer: expected (buffer, dtype, shape, order) arguments")
    # The buffer came from the (size-limited) file, and reshape checks that the shape fits it.
    return _np_core_module("numeric")._frombuffer(buf, _check_dtype(dtype), shape, order)


def _latin1_encode(text: Any, encoding: Any = "utf-8", errors: Any = "strict") -> bytes:
    # Protocols 0-2 store bytes as _codecs.encode(str, 'latin1'); no other codec is needed.
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1", "iso-8859-1", "iso8859-1"):
        raise UnsafePickleError(f"_codecs.encode with encoding {encoding!r} is not allowed (latin-1 only)")
    return text.encode("latin-1", "strict")


_ALLOWED_GLOBALS: dict[tuple[str, str], Callable[..., Any] | _NdarrayToken] = {}
for _base in ("numpy._core", "numpy.core"):
    _ALLOWED_GLOBALS[(f"{_base}.multiarray", "_reconstruct")] = _safe_reconstruct
    _ALLOWED_GLOBALS[(f"{_base}.multiarray", "scalar")] = _safe_scalar
    _ALLOWED_GLOBALS[(f"{_base}.numeric", "_frombuffer")] = _safe_frombuffer
_ALLOWED_GLOBALS[("numpy", "ndarray")] = _NDARRAY
_ALLOWED_GLOBALS[("numpy", "dtype")] = _safe_dtype
_ALLOWED_GLOBALS[("_codecs", "encode")] = _latin1_encode


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that can build dicts of numeric numpy arrays and nothing else (docs/training.md
    §1 lists the globals it resolves and why each is needed)."""

    def __init__(self, file: io.BufferedIOBase, *, source: str = "<pickle>") -> None:
        # latin1 is numpy's documented way to read arrays pickled by Python 2 (GNM's older data).
        super().__init__(file, encoding="latin1")
        self.source = source

    def find_class(self, module: str, name: str) -> Any:
        target = _ALLOWED_GLOBALS.get((module, name))
        if target is None:
            raise UnsafePickleError(
                f"{self.source}: refusing to load global {module}.{name}: traj_data.pkl may only hold a dict of "
                f"numpy arrays (allowed: {', '.join(sorted(f'{m}.{n}' for m, n in _ALLOWED_GLOBALS))})")
        return target


def _read_limited(path: Path, limit: int, what: str, per: str = "one trajectory") -> bytes:
    try:
        size = path.stat().st_size
    except OSError as e:
        raise GNMError(f"{path}: cannot read {what}: {e.strerror or e}") from None
    if size > limit:
        raise GNMError(f"{path}: {what} is {size} bytes, over the {limit}-byte limit for {per}")
    try:
        with open(path, "rb") as f:
            data = f.read(limit + 1)
    except OSError as e:  # a folder in the file's place, a dangling link, a read error
        raise GNMError(f"{path}: cannot read {what}: {e.strerror or e}") from None
    if len(data) > limit:
        raise GNMError(f"{path}: {what} is over the {limit}-byte limit for {per}")
    return data


def load_traj_data(path: str | os.PathLike[str], max_bytes: int = MAX_PKL_BYTES) -> dict[str, Any]:
    """Read a ``traj_data.pkl`` with :class:`RestrictedUnpickler` (no code execution), without
    validating its fields (:func:`load_trajectory` does). Raises GNMError naming the file."""
    return _parse_traj_data(Path(path), _read_limited(Path(path), max_bytes, "traj_data.pkl"))


def _parse_traj_data(path: Path, data: bytes) -> dict[str, Any]:
    try:
        obj = RestrictedUnpickler(io.BytesIO(data), source=str(path)).load()
    except UnsafePickleError as e:
        msg = " ".join(str(e).split())
        if not msg.startswith(str(path)):
            msg = f"{path}: refusing to load: {msg}"
        raise GNMError(msg) from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, IndexError, KeyError, AttributeError, MemoryError,
            OverflowError, UnicodeDecodeError, RecursionError) as e:
        raise GNMError(f"{path}: truncated or corrupt pickle ({type(e).__name__}: "
                       f"{' '.join(str(e).split())[:300]})") from None
    if not isinstance(obj, dict):
        raise GNMError(f"{path}: expected a dict with 'position' and 'yaw', got {type(obj).__name__}")
    return obj


# --- trajectories ----------------------------------------------------------------------------------
def _as_float_array(value: Any, path: Path, name: str) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise GNMError(f"{path}: field {name!r}: expected a numpy array, got {type(value).__name__}")
    if value.dtype.kind not in "fiu":
        raise GNMError(f"{path}: field {name!r}: expected a numeric array, got dtype {value.dtype}")
    arr = value.astype(np.float64)
    if not np.isfinite(arr).all():
        bad = int(np.argwhere(~np.isfinite(arr).reshape(len(arr), -1).all(axis=1))[0, 0]) if arr.ndim else 0
        raise GNMError(f"{path}: field {name!r}: non-finite value at index {bad}")
    return arr


def derive_actions(positions: np.ndarray, yaw: np.ndarray, dt: float) -> np.ndarray:
    """(v, w) commands from consecutive odometry poses (docs/training.md §1): (N, 2) float64."""
    n = len(positions)
    out = np.zeros((n, 2), np.float64)
    if n < 2:
        return out
    d = positions[1:] - positions[:-1]
    c, s = np.cos(yaw[:-1]), np.sin(yaw[:-1])
    dx = c * d[:, 0] + s * d[:, 1]  # forward displacement in the frame of pose t
    theta = np.arctan2(np.sin(yaw[1:] - yaw[:-1]), np.cos(yaw[1:] - yaw[:-1]))  # wrapped yaw change
    th = np.minimum(np.abs(theta), _MAX_ARC_THETA)
    arc = np.where(th > 1e-6, th / np.sin(np.maximum(th, 1e-6)), 1.0)
    out[:-1, 0] = dx * arc / dt
    out[:-1, 1] = theta / dt
    out[-1] = out[-2]
    return out


@dataclass
class Trajectory:
    """One trajectory, after validation and optional subsampling."""

    folder: Path
    name: str  # the folder's name (what the split hashes)
    positions: np.ndarray  # (N, 2) float64, odometry frame
    yaw: np.ndarray  # (N,) float64
    actions: np.ndarray  # (N, 2) float64: a_t, the command executed after frame t
    actions_source: str  # "actions.npy" or "derived"
    images: list[Path]  # N frame files
    perturbed: np.ndarray | None = None  # (N,) bool: a_t was a perturbation (perturbed.npy), or None
    # sha256 hex of the folder as read (traj_data.pkl, actions.npy, perturbed.npy, every frame's
    # size): names the data in a checkpoint without naming where it lay.
    digest: str = ""

    @property
    def key(self) -> str:
        return str(self.folder)

    def __len__(self) -> int:
        return len(self.yaw)

    @property
    def poses(self) -> np.ndarray:
        """(N, 3) (x, y, yaw) in the odometry frame."""
        return np.concatenate([self.positions, self.yaw[:, None]], axis=1)


def load_trajectory(folder: str | os.PathLike[str], dt: float = 0.25, frame_step: int = 1,
                    max_pkl_bytes: int = MAX_PKL_BYTES) -> Trajectory:
    """Read and validate one trajectory folder. Raises GNMError naming the file and field."""
    folder = Path(folder)
    if not isinstance(frame_step, int) or frame_step < 1:
        raise GNMError(f"frame_step={frame_step!r} is invalid: expected an integer >= 1")
    pkl = folder / "traj_data.pkl"
    if not pkl.is_file():
        raise GNMError(f"{folder}: no traj_data.pkl (not a GNM trajectory folder)")
    raw_pkl = _read_limited(pkl, max_pkl_bytes, "traj_data.pkl")
    data = _parse_traj_data(pkl, raw_pkl)
    digest = hashlib.sha256(raw_pkl)
    for key in ("position", "yaw"):
        if key not in data:
            raise GNMError(f"{pkl}: field {key!r} is missing (found: {', '.join(map(repr, data)) or 'nothing'})")
    pos = _as_float_array(data["position"], pkl, "position")
    yaw = _as_float_array(data["yaw"], pkl, "yaw")
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise GNMError(f"{pkl}: field 'position': expected shape (N, 2), got {pos.shape}")
    if yaw.ndim == 2 and yaw.shape[1] == 1:  # some GNM converters store yaw as a column
        yaw = yaw[:, 0]
    if yaw.ndim != 1:
        raise GNMError(f"{pkl}: field 'yaw': expected shape (N,), got {yaw.shape}")
    n = len(pos)
    if len(yaw) != n:
        raise GNMError(f"{pkl}: field 'yaw' has {len(yaw)} entries but 'position' has {n}")
    if n < 2:
        raise GNMError(f"{pkl}: field 'position': a trajectory needs at least 2 poses, got {n}")

    # Frames are looked up in one listing: a pickle declaring a million poses costs no million paths.
    present = _frame_sizes(folder)
    sizes = [present.get(f"{i}.jpg", -1) for i in range(n)]
    if -1 in sizes:
        first = sizes.index(-1)
        raise GNMError(f"{folder / f'{first}.jpg'}: frame missing ({sizes.count(-1)} of the {n} frames "
                       f"0.jpg..{n - 1}.jpg that traj_data.pkl's {n} poses need are absent)")
    images = [folder / f"{i}.jpg" for i in range(n)]

    actions_file = folder / "actions.npy"
    given = None
    if actions_file.exists():
        raw = _read_limited(actions_file, MAX_ACTIONS_BYTES, "actions.npy")
        given = _as_float_array(_load_npy(raw, actions_file, "actions"), actions_file, "actions")
        if given.shape != (n, 2):
            raise GNMError(f"{actions_file}: field 'actions': expected shape ({n}, 2) (one (v, w) per frame), "
                           f"got {given.shape}")

    perturbed = _load_perturbed(folder / "perturbed.npy", n)
    for extra in (given, perturbed):
        digest.update(b"-" if extra is None else extra.tobytes())
    digest.update(np.asarray(sizes, np.int64).tobytes())

    k = frame_step
    if k > 1:
        keep = np.arange(0, n, k)
        if given is not None:
            sums = np.add.reduceat(given, keep, axis=0)
            counts = np.diff(np.append(keep, n))[:, None]
            given = sums / counts
        if perturbed is not None:
            perturbed = np.logical_or.reduceat(perturbed, keep)
        pos, yaw, images = pos[keep], yaw[keep], [images[i] for i in keep]
    if given is not None:
        actions, source = given, "actions.npy"
    else:
        actions, source = derive_actions(pos, yaw, dt), "derived"
    return Trajectory(folder=folder, name=folder.name, positions=pos, yaw=yaw, actions=actions,
                      actions_source=source, images=images, perturbed=perturbed, digest=digest.hexdigest())


def _frame_sizes(folder: Path) -> dict[str, int]:
    """Size of every regular file (links followed, as ``is_file`` does) named ``*.jpg`` in ``folder``."""
    out = {}
    try:
        entries = list(os.scandir(folder))
    except OSError as e:
        raise GNMError(f"{folder}: cannot list the frames: {e.strerror or e}") from None
    for entry in entries:
        if entry.name.endswith(".jpg"):
            try:
                st = entry.stat()
            except OSError:  # a dangling link: no frame
                continue
            if stat.S_ISREG(st.st_mode):
                out[entry.name] = st.st_size
    return out


def _load_npy(raw: bytes, path: Path, field: str) -> np.ndarray:
    """A .npy file's array, never unpickled, its header parsed and its declared size checked
    against the bytes the file holds before anything is allocated."""
    from numpy.lib import format as npy

    f = io.BytesIO(raw)
    try:
        version = npy.read_magic(f)
        if version not in ((1, 0), (2, 0)):
            raise ValueError(f"format version {version} is not supported (1.0 and 2.0 are)")
        read_header = npy.read_array_header_1_0 if version == (1, 0) else npy.read_array_header_2_0
        shape, _, dtype = read_header(f)
    except (ValueError, TypeError, SyntaxError, OverflowError, RecursionError, MemoryError, EOFError,
            UnicodeDecodeError, tokenize.TokenError) as e:
        raise GNMError(f"{path}: not a readable .npy array without pickle ({type(e).__name__}: "
                       f"{' '.join(str(e).split())[:200]})") from None
    if dtype.hasobject:
        raise GNMError(f"{path}: not a readable .npy array without pickle (field {field!r}: dtype {dtype} holds "
                       f"Python objects)")
    need, have = math.prod(shape) * dtype.itemsize, len(raw) - f.tell()
    if need > have:
        raise GNMError(f"{path}: field {field!r}: shape {shape} of {dtype} needs {need} bytes, the file holds {have}")
    try:
        return np.load(io.BytesIO(raw), allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise GNMError(f"{path}: not a readable .npy array without pickle ({e})") from None


def _load_perturbed(path: Path, n: int) -> np.ndarray | None:
    """``perturbed.npy`` of a trajectory of ``n`` frames: (n,) bool, or None when absent."""
    if not path.exists():
        return None
    arr = _load_npy(_read_limited(path, MAX_PERTURBED_BYTES, "perturbed.npy"), path, "perturbed")
    if not isinstance(arr, np.ndarray) or arr.dtype != np.bool_:
        raise GNMError(f"{path}: field 'perturbed': expected a bool array, got dtype "
                       f"{getattr(arr, 'dtype', type(arr).__name__)}")
    if arr.shape != (n,):
        raise GNMError(f"{path}: field 'perturbed': expected shape ({n},) (one flag per frame), got {arr.shape}")
    return arr.copy()


def find_trajectories(data_dir: str | os.PathLike[str]) -> list[Path]:
    """Trajectory folders in a dataset directory (sorted by name), or the directory itself when it
    holds ``traj_data.pkl``."""
    root = Path(data_dir)
    if not root.is_dir():
        raise GNMError(f"dataset directory {str(root)!r} does not exist or is not a directory")
    if (root / "traj_data.pkl").is_file():
        return [root]
    found = sorted((p for p in root.iterdir() if p.is_dir() and (p / "traj_data.pkl").is_file()),
                   key=lambda p: p.name)
    if not found:
        raise GNMError(f"dataset directory {str(root)!r} holds no trajectory folder (a folder with traj_data.pkl "
                       f"and 0.jpg..T.jpg)")
    return found


def load_trajectories(data_dirs: Sequence[str | os.PathLike[str]] | str | os.PathLike[str], dt: float = 0.25,
                      frame_step: int = 1, max_pkl_bytes: int = MAX_PKL_BYTES) -> list[Trajectory]:
    """Every trajectory of every dataset directory, validated."""
    if isinstance(data_dirs, (str, os.PathLike)):
        data_dirs = [data_dirs]
    out: list[Trajectory] = []
    seen: set[str] = set()
    for d in data_dirs:
        for folder in find_trajectories(d):
            key = str(folder.resolve())
            if key in seen:
                continue
            seen.add(key)
            out.append(load_trajectory(folder, dt=dt, frame_step=frame_step, max_pkl_bytes=max_pkl_bytes))
    return out


def split_fraction(name: str, seed: int = 0) -> float:
    """Position of a trajectory name in [0, 1), from SHA-256 of ``"{seed}:{name}"``."""
    digest = hashlib.sha256(f"{seed}:{name}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2.0 ** 64


def split_trajectories(trajectories: Sequence[Trajectory], val_fraction: float = 0.1,
                       seed: int = 0) -> tuple[list[Trajectory], list[Trajectory]]:
    """(train, val) by a seeded hash of each folder name: a trajectory is validation when its hash
    falls below ``val_fraction``. When that leaves no validation trajectory although
    ``val_fraction > 0`` and there are at least two, the one with the smallest hash is held out,
    so a small dataset still gets a validation loss."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction={val_fraction!r} is invalid: expected a float in [0, 1)")
    scored = [(split_fraction(t.name, seed), t) for t in trajectories]
    val = [t for f, t in scored if f < val_fraction]
    if not val and val_fraction > 0 and len(scored) >= 2:
        val = [min(scored, key=lambda ft: (ft[0], ft[1].key))[1]]
    val_keys = {t.key for t in val}
    return [t for t in trajectories if t.key not in val_keys], val


# --- images --------------------------------------------------------------------------------------
def load_image(path: str | os.PathLike[str], size: int) -> np.ndarray:
    """A frame file -> uint8 (size, size, 3) RGB: centre-cropped to at most 4:3, INTER_AREA resize.
    The size its header declares is checked before it is decoded (MAX_FRAME_PIXELS)."""
    data = _read_limited(Path(path), MAX_FRAME_BYTES, "the frame", "one frame")
    wh = encoded_size(data)
    if wh is not None and not (0 < wh[0] * wh[1] <= MAX_FRAME_PIXELS):
        raise GNMError(f"{path}: frame size {wh[0]}x{wh[1]} is empty or over the {MAX_FRAME_PIXELS}-pixel limit")
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if bgr is None or bgr.ndim != 3 or bgr.shape[2] != 3:
        raise GNMError(f"{path}: not a readable image (corrupt, truncated or not a JPEG)")
    bgr = to_model_size(centre_crop(bgr), size)
    return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))


def load_frames(paths: Sequence[Path], size: int, workers: int = 2) -> np.ndarray:
    """Many frame files -> uint8 (N, size, size, 3) (OpenCV releases the GIL, so threads help)."""
    out = np.empty((len(paths), size, size, 3), np.uint8)
    if not paths:
        return out

    def one(i: int) -> None:
        out[i] = load_image(paths[i], size)

    if workers <= 1 or len(paths) < 16:
        for i in range(len(paths)):
            one(i)
    else:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            list(pool.map(one, range(len(paths))))
    return out


def _encode_frames(vae: VAEAdapter, paths: Sequence[Path], batch_size: int, workers: int,
                   sink: Callable[[int, torch.Tensor], None], progress: Callable[[int, int], None] | None) -> None:
    """VAE latents of the frames ``paths``, ``batch_size`` at a time: ``sink(first, z)`` with z
    (n, C, h, w) the latents of paths[first:first + n]."""
    vae_device = next(vae.parameters()).device
    for start in range(0, len(paths), batch_size):
        chunk = paths[start:start + batch_size]
        sink(start, vae.encode(_to_float_images(load_frames(chunk, vae.image_size, workers)).to(vae_device)))
        if progress is not None:
            progress(start + len(chunk), len(paths))


def _to_float_images(frames: np.ndarray) -> torch.Tensor:
    """uint8 (..., S, S, 3) -> float32 (..., 3, S, S) in [0, 1]."""
    t = torch.from_numpy(frames)
    return t.movedim(-1, -3).to(torch.float32).div_(255.0)


# --- latent cache --------------------------------------------------------------------------------
@dataclass
class LatentCache:
    """Scaled VAE latents of every frame of some trajectories, kept in memory.

    ``latents`` (F, C, h, w) on ``device``; ``offsets[trajectory.key]`` = index of its frame 0.
    """

    latents: torch.Tensor
    offsets: dict[str, int] = field(default_factory=dict)
    lengths: dict[str, int] = field(default_factory=dict)

    @classmethod
    @torch.no_grad()
    def build(cls, vae: VAEAdapter, trajectories: Iterable[Trajectory], *, batch_size: int = 64,
              device: str | torch.device | None = None, dtype: torch.dtype = torch.float16, workers: int = 2,
              progress: Callable[[int, int], None] | None = None,
              store: str | os.PathLike[str] | None = None) -> LatentCache:
        """Encode every frame once with the frozen VAE (posterior mean x scaling factor).
        ``store``: a directory of latents on disk (:mod:`.latent_store`): trajectories found there
        are read instead of encoded, and the ones encoded are added. In a process group of several
        processes each encodes a share and every one gets all latents (:mod:`.latent_share`)."""
        from .distributed import world
        from .latent_share import share_latents
        from .latent_store import LatentStore

        trajectories = list(trajectories)
        device = torch.device(device) if device is not None else next(vae.parameters()).device
        disk = LatentStore(store, vae) if store is not None else None
        offsets, lengths = {}, {}
        unique: list[Trajectory] = []
        total = 0
        for t in trajectories:
            if t.key in offsets:
                continue
            offsets[t.key], lengths[t.key] = total, len(t)
            total += len(t)
            unique.append(t)
        C, h, w = vae.latent_shape
        latents = torch.empty((total, C, h, w), dtype=dtype, device=device)

        def encode(some: Sequence[Trajectory], sink: Callable[[int, torch.Tensor], None]) -> None:
            _encode_frames(vae, [p for t in some for p in t.images], batch_size, workers, sink, progress)

        if world().distributed:
            share_latents(unique, latents, offsets, disk, encode)
            return cls(latents, offsets, lengths)
        missing: list[Trajectory] = []
        for t in unique:
            stored = disk.get_for(t) if disk is not None else None
            if stored is None:
                missing.append(t)
            else:
                latents[offsets[t.key]:offsets[t.key] + len(t)] = stored.to(device=device, dtype=dtype)
        # Encode what the store lacks, in batches that span trajectories (64 frames per pass).
        where = [offsets[t.key] + i for t in missing for i in range(len(t))]  # row of each frame in latents
        encoded = torch.empty((len(where), C, h, w), dtype=torch.float32) if disk is not None else None

        def keep(start: int, z: torch.Tensor) -> None:
            latents[torch.as_tensor(where[start:start + len(z)], device=device)] = z.to(device=device, dtype=dtype)
            if encoded is not None:
                encoded[start:start + len(z)] = z.float().cpu()

        encode(missing, keep)
        if disk is not None:
            start = 0
            for t in missing:
                disk.put_for(t, encoded[start:start + len(t)])
                start += len(t)
        return cls(latents, offsets, lengths)

    def __len__(self) -> int:
        return self.latents.shape[0]

    def indices(self, trajectory: Trajectory) -> np.ndarray:
        if trajectory.key not in self.offsets:
            raise KeyError(f"trajectory {trajectory.key!r} is not in the latent cache")
        if self.lengths[trajectory.key] != len(trajectory):
            raise ValueError(f"trajectory {trajectory.key!r}: cache holds {self.lengths[trajectory.key]} frames, "
                             f"the trajectory has {len(trajectory)}")
        return self.offsets[trajectory.key] + np.arange(len(trajectory))


# --- the dataset ---------------------------------------------------------------------------------
class GNMDataset(torch.utils.data.Dataset):
    """Training windows over GNM trajectories (docs/training.md §1).

    ``dataset[i]`` is one window without a batch dimension; :meth:`batch` gathers many at once
    (vectorised, the trainer's path). Images come from disk (``hist_images``/``fut_images``, float
    (K|H, 3, S, S) in [0, 1]) unless a :class:`LatentCache` is attached, then
    ``hist_latents``/``fut_latents`` (float32) come from memory.
    """

    def __init__(self, trajectories: Sequence[Trajectory], config: HydraConfig, *,
                 backward_threshold: float = BACKWARD_THRESHOLD_M, latent_cache: LatentCache | None = None) -> None:
        self.config = config
        self.trajectories = list(trajectories)
        K, H = config.context_length, config.horizon
        self.K, self.H = K, H
        poses, actions, paths, window_t = [], [], [], []
        self.dropped_backward = 0
        self.dropped_perturbed = 0
        self.short_trajectories = 0
        offset = 0
        for traj in self.trajectories:
            n = len(traj)
            p = torch.from_numpy(traj.poses)  # float64 odometry poses
            # Forward displacement of each step in the frame of its start pose.
            fwd = to_frame(p[1:, None, :], p[:-1]).squeeze(-2)[:, 0].numpy() if n > 1 else np.zeros(0)
            ts = np.arange(K, n - H)
            if len(ts) == 0:
                self.short_trajectories += 1
            else:
                # Window t's future steps are t..t+H-1 (step j goes from frame j to j+1).
                steps = ts[:, None] + np.arange(H)[None, :]
                backward = (fwd[steps] < -backward_threshold).any(axis=1)
                self.dropped_backward += int(backward.sum())
                drop = backward
                if traj.perturbed is not None:  # the future actions a_t..a_{t+H-1} must be the expert's
                    perturbed = traj.perturbed[steps].any(axis=1) & ~backward
                    self.dropped_perturbed += int(perturbed.sum())
                    drop = backward | perturbed
                window_t.append(offset + ts[~drop])
            poses.append(p)
            actions.append(torch.from_numpy(traj.actions))
            paths.extend(traj.images)
            offset += n
        self._poses = torch.cat(poses) if poses else torch.zeros(0, 3, dtype=torch.float64)
        self._actions = (torch.cat(actions) if actions else torch.zeros(0, 2, dtype=torch.float64)).float()
        self._paths = paths
        self._windows = (torch.from_numpy(np.concatenate(window_t)).long() if window_t
                         else torch.zeros(0, dtype=torch.long))
        self.num_frames = offset
        self._cache: LatentCache | None = None
        self._cache_index: torch.Tensor | None = None
        if latent_cache is not None:
            self.attach_latents(latent_cache)

    # --- construction -------------------------------------------------------------------------
    @classmethod
    def from_dirs(cls, data_dirs: Sequence[str | os.PathLike[str]] | str, config: HydraConfig, *,
                  split: str = "all", val_fraction: float = 0.1, split_seed: int = 0, frame_step: int = 1,
                  backward_threshold: float = BACKWARD_THRESHOLD_M) -> GNMDataset:
        """Load directories and keep the ``split`` ("train", "val" or "all") trajectories."""
        trajectories = load_trajectories(data_dirs, dt=config.dt, frame_step=frame_step)
        if split != "all":
            train, val = split_trajectories(trajectories, val_fraction, split_seed)
            if split == "train":
                trajectories = train
            elif split == "val":
                trajectories = val
            else:
                raise ValueError(f"split={split!r} is invalid: expected 'train', 'val' or 'all'")
        return cls(trajectories, config, backward_threshold=backward_threshold)

    def attach_latents(self, cache: LatentCache) -> None:
        """Serve latents from ``cache`` (which must hold every trajectory of this dataset)."""
        index = [cache.indices(t) for t in self.trajectories]
        self._cache = cache
        self._cache_index = torch.from_numpy(np.concatenate(index) if index else np.zeros(0, np.int64)).long()

    @property
    def latent_cache(self) -> LatentCache | None:
        return self._cache

    # --- access -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self._windows.numel())

    @property
    def frame_paths(self) -> list[Path]:
        return list(self._paths)

    def window_frames(self, i: int) -> tuple[Trajectory, int]:
        """(trajectory, t) of window ``i``."""
        g = int(self._windows[i])
        for traj in self.trajectories:
            if g < len(traj):
                return traj, g
            g -= len(traj)
        raise IndexError(i)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"window {i} out of range (dataset has {len(self)})")
        return {k: v[0] for k, v in self.batch([i % len(self)]).items()}

    def _frame_indices(self, indices) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Global frame indices of windows ``indices``: t (B,), history t-K+1..t (B, K), future
        t+1..t+H (B, H)."""
        g = self._windows[torch.as_tensor(indices, dtype=torch.long)]  # (B,)
        return g, g[:, None] + torch.arange(-self.K + 1, 1), g[:, None] + torch.arange(1, self.H + 1)

    def kinematics(self, indices: Sequence[int] | torch.Tensor) -> dict[str, torch.Tensor]:
        """The poses and actions of windows ``indices`` (no images): hist_poses (B, K, 3),
        hist_actions (B, K, 2), fut_poses (B, H, 3), fut_actions (B, H, 2), poses in the robot
        frame at t."""
        g, hist, fut = self._frame_indices(indices)
        origin = self._poses[g]  # (B, 3)
        return {
            "hist_poses": to_frame(self._poses[hist], origin).float(),
            "hist_actions": self._actions[g[:, None] + torch.arange(-self.K, 0)],  # a_{t-K}..a_{t-1}
            "fut_poses": to_frame(self._poses[fut], origin).float(),
            "fut_actions": self._actions[g[:, None] + torch.arange(0, self.H)],  # a_t..a_{t+H-1}
        }

    def batch(self, indices: Sequence[int] | torch.Tensor, device: str | torch.device | None = None
              ) -> dict[str, torch.Tensor]:
        """Windows ``indices`` as one batch in the layout of :mod:`hydra_server.training.objective`."""
        K, H = self.K, self.H
        g, hist, fut = self._frame_indices(indices)
        out = self.kinematics(indices)
        if self._cache is not None:
            lat = self._cache.latents
            ci = self._cache_index.to(lat.device)
            out["hist_latents"] = lat[ci[hist.to(lat.device)]].float()
            out["fut_latents"] = lat[ci[fut.to(lat.device)]].float()
        else:
            S = self.config.image_size
            frames = torch.cat([hist, fut], dim=1)  # (B, K+H)
            imgs = load_frames([self._paths[j] for j in frames.reshape(-1).tolist()], S)
            imgs = _to_float_images(imgs).reshape(len(g), K + H, 3, S, S)
            out["hist_images"], out["fut_images"] = imgs[:, :K], imgs[:, K:]
        if device is not None:
            out = {k: v.to(device, non_blocking=True) for k, v in out.items()}
        return out

    def summary(self) -> dict[str, Any]:
        """Counts for logs and checkpoint metadata."""
        sources: dict[str, int] = {}
        for t in self.trajectories:
            sources[t.actions_source] = sources.get(t.actions_source, 0) + 1
        return {"trajectories": len(self.trajectories), "frames": self.num_frames, "windows": len(self),
                "dropped_backward_windows": self.dropped_backward,
                "dropped_perturbed_windows": self.dropped_perturbed,
                "trajectories_too_short": self.short_trajectories, "actions": sources}
