"""What one plan was computed from, recorded (``/hydra/plan_input``) so ``hydra-replay`` can plan it again.

Per plan, as JSON (``hydra.PlanInput``): the observations exactly as the planner got them (frames
by digest), the goal in the robot frame, the planner, its options, seed and budget, and the
generator's state when the plan started, so the same checkpoint draws the same noise again; each
distinct frame is one ``/hydra/frame`` message (PNG, lossless), named by :func:`frame_digest`.
:func:`capture` runs on the planning side and copies arrays only; encoding runs on the recorder
thread. :func:`decode` and :func:`decode_frame` read files that may come from anywhere: JSON only,
every field checked and bounded, a frame's pixels must hash to its digest, and an error names the
field. The fields one by one: docs/recording.md §2.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import hashlib
import math
import re
from dataclasses import dataclass

import cv2
import numpy as np

from .png_check import checked_png

__all__ = ["PlanInput", "capture", "encode", "decode", "field_error", "frame_digest", "encode_frame", "decode_frame",
           "frame_refs", "SCHEMA", "FRAME_SCHEMA", "FRAME", "MAX_HISTORY", "MAX_INPUT_BYTES", "MAX_FRAMES",
           "MAX_FRAME_BYTES", "MAX_FRAME_PNG_BYTES", "MAX_DECODED_BYTES"]

FRAME = "base_link"
# A history longer than this is no model's context (the paper's K is 8).
MAX_HISTORY = 64
# One record at most: K = 64 PNG frames of 4096^2 would be far more, but no model sees such frames
# (S is 224 at most in every preset); a larger message is refused before it is parsed.
MAX_INPUT_BYTES = 64 << 20
# Frames a reader keeps (digest -> PNG, least recently used out first), and so the most a writer
# may count as already in the file: well above K x robots (8 x 16 = 128). At 224 px a PNG frame is
# at most ~150 kB (noise; a camera's compresses better), so 1024 of them are under ~150 MB; the
# table's bytes are capped as well (a file may come from anywhere), and the writer counts against
# the same cap (its base64 text, more than the PNG).
MAX_FRAMES = 1024
MAX_FRAME_BYTES = 256 << 20
# One frame's PNG at most (a 2048 x 2048 noise frame is 12.6 MB; presets are 224 px at most).
MAX_FRAME_PNG_BYTES = 16 << 20
# The pixels one plan's frames decode to (K + 1 frames of 3 x S x S bytes): checked before any is
# decoded. The paper's K = 8 at 224 px is 1.4 MB; K = 64 at 512 px is 51 MB.
MAX_DECODED_BYTES = 64 << 20
_DIGEST_BYTES = 16
_DIGEST = re.compile(r"[0-9a-f]{%d}" % (2 * _DIGEST_BYTES))
# torch's CPU generator (mt19937) state: exactly this many bytes.
_GENERATOR_STATE_BYTES = 5056
_OPTIONS = ("iterations", "candidates", "horizon", "omega", "weights")
_NULLABLE_NUMBER = {"type": ["number", "null"]}
_POINT = {"type": "array", "items": {"type": "number"}}
SCHEMA = {
    "type": "object",
    "properties": {
        "rpc": {"type": "string"}, "request_id": {"type": "string"}, "planner": {"type": "string"},
        "options": {"type": "object"}, "constraints": {"type": ["object", "null"]},
        "seed": {"type": "integer"}, "generator_state": {"type": ["string", "null"]},
        "budget_ms": _NULLABLE_NUMBER, "precision": {"type": "string"},
        "image_size": {"type": "integer"}, "context_length": {"type": "integer"}, "horizon": {"type": "integer"},
        "history": {"type": "array", "items": {"type": "object", "properties": {
            "stamp": {"type": "number"}, "frame": {"type": ["string", "null"]},
            "pose": {"type": ["array", "null"]}, "action": {"type": ["array", "null"]}}}},
        "goal": {"type": "object", "properties": {
            "frame": {"type": "string"}, "position": {"type": ["array", "null"]},
            "path": {"type": ["array", "null"], "items": _POINT}, "image_frame": {"type": ["string", "null"]},
            "visible": {"type": "boolean"}}},
    },
}
FRAME_SCHEMA = {
    "type": "object",
    "properties": {"digest": {"type": "string"}, "image": {"type": "string"},
                   "shape": {"type": "array", "items": {"type": "integer"}}},
}


@dataclass
class PlanInput:
    """One plan's input; every array a copy the planning side will not touch."""

    rpc: str
    request_id: str
    planner: str  # registry name
    options: dict  # registry overrides: iterations, candidates, horizon, omega, weights (a dict); None = default
    constraints: dict | None  # CodeConstraints fields; None = none
    seed: int  # the request's seed, 0 = none
    generator_state: bytes | None  # torch.Generator.get_state() when the plan started; None = torch's global RNG
    budget_ms: float | None
    precision: str
    image_size: int
    context_length: int
    horizon: int
    stamps: list[float]
    images: list[np.ndarray | None]  # (3, S, S) uint8 RGB
    poses: list[np.ndarray | None]  # (3,) odometry frame
    actions: list[np.ndarray | None]  # (2,)
    goal_position: np.ndarray | None = None  # (2,) robot frame
    goal_path: np.ndarray | None = None  # (n, 2) robot frame
    goal_image: np.ndarray | None = None  # (3, S, S) uint8
    goal_visible: bool = False

    def overrides(self) -> dict:
        """The registry overrides (``build_planner(name, model, **overrides)``)."""
        from ...planning.costs import KPCWeights

        w = self.options.get("weights")
        return {**{k: self.options.get(k) for k in _OPTIONS}, "weights": None if w is None else KPCWeights(**w)}

    def code_constraints(self):
        """The recorded :class:`~hydra_server.planning.motion.CodeConstraints`, or None."""
        from ...planning.motion import CodeConstraints

        return None if self.constraints is None else CodeConstraints(**self.constraints)

    def entries(self):
        """The history as the wire's decoded observations (``wire.ObservationEntry``)."""
        import torch

        from ..wire import ObservationEntry

        return [ObservationEntry(s, None if im is None else torch.from_numpy(im.copy()), p, a)
                for s, im, p, a in zip(self.stamps, self.images, self.poses, self.actions)]

    def goal(self):
        """The planning :class:`~hydra_server.planning.types.Goal`."""
        import torch

        from ...planning.types import Goal

        return Goal(position=None if self.goal_position is None else torch.from_numpy(self.goal_position).float(),
                    path=None if self.goal_path is None else torch.from_numpy(self.goal_path).float(),
                    image=None if self.goal_image is None else torch.from_numpy(self.goal_image.copy()),
                    visible=self.goal_visible)

    def generator(self):
        """A CPU generator in the recorded state (None when the plan drew from the global RNG)."""
        import torch

        if self.generator_state is None:
            return None
        g = torch.Generator()
        g.set_state(torch.frombuffer(bytearray(self.generator_state), dtype=torch.uint8))
        return g


def _array(t) -> np.ndarray:
    return t.detach().cpu().numpy().copy() if hasattr(t, "detach") else np.array(t, copy=True)


def capture(rpc: str, request_id: str, entries, goal, choice, *, generator_state, precision: str,
            model_config) -> PlanInput:
    """The input of one plan: ``entries`` (``wire.ObservationEntry``, newest last), ``goal`` (the
    planning Goal), ``choice`` (the ``PlannerChoice`` it ran), ``generator_state`` (a uint8 tensor
    or None). Copies only; nothing here encodes."""
    options = dict(choice.overrides)
    if dataclasses.is_dataclass(options.get("weights")):
        options["weights"] = dataclasses.asdict(options["weights"])
    c = choice.constraints
    return PlanInput(
        rpc=rpc, request_id=request_id, planner=choice.name, options=options,
        constraints=None if c is None else dataclasses.asdict(c), seed=int(choice.seed),
        generator_state=None if generator_state is None else generator_state.numpy().tobytes(),
        budget_ms=None if choice.budget_s is None else choice.budget_s * 1e3, precision=precision,
        image_size=model_config.image_size, context_length=model_config.context_length,
        horizon=model_config.horizon, stamps=[float(e.stamp) for e in entries],
        images=[None if e.image is None else _array(e.image) for e in entries],
        poses=[None if e.pose is None else np.array(e.pose, dtype=np.float64) for e in entries],
        actions=[None if e.action is None else np.array(e.action, dtype=np.float64) for e in entries],
        goal_position=None if goal.position is None else _array(goal.position),
        goal_path=None if goal.path is None else _array(goal.path),
        goal_image=None if goal.image is None else _array(goal.image), goal_visible=bool(goal.visible))


# --- encoding (the recorder thread) -------------------------------------------------------------
def _png(image: np.ndarray | None) -> str | None:
    if image is None:
        return None
    bgr = cv2.cvtColor(np.ascontiguousarray(image.transpose(1, 2, 0)), cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", bgr)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return base64.b64encode(buf.tobytes()).decode("ascii")


def _list(a: np.ndarray | None):
    return None if a is None else np.asarray(a, dtype=np.float64).tolist()


def frame_digest(image: np.ndarray) -> str:
    """blake2b (16 bytes, hex) over a uint8 frame's shape and raw bytes: what a plan references it by."""
    a = np.ascontiguousarray(image, dtype=np.uint8)
    h = hashlib.blake2b(",".join(map(str, a.shape)).encode() + b":", digest_size=_DIGEST_BYTES)
    h.update(memoryview(a).cast("B"))
    return h.hexdigest()


def encode_frame(digest: str, image: np.ndarray) -> dict:
    """The ``/hydra/frame`` message (:data:`FRAME_SCHEMA`) of one frame."""
    return {"digest": digest, "image": _png(image), "shape": [int(n) for n in image.shape]}


def encode(p: PlanInput) -> tuple[dict, list[tuple[str, np.ndarray]]]:
    """(the JSON message (:data:`SCHEMA`), the distinct frames it references as (digest, image),
    oldest first, the goal image last): the frames go out as ``/hydra/frame`` messages before it,
    unless the file has them already. Floats go out as Python floats: JSON keeps them exactly."""
    frames: dict[str, np.ndarray] = {}

    def ref(image):
        if image is None:
            return None
        d = frame_digest(image)
        frames.setdefault(d, image)
        return d

    return {
        "rpc": p.rpc, "request_id": p.request_id, "planner": p.planner, "options": p.options,
        "constraints": p.constraints, "seed": p.seed,
        "generator_state": None if p.generator_state is None else base64.b64encode(p.generator_state).decode("ascii"),
        "budget_ms": p.budget_ms, "precision": p.precision, "image_size": p.image_size,
        "context_length": p.context_length, "horizon": p.horizon,
        "history": [{"stamp": s, "frame": ref(im), "pose": _list(pose), "action": _list(a)}
                    for s, im, pose, a in zip(p.stamps, p.images, p.poses, p.actions)],
        "goal": {"frame": FRAME, "position": _list(p.goal_position), "path": _list(p.goal_path),
                 "image_frame": ref(p.goal_image), "visible": p.goal_visible},
    }, list(frames.items())


# --- decoding (hydra-replay: untrusted input) ------------------------------------------------------
def field_error(field: str, message: str):
    """A ``wire.WireError`` (imported on use: the wire brings torch)."""
    from ..wire import WireError

    return WireError(field, message)


_bad = field_error


def _get(d: dict, key: str, field: str, types, *, nullable: bool = False):
    if not isinstance(d, dict):
        raise _bad(field, f"expected an object, got {type(d).__name__}")
    if key not in d:
        raise _bad(f"{field}.{key}" if field else key, "missing")
    v = d[key]
    if v is None and nullable:
        return None
    if isinstance(v, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise _bad(f"{field}.{key}" if field else key, f"expected {_names(types)}, got a boolean")
    if not isinstance(v, types):
        raise _bad(f"{field}.{key}" if field else key, f"expected {_names(types)}, got {type(v).__name__}")
    return v


def _names(types) -> str:
    return " or ".join(t.__name__ for t in (types if isinstance(types, tuple) else (types,)))


def _int(d: dict, key: str, field: str, lo: int, hi: int, *, nullable: bool = False) -> int | None:
    v = _get(d, key, field, int, nullable=nullable)
    if v is not None and not lo <= v <= hi:
        raise _bad(f"{field}.{key}" if field else key, f"{v} is outside {lo}..{hi}")
    return v


def _vector(v, n: int, field: str, bound: float) -> np.ndarray:
    from ..wire import finite

    if not isinstance(v, list) or len(v) != n:
        raise _bad(field, f"expected {n} numbers")
    return np.array([finite(f"{field}[{i}]", _number(x, f"{field}[{i}]"), bound) for i, x in enumerate(v)],
                    dtype=np.float64)


def _number(x, field: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise _bad(field, f"expected a number, got {type(x).__name__}")
    return float(x)


def _png_bytes(b64, field: str) -> bytes:
    """Base64 text of a PNG -> its bytes (checked: base64, the PNG signature)."""
    if not isinstance(b64, str):
        raise _bad(field, f"expected base64 PNG text, got {type(b64).__name__}")
    try:
        data = base64.b64decode(b64, validate=True)
    except (binascii.Error, ValueError):
        raise _bad(field, "not valid base64") from None
    if not data.startswith(b"\x89PNG\r\n\x1a\n"):
        raise _bad(field, "expected a PNG image (lossless), got another format")
    return data


def _png_image(data: bytes, size: int, field: str) -> np.ndarray:
    """The PNG ``data`` decoded: it must be ``size`` x ``size`` (recorded frames are the planner's,
    never resized on the way back)."""
    from hydra_client._proto import hydra_pb2

    from ..wire import _png_size, decode_image

    wh = _png_size(data)
    if wh is not None and wh != (size, size):
        raise _bad(field, f"the PNG is {wh[0]}x{wh[1]} px but the plan's image_size is {size}: expected {size}x{size}")
    try:
        data = checked_png(data)  # whole: the decoder's own complaints never reach stderr
    except ValueError as e:
        raise _bad(field, str(e)) from None
    return decode_image(hydra_pb2.Image(encoded=data), size, field).numpy().copy()


def _image(b64, size: int, field: str) -> np.ndarray | None:
    return None if b64 is None else _png_image(_png_bytes(b64, field), size, field)


def _digest(v, field: str) -> str:
    if not isinstance(v, str) or not _DIGEST.fullmatch(v):
        raise _bad(field, f"expected a frame digest ({2 * _DIGEST_BYTES} lowercase hex digits), got "
                          f"{str(v)[:40]!r}")
    return v


def _picture(d: dict, inline: str, ref: str, size: int, field: str, frames) -> np.ndarray | None:
    """One frame of a record: by digest (``ref``, looked up in ``frames``) or, in a recording from
    before frames were stored once per file, inline (``inline``: base64 PNG)."""
    if d.get(ref) is None:
        return _image(d.get(inline), size, f"{field}.{inline}")
    f = f"{field}.{ref}"
    if d.get(inline) is not None:
        raise _bad(field, f"both {inline} (inline PNG) and {ref} (a digest): expected one")
    digest = _digest(d[ref], f)
    png = None if frames is None else frames.get(digest)
    if png is None:
        raise _bad(f, f"frame {digest} is missing: expected a /hydra/frame message with this digest earlier in "
                      f"the same file (the file was cut or edited, or its frames in use outgrew a reader's table: "
                      f"{MAX_FRAMES} frames, {MAX_FRAME_BYTES >> 20} MiB)")
    image = _png_image(png, size, f)
    if frame_digest(image) != digest:
        raise _bad(f, f"frame {digest}: its pixels do not hash to the digest")
    return image


def frame_refs(msg) -> list[str]:
    """The frame digests a parsed ``/hydra/plan_input`` message references (strings only; what is
    malformed is left to :func:`decode`, which names it)."""
    if not isinstance(msg, dict):
        return []
    items = msg.get("history") if isinstance(msg.get("history"), list) else []
    refs = [h.get("frame") for h in items[:MAX_HISTORY] if isinstance(h, dict)]
    if isinstance(msg.get("goal"), dict):
        refs.append(msg["goal"].get("image_frame"))
    return [r for r in refs if isinstance(r, str)]


def decode_frame(msg) -> tuple[str, bytes]:
    """A ``/hydra/frame`` message (parsed JSON) -> (its digest, the PNG's bytes); a ``WireError``
    names the bad field. The pixels are decoded, and checked against the digest, when a plan uses them."""
    if not isinstance(msg, dict):
        raise _bad("frame", f"expected a JSON object, got {type(msg).__name__}")
    digest = _digest(msg.get("digest"), "digest")
    shape = _get(msg, "shape", "", list)
    if len(shape) != 3 or shape[0] != 3 or not all(isinstance(n, int) and not isinstance(n, bool) and 1 <= n <= 4096
                                                   for n in shape) or shape[1] != shape[2]:
        raise _bad("shape", f"expected [3, S, S] with S in 1..4096, got {str(shape)[:40]}")
    png = _png_bytes(_get(msg, "image", "", str), "image")
    if len(png) > MAX_FRAME_PNG_BYTES:
        raise _bad("image", f"{len(png)} bytes exceeds the limit of {MAX_FRAME_PNG_BYTES} (MAX_FRAME_PNG_BYTES)")
    from ..wire import _png_size

    wh = _png_size(png)
    if wh != (shape[2], shape[1]):
        shown = "an unreadable header" if wh is None else f"{wh[0]}x{wh[1]} px"
        raise _bad("shape", f"{shape} but the PNG has {shown}: expected the PNG's own size")
    return digest, png


def _options(d, field: str) -> dict:
    from ...planning.costs import KPCWeights
    from ..planners import MAX_CANDIDATES, MAX_ITERATIONS, MAX_OMEGA

    if not isinstance(d, dict):
        raise _bad(field, f"expected an object, got {type(d).__name__}")
    unknown = set(d) - set(_OPTIONS)
    if unknown:
        raise _bad(field, f"unknown option(s) {', '.join(sorted(unknown))}: expected {', '.join(_OPTIONS)}")
    out = {"iterations": _int(d, "iterations", field, 1, MAX_ITERATIONS, nullable=True) if "iterations" in d else None,
           "candidates": _int(d, "candidates", field, 1, MAX_CANDIDATES, nullable=True) if "candidates" in d else None,
           "horizon": _int(d, "horizon", field, 1, 1000, nullable=True) if "horizon" in d else None,
           "omega": None, "weights": None}
    if d.get("omega") is not None:
        omega = _number(d["omega"], f"{field}.omega")
        if not (math.isfinite(omega) and 0 < omega <= MAX_OMEGA):
            raise _bad(f"{field}.omega", f"{omega} is outside (0, {MAX_OMEGA:g}]")
        out["omega"] = omega
    if d.get("weights") is not None:
        w = d["weights"]
        names = {f.name for f in dataclasses.fields(KPCWeights)}
        if not isinstance(w, dict) or set(w) - names:
            raise _bad(f"{field}.weights", f"expected an object with fields among {', '.join(sorted(names))}")
        try:
            KPCWeights(**w)
        except (TypeError, ValueError) as e:
            raise _bad(f"{field}.weights", str(e)) from None
        out["weights"] = dict(w)
    return out


def _constraints(d, field: str) -> dict | None:
    from ...planning.motion import CodeConstraints

    if d is None:
        return None
    names = {f.name for f in dataclasses.fields(CodeConstraints)}
    if not isinstance(d, dict) or set(d) - names:
        raise _bad(field, f"expected null or an object with fields among {', '.join(sorted(names))}")
    try:
        CodeConstraints(**d)
    except (TypeError, ValueError) as e:
        raise _bad(field, str(e)) from None
    return dict(d)


def _check_pixels(history: list, goal: dict, size: int) -> None:
    """The frames a plan references decode to at most :data:`MAX_DECODED_BYTES`."""
    n = sum(isinstance(h, dict) and (h.get("frame") is not None or h.get("image") is not None) for h in history)
    n += goal.get("image_frame") is not None or goal.get("image") is not None
    if n * 3 * size * size > MAX_DECODED_BYTES:
        raise _bad("image_size", f"{n} frames of 3 x {size} x {size} decode to {n * 3 * size * size} bytes, over "
                                 f"the limit of {MAX_DECODED_BYTES} (MAX_DECODED_BYTES)")


def decode(msg: dict, frames=None) -> PlanInput:
    """A ``/hydra/plan_input`` message (parsed JSON) -> :class:`PlanInput`; a ``WireError`` names
    the first bad field. ``frames`` maps a digest to its PNG's bytes (:func:`decode_frame`): the
    frames the file holds before the message."""
    from ...model.precision import PRECISIONS
    from ...planning.registry import FOLLOWERS, PLANNERS
    from ..wire import MAX_COORDINATE_M, MAX_ODOMETRY, MAX_PATH_POINTS, MAX_SPEED, finite

    if not isinstance(msg, dict):
        raise _bad("plan_input", f"expected a JSON object, got {type(msg).__name__}")
    planner = _get(msg, "planner", "", str)
    if planner not in PLANNERS + FOLLOWERS:
        raise _bad("planner", f"{planner[:40]!r} is unknown: expected one of {', '.join(PLANNERS + FOLLOWERS)}")
    precision = _get(msg, "precision", "", str)
    if precision not in PRECISIONS:
        raise _bad("precision", f"{precision[:40]!r}: expected one of {', '.join(PRECISIONS)}")
    size = _int(msg, "image_size", "", 1, 4096)
    state = _get(msg, "generator_state", "", str, nullable=True)
    if state is not None:
        try:
            state = base64.b64decode(state, validate=True)
        except (binascii.Error, ValueError):
            raise _bad("generator_state", "not valid base64") from None
        if len(state) != _GENERATOR_STATE_BYTES:
            raise _bad("generator_state", f"expected {_GENERATOR_STATE_BYTES} bytes (a CPU generator's state), "
                                          f"got {len(state)}")
    budget = _get(msg, "budget_ms", "", (int, float), nullable=True)
    if budget is not None and not (math.isfinite(budget) and budget > 0):
        raise _bad("budget_ms", f"expected null or a finite time > 0 ms, got {budget}")
    history = _get(msg, "history", "", list)
    if not 1 <= len(history) <= MAX_HISTORY:
        raise _bad("history", f"expected 1..{MAX_HISTORY} observations, got {len(history)}")
    _check_pixels(history, _get(msg, "goal", "", dict), size)
    stamps, images, poses, actions = [], [], [], []
    for i, h in enumerate(history):
        f = f"history[{i}]"
        stamps.append(finite(f"{f}.stamp", _number(_get(h, "stamp", f, (int, float)), f"{f}.stamp")))
        if i and not stamps[-1] > stamps[-2]:
            raise _bad(f"{f}.stamp", "stamps must strictly increase (oldest first)")
        images.append(_picture(h, "image", "frame", size, f, frames))
        p, a = h.get("pose"), h.get("action")
        poses.append(None if p is None else _vector(p, 3, f"{f}.pose", MAX_ODOMETRY))
        actions.append(None if a is None else _vector(a, 2, f"{f}.action", MAX_SPEED))
    goal = _get(msg, "goal", "", dict)
    if goal.get("frame") != FRAME:
        raise _bad("goal.frame", f"expected {FRAME!r}, got {str(goal.get('frame'))[:40]!r}")
    position = path = None
    if goal.get("position") is not None:
        position = _vector(goal["position"], 2, "goal.position", MAX_COORDINATE_M)
    if goal.get("path") is not None:
        pts = goal["path"]
        if not isinstance(pts, list) or not 1 <= len(pts) <= MAX_PATH_POINTS:
            raise _bad("goal.path", f"expected 1..{MAX_PATH_POINTS} points")
        path = np.stack([_vector(q, 2, f"goal.path[{i}]", MAX_COORDINATE_M) for i, q in enumerate(pts)])
    visible = _get(goal, "visible", "goal", bool) if "visible" in goal else False
    return PlanInput(
        rpc=str(msg.get("rpc", ""))[:64], request_id=str(msg.get("request_id", ""))[:128], planner=planner,
        options=_options(msg.get("options", {}), "options"),
        constraints=_constraints(msg.get("constraints"), "constraints"),
        seed=_int(msg, "seed", "", 0, 2**64 - 1) if "seed" in msg else 0, generator_state=state,
        budget_ms=None if budget is None else float(budget), precision=precision, image_size=size,
        context_length=_int(msg, "context_length", "", 1, MAX_HISTORY), horizon=_int(msg, "horizon", "", 1, 1000),
        stamps=stamps, images=images, poses=poses, actions=actions, goal_position=position, goal_path=path,
        goal_image=_picture(goal, "image", "image_frame", size, "goal", frames), goal_visible=visible)
