"""SimWorld: a pybullet (DIRECT, TinyRenderer) world for one :class:`~hydra_sim.scene.Scenario`.

A kinematic unicycle robot (a 0.2 m cylinder moved along the exact arc of its command, which is
all the model's (v, w) data needs), collisions found by pybullet's contact queries along each
arc, command limits applied as a real base would, perfect odometry in the start pose's frame, and
an ego camera (90 deg pinhole, optional supersampling against texture flicker) with per-pixel
labels from the segmentation mask. ``advance`` lets simulated time pass during plan latency while
the robot keeps executing its command. Robot, collisions, limits, frames, camera and textures:
docs/simulator.md §2.
"""
from __future__ import annotations

import math
import os
import shutil
import tempfile
from dataclasses import dataclass

import cv2
import numpy as np
import pybullet as p

from hydra_sim.scene import ROBOT_RADIUS, Box, Cylinder, Scenario, Texture, texture_image

ROBOT_HEIGHT = 0.3
ROBOT_GROUND_CLEARANCE = 0.03
LABEL_MIXED, LABEL_OTHER, LABEL_WALL, LABEL_OBSTACLE = -1, 0, 1, 2
"""Pixel labels of :meth:`SimWorld.render_labels_at`."""


@dataclass(frozen=True)
class StepInfo:
    """Result of ``step``/``advance``: pose (x, y, yaw) in the odometry frame after the step,
    whether the robot touched a wall/obstacle during it, the commanded and the applied (limited)
    (v, w), and the simulated time after it."""

    pose: np.ndarray
    collided: bool
    commanded: tuple[float, float]
    applied: tuple[float, float]
    time: float


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _quat_yaw(yaw: float):
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


def _box_mesh(hx, hy, h, scale):
    """Vertices/indices/normals/uvs of an upright box (x in +-hx, y in +-hy, z in 0..h, centred
    at h/2), without its bottom face, with metric UVs."""
    z0, z1 = -h / 2, h / 2
    faces = [  # (4 corners CCW seen from outside, normal, face width, face height)
        ([(hx, -hy, z0), (hx, hy, z0), (hx, hy, z1), (hx, -hy, z1)], (1, 0, 0), 2 * hy, h),
        ([(-hx, hy, z0), (-hx, -hy, z0), (-hx, -hy, z1), (-hx, hy, z1)], (-1, 0, 0), 2 * hy, h),
        ([(hx, hy, z0), (-hx, hy, z0), (-hx, hy, z1), (hx, hy, z1)], (0, 1, 0), 2 * hx, h),
        ([(-hx, -hy, z0), (hx, -hy, z0), (hx, -hy, z1), (-hx, -hy, z1)], (0, -1, 0), 2 * hx, h),
        ([(-hx, -hy, z1), (hx, -hy, z1), (hx, hy, z1), (-hx, hy, z1)], (0, 0, 1), 2 * hx, 2 * hy),
    ]
    verts, idx, normals, uvs = [], [], [], []
    for corners, n, fw, fh in faces:
        b = len(verts)
        verts += corners
        normals += [n] * 4
        su, sv = fw / scale, fh / scale
        uvs += [(0, 0), (su, 0), (su, sv), (0, sv)]
        idx += [b, b + 1, b + 2, b, b + 2, b + 3]
    return verts, idx, normals, uvs


def _cylinder_mesh(r, h, scale, segments=20):
    z0, z1 = -h / 2, h / 2
    verts, idx, normals, uvs = [], [], [], []
    circ = 2 * math.pi * r
    # per-face quads (flat-ish shading is fine at 64 px)
    for i in range(segments):
        a0, a1 = 2 * math.pi * i / segments, 2 * math.pi * (i + 1) / segments
        am = (a0 + a1) / 2
        c0, s0, c1, s1 = math.cos(a0), math.sin(a0), math.cos(a1), math.sin(a1)
        b = len(verts)
        verts += [(r * c0, r * s0, z0), (r * c1, r * s1, z0), (r * c1, r * s1, z1), (r * c0, r * s0, z1)]
        normals += [(math.cos(am), math.sin(am), 0)] * 4
        u0, u1 = circ * i / segments / scale, circ * (i + 1) / segments / scale
        uvs += [(u0, 0), (u1, 0), (u1, h / scale), (u0, h / scale)]
        idx += [b, b + 1, b + 2, b, b + 2, b + 3]
    # top cap (fan)
    b = len(verts)
    verts.append((0, 0, z1))
    normals.append((0, 0, 1))
    uvs.append((0.5 * r / scale, 0.5 * r / scale))
    for i in range(segments):
        a = 2 * math.pi * i / segments
        verts.append((r * math.cos(a), r * math.sin(a), z1))
        normals.append((0, 0, 1))
        uvs.append(((0.5 + 0.5 * math.cos(a)) * r / scale, (0.5 + 0.5 * math.sin(a)) * r / scale))
    for i in range(segments):
        idx += [b, b + 1 + i, b + 1 + (i + 1) % segments]
    return verts, idx, normals, uvs


class SimWorld:
    """One scenario in its own pybullet DIRECT client (several worlds may live in one process)."""

    def __init__(self, scenario: Scenario, image_size: int = 64, dt: float = 0.25,
                 max_speed: float = 1.0, max_yaw_rate: float = 1.5, max_accel: float = 1.0,
                 max_yaw_accel: float = 3.0, *, camera_height: float = 0.4, fov_deg: float = 90.0,
                 camera_pitch_deg: float = 5.0, supersample: int = 2, collision_step: float = 0.05,
                 texture_size: int = 64):
        self.scenario = scenario
        self.image_size = int(image_size)
        self.dt = float(dt)
        self.max_speed = float(max_speed)
        self.max_yaw_rate = float(max_yaw_rate)
        self.max_accel = float(max_accel)
        self.max_yaw_accel = float(max_yaw_accel)
        self.camera_height = float(camera_height)
        self.fov_deg = float(fov_deg)
        self.camera_pitch = math.radians(camera_pitch_deg)
        self.supersample = max(1, int(supersample))
        self.collision_step = float(collision_step)
        self._tex_size = int(texture_size)
        self._client = p.connect(p.DIRECT)
        self._tmp = tempfile.mkdtemp(prefix="hydra_sim_tex_")
        self._textures: dict[Texture, int] = {}
        self._obstacle_ids: set[int] = set()  # every wall and obstacle body
        self._wall_ids: set[int] = set()
        self.last_contact: str | None = None  # "wall" or "obstacle": what the last contact touched
        self._proj = p.computeProjectionMatrixFOV(self.fov_deg, 1.0, 0.05, 60.0, physicsClientId=self._client)
        try:
            self._build()
        except Exception:
            self.close()
            raise
        self.reset()

    # ---- construction -------------------------------------------------------------------------

    def _texture_id(self, tex: Texture) -> int:
        tid = self._textures.get(tex)
        if tid is None:
            path = os.path.join(self._tmp, f"t{len(self._textures)}.png")
            cv2.imwrite(path, texture_image(tex, self._tex_size)[:, :, ::-1])
            tid = p.loadTexture(path, physicsClientId=self._client)
            self._textures[tex] = tid
        return tid

    def _mesh_body(self, mesh, position, yaw, tex: Texture, collision: int = -1) -> int:
        c = self._client
        verts, idx, normals, uvs = mesh
        vis = p.createVisualShape(p.GEOM_MESH, vertices=verts, indices=idx, normals=normals, uvs=uvs,
                                  rgbaColor=[1, 1, 1, 1], physicsClientId=c)
        body = p.createMultiBody(0, collision, vis, basePosition=position, baseOrientation=_quat_yaw(yaw),
                                 physicsClientId=c)
        p.changeVisualShape(body, -1, textureUniqueId=self._texture_id(tex), rgbaColor=[1, 1, 1, 1],
                            physicsClientId=c)
        return body

    def _build(self):
        c, sc = self._client, self.scenario
        x0, y0, x1, y1 = sc.bounds
        m = 30.0  # floor well past the walls so open scenes have a horizon
        fx0, fy0, fx1, fy1 = x0 - m, y0 - m, x1 + m, y1 + m
        s = sc.floor.scale
        floor = ([(fx0, fy0, 0), (fx1, fy0, 0), (fx1, fy1, 0), (fx0, fy1, 0)], [0, 1, 2, 0, 2, 3],
                 [(0, 0, 1)] * 4, [(fx0 / s, fy0 / s), (fx1 / s, fy0 / s), (fx1 / s, fy1 / s), (fx0 / s, fy1 / s)])
        self._floor = self._mesh_body(floor, (0, 0, 0), 0.0, sc.floor)
        if sc.ceiling is not None:
            h, s = sc.wall_height, sc.ceiling.scale
            ceil = ([(x0, y0, 0), (x0, y1, 0), (x1, y1, 0), (x1, y0, 0)], [0, 1, 2, 0, 2, 3], [(0, 0, -1)] * 4,
                    [(x0 / s, y0 / s), (x0 / s, y1 / s), (x1 / s, y1 / s), (x1 / s, y0 / s)])
            self._mesh_body(ceil, (0, 0, h), 0.0, sc.ceiling)
        n_walls = len(sc.walls)
        for i, shape in enumerate(sc.shapes):
            if isinstance(shape, Box):
                col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[shape.hx, shape.hy, shape.height / 2],
                                             physicsClientId=c)
                mesh = _box_mesh(shape.hx, shape.hy, shape.height, shape.texture.scale)
                body = self._mesh_body(mesh, (shape.x, shape.y, shape.height / 2), shape.yaw, shape.texture, col)
            elif isinstance(shape, Cylinder):
                col = p.createCollisionShape(p.GEOM_CYLINDER, radius=shape.r, height=shape.height,
                                             physicsClientId=c)
                mesh = _cylinder_mesh(shape.r, shape.height, shape.texture.scale)
                body = self._mesh_body(mesh, (shape.x, shape.y, shape.height / 2), 0.0, shape.texture, col)
            else:  # pragma: no cover
                raise TypeError(f"unknown shape {shape!r}")
            self._obstacle_ids.add(body)
            if i < n_walls:
                self._wall_ids.add(body)
        col = p.createCollisionShape(p.GEOM_CYLINDER, radius=ROBOT_RADIUS, height=ROBOT_HEIGHT, physicsClientId=c)
        # The renderers draw the collision shape of a body without a visual one; a tiny visual
        # sphere buried under the floor keeps the robot out of its own camera.
        vis = p.createVisualShape(p.GEOM_SPHERE, radius=0.001, visualFramePosition=(0, 0, -1.0),
                                  rgbaColor=[0, 0, 0, 1], physicsClientId=c)
        self._robot = p.createMultiBody(0, col, vis, basePosition=(0, 0, self._robot_z), physicsClientId=c)

    @property
    def _robot_z(self) -> float:
        return ROBOT_GROUND_CLEARANCE + ROBOT_HEIGHT / 2

    # ---- state ----------------------------------------------------------------------------------

    def reset(self) -> StepInfo:
        """Back to the scenario's start pose, at rest, time 0."""
        sx, sy, syaw = self.scenario.start
        self._wpose = np.array([sx, sy, syaw], float)
        self._vel = (0.0, 0.0)
        self._cmd = (0.0, 0.0)
        self._time = 0.0
        self.collisions = 0
        self.last_contact = None
        self._place(self._wpose)
        return StepInfo(self.pose(), False, (0.0, 0.0), (0.0, 0.0), 0.0)

    @property
    def time(self) -> float:
        """Simulated seconds since ``reset()``."""
        return self._time

    @property
    def command(self) -> tuple[float, float]:
        """The last commanded (v, w)."""
        return self._cmd

    @property
    def velocity(self) -> tuple[float, float]:
        """The currently applied (v, w)."""
        return self._vel

    def world_pose(self) -> np.ndarray:
        return self._wpose.copy()

    def to_odom(self, x: float, y: float, yaw: float | None = None):
        """World-frame point (and yaw) to the odometry frame (the start pose)."""
        sx, sy, syaw = self.scenario.start
        c, s = math.cos(syaw), math.sin(syaw)
        dx, dy = x - sx, y - sy
        ox, oy = c * dx + s * dy, -s * dx + c * dy
        return (ox, oy) if yaw is None else (ox, oy, _wrap(yaw - syaw))

    def pose(self) -> np.ndarray:
        """(x, y, yaw) in the odometry frame."""
        return np.array(self.to_odom(*self._wpose), float)

    def goal_odom(self) -> np.ndarray:
        return np.array(self.to_odom(*self.scenario.goal), float)

    def goal_robot(self) -> np.ndarray:
        """The goal (x, y) in the current robot frame (x forward, y left)."""
        x, y, yaw = self._wpose
        gx, gy = self.scenario.goal
        c, s = math.cos(yaw), math.sin(yaw)
        return np.array([c * (gx - x) + s * (gy - y), -s * (gx - x) + c * (gy - y)])

    def distance_to_goal(self) -> float:
        gx, gy = self.scenario.goal
        return float(math.hypot(gx - self._wpose[0], gy - self._wpose[1]))

    def goal_in_line_of_sight(self) -> bool:
        """True when a ray from the camera to the point at camera height above the goal hits no
        wall or obstacle (whatever the robot's heading)."""
        x, y, _ = self._wpose
        hit = p.rayTest((x, y, self.camera_height), (*self.scenario.goal, self.camera_height),
                        physicsClientId=self._client)[0]
        return hit[0] < 0 or hit[0] not in self._obstacle_ids

    def goal_visible(self) -> bool:
        """True when the goal is in line of sight and inside the horizontal field of view (the
        gate of the paper's image-goal cost C_img)."""
        gx, gy = self.goal_robot()
        if gx <= 0 or abs(math.atan2(gy, gx)) > math.radians(self.fov_deg) / 2:
            return False
        return self.goal_in_line_of_sight()

    # ---- motion ----------------------------------------------------------------------------------

    def _place(self, wpose):
        p.resetBasePositionAndOrientation(self._robot, (wpose[0], wpose[1], self._robot_z), _quat_yaw(wpose[2]),
                                          physicsClientId=self._client)

    def in_collision(self) -> bool:
        """True when the robot body touches or penetrates a wall/obstacle at its current pose."""
        c = self._client
        x, y = self._wpose[0], self._wpose[1]
        r = ROBOT_RADIUS + 0.01
        cands = p.getOverlappingObjects((x - r, y - r, 0.0), (x + r, y + r, self._robot_z + ROBOT_HEIGHT),
                                        physicsClientId=c) or ()
        for body, _link in cands:
            if body in self._obstacle_ids and p.getClosestPoints(self._robot, body, 0.0, physicsClientId=c):
                self.last_contact = "wall" if body in self._wall_ids else "obstacle"
                return True
        return False

    def _limit(self, v: float, w: float, duration: float) -> tuple[float, float]:
        v0, w0 = self._vel
        dv, dw = self.max_accel * duration, self.max_yaw_accel * duration
        v = min(max(v, v0 - dv), v0 + dv)
        w = min(max(w, w0 - dw), w0 + dw)
        v = min(max(v, -self.max_speed), self.max_speed)
        w = min(max(w, -self.max_yaw_rate), self.max_yaw_rate)
        return float(v), float(w)

    def _move(self, v: float, w: float, duration: float) -> bool:
        """Drive the exact unicycle arc for ``duration`` with collision substeps; True on contact."""
        n = max(1, int(math.ceil(max(abs(v) * duration / self.collision_step, abs(w) * duration / 0.1))))
        h = duration / n
        for _ in range(n):
            x, y, th = self._wpose
            if abs(w) > 1e-9:
                nth = th + w * h
                nx = x + v / w * (math.sin(nth) - math.sin(th))
                ny = y - v / w * (math.cos(nth) - math.cos(th))
            else:
                nth, nx, ny = th, x + v * h * math.cos(th), y + v * h * math.sin(th)
            prev = self._wpose
            self._wpose = np.array([nx, ny, _wrap(nth)])
            self._place(self._wpose)
            if self.in_collision():
                self._wpose = prev
                self._place(prev)
                return True
        return False

    def _segment(self, v: float, w: float, duration: float) -> tuple[tuple[float, float], bool]:
        self._cmd = (v, w)
        applied = self._limit(v, w, duration)
        self._vel = applied
        hit = self._move(applied[0], applied[1], duration)
        self._time += duration
        if hit:
            self._vel = (0.0, 0.0)
            self.collisions += 1
        return applied, hit

    def step(self, v: float, w: float) -> StepInfo:
        """Execute the command (v m/s, w rad/s) for ``dt`` seconds within the limits."""
        applied, hit = self._segment(float(v), float(w), self.dt)
        return StepInfo(self.pose(), hit, (float(v), float(w)), applied, self._time)

    def advance(self, seconds: float, v: float | None = None, w: float | None = None) -> StepInfo:
        """Let ``seconds`` of simulated time pass executing (v, w) (default: the last commanded
        (v, w), which the robot keeps ramping towards within its limits), in pieces of at most
        ``dt``. ``applied`` in the result is the last piece's."""
        if v is None or w is None:
            v, w = self._cmd
        remaining, hit_any = float(seconds), False
        applied = self._vel
        while remaining > 1e-9:
            h = min(self.dt, remaining)
            applied, hit = self._segment(float(v), float(w), h)
            hit_any |= hit
            remaining -= h
        return StepInfo(self.pose(), hit_any, (float(v), float(w)), applied, self._time)

    # ---- camera -----------------------------------------------------------------------------------

    def _camera(self, x: float, y: float, yaw: float, segmentation: bool = False):
        """(RGB uint8 (kS, kS, 3), pybullet body ids (kS, kS) or None) seen from world pose (x, y, yaw)."""
        S, k = self.image_size, self.supersample
        cp = math.cos(self.camera_pitch)
        eye = (x, y, self.camera_height)
        target = (x + cp * math.cos(yaw), y + cp * math.sin(yaw), self.camera_height - math.sin(self.camera_pitch))
        view = p.computeViewMatrix(eye, target, (0, 0, 1), physicsClientId=self._client)
        lt = self.scenario.lighting
        _, _, rgba, _, seg = p.getCameraImage(
            S * k, S * k, view, self._proj, renderer=p.ER_TINY_RENDERER,
            flags=0 if segmentation else p.ER_NO_SEGMENTATION_MASK,
            shadow=0, lightDirection=lt.direction, lightAmbientCoeff=lt.ambient, lightDiffuseCoeff=lt.diffuse,
            lightSpecularCoeff=lt.specular, physicsClientId=self._client)
        img = np.asarray(rgba, np.uint8).reshape(S * k, S * k, 4)[:, :, :3]
        return img, (np.asarray(seg, np.int64).reshape(S * k, S * k) if segmentation else None)

    def _downsample(self, img: np.ndarray) -> np.ndarray:
        S = self.image_size
        if self.supersample > 1:
            img = cv2.resize(img, (S, S), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(img)

    def render_at(self, x: float, y: float, yaw: float) -> np.ndarray:
        """The ego image from world pose (x, y, yaw) (e.g. a goal image)."""
        return self._downsample(self._camera(x, y, yaw)[0])

    def render_labels_at(self, x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """The ego image from world pose (x, y, yaw) (what ``render_at`` gives) and what each of its
        pixels shows, int8 (S, S): :data:`LABEL_OTHER` (floor, ceiling, sky), :data:`LABEL_WALL`,
        :data:`LABEL_OBSTACLE`, or :data:`LABEL_MIXED` where the ``supersample`` x ``supersample``
        rendered pixels behind it show more than one of these (object edges)."""
        img, seg = self._camera(x, y, yaw, segmentation=True)
        lab = np.full(seg.shape, LABEL_OTHER, np.int8)
        for body in self._obstacle_ids:
            lab[seg == body] = LABEL_WALL if body in self._wall_ids else LABEL_OBSTACLE
        S, k = self.image_size, self.supersample
        blocks = lab.reshape(S, k, S, k).transpose(0, 2, 1, 3).reshape(S, S, k * k)
        out = blocks[:, :, 0].copy()
        out[(blocks != blocks[:, :, :1]).any(-1)] = LABEL_MIXED
        return self._downsample(img), out

    def render(self) -> np.ndarray:
        """The ego camera image at the current pose, uint8 (S, S, 3) RGB."""
        return self.render_at(*self._wpose)

    # ---- lifetime ---------------------------------------------------------------------------------

    def close(self):
        """Disconnect the pybullet client and delete the texture folder (idempotent)."""
        client, self._client = getattr(self, "_client", None), None
        tmp, self._tmp = getattr(self, "_tmp", None), None
        try:
            if client is not None:
                p.disconnect(physicsClientId=client)
        except Exception:  # pragma: no cover - e.g. at interpreter shutdown
            pass
        try:
            if tmp:
                shutil.rmtree(tmp, ignore_errors=True)
        except Exception:  # pragma: no cover
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        self.close()
