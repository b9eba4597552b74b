"""``hydra-server --record DIR``: every plan the server answers, written to MCAP files Foxglove opens.

One record per plan (Plan, FollowPath, Drive) on :data:`CHANNELS`: the newest frame, the robot's
poses and goal, the candidates, the plan's stats and its input (:mod:`.plan_input`), so that
``hydra-replay`` can plan it again draw for draw; each frame is written once per file, and every
file stands alone. Recording never delays or fails a reply: the planning side only copies arrays
into a bounded queue (:meth:`Recorder.submit`; a full queue drops the record, counted), encoding
and writing happen on the recorder's own thread, and a writer error disables recording with one
logged error. Files rotate and are capped in number, so the disk used stays bounded.
``--foxglove-port N`` sends the same channels to a Foxglove WebSocket (live view, no
authentication of its own, so loopback unless told otherwise). Channels, schemas and the frame
rules: docs/recording.md §1.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from hydra_client.bounded_json import dumps as _json_text
from hydra_client.recording.bounded_writer import BoundedWriter

from . import plan_input as _input

__all__ = ["PlanRecord", "Recorder", "plan_record", "write_mcap", "CHANNELS", "FRAME"]

log = logging.getLogger(__name__)

FRAME = _input.FRAME  # the robot frame at the newest observation: what every planned pose is in
CHANNELS = ("/hydra/camera", "/hydra/robot", "/hydra/candidates", "/hydra/plan_stats", "/hydra/plan_input",
            "/hydra/frame")
_STATS_SCHEMA = {
    "type": "object",
    "properties": {
        "rpc": {"type": "string"}, "planner": {"type": "string"}, "robot_id": {"type": "string"},
        "request_id": {"type": "string"},
        "iterations_done": {"type": "integer"}, "iterations_requested": {"type": "integer"},
        "v": {"type": "array", "items": {"type": "number"}},
        "w": {"type": "array", "items": {"type": "number"}},
        "x": {"type": "array", "items": {"type": "number"}},
        "y": {"type": "array", "items": {"type": "number"}},
        "yaw": {"type": "array", "items": {"type": "number"}},
        "v0": {"type": "number"}, "w0": {"type": "number"},
        "cost": {"type": "object", "additionalProperties": {"type": "number"}},
        "timing_ms": {"type": "object", "additionalProperties": {"type": "number"}},
        "candidates": {"type": "integer"},
    },
}
_JPEG_QUALITY = 85
# A JPEG-sized chunk at most: the file size on disk follows the records closely, so the size
# cap holds to about one chunk.
_CHUNK_BYTES = 1 << 20


@dataclass
class PlanRecord:
    """What one plan leaves in the recording; every array a copy the planning side will not touch."""

    log_time_ns: int
    rpc: str
    request_id: str
    robot_id: str
    planner: str
    image: np.ndarray | None  # (3, S, S) uint8 RGB, the newest observation frame
    history_poses: np.ndarray  # (k, 3) odometry-frame poses of the history, oldest first (known ones)
    newest_pose: np.ndarray | None  # (3,) odometry pose of the newest observation (None = unknown)
    goal_points: np.ndarray | None  # (n, 2) robot frame: the goal position, or the path
    poses: np.ndarray  # (h, 3) the winner, robot frame
    actions: np.ndarray  # (h, 2) v, w
    candidate_poses: np.ndarray  # (M, h, 3)
    candidate_costs: np.ndarray  # (M,)
    cost_terms: dict[str, float] = field(default_factory=dict)
    timing_ms: dict[str, float] = field(default_factory=dict)
    iterations_done: int = 0
    iterations_requested: int = 0
    inputs: _input.PlanInput | None = None  # what it was planned from (None = not recorded)


def plan_record(rpc: str, request_id: str, robot_id: str, entries, goal, plan, timing_ms: dict,
                inputs: _input.PlanInput | None = None) -> PlanRecord:
    """The record of one answered plan: ``entries`` the decoded observations it planned on
    (``wire.ObservationEntry``, newest last), ``goal`` its planning Goal, ``inputs`` its
    :func:`.plan_input.capture`. Copies only: the newest frame (3 x S x S bytes) and a few small
    arrays; nothing here encodes or writes."""
    newest = entries[-1]
    image = newest.image.numpy().copy() if newest.image is not None else None
    known = [e.pose for e in entries if e.pose is not None]
    goal_points = None
    if goal.path is not None:
        goal_points = goal.path.numpy().astype(np.float64)
    elif goal.position is not None:
        goal_points = goal.position.numpy().astype(np.float64).reshape(1, 2)
    return PlanRecord(
        log_time_ns=time.time_ns(), rpc=rpc, request_id=request_id, robot_id=robot_id, planner=plan.planner,
        image=image, history_poses=np.array(known, dtype=np.float64).reshape(-1, 3),
        newest_pose=None if newest.pose is None else np.array(newest.pose, dtype=np.float64),
        goal_points=goal_points, poses=np.array(plan.poses), actions=np.array(plan.actions),
        candidate_poses=np.array(plan.candidate_poses), candidate_costs=np.array(plan.candidate_costs),
        cost_terms=dict(plan.cost_terms), timing_ms=dict(timing_ms), iterations_done=int(plan.iterations_done),
        iterations_requested=int(plan.iterations_requested), inputs=inputs)


def _robot_frame(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Odometry poses (k, 3) in the robot frame at ``origin``."""
    c, s = math.cos(origin[2]), math.sin(origin[2])
    d = poses[:, :2] - origin[:2]
    x, y = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    yaw = (poses[:, 2] - origin[2] + math.pi) % (2 * math.pi) - math.pi
    return np.stack([x, y, yaw], axis=1)


def _cost_colour(t: float):
    """0 -> green, 1 -> red, through yellow."""
    from foxglove.messages import Color

    return Color(r=min(1.0, 2 * t), g=min(1.0, 2 * (1 - t)), b=0.0, a=0.8)


def _points(poses: np.ndarray, z: float = 0.0) -> list:
    from foxglove.messages import Point3

    return [Point3(x=float(p[0]), y=float(p[1]), z=z) for p in poses]


def _yaw_pose(x: float, y: float, yaw: float, z: float = 0.0):
    from foxglove.messages import Pose, Quaternion, Vector3

    return Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2),
                                                                       w=math.cos(yaw / 2)))


def _create(path: Path):
    """A new file to write (never an existing one: ``x``)."""
    return open(path, "xb")


class _KeepsWriteError:
    """The file the MCAP writer writes through, keeping the OSError of a failed write: the writer
    reports only "I/O error", and a user needs to read "No space left on device"."""

    def __init__(self, file):
        self._file, self.error = file, None

    def _kept(self, method, *args):
        try:
            return method(*args)
        except OSError as e:
            self.error = e
            raise

    def write(self, data):
        return self._kept(self._file.write, data)

    def flush(self):
        return self._kept(self._file.flush)

    def seek(self, *args):
        return self._kept(self._file.seek, *args)

    def __getattr__(self, name):
        return getattr(self._file, name)


class _McapFiles:
    """The channels of one recording and its rotating files: ``hydra-<start>-<k>.mcap`` in
    ``directory``, a new one past ``max_bytes``, at most ``max_files`` kept; or, with ``path``,
    that one file (no rotation). ``prefix`` goes before every channel name."""

    def __init__(self, directory: Path | None, max_bytes: int, max_files: int, *, path: Path | None = None,
                 prefix: str = ""):
        import foxglove
        from foxglove import channels

        self.directory, self.max_bytes, self.max_files = directory, max_bytes, max_files
        self.single = path
        if path is not None:
            self.directory, self.max_bytes = path.parent, 1 << 62
        self.start = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        self.index = 0
        # Earlier runs' files count against max_files too, oldest first.
        self.kept: list[Path] = sorted(directory.glob("hydra-*.mcap"), key=lambda p: p.stat().st_mtime) \
            if directory is not None and path is None and directory.is_dir() else []
        # Its own context: the channels go to this recording's files (and live view) only, never to a
        # global sink.
        self.context = foxglove.Context()
        names = [prefix + c for c in CHANNELS]
        self.camera = channels.CompressedImageChannel(names[0], context=self.context)
        self.robot = channels.SceneUpdateChannel(names[1], context=self.context)
        self.candidates = channels.SceneUpdateChannel(names[2], context=self.context)
        self.stats, self.inputs, self.frames = (foxglove.Channel(name, context=self.context, schema=foxglove.Schema(
            name=schema_name, encoding="jsonschema", data=json.dumps(schema).encode()), message_encoding="json")
            for name, schema_name, schema in ((names[3], "hydra.PlanStats", _STATS_SCHEMA),
                                              (names[4], "hydra.PlanInput", _input.SCHEMA),
                                              (names[5], "hydra.Frame", _input.FRAME_SCHEMA)))
        # The frames in the current file (this thread's only), digest -> the bytes a reader keeps of
        # it at most (its base64 text): a frame is written once.
        self.written_frames: dict[str, int] = {}
        self.writer = None
        self.file = None
        self.path: Path | None = None

    def open(self) -> None:
        import foxglove
        from foxglove.mcap import MCAPWriteOptions

        self.directory.mkdir(parents=True, exist_ok=True)
        self.path = self.single or self.directory / f"hydra-{self.start}-{self.index}.mcap"
        self.index += 1
        self.written_frames.clear()  # a file of its own: it holds every frame its plans reference
        # No compression threads of its own: the planner's cores stay the planner's.
        options = MCAPWriteOptions(chunk_size=max(4096, min(_CHUNK_BYTES, self.max_bytes // 8)),
                                   compression_threads=0)
        # The writer gets a file object of ours: its tell() is the size on disk, for rotation.
        self.file = _KeepsWriteError(_create(self.path))
        try:
            self.writer = foxglove.open_mcap(self.file, context=self.context, writer_options=options)
        except BaseException:
            self.file.close()
            raise
        self.kept.append(self.path)
        while len(self.kept) > self.max_files:
            old = self.kept.pop(0)
            old.unlink(missing_ok=True)

    def close(self) -> None:
        if self.writer is not None:
            writer, self.writer = self.writer, None
            try:
                writer.close()
            except RuntimeError as e:
                self._raise_write_error(e)
            finally:
                self.file.close()

    def _raise_write_error(self, e: RuntimeError):
        """The writer's error, as the OSError behind it where the file kept one."""
        if self.file.error is None:
            raise e
        raise self.file.error from e

    def write(self, r: PlanRecord) -> None:
        from foxglove.messages import (ArrowPrimitive, CompressedImage, LinePrimitive, LinePrimitiveLineType,
                                       SceneEntity, SceneUpdate, SpherePrimitive, Timestamp, Vector3, Color)

        if self.writer is None and self.directory is not None:
            self.open()
        t = r.log_time_ns
        stamp = Timestamp(sec=t // 1_000_000_000, nsec=t % 1_000_000_000)
        if r.image is not None:
            bgr = cv2.cvtColor(np.ascontiguousarray(r.image.transpose(1, 2, 0)), cv2.COLOR_RGB2BGR)
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, _JPEG_QUALITY])
            if ok:
                self.camera.log(CompressedImage(timestamp=stamp, frame_id="camera", data=buf.tobytes(),
                                                format="jpeg"), log_time=t)
        # Pose history and goal, in the robot frame at the newest observation.
        lines, spheres, arrows = [], [], []
        if r.newest_pose is not None and len(r.history_poses):
            past = _robot_frame(r.history_poses, r.newest_pose)
            lines.append(LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.02, points=_points(past),
                                       color=Color(r=0.6, g=0.6, b=0.6, a=1.0)))
            arrows += [ArrowPrimitive(pose=_yaw_pose(float(p[0]), float(p[1]), float(p[2])), shaft_length=0.15,
                                      shaft_diameter=0.02, head_length=0.06, head_diameter=0.05,
                                      color=Color(r=0.3, g=0.3, b=1.0, a=1.0)) for p in past]
        else:
            arrows.append(ArrowPrimitive(pose=_yaw_pose(0.0, 0.0, 0.0), shaft_length=0.15, shaft_diameter=0.02,
                                         head_length=0.06, head_diameter=0.05, color=Color(r=0.3, g=0.3, b=1.0, a=1)))
        if r.goal_points is not None and len(r.goal_points):
            gp = np.concatenate([r.goal_points, np.zeros((len(r.goal_points), 1))], axis=1)
            if len(gp) > 1:
                lines.append(LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.03, points=_points(gp),
                                           color=Color(r=1.0, g=0.0, b=1.0, a=0.8)))
            end = gp[-1]
            spheres.append(SpherePrimitive(pose=_yaw_pose(float(end[0]), float(end[1]), 0.0),
                                           size=Vector3(x=0.2, y=0.2, z=0.2), color=Color(r=1.0, g=0.0, b=1.0, a=1.0)))
        self.robot.log(SceneUpdate(entities=[SceneEntity(timestamp=stamp, frame_id=FRAME, id="robot", lines=lines,
                                                         spheres=spheres, arrows=arrows)]), log_time=t)
        # Candidates: cost rank -> colour (ranks, so one outlier does not turn the rest green).
        cand = []
        costs = np.asarray(r.candidate_costs, dtype=np.float64).reshape(-1)
        if len(costs) and r.candidate_poses.ndim == 3:
            order = np.argsort(np.argsort(np.where(np.isfinite(costs), costs, np.inf)))
            span = max(1, len(costs) - 1)
            origin = np.zeros((1, 3))
            cand = [LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.01,
                                  points=_points(np.concatenate([origin, p])), color=_cost_colour(order[i] / span))
                    for i, p in enumerate(r.candidate_poses)]
        winner = LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.05,
                               points=_points(np.concatenate([np.zeros((1, 3)), r.poses]), z=0.01),
                               color=Color(r=0.0, g=0.5, b=1.0, a=1.0))
        self.candidates.log(SceneUpdate(entities=[SceneEntity(timestamp=stamp, frame_id=FRAME, id="candidates",
                                                              lines=cand + [winner])]), log_time=t)
        v, w = [float(a[0]) for a in r.actions], [float(a[1]) for a in r.actions]
        self._log_json(self.stats, t, {
            "rpc": r.rpc, "planner": r.planner, "robot_id": r.robot_id, "request_id": r.request_id,
            "iterations_done": r.iterations_done, "iterations_requested": r.iterations_requested,
            "v": v, "w": w, "v0": v[0] if v else 0.0, "w0": w[0] if w else 0.0,
            "x": [float(p[0]) for p in r.poses], "y": [float(p[1]) for p in r.poses],
            "yaw": [float(p[2]) for p in r.poses],
            "cost": {k: float(x) for k, x in r.cost_terms.items()},
            "timing_ms": {k: float(x) for k, x in r.timing_ms.items()},
            "candidates": int(len(costs))})
        if r.inputs is not None:
            self._log_inputs(r.inputs, t)
        # foxglove's log() reports a failed write (a full disk) only on its stderr; flush raises it.
        # Once per plan also puts each plan on disk as it happens (a crash loses at most one).
        if self.writer is not None:
            try:
                self.writer.flush()
            except RuntimeError as e:
                self._raise_write_error(e)
            if self.file.tell() >= self.max_bytes:
                self.close()  # the next record opens the next file

    def _log_inputs(self, inputs: _input.PlanInput, t: int) -> None:
        """The plan input, after the frames it references that the file does not hold yet."""
        msg, frames = _input.encode(inputs)
        seen = self.written_frames
        new = {d: _input.encode_frame(d, im) for d, im in frames if d not in seen}
        if (len(seen) + len(new) > _input.MAX_FRAMES
                or sum(seen.values()) + sum(len(m["image"]) for m in new.values()) > _input.MAX_FRAME_BYTES):
            # Start over, before this plan: what a file counts on stays within what a reader keeps.
            seen.clear()
            new = {d: new.get(d) or _input.encode_frame(d, im) for d, im in frames}
        for digest, m in new.items():
            self._log_json(self.frames, t, m)
            seen[digest] = len(m["image"])
        self._log_json(self.inputs, t, msg)

    @staticmethod
    def _log_json(channel, t: int, message: dict) -> None:
        """Standard JSON (a non-finite cost term is null, never NaN), as the channel would write it."""
        channel.log(_json_text(message).encode(), log_time=t)


def write_mcap(path: str | os.PathLike, records, *, prefix: str = "") -> int:
    """``records`` (PlanRecords) written to one new MCAP file at ``path`` (an existing file is
    an error: ``FileExistsError``), on the channels a recording has, each name after ``prefix``.
    Returns how many were written."""
    files = _McapFiles(None, 0, 1, path=Path(path), prefix=prefix)
    n = 0
    try:
        for r in records:
            files.write(r)
            n += 1
    finally:
        files.close()
    return n


class Recorder(BoundedWriter):
    """The background writer (a :class:`hydra_client.recording.bounded_writer.BoundedWriter`).
    ``submit`` never blocks; ``close`` flushes and closes the file and stops live view.

    Args:
        directory: where the ``.mcap`` files go (created); None = no files (live view only).
        max_mb: rotate to a new file past this size (MiB).
        max_files: files kept; the oldest is deleted past it.
        queue_size: records waiting for the writer; a full queue drops (``dropped``, ``on_drop``).
        on_drop, on_error: callbacks (metrics) for a dropped record and the one writer failure.
        live_port: serve the channels over Foxglove's WebSocket protocol on this port (0 = any free
            port, read back as ``live_port`` after start; None = off), bound to ``live_host``.
    """

    def __init__(self, directory: str | os.PathLike | None, *, max_mb: float = 256, max_files: int = 8,
                 queue_size: int = 64, on_drop=None, on_error=None, live_port: int | None = None,
                 live_host: str = "127.0.0.1"):
        if directory is None and live_port is None:
            raise ValueError("a Recorder needs a directory or a live_port")
        self.directory = Path(directory) if directory is not None else None
        super().__init__(self.directory or "live view", queue_size, on_drop=on_drop, on_error=on_error, logger=log)
        self.max_bytes = max(1, int(max_mb * 1024 * 1024))
        self.max_files = max_files
        self._files: _McapFiles | None = None
        self._live = None  # foxglove.WebSocketServer
        self.live_port: int | None = None
        if live_port is not None:
            import foxglove

            # The channels exist before any plan, so a viewer that connects first sees them advertised.
            self._files = _McapFiles(self.directory, self.max_bytes, self.max_files)
            try:
                self._live = foxglove.start_server(name="hydra-server", host=live_host, port=live_port,
                                                   context=self._files.context)
            except RuntimeError as e:  # FoxgloveError: a port in use, an address not ours
                raise OSError(f"live view on {live_host}:{live_port}: {e}") from e
            self.live_port = self._live.port
        self._start()

    @property
    def files(self) -> list[Path]:
        return list(self._files.kept) if self._files is not None else []

    def _write(self, record: PlanRecord) -> None:
        if self._files is None:
            self._files = _McapFiles(self.directory, self.max_bytes, self.max_files)
        self._files.write(record)

    def _finish(self) -> None:
        if self._files is not None:
            self._files.close()

    def close(self, timeout: float = 10.0) -> None:
        """Write what is queued (for up to ``timeout`` seconds), close the file, stop live view.
        Idempotent."""
        super().close(timeout)
        if self._live is not None:
            live, self._live = self._live, None
            live.stop()
