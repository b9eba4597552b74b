"""numpy <-> hydra.v1 protobuf conversion for the robot side: numpy, OpenCV and protobuf only, never torch.

Conventions (proto/hydra/v1/hydra.proto, docs/DESIGN.md §2):

- Units are SI: metres, radians, seconds, m/s, rad/s; angles counter-clockwise positive.
- Images are ``uint8`` (H, W, 3) arrays in **RGB** order. OpenCV works in BGR, so
  :func:`encode_image` / :func:`decode_image` swap channels at the boundary and nowhere else.
- Observation poses are (x, y, yaw) in the robot's **odometry** frame; plan poses come back in
  the **robot frame** of the newest observation of the request (+x forward, +y left).
- Stamps are seconds on the **robot's** clock. The server only copies them into replies.
- Arrays travel as packed little-endian float32 with an explicit shape (``FloatArray``). Nothing
  is ever unpickled.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Optional, Sequence, Union

import cv2
import numpy as np

from hydra_client._proto import hydra_pb2 as pb

__all__ = [
    "encode_image",
    "decode_image",
    "observation",
    "history_to_proto",
    "pack_array",
    "unpack_array",
    "Plan",
    "ImaginedFrame",
    "ModelInfo",
    "plan_from_proto",
    "imagined_frame_from_proto",
    "model_info_from_proto",
    "IMAGE_FORMATS",
]

# Wire value of each image format name; "raw" skips compression (largest, but lossless and free
# of encode cost on a weak robot CPU).
IMAGE_FORMATS = {
    "jpeg": pb.IMAGE_FORMAT_JPEG,
    "png": pb.IMAGE_FORMAT_PNG,
    "raw": pb.IMAGE_FORMAT_RAW,
}

ImageLike = Union[np.ndarray, bytes, "pb.Image"]


# ---------------------------------------------------------------------------------------------
# Images

def _check_rgb(rgb: Any, name: str) -> np.ndarray:
    if not isinstance(rgb, np.ndarray):
        raise ValueError(f"{name}: expected a numpy uint8 array of shape (H, W, 3), got {type(rgb).__name__}")
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] < 1 or rgb.shape[1] < 1:
        raise ValueError(f"{name}: expected a uint8 RGB array of shape (H, W, 3), got {rgb.dtype} {rgb.shape}")
    return np.ascontiguousarray(rgb)


def encode_image(rgb: np.ndarray, format: str = "jpeg", quality: int = 90) -> pb.Image:
    """Encode an RGB image for the wire.

    Args:
        rgb: uint8 array (H, W, 3), RGB channel order (not OpenCV's BGR).
        format: "jpeg" (lossy, smallest), "png" (lossless) or "raw" (uncompressed RGB bytes).
        quality: JPEG quality 1..100; ignored for "png" and "raw".

    Returns:
        A ``hydra.v1.Image``. The server resizes to the model's square input itself, so send the
        camera image as it is (aspect ratio within 4:3 either way).
    """
    rgb = _check_rgb(rgb, "rgb")
    fmt = str(format).lower()
    if fmt == "jpg":
        fmt = "jpeg"
    if fmt not in IMAGE_FORMATS:
        raise ValueError(f"format: expected one of {sorted(IMAGE_FORMATS)}, got {format!r}")
    if fmt == "raw":
        h, w = rgb.shape[:2]
        return pb.Image(raw=pb.RawImage(height=h, width=w, rgb=rgb.tobytes()))
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)  # OpenCV encoders expect BGR
    if fmt == "jpeg":
        if not isinstance(quality, (int, np.integer)) or not 1 <= int(quality) <= 100:
            raise ValueError(f"quality: expected an integer in 1..100, got {quality!r}")
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    else:
        ok, buf = cv2.imencode(".png", bgr)
    if not ok:  # pragma: no cover - OpenCV only fails on unsupported shapes, which we reject above
        raise ValueError(f"rgb: OpenCV could not encode the image as {fmt}")
    return pb.Image(encoded=buf.tobytes())


def decode_image(image: Union["pb.Image", bytes], name: str = "image") -> np.ndarray:
    """Decode a ``hydra.v1.Image`` (or raw JPEG/PNG file bytes) to a uint8 (H, W, 3) RGB array."""
    if isinstance(image, (bytes, bytearray, memoryview)):
        image = pb.Image(encoded=bytes(image))
    which = image.WhichOneof("data")
    if which == "raw":
        raw = image.raw
        h, w = int(raw.height), int(raw.width)
        if h < 1 or w < 1 or len(raw.rgb) != h * w * 3:
            raise ValueError(f"{name}: raw image has {len(raw.rgb)} bytes, {h}x{w}x3 needs {h * w * 3}")
        return np.frombuffer(raw.rgb, dtype=np.uint8).reshape(h, w, 3).copy()
    if which == "encoded":
        bgr = cv2.imdecode(np.frombuffer(image.encoded, dtype=np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"{name}: not a decodable JPEG/PNG file ({len(image.encoded)} bytes)")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    raise ValueError(f"{name}: empty image (neither encoded nor raw)")


def _image_to_proto(image: ImageLike, name: str, fmt: str = "jpeg", quality: int = 90) -> pb.Image:
    if isinstance(image, pb.Image):
        return image
    if isinstance(image, (bytes, bytearray, memoryview)):
        if len(image) == 0:
            raise ValueError(f"{name}: empty bytes")
        return pb.Image(encoded=bytes(image))  # an already encoded JPEG/PNG file
    if isinstance(image, np.ndarray):
        _check_rgb(image, name)
        return encode_image(image, fmt, quality)
    raise ValueError(f"{name}: expected a uint8 (H, W, 3) RGB array, JPEG/PNG bytes or hydra.v1.Image, "
                     f"got {type(image).__name__}")


# ---------------------------------------------------------------------------------------------
# Small vectors

def _finite_vector(value: Any, n: int, name: str, what: str) -> list[float]:
    try:
        vals = [float(v) for v in np.asarray(value, dtype=np.float64).reshape(-1)]
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected {what}, got {value!r}") from None
    if len(vals) != n:
        raise ValueError(f"{name}: expected {what} ({n} numbers), got {len(vals)}")
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"{name}: values must be finite, got {vals}")
    return vals


def _pose_to_proto(pose: Any, name: str) -> pb.Pose2D:
    if isinstance(pose, pb.Pose2D):
        return pose
    x, y, yaw = _finite_vector(pose, 3, name, "(x, y, yaw) in metres and radians")
    return pb.Pose2D(x=x, y=y, yaw=yaw)


def _velocity_to_proto(vel: Any, name: str) -> pb.Velocity:
    if isinstance(vel, pb.Velocity):
        return vel
    v, w = _finite_vector(vel, 2, name, "(v m/s, w rad/s)")
    return pb.Velocity(v=v, w=w)


def _finite_float(value: Any, name: str) -> float:
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"{name}: must be finite, got {f}")
    return f


# ---------------------------------------------------------------------------------------------
# Observations

def observation(
    stamp: float,
    image: Optional[ImageLike] = None,
    pose: Optional[Sequence[float]] = None,
    last_action: Optional[Sequence[float]] = None,
    *,
    image_format: str = "jpeg",
    quality: int = 90,
) -> pb.Observation:
    """Build one observation O_t = {I_t, p_t, a_{t-1}}.

    Args:
        stamp: seconds on the robot's clock (strictly increasing along a history).
        image: ego camera, uint8 (H, W, 3) RGB (encoded with ``image_format``/``quality``), JPEG/PNG
            bytes, or a ready ``hydra.v1.Image``. None = missing: the model uses its mask embedding.
        pose: (x, y, yaw) in the robot's odometry frame, metres/radians. None = missing telemetry.
        last_action: (v m/s, w rad/s), the command executed since the previous observation.
            None = missing.
    """
    obs = pb.Observation(stamp=_finite_float(stamp, "stamp"))
    if image is not None:
        obs.image.CopyFrom(_image_to_proto(image, "image", image_format, quality))
    if pose is not None:
        obs.pose.CopyFrom(_pose_to_proto(pose, "pose"))
    if last_action is not None:
        obs.last_action.CopyFrom(_velocity_to_proto(last_action, "last_action"))
    return obs


_OBS_KEYS = {"stamp", "image", "pose", "last_action"}


def _observation_like(item: Any, name: str) -> pb.Observation:
    if isinstance(item, pb.Observation):
        return item
    if isinstance(item, Mapping):
        unknown = set(item) - _OBS_KEYS
        if unknown:
            raise ValueError(f"{name}: unknown observation keys {sorted(unknown)}; expected {sorted(_OBS_KEYS)}")
        if "stamp" not in item:
            raise ValueError(f"{name}: an observation needs a 'stamp' (robot clock, seconds)")
        try:
            return observation(item["stamp"], item.get("image"), item.get("pose"), item.get("last_action"))
        except ValueError as e:
            raise ValueError(f"{name}.{e}") from None
    raise ValueError(f"{name}: expected a dict or hydra.v1.Observation (see hydra_client.observation), "
                     f"got {type(item).__name__}")


def history_to_proto(history: Iterable[Any], name: str = "history") -> list[pb.Observation]:
    """Normalise a history (oldest first, the last one is "now") to ``hydra.v1.Observation``s.

    Items are ``observation()`` results or dicts with keys stamp/image/pose/last_action.
    Raises ValueError when it is empty or its stamps are not strictly increasing.
    """
    if isinstance(history, (pb.Observation, Mapping)):
        raise ValueError(f"{name}: expected a list of observations (oldest first), got a single observation")
    out = [_observation_like(item, f"{name}[{i}]") for i, item in enumerate(history)]
    if not out:
        raise ValueError(f"{name}: needs at least one observation")
    for i in range(1, len(out)):
        if not out[i].stamp > out[i - 1].stamp:
            raise ValueError(f"{name}[{i}].stamp: stamps must be strictly increasing "
                             f"({out[i - 1].stamp} then {out[i].stamp})")
    return out


# ---------------------------------------------------------------------------------------------
# FloatArray

def pack_array(array: Any, name: str = "array") -> pb.FloatArray:
    """Pack any real array as little-endian float32, row-major, with its shape."""
    arr = np.asarray(array)
    if arr.dtype.kind not in "biuf":
        raise ValueError(f"{name}: expected a real numeric array, got dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype="<f4")
    return pb.FloatArray(shape=list(arr.shape), data=arr.tobytes())


def unpack_array(msg: pb.FloatArray, name: str = "array") -> np.ndarray:
    """Unpack a FloatArray to a float32 numpy array of its shape.

    An unset FloatArray (no shape, no data) gives an empty array of shape (0,). Raises ValueError
    (naming ``name``) when the data length is not prod(shape) * 4 bytes.
    """
    shape = tuple(int(s) for s in msg.shape)
    data = msg.data
    if not shape and not data:
        return np.zeros((0,), dtype=np.float32)
    n = int(np.prod(shape, dtype=np.int64)) if shape else 1
    if len(data) != n * 4:
        raise ValueError(f"{name}: data has {len(data)} bytes but shape {list(shape)} needs {n * 4}")
    return np.frombuffer(data, dtype="<f4").astype(np.float32).reshape(shape)


def _unpack_shaped(msg: pb.FloatArray, name: str, trailing: tuple, allow_empty: bool) -> np.ndarray:
    arr = unpack_array(msg, name)
    if arr.size == 0 and allow_empty:
        return np.zeros((0,) + tuple(t if t is not None else 0 for t in trailing), dtype=np.float32)
    ok = arr.ndim == len(trailing) + 1 and all(t is None or s == t for s, t in zip(arr.shape[1:], trailing))
    if not ok:
        want = "(n, " + ", ".join("*" if t is None else str(t) for t in trailing) + ")" if trailing else "(n,)"
        raise ValueError(f"{name}: expected shape {want}, got {list(arr.shape)}")
    return arr


# ---------------------------------------------------------------------------------------------
# Replies

_TIMING_FIELDS = ("queue_ms", "image_decode_ms", "vae_ms", "encode_ms", "search_ms", "decode_ms", "total_ms",
                  "model_ms")


@dataclass(frozen=True, eq=False)
class Plan:
    """One action chunk from Plan, FollowPath or Drive.

    Attributes:
        actions: float32 (h, 2): (v m/s, w rad/s); step k is the command for robot-clock
            [observation_stamp + k*dt, observation_stamp + (k+1)*dt).
        poses: float32 (h, 3): (x m, y m, yaw rad) after each step, robot frame of the
            observation planned from.
        dt: seconds per step.
        observation_stamp: robot-clock stamp of the observation planned from.
        valid_until: robot clock; never execute any of this plan at or after it.
        cost_terms: the elite's cost terms (geo, img, prior, ent, vq, total, ...).
        candidate_poses: float32 (M, h, 3), every evaluated candidate, robot frame; (0, h, 3) when
            the server omitted them.
        candidate_costs: float32 (M,).
        iterations_done / iterations_requested: fewer done = the time budget cut the search.
        timing: server-side milliseconds per stage (queue_ms, image_decode_ms, vae_ms, encode_ms,
            search_ms, decode_ms, total_ms, model_ms: the whole job on the model worker).
        planner: the name of its :data:`hydra_client.planners.TABLE` entry (a planner or a follow mode).
        request_id: also in the server log.
        pose_codes / action_codes: executed codebook indices (h,), int32.
    """

    actions: np.ndarray
    poses: np.ndarray
    dt: float
    observation_stamp: float
    valid_until: float
    cost_terms: dict = field(default_factory=dict)
    candidate_poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3), np.float32))
    candidate_costs: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.float32))
    iterations_done: int = 0
    iterations_requested: int = 0
    timing: dict = field(default_factory=dict)
    planner: str = ""
    request_id: str = ""
    pose_codes: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int32))
    action_codes: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int32))

    @property
    def horizon(self) -> int:
        """Number of steps h."""
        return int(self.actions.shape[0])

    def expired(self, now: float) -> bool:
        """True when robot-clock time ``now`` is at or past ``valid_until``."""
        return now >= self.valid_until

    def action_at(self, now: float) -> Optional[np.ndarray]:
        """The (v, w) command of this plan alone for robot-clock time ``now``; None when outside it."""
        if now < self.observation_stamp or self.expired(now):
            return None
        k = int(math.floor((now - self.observation_stamp) / self.dt + 1e-9))
        return self.actions[k].copy() if 0 <= k < self.horizon else None


def plan_from_proto(msg: pb.PlanResponse) -> Plan:
    """Convert a PlanResponse; raises ValueError (naming the field) on a malformed reply."""
    actions = _unpack_shaped(msg.actions, "actions", (2,), allow_empty=False)
    h = actions.shape[0]
    if h < 1:
        raise ValueError("actions: a plan needs at least one step")
    poses = _unpack_shaped(msg.poses, "poses", (3,), allow_empty=True)
    if poses.shape[0] not in (0, h):
        raise ValueError(f"poses: expected {h} rows (one per action), got {poses.shape[0]}")
    dt = float(msg.dt)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt: must be > 0 seconds, got {dt}")
    cand_poses = _unpack_shaped(msg.candidate_poses, "candidate_poses", (None, 3), allow_empty=True)
    if cand_poses.shape[0] == 0:
        cand_poses = np.zeros((0, h, 3), np.float32)
    cand_costs = unpack_array(msg.candidate_costs, "candidate_costs").reshape(-1)
    if cand_costs.shape[0] != cand_poses.shape[0]:
        raise ValueError(f"candidate_costs: {cand_costs.shape[0]} costs for {cand_poses.shape[0]} candidates")
    timing = {f: float(getattr(msg.timing, f)) for f in _TIMING_FIELDS}
    return Plan(
        actions=actions,
        poses=poses,
        dt=dt,
        observation_stamp=float(msg.observation_stamp),
        valid_until=float(msg.valid_until),
        cost_terms={str(k): float(v) for k, v in msg.cost_terms.items()},
        candidate_poses=cand_poses,
        candidate_costs=cand_costs,
        iterations_done=int(msg.iterations_done),
        iterations_requested=int(msg.iterations_requested),
        timing=timing,
        planner=str(msg.planner),
        request_id=str(msg.request_id),
        pose_codes=np.asarray(list(msg.pose_codes), dtype=np.int32),
        action_codes=np.asarray(list(msg.action_codes), dtype=np.int32),
    )


@dataclass(frozen=True, eq=False)
class ImaginedFrame:
    """One predicted step of an Imagine rollout.

    Attributes:
        step: 1-based; the frame at stamp = newest observation stamp + step*dt.
        stamp: robot clock, seconds.
        image: predicted ego view, uint8 (S, S, 3) RGB at the model's image size.
        pose: float64 (3,) predicted (x m, y m, yaw rad), robot frame of the request.
        c_vq: mean cosine quantisation error of the visual intents (manifold rejection signal).
        c_ent: mean entropy (nats) of the visual code distribution.
    """

    step: int
    stamp: float
    image: np.ndarray
    pose: np.ndarray
    c_vq: float
    c_ent: float


def imagined_frame_from_proto(msg: pb.ImaginedFrame) -> ImaginedFrame:
    return ImaginedFrame(
        step=int(msg.step),
        stamp=float(msg.stamp),
        image=decode_image(msg.image, "image"),
        pose=np.array([msg.pose.x, msg.pose.y, msg.pose.yaw], dtype=np.float64),
        c_vq=float(msg.c_vq),
        c_ent=float(msg.c_ent),
    )


@dataclass(frozen=True)
class ModelInfo:
    """What the served model is and can do (GetModelInfo). dt in seconds, rate in Hz, sizes in pixels."""

    preset: str
    trainable_parameters: int
    rate_hz: float
    dt: float
    context_length: int
    horizon: int
    image_size: int
    image_codebook_size: int
    pose_codebook_size: int
    action_codebook_size: int
    planners: tuple
    follow_modes: tuple
    trained: bool
    proto_version: str
    device: str
    checkpoint_metadata: dict


def model_info_from_proto(msg: pb.ModelInfo) -> ModelInfo:
    return ModelInfo(
        preset=str(msg.preset),
        trainable_parameters=int(msg.trainable_parameters),
        rate_hz=float(msg.rate_hz),
        dt=float(msg.dt),
        context_length=int(msg.context_length),
        horizon=int(msg.horizon),
        image_size=int(msg.image_size),
        image_codebook_size=int(msg.image_codebook_size),
        pose_codebook_size=int(msg.pose_codebook_size),
        action_codebook_size=int(msg.action_codebook_size),
        planners=tuple(msg.planners),
        follow_modes=tuple(msg.follow_modes),
        trained=bool(msg.trained),
        proto_version=str(msg.proto_version),
        device=str(msg.device),
        checkpoint_metadata=dict(msg.checkpoint_metadata),
    )
