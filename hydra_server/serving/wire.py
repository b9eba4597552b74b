"""hydra.v1 messages <-> planning tensors: decoding and validating everything that arrives on the
wire, and packing plans and frames for the way back.

Everything a robot sends is untrusted, so it is checked here once, before any planning: every
check raises :class:`WireError` naming the offending field (``history[2].stamp``), which the
servicer returns as INVALID_ARGUMENT. Decoding runs on CPU threads and never touches the model's
device, so it blocks neither the model worker nor the event loop. Frame conventions and the image
policy (JPEG/PNG only, size read before decoding, resize within 4:3): docs/serving.md §1.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from hydra_client._proto import hydra_pb2

from ..model.geometry import to_frame
from ..model.images import JPEG_SOI as _JPEG_SOI
from ..model.images import MAX_ASPECT, to_model_size, within_aspect
from ..model.images import PNG_SIGNATURE as _PNG_SIGNATURE
from ..model.images import jpeg_size as _jpeg_size
from ..model.images import png_size as _png_size
from ..planning.frame_cache import frame_digest
from ..planning.types import Goal, History, Plan

__all__ = [
    "MAX_ASPECT",
    "MAX_COORDINATE_M",
    "MAX_IMAGE_SIDE",
    "MAX_ODOMETRY",
    "MAX_PATH_POINTS",
    "MAX_SPEED",
    "ObservationEntry",
    "TargetSpec",
    "WireError",
    "build_history",
    "check_enum",
    "decode_follow_request",
    "decode_history",
    "decode_image",
    "decode_observation",
    "decode_plan_request",
    "encode_image",
    "finite",
    "float_array",
    "goal_spec",
    "path_spec",
    "plan_response",
]

# Largest accepted image side in pixels: a 4096^2 RGB frame is 48 MiB decoded, already far
# beyond any robot camera stream; bigger headers are refused before decoding (decompression bombs).
MAX_IMAGE_SIDE = 4096
# A reference path of more than 1000 waypoints is not a local path (at 4 Hz and H = 12 the planner
# sees 3 s of it); it also bounds the O(T*S) Chamfer cost.
MAX_PATH_POINTS = 1000
# Any goal or waypoint coordinate farther than 1 km from the robot is a unit or frame mistake; so
# is a history pose that far from the newest one (the history spans K/4 Hz = 2 s).
MAX_COORDINATE_M = 1000.0
# Odometry coordinates and yaw (unwrapped yaw accumulates): 1000 km / 1e6 rad. Beyond, float64
# odometry minus float32 model inputs lose the metres; it is a broken odometry source.
MAX_ODOMETRY = 1e6
# Speeds: 50 m/s and 50 rad/s are beyond any ground robot. Bounding them (not only finiteness)
# keeps the float32 model inputs far from overflow, where a "finite" 1e25 made NaN plans.
MAX_SPEED = 50.0


class WireError(ValueError):
    """An invalid request field: mapped to INVALID_ARGUMENT with the text ``"field: message"``."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


def finite(field: str, value: float, bound: float | None = None, unit: str = "") -> float:
    """``value`` as a float, or WireError when it is NaN, infinite, or (with ``bound``) beyond
    +-bound."""
    v = float(value)
    if not math.isfinite(v):
        raise WireError(field, f"expected a finite number, got {v}")
    if bound is not None and abs(v) > bound:
        raise WireError(field, f"{v:g} is beyond the limit of +-{bound:g}{unit}")
    return v


def check_enum(field: str, value: int, enum) -> int:
    """Proto3 enums are open: an unknown number (e.g. from a newer client) arrives as an int."""
    if value not in enum.values():
        names = ", ".join(f"{n}={v}" for n, v in enum.items())
        raise WireError(field, f"unknown value {value}: expected one of {names}")
    return value


# --- images ---------------------------------------------------------------------------------
def _check_size(field: str, w: int, h: int) -> None:
    if w < 1 or h < 1:
        raise WireError(field, f"image size {w}x{h} is empty")
    if w > MAX_IMAGE_SIDE or h > MAX_IMAGE_SIDE:
        raise WireError(field, f"image size {w}x{h} exceeds the limit of {MAX_IMAGE_SIDE} px a side")
    if not within_aspect(w, h):
        raise WireError(field, f"image size {w}x{h} has an aspect ratio beyond 4:3 (either way); "
                               f"crop it toward square before sending")


def decode_image(msg: hydra_pb2.Image, size: int, field: str) -> torch.Tensor:
    """An ``Image`` message -> uint8 (3, size, size) RGB in 0..255 (docs/serving.md §1 for the
    accepted formats, the size limit and the resize policy). Raises WireError naming ``field``.

    No torch kernel runs here (the result is a view of the decoded array): this runs on the
    decode pool, and a torch op big enough to go parallel would start an OpenMP thread team owned
    by that thread. With more teams than cores libgomp stops spinning between parallel regions,
    and every plan on the model worker then runs measurably slower (``benchmarks/bench_threads.py``).
    The planner scales to [0, 1] on the worker (:func:`hydra_server.planning.types.pixels`)."""
    kind = msg.WhichOneof("data")
    if kind == "encoded":
        data = msg.encoded
        if data.startswith(_PNG_SIGNATURE):
            wh = _png_size(data)
        elif data.startswith(_JPEG_SOI):
            wh = _jpeg_size(data)
        else:
            raise WireError(f"{field}.encoded", "not a JPEG or PNG file (unrecognised signature)")
        if wh is None:
            raise WireError(f"{field}.encoded", "undecodable image: corrupt or truncated header")
        _check_size(f"{field}.encoded", *wh)
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        if bgr is None or bgr.ndim != 3 or bgr.shape[2] != 3:
            raise WireError(f"{field}.encoded", "undecodable image: corrupt or truncated data")
        if (bgr.shape[1], bgr.shape[0]) != wh:
            raise WireError(f"{field}.encoded", f"decoded size {bgr.shape[1]}x{bgr.shape[0]} differs from "
                                                f"the header's {wh[0]}x{wh[1]}")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    elif kind == "raw":
        raw = msg.raw
        h, w = int(raw.height), int(raw.width)
        _check_size(f"{field}.raw", w, h)
        if len(raw.rgb) != h * w * 3:
            raise WireError(f"{field}.raw.rgb", f"expected height*width*3 = {h * w * 3} bytes, got {len(raw.rgb)}")
        rgb = np.frombuffer(raw.rgb, np.uint8).reshape(h, w, 3)
    else:
        raise WireError(field, "expected encoded bytes or a raw image, got neither")
    rgb = to_model_size(rgb, size)
    # np.require copies a read-only (frombuffer) array: torch warns on non-writable memory.
    return torch.from_numpy(np.require(rgb, requirements=("C", "W"))).permute(2, 0, 1)  # (S, S, 3) -> (3, S, S)


def encode_image(image: torch.Tensor, fmt: int, *, jpeg_quality: int = 90) -> hydra_pb2.Image:
    """float (3, S, S) in [0, 1] -> an ``Image`` message: JPEG (the default for
    IMAGE_FORMAT_UNSPECIFIED), PNG, or raw RGB."""
    rgb = (image.detach().float().clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).permute(1, 2, 0).cpu().numpy()
    rgb = np.ascontiguousarray(rgb)
    if fmt == hydra_pb2.IMAGE_FORMAT_RAW:
        return hydra_pb2.Image(raw=hydra_pb2.RawImage(height=rgb.shape[0], width=rgb.shape[1], rgb=rgb.tobytes()))
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if fmt == hydra_pb2.IMAGE_FORMAT_PNG:
        ok, buf = cv2.imencode(".png", bgr)
    else:
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    if not ok:
        raise RuntimeError("image encoding failed")
    return hydra_pb2.Image(encoded=buf.tobytes())


# --- observations and history -----------------------------------------------------------------
@dataclass
class ObservationEntry:
    """One decoded observation. ``pose`` is in the odometry frame (float64, so large odometry
    coordinates keep millimetres); None = missing, as are ``image`` and ``action``."""

    stamp: float  # seconds, robot clock
    image: torch.Tensor | None  # (3, S, S) uint8 RGB
    pose: np.ndarray | None  # (3,) x m, y m, yaw rad; odometry frame
    action: np.ndarray | None  # (2,) v m/s, w rad/s: a_{t-1}
    decode_seconds: float = 0.0
    # The image's planning.frame_cache.frame_digest, hashed here on the decode pool once, not on
    # the model worker at every plan whose window holds it; None = not computed.
    digest: bytes | None = None


def decode_observation(obs: hydra_pb2.Observation, image_size: int, field: str) -> ObservationEntry:
    """Validate and decode one ``Observation`` (NaN/inf anywhere is refused, naming the field)."""
    t0 = time.perf_counter()
    stamp = finite(f"{field}.stamp", obs.stamp)
    pose = action = image = None
    if obs.HasField("pose"):
        p = obs.pose
        pose = np.array([finite(f"{field}.pose.x", p.x, MAX_ODOMETRY, " m"),
                         finite(f"{field}.pose.y", p.y, MAX_ODOMETRY, " m"),
                         finite(f"{field}.pose.yaw", p.yaw, MAX_ODOMETRY, " rad")], dtype=np.float64)
    if obs.HasField("last_action"):
        a = obs.last_action
        action = np.array([finite(f"{field}.last_action.v", a.v, MAX_SPEED, " m/s"),
                           finite(f"{field}.last_action.w", a.w, MAX_SPEED, " rad/s")], dtype=np.float64)
    digest = None
    if obs.HasField("image"):
        image = decode_image(obs.image, image_size, f"{field}.image")
        digest = frame_digest(image)
    return ObservationEntry(stamp, image, pose, action, time.perf_counter() - t0, digest)


def decode_history(observations, image_size: int, context_length: int,
                   field: str = "history") -> list[ObservationEntry]:
    """A request's ``repeated Observation``: 1..K entries, oldest first, strictly increasing stamps."""
    n = len(observations)
    if n == 0:
        raise WireError(field, f"expected 1..{context_length} observations, got none")
    if n > context_length:
        raise WireError(field, f"expected at most K={context_length} observations, got {n}")
    entries: list[ObservationEntry] = []
    for i, obs in enumerate(observations):
        e = decode_observation(obs, image_size, f"{field}[{i}]")
        if entries and not e.stamp > entries[-1].stamp:
            raise WireError(f"{field}[{i}].stamp", f"stamps must strictly increase (oldest first): "
                                                  f"{e.stamp} follows {entries[-1].stamp}")
        entries.append(e)
    newest = entries[-1].pose
    for i, e in enumerate(entries[:-1]):
        d = _spread(e.pose, newest)
        if d > MAX_COORDINATE_M:
            raise WireError(f"{field}[{i}].pose", f"is {d:.0f} m from the newest pose, beyond {MAX_COORDINATE_M:.0f} m: "
                                                  f"a history spans seconds (odometry reset or wrong frame?)")
    return entries


def decode_plan_request(request: hydra_pb2.PlanRequest, image_size: int,
                        context_length: int) -> tuple[list[ObservationEntry], Goal]:
    """A PlanRequest's history and goal, validated: (entries, the goal in the robot frame of the
    newest observation)."""
    entries = decode_history(request.history, image_size, context_length)
    if not request.HasField("goal"):
        raise WireError("goal", "expected a goal pose, a goal image, or both")
    return entries, goal_spec(request.goal, image_size).resolve(entries[-1].pose)


def decode_follow_request(request: hydra_pb2.FollowPathRequest, image_size: int,
                          context_length: int) -> tuple[list[ObservationEntry], Goal]:
    """A FollowPathRequest's history and path (or subgoal), validated, as :func:`decode_plan_request`."""
    entries = decode_history(request.history, image_size, context_length)
    spec = path_spec(request.path, request.subgoal if request.HasField("subgoal") else None, request.frame)
    return entries, spec.resolve(entries[-1].pose)


def _spread(pose: np.ndarray | None, newest: np.ndarray | None) -> float:
    """Planar distance (m) of a history pose from the newest one; 0 when either is missing."""
    if pose is None or newest is None:
        return 0.0
    return math.hypot(*(pose[:2] - newest[:2]))


def build_history(entries: list[ObservationEntry], image_size: int, context_length: int) -> History:
    """The newest ``context_length`` entries -> a planning :class:`History`.

    Poses are re-expressed in the robot frame at the newest observation. When the newest pose is
    missing that frame is unknown, so every history pose is masked. Fewer than K entries are
    padded at the front with masked entries (zero values, ``*_valid`` False)."""
    K, S = context_length, image_size
    entries = entries[-K:]
    pad = K - len(entries)
    images = torch.zeros(K, 3, S, S, dtype=torch.uint8)  # scaled to [0, 1] by the planner
    poses = torch.zeros(K, 3, dtype=torch.float64)
    actions = torch.zeros(K, 2)
    image_valid = torch.zeros(K, dtype=torch.bool)
    pose_valid = torch.zeros(K, dtype=torch.bool)
    action_valid = torch.zeros(K, dtype=torch.bool)
    digests: list[bytes | None] = [None] * K
    newest = entries[-1].pose
    for j, e in enumerate(entries):
        k = pad + j
        if e.image is not None:
            images[k], image_valid[k], digests[k] = e.image, True, e.digest
        # A pose implausibly far from the newest one (an odometry reset inside a Drive window)
        # is treated as missing rather than fed to the model as a kilometre-long history.
        if e.pose is not None and newest is not None and _spread(e.pose, newest) <= MAX_COORDINATE_M:
            poses[k], pose_valid[k] = torch.from_numpy(e.pose), True
        if e.action is not None:
            actions[k], action_valid[k] = torch.from_numpy(e.action).float(), True
    if newest is not None:
        # float64 until the subtraction is done: odometry can be kilometres from its origin.
        poses = torch.where(pose_valid[:, None], to_frame(poses, torch.from_numpy(newest)), torch.zeros(()).double())
    return History(poses=poses.float(), actions=actions, images=images, image_valid=image_valid,
                   pose_valid=pose_valid, action_valid=action_valid, image_digests=tuple(digests))


# --- goals and paths -----------------------------------------------------------------------------
def _points_to_robot(xy: np.ndarray, frame: int, newest_pose: np.ndarray | None, frame_field: str) -> np.ndarray:
    """(N, 2) points in ``frame`` -> the robot frame at the newest observation (float64)."""
    if frame == hydra_pb2.FRAME_ODOM:
        if newest_pose is None:
            raise WireError(frame_field, "FRAME_ODOM needs the newest observation's pose, which is unset; "
                                         "send the pose or give the target in FRAME_ROBOT")
        pts = torch.cat([torch.from_numpy(xy), torch.zeros(len(xy), 1, dtype=torch.float64)], dim=-1)
        xy = to_frame(pts, torch.from_numpy(newest_pose))[:, :2].numpy()
    return xy


def _from_frame(xy: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(N, 2) points given in the frame of ``origin`` (3,) -> the outer (odometry) frame."""
    c, s = math.cos(origin[2]), math.sin(origin[2])
    return np.stack([origin[0] + c * xy[:, 0] - s * xy[:, 1], origin[1] + s * xy[:, 0] + c * xy[:, 1]], axis=-1)


def _check_range(field: str, xy: np.ndarray, indexed: bool) -> None:
    far = np.abs(xy).max(axis=-1) > MAX_COORDINATE_M
    if far.any():
        i = int(np.argmax(far))
        raise WireError(f"{field}[{i}]" if indexed else field,
                        f"({xy[i, 0]:.1f}, {xy[i, 1]:.1f}) m in the robot frame is beyond {MAX_COORDINATE_M:.0f} m "
                        f"of the robot: check the units and the frame")


@dataclass(frozen=True)
class TargetSpec:
    """A goal or a path as received: validated, images decoded, points still in their ``frame``.
    :meth:`resolve` turns it into a planning :class:`Goal` in the robot frame of a given newest
    observation, so a Drive session can re-resolve it for every plan."""

    points: np.ndarray | None  # (N, 2) metres: path waypoints, or one goal position / subgoal
    is_path: bool  # points are waypoints (Goal.path), else one position (Goal.position)
    frame: int  # hydra_pb2.Frame
    image: torch.Tensor | None = None  # (3, S, S) uint8 goal view
    visible: bool = False
    field: str = "goal"  # names the points in errors
    frame_field: str = "goal.frame"

    def resolve(self, newest_pose: np.ndarray | None) -> Goal:
        """The planning goal in the robot frame at the observation whose odometry pose is
        ``newest_pose`` (None = unknown: only FRAME_ROBOT targets resolve)."""
        position = path = None
        if self.points is not None:
            xy = _points_to_robot(self.points, self.frame, newest_pose, self.frame_field)
            _check_range(self.field, xy, self.is_path)
            t = torch.tensor(xy, dtype=torch.float32)
            path, position = (t, None) if self.is_path else (None, t[0])
        return Goal(position=position, path=path, image=self.image, visible=self.visible)

    def anchored(self, anchor_pose: np.ndarray | None) -> TargetSpec:
        """A FRAME_ROBOT target fixed in the odometry frame at ``anchor_pose`` (the robot's pose when
        it was given), so it stays put while the robot moves; unchanged without an anchor."""
        if self.frame != hydra_pb2.FRAME_ROBOT or anchor_pose is None or self.points is None:
            return self
        return TargetSpec(_from_frame(self.points, anchor_pose), self.is_path, hydra_pb2.FRAME_ODOM, self.image,
                          self.visible, self.field, self.frame_field)


def goal_spec(msg: hydra_pb2.Goal, image_size: int, field: str = "goal") -> TargetSpec:
    """A ``Goal`` (pose and/or image). A goal with neither is refused (a plan toward nothing)."""
    frame = check_enum(f"{field}.frame", msg.frame, hydra_pb2.Frame)
    points = image = None
    if msg.HasField("pose"):
        points = np.array([[finite(f"{field}.pose.x", msg.pose.x), finite(f"{field}.pose.y", msg.pose.y)]])
        finite(f"{field}.pose.yaw", msg.pose.yaw)  # carried, not scored (C_geo is positional), never NaN
        if frame == hydra_pb2.FRAME_ROBOT:
            _check_range(f"{field}.pose", points, False)
    if msg.HasField("image"):
        image = decode_image(msg.image, image_size, f"{field}.image")
    if points is None and image is None:
        raise WireError(field, "expected a goal pose, a goal image, or both")
    return TargetSpec(points, False, frame, image, bool(msg.visible), f"{field}.pose", f"{field}.frame")


def path_spec(points, subgoal: hydra_pb2.Point2D | None, frame: int, *, field: str = "path",
              subgoal_field: str = "subgoal", frame_field: str = "frame") -> TargetSpec:
    """Reference waypoints (nearest first, <= :data:`MAX_PATH_POINTS`) or, when there are none, a
    single ``subgoal`` (None = not given)."""
    frame = check_enum(frame_field, frame, hydra_pb2.Frame)
    n = len(points)
    if n > MAX_PATH_POINTS:
        raise WireError(field, f"{n} waypoints exceed the limit of {MAX_PATH_POINTS}")
    if n:
        xy = np.array([[finite(f"{field}[{i}].x", p.x), finite(f"{field}[{i}].y", p.y)]
                       for i, p in enumerate(points)], dtype=np.float64)
        spec = TargetSpec(xy, True, frame, field=field, frame_field=frame_field)
    elif subgoal is not None:
        xy = np.array([[finite(f"{subgoal_field}.x", subgoal.x), finite(f"{subgoal_field}.y", subgoal.y)]])
        spec = TargetSpec(xy, False, frame, field=subgoal_field, frame_field=frame_field)
    else:
        raise WireError(field, f"empty: expected waypoints, or a {subgoal_field} when there are none")
    if frame == hydra_pb2.FRAME_ROBOT:
        _check_range(spec.field, spec.points, spec.is_path)
    return spec


# --- replies ---------------------------------------------------------------------------------------
def float_array(a) -> hydra_pb2.FloatArray:
    """Packed little-endian float32, row-major, with its shape."""
    a = np.ascontiguousarray(np.asarray(a, dtype="<f4"))
    return hydra_pb2.FloatArray(shape=list(a.shape), data=a.tobytes())


def plan_response(plan: Plan, *, observation_stamp: float, request_id: str, timing_ms: dict[str, float],
                  omit_candidates: bool = False) -> hydra_pb2.PlanResponse:
    """A :class:`Plan` -> ``PlanResponse``. ``valid_until`` = observation_stamp + h * dt (robot
    clock); ``timing_ms`` holds the Timing fields by name (queue, image_decode, vae, ..., total)."""
    h = int(plan.actions.shape[0])
    if h < 1 or plan.poses.shape[0] != h:
        # Never an empty success: a planner bug must surface as INTERNAL, not a blank plan.
        raise RuntimeError(f"planner {plan.planner!r} returned actions {plan.actions.shape} / poses {plan.poses.shape}")
    resp = hydra_pb2.PlanResponse(
        actions=float_array(plan.actions), poses=float_array(plan.poses), dt=float(plan.dt),
        observation_stamp=observation_stamp, valid_until=observation_stamp + h * float(plan.dt),
        cost_terms={k: float(v) for k, v in plan.cost_terms.items()},
        iterations_done=int(plan.iterations_done), iterations_requested=int(plan.iterations_requested),
        timing=hydra_pb2.Timing(**{f"{k}_ms": float(v) for k, v in timing_ms.items()}),
        planner=plan.planner, request_id=request_id,
        pose_codes=[int(c) for c in plan.pose_codes], action_codes=[int(c) for c in plan.action_codes])
    if not omit_candidates:
        resp.candidate_poses.CopyFrom(float_array(plan.candidate_poses))
        resp.candidate_costs.CopyFrom(float_array(plan.candidate_costs))
    return resp
