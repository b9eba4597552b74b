"""``client.drive(..., record="run.mcap")``: the robot's side of a drive session as MCAP Foxglove opens.

What the robot saw, asked for and did (camera, odometry, goal, every plan received and what the
session did with it, every ``command()`` result, link events), on the robot's wall clock, which
the server's ``--record`` files use too, so both open together. Written with the pure-Python
``mcap`` package and JSON schemas rather than foxglove-sdk, so the robot install stays thin (the
optional ``[record]`` extra). It never stalls the control loop: callers only enqueue references
into a bounded queue, the recorder's own thread encodes and writes, a full queue drops the record
(``dropped``), a writer failure disables recording (``failed``) and the drive carries on. Files
rotate past ``max_mb`` (``run.mcap``, ``run-1.mcap``, ...), at most ``max_files`` kept. Channels
and schemas: docs/recording.md §5.
"""
from __future__ import annotations

import base64
import json
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hydra_client._proto import hydra_pb2 as pb

from ..bounded_json import dumps as _json_text
from .bounded_writer import BoundedWriter

__all__ = ["CHANNELS", "EXTRA", "SessionRecorder", "record_path"]

EXTRA = "record"  # pip install 'hydra-nav[record]'
ODOM, BASE = "odom", "base_link"
_JPEG_QUALITY = 85
_CHUNK_BYTES = 256 * 1024  # a crash loses at most one chunk

_TIME = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_VEC3 = {"title": "foxglove.Vector3", "type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"title": "foxglove.Quaternion", "type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_POSE = {"title": "foxglove.Pose", "type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}
_NUM, _STR, _BOOL = {"type": "number"}, {"type": "string"}, {"type": "boolean"}
_NUMS = {"type": "array", "items": _NUM}


def _obj(**props: Any) -> dict:
    return {"type": "object", "properties": props}


# topic -> (schema name, JSON schema); the foxglove.* ones follow Foxglove's published JSON schemas.
_SCHEMAS = {
    "/client/camera": ("foxglove.CompressedImage", _obj(
        timestamp=_TIME, frame_id=_STR, data={"type": "string", "contentEncoding": "base64"}, format=_STR)),
    "/client/odom": ("foxglove.PoseInFrame", _obj(timestamp=_TIME, frame_id=_STR, pose=_POSE)),
    "/client/observation": ("hydra.ClientObservation", _obj(
        stamp=_NUM, x=_NUM, y=_NUM, yaw=_NUM, v=_NUM, w=_NUM, has_pose=_BOOL, has_image=_BOOL)),
    "/client/goal": ("foxglove.PosesInFrame", _obj(timestamp=_TIME, frame_id=_STR,
                                                  poses={"type": "array", "items": _POSE})),
    "/client/plan": ("foxglove.PosesInFrame", _obj(timestamp=_TIME, frame_id=_STR,
                                                  poses={"type": "array", "items": _POSE})),
    "/client/plan_info": ("hydra.ClientPlan", _obj(
        observation_stamp=_NUM, valid_until=_NUM, dt=_NUM, outcome=_STR, planner=_STR, request_id=_STR,
        v=_NUMS, w=_NUMS, v0=_NUM, w0=_NUM, frame_id=_STR)),
    "/client/command": ("hydra.ClientCommand", _obj(now=_NUM, v=_NUM, w=_NUM, source=_STR, link_ok=_BOOL)),
    "/client/events": ("hydra.ClientEvent", _obj(event=_STR, detail=_STR)),
}
_SCHEMAS = {topic: (name, {"title": name, **schema}) for topic, (name, schema) in _SCHEMAS.items()}
CHANNELS = tuple(_SCHEMAS)


def record_path(record: Any) -> Path:
    """The first file of ``record``: a str or os.PathLike ending in ``.mcap`` that does not exist yet;
    ValueError (naming ``record``) otherwise. Its directory is created by the writer."""
    if isinstance(record, (bytes, bytearray)) or not isinstance(record, (str, os.PathLike)):
        raise ValueError(f"record: expected a path to a .mcap file (str or os.PathLike), got {type(record).__name__}")
    path = Path(record)
    if path.suffix != ".mcap" or not path.stem:
        raise ValueError(f"record: expected a path to a .mcap file (rotation appends -1, -2, ...), got {str(record)!r}")
    if path.exists():
        raise ValueError(f"record: {str(path)!r} already exists; expected a new .mcap file")
    return path


def _stamp(t_ns: int) -> dict:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _pose(x: float, y: float, yaw: float) -> dict:
    return {"position": {"x": float(x), "y": float(y), "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}


def _lift(poses: Sequence[Sequence[float]], origin: Sequence[float]) -> list:
    """Robot-frame (x, y, yaw) rows, planned from odometry pose ``origin``, in odometry."""
    ox, oy, oyaw = origin
    c, s = math.cos(oyaw), math.sin(oyaw)
    return [(ox + c * p[0] - s * p[1], oy + s * p[0] + c * p[1], oyaw + p[2]) for p in poses]


def _image(image: Any) -> tuple:
    """(bytes, format) of a ``hydra.v1.Image`` for CompressedImage: encoded files as they are, raw
    RGB encoded to JPEG here (the writer's thread); (None, "") when there is nothing to show."""
    which = image.WhichOneof("data")
    if which == "encoded":
        data = bytes(image.encoded)
        return data, "png" if data.startswith(b"\x89PNG") else "jpeg"
    if which == "raw":
        import cv2
        import numpy as np

        h, w = int(image.raw.height), int(image.raw.width)
        rgb = np.frombuffer(image.raw.rgb, np.uint8).reshape(h, w, 3)
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, _JPEG_QUALITY])
        return (buf.tobytes(), "jpeg") if ok else (None, "")
    return None, ""


class _Files:
    """The rotating files of one recording: ``run.mcap``, ``run-1.mcap``, ... (writer thread only)."""

    def __init__(self, first: Path, max_bytes: int, max_files: int):
        self.first, self.max_bytes, self.max_files = first, max_bytes, max_files
        self.index = 0
        self.kept: list[Path] = []
        self.file = None
        self.writer = None
        self.channels: dict[str, int] = {}
        self._flushed = 0  # file size when the writer last wrote a chunk
        self._pending = 0  # bytes logged since, held in the writer's open chunk
        self._chunks = 0
        self._defs = 0

    @property
    def size(self) -> int:
        """About the file's size once closed: what is on disk, the writer's open chunk, and the
        summary ``finish()`` appends (the schemas and channels again, one index entry per chunk)."""
        return self._flushed + self._pending + 2 * self._defs + 96 * self._chunks + 512

    def _grew(self, n: int) -> None:
        told = self.file.tell()
        if told != self._flushed:  # the writer wrote its chunk out, n bytes included
            self._flushed, self._pending = told, 0
            self._chunks += 1
        else:
            self._pending += n

    def open(self) -> None:
        from mcap.writer import CompressionType, Writer

        path = self.first if self.index == 0 else self.first.with_name(f"{self.first.stem}-{self.index}.mcap")
        self.index += 1
        path.parent.mkdir(parents=True, exist_ok=True)
        self.file = open(path, "xb")  # never an existing file
        self.kept.append(path)
        try:
            writer = Writer(self.file, chunk_size=max(4096, min(_CHUNK_BYTES, self.max_bytes // 8)),
                            compression=CompressionType.NONE)
            writer.start(profile="", library="hydra_client")
            self._flushed, self._pending, self._chunks = self.file.tell(), 0, 0
            self._defs = 0  # bytes of the schema and channel records
            schema_ids: dict[bytes, int] = {}
            for topic, (name, schema) in _SCHEMAS.items():
                data = json.dumps(schema).encode()
                if data not in schema_ids:
                    schema_ids[data] = writer.register_schema(name=name, encoding="jsonschema", data=data)
                    self._defs += len(data) + len(name) + 20
                self.channels[topic] = writer.register_channel(topic=topic, message_encoding="json",
                                                               schema_id=schema_ids[data])
                self._defs += len(topic) + 20
            self._grew(self._defs)
        except BaseException:
            self.file.close()
            raise
        self.writer = writer
        while len(self.kept) > self.max_files:
            self.kept.pop(0).unlink(missing_ok=True)

    def log(self, topic: str, t_ns: int, message: dict) -> None:
        data = _json_text(message, separators=(",", ":")).encode()  # a NaN reading is null: Foxglove reads it
        self.writer.add_message(self.channels[topic], log_time=t_ns, publish_time=t_ns, data=data)
        self._grew(len(data) + 31)  # 31: the message record's header

    def close(self) -> None:
        if self.writer is not None:
            writer, self.writer = self.writer, None
            try:
                writer.finish()
            finally:
                self.file.close()


class SessionRecorder(BoundedWriter):
    """The background writer of a DriveSession's recording. Every ``on_*`` method returns at once.

    Args:
        record: path of the first ``.mcap`` file (see :func:`record_path`).
        max_mb: rotate to the next file past this size (MiB).
        max_files: files kept; the oldest is deleted past it.
        queue_size: records waiting for the writer; a full queue drops (``dropped``).
    """

    def __init__(self, record: Any, *, max_mb: float = 256.0, max_files: int = 8, queue_size: int = 256):
        path = record_path(record)
        for name, val in (("record_max_mb", max_mb), ("record_max_files", max_files), ("record_queue", queue_size)):
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not (math.isfinite(val) and val > 0):
                raise ValueError(f"{name}: must be a number > 0, got {val!r}")
        try:
            import mcap.writer  # noqa: F401
        except ImportError as e:
            raise ImportError(f"record: writing MCAP needs the 'mcap' package, the [{EXTRA}] extra: "
                              f"pip install 'hydra-nav[{EXTRA}]'") from e
        super().__init__(path, queue_size, name="hydra-client-recorder")
        self.path = path
        self._files = _Files(path, max(1, int(max_mb * 1024 * 1024)), max(1, int(max_files)))
        self._goal: tuple | None = None  # the last goal record, re-logged at the top of each file
        self._start()

    @property
    def files(self) -> list[Path]:
        """The files written and kept, oldest first."""
        return list(self._files.kept)

    # --- producers (control loop, stream thread): a tuple into the queue, nothing else ---------
    def on_observation(self, obs: Any) -> bool:
        """A ``hydra.v1.Observation`` handed to send_observation."""
        return self.submit(("obs", time.time_ns(), obs))

    def on_goal(self, target: Any) -> bool:
        """The session's target, a ``DriveRequest`` (goal or path), in odometry where it can be."""
        return self.submit(("goal", time.time_ns(), target))

    def on_plan(self, plan: Any, origin: Sequence[float] | None, outcome: str) -> bool:
        """A received plan (``Plan``), the odometry pose it was planned from (None = unknown)."""
        return self.submit(("plan", time.time_ns(), plan, origin, outcome))

    def on_command(self, now: float, command: Sequence[float], source: str, link_ok: bool) -> bool:
        return self.submit(("cmd", time.time_ns(), now, command, source, link_ok))

    def on_event(self, event: str, detail: str = "") -> bool:
        return self.submit(("event", time.time_ns(), event, detail))

    # --- the writer thread --------------------------------------------------------------------
    def _write_obs(self, t: int, obs: Any) -> None:
        has_pose, has_image = obs.HasField("pose"), obs.HasField("image")
        if has_image:
            data, fmt = _image(obs.image)
            if data is not None:
                self._files.log("/client/camera", t, {"timestamp": _stamp(t), "frame_id": "camera",
                                                      "data": base64.b64encode(data).decode(), "format": fmt})
        p, a = obs.pose, obs.last_action
        if has_pose:
            self._files.log("/client/odom", t, {"timestamp": _stamp(t), "frame_id": ODOM,
                                                "pose": _pose(p.x, p.y, p.yaw)})
        self._files.log("/client/observation", t, {"stamp": obs.stamp, "x": p.x, "y": p.y, "yaw": p.yaw,
                                                   "v": a.v, "w": a.w, "has_pose": has_pose,
                                                   "has_image": has_image})

    def _write_goal(self, t: int, target: Any) -> None:
        which = target.WhichOneof("update")
        inner = target.goal if which == "goal" else target.path
        frame = BASE if inner.frame == pb.FRAME_ROBOT else ODOM
        if which == "goal":
            rows = [(inner.pose.x, inner.pose.y, inner.pose.yaw)] if inner.HasField("pose") else []
        else:
            pts = list(inner.path)
            rows = [(q.x, q.y, math.atan2(q.y - p.y, q.x - p.x)) for p, q in zip([pts[0]] + pts, pts)]
        self._files.log("/client/goal", t, {"timestamp": _stamp(t), "frame_id": frame,
                                            "poses": [_pose(*r) for r in rows]})

    def _write_plan(self, t: int, plan: Any, origin: Sequence[float] | None, outcome: str) -> None:
        poses = [tuple(map(float, p)) for p in plan.poses]
        frame = BASE if origin is None else ODOM
        if origin is not None:
            poses = [tuple(origin)] + _lift(poses, origin)
        self._files.log("/client/plan", t, {"timestamp": _stamp(t), "frame_id": frame,
                                            "poses": [_pose(*p) for p in poses]})
        v, w = [float(a[0]) for a in plan.actions], [float(a[1]) for a in plan.actions]
        self._files.log("/client/plan_info", t, {
            "observation_stamp": plan.observation_stamp, "valid_until": plan.valid_until, "dt": plan.dt,
            "outcome": outcome, "planner": plan.planner, "request_id": plan.request_id, "v": v, "w": w,
            "v0": v[0] if v else 0.0, "w0": w[0] if w else 0.0, "frame_id": frame})

    def _write_cmd(self, t: int, now: float, command: Sequence[float], source: str, link_ok: bool) -> None:
        self._files.log("/client/command", t, {"now": now, "v": float(command[0]), "w": float(command[1]),
                                               "source": source, "link_ok": bool(link_ok)})

    def _write_event(self, t: int, event: str, detail: str) -> None:
        self._files.log("/client/events", t, {"event": event, "detail": detail})

    def _write(self, record: tuple) -> None:
        files = self._files
        if record[0] == "goal":
            self._goal = record
        if files.writer is None:
            files.open()
            if self._goal is not None and record[0] != "goal":
                self._write_goal(*self._goal[1:])
        getattr(self, "_write_" + record[0])(*record[1:])
        if self._queue.empty():
            files.file.flush()  # a full disk shows up now, not at the end
        if files.size >= files.max_bytes:
            files.close()  # the next record opens the next file

    def _finish(self) -> None:
        self._files.close()
