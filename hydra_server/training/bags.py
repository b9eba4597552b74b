"""Robot bags (ROS 1 ``.bag``, ROS 2 sqlite3 / MCAP) to GNM trajectory folders for ``hydra-train``.

Read with the pure-Python ``rosbags`` library (the ``data`` extra), so no ROS install is needed.
Images, odometry and velocity commands are resampled onto ticks ``rate`` Hz apart (GNM's 4 Hz);
trajectories are split where a tick is unusable (a missing or stale image, an odometry gap, an
old command) and, as GNM's own processing does, where the robot moves backwards; segments too
short for a training window are dropped. Only the kept ticks' images are decoded, in a second
pass, so memory stays at the size of the stamps. Every bag is checked before anything is written;
a problem raises BagError, one line naming the file and the field or topic, and a failed
conversion leaves nothing behind. ``dataset.json`` names each bag by name and digest, never by its
path. Each rule in detail: docs/training.md §1, "Robot bags".
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..model.images import MAX_FRAME_PIXELS, encoded_size
from .gnm_writer import write_frame, write_poses
from .provenance import file_ref

__all__ = ["CMD_TYPES", "IMAGE_TYPES", "MAX_FRAME_PIXELS", "MAX_METADATA_BYTES", "ODOM_TYPES", "BagConfig", "BagError", "check_bag",
           "convert_bag", "convert_bags"]

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
ODOM_TYPES = ("nav_msgs/msg/Odometry",)
CMD_TYPES = ("geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped")
# Raw encodings -> (channels, cv2 conversion to BGR or None when already BGR / grey).
_ENCODINGS = {"rgb8": (3, cv2.COLOR_RGB2BGR), "bgr8": (3, None), "mono8": (1, None),
              "rgba8": (4, cv2.COLOR_RGBA2BGR), "bgra8": (4, cv2.COLOR_BGRA2BGR)}


# A ROS 2 metadata.yaml lists a bag's topics and files: kilobytes for a robot's recording. A
# bigger one is no bag's, and is refused before it is read.
MAX_METADATA_BYTES = 4 * 1024 * 1024
_NEEDS_ROSBAGS = "reading bags needs the rosbags library: pip install 'hydra-nav[data]'"


class BagError(ValueError):
    """A bag is missing, unreadable or malformed, or lacks what a conversion needs (the message
    names the file and the field or topic)."""


def _one_line(error: object) -> str:
    """An error's text on one line, at most 300 characters (a reader may quote a whole record)."""
    text = " ".join(str(error).split())
    return text if len(text) <= 300 else text[:300] + "..."


def _why(error: BaseException) -> str:
    """``Type: text`` of a reader's exception; a MemoryError is a size field no file can hold."""
    if isinstance(error, MemoryError):
        return "a record declares a size no bag holds (corrupt)"
    text = _one_line(error)
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


@dataclass(frozen=True)
class BagConfig:
    """Topics and resampling of one conversion (see the module docstring for each rule)."""

    # The common ROS names for a mobile base's camera, odometry and velocity command.
    image_topic: str = "/camera/image_raw"
    odom_topic: str = "/odom"
    cmd_topic: str = "/cmd_vel"
    # GNM's frame rate; the model's dt is 1 / rate.
    rate: float = 4.0
    # Under one 4 Hz step: a frame more than 0.2 s older than its pose would misplace it.
    image_tolerance: float = 0.2
    # Seconds of silence on odometry or commands that end a trajectory.
    gap: float = 1.0
    # GNM's backward filter, metres of reverse motion between two frames.
    backward: float = 0.05
    # context_length + horizon + 1 (8 + 12 + 1): the shortest segment that yields a training window.
    min_frames: int = 21
    jpeg_quality: int = 95

    def __post_init__(self) -> None:
        for name in ("image_topic", "odom_topic", "cmd_topic"):
            if not getattr(self, name):
                raise ValueError(f"BagConfig.{name}={getattr(self, name)!r} is invalid: expected a topic name")
        for name in ("rate", "image_tolerance", "gap"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"BagConfig.{name}={value!r} is invalid: expected a positive finite number")
        if not (isinstance(self.backward, (int, float)) and math.isfinite(self.backward) and self.backward >= 0):
            raise ValueError(f"BagConfig.backward={self.backward!r} is invalid: expected a finite number >= 0")
        if not (isinstance(self.min_frames, int) and self.min_frames >= 2):
            raise ValueError(f"BagConfig.min_frames={self.min_frames!r} is invalid: expected an integer >= 2")
        if not (isinstance(self.jpeg_quality, int) and 1 <= self.jpeg_quality <= 100):
            raise ValueError(f"BagConfig.jpeg_quality={self.jpeg_quality!r} is invalid: expected 1..100")

    @property
    def dt(self) -> float:
        return 1.0 / self.rate


def _stamp(msg: Any, bag_ns: int) -> float:
    header = getattr(msg, "header", None)
    if header is not None:
        ns = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
        if ns > 0:
            return ns * 1e-9
    return bag_ns * 1e-9


def _yaw(q: Any) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _decode(msg: Any, msgtype: str, where: str) -> np.ndarray:
    """uint8 BGR (or grey) image of an Image / CompressedImage message."""
    if msgtype.endswith("CompressedImage"):
        data = bytes(msg.data)
        wh = encoded_size(data)
        if wh is None:
            raise BagError(f"{where}: CompressedImage data (format {msg.format!r}) is no JPEG or PNG with a size")
        _check_pixels(*wh, where)
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise BagError(f"{where}: cannot decode CompressedImage (format {msg.format!r})")
        return img
    if msg.encoding not in _ENCODINGS:
        raise BagError(f"{where}: image encoding {msg.encoding!r} is not supported "
                         f"(expected one of {', '.join(_ENCODINGS)})")
    channels, conversion = _ENCODINGS[msg.encoding]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    _check_pixels(w, h, where)
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if step < w * channels or len(data) < h * step:
        raise BagError(f"{where}: image data is {len(data)} bytes, too short for {h}x{w} {msg.encoding} "
                         f"with step {step}")
    # Rows may be padded to ``step`` bytes.
    img = data[:h * step].reshape(h, step)[:, :w * channels].reshape(h, w, channels)
    if conversion is not None:
        img = cv2.cvtColor(img, conversion)
    return np.ascontiguousarray(img if channels > 1 else img[:, :, 0])


def check_bag(bag: str | os.PathLike[str]) -> None:
    """Raise BagError, naming the file, when ``bag`` is no bag a reader could open: missing, or a
    ROS 2 folder whose ``metadata.yaml`` is missing, oversized, not YAML or not a bag's."""
    bag = Path(bag)
    if not bag.exists():
        raise BagError(f"{bag}: no such bag (expected a ROS 1 .bag file or a ROS 2 bag folder)")
    if not bag.is_dir():
        return
    meta = bag / "metadata.yaml"
    if not meta.is_file():
        raise BagError(f"{meta}: missing (a ROS 2 bag folder holds metadata.yaml and its .db3 or .mcap files)")
    size = meta.stat().st_size
    if size > MAX_METADATA_BYTES:
        raise BagError(f"{meta}: {size} bytes, over the {MAX_METADATA_BYTES}-byte limit for a bag's metadata")
    try:
        from ruamel.yaml import YAML
        from ruamel.yaml.error import MarkedYAMLError, YAMLError
    except ImportError:
        raise BagError(_NEEDS_ROSBAGS) from None
    try:
        doc = YAML(typ="safe", pure=True).load(meta.read_bytes()[:MAX_METADATA_BYTES].decode("utf-8"))
    except MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise BagError(f"{meta}: not valid YAML: {_one_line(e.problem or e.context or e)}{where}") from None
    except (YAMLError, RecursionError, UnicodeDecodeError, ValueError, TypeError) as e:
        raise BagError(f"{meta}: not valid YAML: {_one_line(e)}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("rosbag2_bagfile_information"), dict):
        raise BagError(f"{meta}: field 'rosbag2_bagfile_information': missing or not a mapping "
                       f"(not a ROS 2 bag's metadata)")


def _check_pixels(w: int, h: int, where: str) -> None:
    if w < 1 or h < 1 or w * h > MAX_FRAME_PIXELS:
        raise BagError(f"{where}: image size {w}x{h} is empty or over the {MAX_FRAME_PIXELS}-pixel limit")


def _open(bag: Path):
    check_bag(bag)
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise BagError(_NEEDS_ROSBAGS) from None
    try:
        reader = AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as e:  # rosbags raises several reader-specific errors for unreadable files
        raise BagError(f"{bag}: cannot read bag: {_why(e)}") from None
    return reader


def _connections(reader: Any, bag: Path, topic: str, types: Sequence[str], role: str) -> tuple[list, str]:
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        have = ", ".join(sorted({c.topic for c in reader.connections})) or "none"
        raise BagError(f"{bag}: {role} topic {topic!r} is missing (expected {' or '.join(types)}; "
                         f"topics in the bag: {have})")
    msgtype = conns[0].msgtype
    if msgtype not in types or any(c.msgtype != msgtype for c in conns):
        raise BagError(f"{bag}: {role} topic {topic!r} has type {msgtype}, expected {' or '.join(types)}")
    return conns, msgtype


def _read_streams(reader: Any, bag: Path, cfg: BagConfig):
    img_conns, img_type = _connections(reader, bag, cfg.image_topic, IMAGE_TYPES, "image")
    odom_conns, _ = _connections(reader, bag, cfg.odom_topic, ODOM_TYPES, "odometry")
    cmd_conns, _ = _connections(reader, bag, cfg.cmd_topic, CMD_TYPES, "command")
    img_t, odom, cmd = [], [], []
    try:
        for conn, ns, raw in reader.messages(connections=img_conns + odom_conns + cmd_conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == cfg.image_topic:
                img_t.append(_stamp(msg, ns))
            elif conn.topic == cfg.odom_topic:
                p, q = msg.pose.pose.position, msg.pose.pose.orientation
                odom.append((_stamp(msg, ns), p.x, p.y, _yaw(q)))
            else:
                twist = msg.twist if hasattr(msg, "twist") else msg
                cmd.append((_stamp(msg, ns), twist.linear.x, twist.angular.z))
    except BagError:
        raise
    except Exception as e:
        raise BagError(f"{bag}: cannot read messages: {_why(e)}") from None
    for role, topic, rows in (("image", cfg.image_topic, img_t), ("odometry", cfg.odom_topic, odom)):
        if not rows:
            raise BagError(f"{bag}: {role} topic {topic!r} has no messages")
    img_t = np.asarray(img_t)
    odom = np.asarray(odom).reshape(-1, 4)
    cmd = np.asarray(cmd, np.float64).reshape(-1, 3)
    # Messages are read in bag order; header stamps may differ slightly from it.
    return img_t, img_type, odom[np.argsort(odom[:, 0], kind="stable")], cmd[np.argsort(cmd[:, 0], kind="stable")]


def _resample(img_t: np.ndarray, odom: np.ndarray, cmd: np.ndarray, cfg: BagConfig):
    """Ticks, per-tick image index, poses (N, 3), actions (N, 2), usable mask and the reason counts."""
    order = np.argsort(img_t, kind="stable")
    t0 = max(img_t.min(), odom[0, 0])
    t1 = min(img_t.max(), odom[-1, 0])
    n = int(math.floor((t1 - t0) / cfg.dt + 1e-9)) + 1 if t1 >= t0 else 0
    ticks = t0 + cfg.dt * np.arange(n)
    sorted_t = img_t[order]
    k = np.searchsorted(sorted_t, ticks + 1e-9, side="right") - 1
    has_img = k >= 0
    img_ok = has_img & (ticks - sorted_t[np.clip(k, 0, None)] <= cfg.image_tolerance + 1e-9)
    image_index = order[np.clip(k, 0, None)]

    ot = odom[:, 0]
    yaw = np.unwrap(odom[:, 3])
    poses = np.stack([np.interp(ticks, ot, odom[:, 1]), np.interp(ticks, ot, odom[:, 2]),
                      np.interp(ticks, ot, yaw)], axis=1)
    after = np.clip(np.searchsorted(ot, ticks, side="left"), 0, len(ot) - 1)
    before = np.clip(np.searchsorted(ot, ticks, side="right") - 1, 0, len(ot) - 1)
    odom_ok = ot[after] - ot[before] <= cfg.gap + 1e-9

    actions = np.zeros((n, 2))
    cmd_ok = np.ones(n, bool)
    if len(cmd):
        j = np.searchsorted(cmd[:, 0], ticks + 1e-9, side="right") - 1
        started = j >= 0
        actions[started] = cmd[j[started], 1:]
        # Before the first command the robot is idle (zero); afterwards a silent command stream is a gap.
        cmd_ok = ~started | (ticks - cmd[np.clip(j, 0, None), 0] <= cfg.gap + 1e-9)
    usable = img_ok & odom_ok & cmd_ok
    reasons = {"ticks": n, "ticks_without_image": int((~img_ok).sum()),
               "ticks_in_odometry_gap": int((~odom_ok).sum()), "ticks_in_command_gap": int((~cmd_ok).sum())}
    return ticks, image_index, poses, actions, usable, reasons


def _segments(poses: np.ndarray, usable: np.ndarray, cfg: BagConfig, reasons: dict[str, int]) -> list[range]:
    """Runs of usable ticks, split where the robot moves backwards, at least ``min_frames`` long."""
    d = poses[1:, :2] - poses[:-1, :2]
    fwd = np.cos(poses[:-1, 2]) * d[:, 0] + np.sin(poses[:-1, 2]) * d[:, 1]
    backward = fwd < -cfg.backward
    reasons["backward_steps"] = int((backward & usable[1:] & usable[:-1]).sum())
    runs, start = [], None
    for i in range(len(usable)):
        if usable[i] and start is not None and backward[i - 1]:
            runs.append(range(start, i))
            start = i
        elif usable[i] and start is None:
            start = i
        elif not usable[i] and start is not None:
            runs.append(range(start, i))
            start = None
    if start is not None:
        runs.append(range(start, len(usable)))
    kept = [r for r in runs if len(r) >= cfg.min_frames]
    reasons["short_segments"] = len(runs) - len(kept)
    reasons["frames_in_short_segments"] = sum(len(r) for r in runs if len(r) < cfg.min_frames)
    return kept


def _write_frames(reader: Any, bag: Path, cfg: BagConfig, img_type: str,
                  wanted: dict[int, list[tuple[Path, int]]]) -> None:
    """The second pass: decode each image a kept tick uses and write it to its folders."""
    img_conns = [c for c in reader.connections if c.topic == cfg.image_topic]
    where = f"{bag}: image topic {cfg.image_topic!r}"
    try:
        for i, (conn, _, raw) in enumerate(reader.messages(connections=img_conns)):
            targets = wanted.get(i)
            if targets:
                img = _decode(reader.deserialize(raw, conn.msgtype), img_type, f"{where} message {i}")
                for folder, t in targets:
                    write_frame(folder, t, img, cfg.jpeg_quality)
    except (BagError, OSError):
        raise
    except Exception as e:  # noqa: BLE001 (rosbags' readers and deserialisers raise many types)
        raise BagError(f"{where}: cannot read messages: {_why(e)}") from None


def convert_bag(bag: str | os.PathLike[str], out: str | os.PathLike[str], config: BagConfig | None = None
                ) -> dict[str, Any]:
    """Convert one bag into ``out/<bagstem>_<k>`` trajectory folders; returns its summary (the
    trajectories written, frames and the dropped-tick counts). Writes nothing when no segment is kept."""
    cfg = config or BagConfig()
    bag, out = Path(bag), Path(out)
    reader = _open(bag)
    try:
        img_t, img_type, odom, cmd = _read_streams(reader, bag, cfg)
        ticks, image_index, poses, actions, usable, reasons = _resample(img_t, odom, cmd, cfg)
        segments = _segments(poses, usable, cfg, reasons)
        # Which output folder and frame number each needed image goes to.
        wanted: dict[int, list[tuple[Path, int]]] = {}
        folders = []
        for s, seg in enumerate(segments):
            folder = out / f"{bag.stem}_{s}"
            folders.append(folder)
            for t, tick in enumerate(seg):
                wanted.setdefault(int(image_index[tick]), []).append((folder, t))
        written = []
        try:
            for folder, seg in zip(folders, segments):
                if folder.exists():
                    shutil.rmtree(folder)  # a stale folder from an earlier run could hold extra frames
                folder.mkdir(parents=True)
                written.append(folder)
                write_poses(folder, poses[seg.start:seg.stop], actions[seg.start:seg.stop])
            if wanted:
                _write_frames(reader, bag, cfg, img_type, wanted)
        except BaseException:
            for folder in written:  # no half-written trajectories
                shutil.rmtree(folder, ignore_errors=True)
            raise
    finally:
        reader.close()
    return {"bag": file_ref(bag), "trajectories": [f.name for f in folders], "frames": sum(len(s) for s in segments),
            "segment_frames": [len(s) for s in segments],
            "duration_s": float(ticks[-1] - ticks[0]) if len(ticks) else 0.0, "dropped": reasons}


def _make_out(out: Path) -> list[Path]:
    """Create ``out`` (and its missing parents); returns the folders created, deepest first."""
    if out.exists() and not out.is_dir():
        raise BagError(f"out {str(out)!r} exists and is not a directory (expected the dataset directory to write)")
    created = [p for p in (out, *out.parents) if not p.exists()]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise BagError(f"out {str(out)!r}: cannot create the directory: {e.strerror or e}") from None
    return created


def convert_bags(bags: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str],
                 config: BagConfig | None = None) -> dict[str, Any]:
    """Convert every bag into ``out`` and write ``out/dataset.json`` summarising the run. Every bag
    is checked before anything is written; when one fails, what this call wrote (trajectory
    folders, ``out`` itself when it created it) is removed again."""
    cfg = config or BagConfig()
    out = Path(out)
    stems = [Path(b).stem for b in bags]
    dup = sorted({s for s in stems if stems.count(s) > 1})
    if dup:
        raise BagError(f"bags {', '.join(dup)} share a name: their trajectory folders would collide")
    for b in bags:
        check_bag(b)
    created = _make_out(out)
    per_bag: list[dict[str, Any]] = []
    try:
        for b in bags:
            per_bag.append(convert_bag(b, out, cfg))
        summary = {"config": asdict(cfg), "bags": per_bag,
                   "segments": sum(len(b["trajectories"]) for b in per_bag),
                   "frames": sum(b["frames"] for b in per_bag),
                   "bags_without_segments": [b["bag"]["name"] for b in per_bag if not b["trajectories"]]}
        (out / "dataset.json").write_text(json.dumps(summary, indent=2) + "\n")
    except BaseException:
        for name in (t for b in per_bag for t in b["trajectories"]):
            shutil.rmtree(out / name, ignore_errors=True)
        for folder in created:  # deepest first; only if nothing else was put there meanwhile
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise
    return summary
