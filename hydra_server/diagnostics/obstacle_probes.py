"""Vision probes on the simulator: does the model see an obstacle it is driving at?

For scenes of the ``obstructed`` family the robot drives straight at the obstacle until straight
on would touch it within ``hit_within`` seconds; its last K observations are the history. The
probes: the collision signal (C_vq and C_ent of the imagined futures "straight on" against "hard
left/right", Sec. "Latent Collision Detection"), collision runs (the figure's own protocol: the
straight future imagined at every step until contact, the signal read over the last second
against its 95th percentile on the expert's own futures) and vision sensitivity (how far the
prior's plan moves when the frames turn grey, and how far it turns away beside the expert's
route). When each fires and what it is compared with: docs/diagnostics.md §2.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["ObstacleApproach", "obstacle_approaches", "collision_signal", "probe_report", "CollisionRun",
           "collision_runs", "run_signals", "rise_thresholds", "collision_run_report"]

SPEED = 0.6  # m/s: the demonstrations' mean forward speed
TURN_RATE = 0.8  # rad/s of a "hard" turn: ~3.4 std of the demonstrations' yaw rate, inside the robot's limits


@dataclass
class ObstacleApproach:
    seed: int
    history: object  # hydra_server.planning.History
    ahead_m: float  # free distance straight on (robot disc) at the history's last pose
    expert_lateral_m: float  # the expert route's lateral offset at 1.8 m of arc, robot frame


def _free_ahead(grid, x: float, y: float, yaw: float, limit: float = 6.0, step: float = 0.02) -> float:
    s = np.arange(0.0, limit, step)
    occ = grid.occupied(x + s * math.cos(yaw), y + s * math.sin(yaw))
    return float(s[np.argmax(occ)]) if occ.any() else limit


def obstacle_approaches(n: int, *, seed: int = 9000, context_length: int = 8, image_size: int = 64,
                        hit_within: float = 3.0, max_seeds: int = 200,
                        family: str = "obstructed") -> list[ObstacleApproach]:
    """Histories of ``n`` obstructed scenes (seeds from ``seed``) driving straight at the obstacle,
    ending where straight on touches it within ``hit_within`` s at SPEED (and not sooner than 1 s).
    Fewer frames than K of approach are padded with the first, at rest. ``family="unobstructed"``
    is the free-space control: K frames of the same straight drive, with nothing within
    ``hit_within`` s ahead at the end."""
    if family not in ("obstructed", "unobstructed"):
        raise ValueError(f"family={family!r} is invalid: expected 'obstructed' or 'unobstructed'")
    free = family == "unobstructed"
    from hydra_sim.expert import ExpertParams, plan_path
    from hydra_sim.scene import ROBOT_RADIUS, generate_scenario
    from hydra_sim.world import SimWorld

    from ..model.geometry import to_frame
    from ..planning import History

    out: list[ObstacleApproach] = []
    for s in range(seed, seed + max_seeds):
        if len(out) >= n:
            break
        scenario = generate_scenario(family, s, start_yaw_offset=0.0)
        grid = scenario.occupancy().inflate(ROBOT_RADIUS)
        world = SimWorld(scenario, image_size=image_size)
        try:
            world.reset()
            frames, poses, acts = [], [], []
            while True:
                x, y, yaw = world.world_pose()
                ahead = _free_ahead(grid, x, y, yaw)
                frames.append(world.render())
                poses.append(world.pose())
                if (len(frames) >= context_length) if free else (ahead <= SPEED * hit_within or ahead < SPEED):
                    break
                acts.append((SPEED, 0.0))
                if world.step(SPEED, 0.0).collided:
                    break
            if (ahead <= SPEED * hit_within) if free else not SPEED <= ahead <= SPEED * hit_within:
                continue
        finally:
            world.close()
        route = plan_path(dataclasses.replace(scenario, start=(float(x), float(y), float(yaw))), ExpertParams())
        K = context_length
        pad = max(0, K - len(frames))
        frames = [frames[0]] * pad + frames[-K:]
        poses = [poses[0]] * pad + poses[-K:]
        acts = [(0.0, 0.0)] * (pad + 1) + acts  # a_{t-K}..a_{t-1}: at rest before the first move
        acts = acts[-K:]
        P = torch.as_tensor(np.array(poses), dtype=torch.float64)
        rel = to_frame(P[None], P[-1][None])[0].float()  # (K, 3) in the robot frame at t
        images = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).contiguous()  # (K, 3, S, S) uint8
        hist = History(poses=rel, actions=torch.tensor(acts, dtype=torch.float32), images=images)
        out.append(ObstacleApproach(s, hist, ahead, _lateral_at(route, (x, y, yaw), 1.8)))
    return out


def _lateral_at(route, pose, arc: float) -> float:
    """The route's lateral offset (m, left +) in the robot frame, ``arc`` m past its nearest point."""
    if route is None:
        return float("nan")
    x, y, yaw = pose
    d = np.hypot(route[:, 0] - x, route[:, 1] - y)
    i = int(np.argmin(d))
    seg = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(route[i:], axis=0).T))])
    j = i + int(np.searchsorted(seg, arc).clip(0, len(seg) - 1))
    dx, dy = route[j, 0] - x, route[j, 1] - y
    return float(-math.sin(yaw) * dx + math.cos(yaw) * dy)


@torch.no_grad()
def collision_signal(model, history, *, mask_images: bool = False) -> dict[str, dict[str, float]]:
    """Mean C_vq and C_ent over the horizon of the teacher-forced futures straight / left / right;
    ``mask_images``: with every history frame replaced by the image mask embedding (what the signal
    is without the camera)."""
    from ..planning.costs import visual_entropy, visual_quantisation_error
    from ..planning.types import pixels

    H, K = model.config.horizon, model.config.context_length
    lat = model.encode_images(pixels(history.images, "cpu")[None])  # (1, K, C, h, w)
    image_valid = torch.zeros(1, K, dtype=torch.bool) if mask_images else None
    ctx = model.encode_history(lat, history.poses[None].float(), history.actions[None].float(), image_valid)
    out = {}
    for name, w in (("straight", 0.0), ("left", TURN_RATE), ("right", -TURN_RATE)):
        acts = torch.tensor([[SPEED, w]] * H, dtype=torch.float32)[None]  # (1, H, 2)
        it = model.decode_intents(ctx, model.intent_queries(actions=acts))
        out[name] = {"c_vq": float(visual_quantisation_error(it.image.error)[0].mean()),
                     "c_ent": float(visual_entropy(it.image.logits)[0].mean())}
    return out


@torch.no_grad()
def probe_report(model, n: int = 10, *, seed: int = 9000, control_seed: int = 9500, vq_ratio: float = 1.2,
                 ent_margin: float = 0.05) -> dict:
    """The probes above over ``n`` scenes: per scene and summarised."""
    from ..planning import History
    from ..planning.context import PlanningContext

    c = model.config

    def fires_on(sig) -> bool:
        turns_vq = max(sig["left"]["c_vq"], sig["right"]["c_vq"])
        turns_ent = max(sig["left"]["c_ent"], sig["right"]["c_ent"])
        return sig["straight"]["c_vq"] > vq_ratio * turns_vq or sig["straight"]["c_ent"] > turns_ent + ent_margin

    def image_part(sig, history) -> dict[str, float]:
        # The image-dependent part of straight on's signal: with the camera less without it.
        blind = collision_signal(model, history, mask_images=True)["straight"]
        return {k: sig["straight"][k] - blind[k] for k in ("c_vq", "c_ent")}

    # The control: the same comparison with nothing ahead. A signal that fires there as often
    # prefers turning to straight on, whatever the camera shows: it is no obstacle detector.
    control, control_image = [], []
    for a in obstacle_approaches(n, seed=control_seed, context_length=c.context_length, image_size=c.image_size,
                                 family="unobstructed"):
        sig = collision_signal(model, a.history)
        control.append(fires_on(sig))
        control_image.append(image_part(sig, a.history))
    scenes = []
    for a in obstacle_approaches(n, seed=seed, context_length=c.context_length, image_size=c.image_size):
        sig = collision_signal(model, a.history)
        fires = fires_on(sig)
        grey = History(poses=a.history.poses, actions=a.history.actions,
                       images=torch.full_like(a.history.images, 128))
        ends = [PlanningContext(model, h, c.horizon).prior_rollout.poses[0, -1] for h in (a.history, grey)]
        scenes.append({"seed": a.seed, "ahead_m": a.ahead_m, "signal": sig, "fires": bool(fires),
                       "image_part": image_part(sig, a.history),
                       "grey_prior_shift_m": float(torch.linalg.vector_norm(ends[0][:2] - ends[1][:2])),
                       "prior_lateral_m": float(ends[0][1]), "expert_lateral_m": a.expert_lateral_m})
    k = len(scenes)
    return {
        "scenes": k, "collision_signal_fires": sum(s["fires"] for s in scenes),
        "control_scenes": len(control), "control_fires": sum(control),
        "grey_prior_shift_m": float(np.mean([s["grey_prior_shift_m"] for s in scenes])) if k else None,
        "prior_turn_away_m": float(np.mean([abs(s["prior_lateral_m"]) for s in scenes])) if k else None,
        "expert_turn_away_m": float(np.nanmean([abs(s["expert_lateral_m"]) for s in scenes])) if k else None,
        # Mean image-dependent part of straight on's C_vq / C_ent at the obstacles and in the control.
        "image_part": {t: float(np.mean([s["image_part"][t] for s in scenes])) if scenes else None
                       for t in ("c_vq", "c_ent")},
        "control_image_part": {t: float(np.mean([p[t] for p in control_image])) if control_image else None
                               for t in ("c_vq", "c_ent")},
        "criteria": {"vq_ratio": vq_ratio, "ent_margin_nats": ent_margin, "speed": SPEED, "turn_rate": TURN_RATE},
        "per_scene": scenes,
    }



@dataclass
class CollisionRun:
    seed: int
    images: torch.Tensor  # (T, 3, S, S) uint8: the frame at each step, the last one at contact
    poses: torch.Tensor  # (T, 3) world frame
    actions: torch.Tensor  # (T, 2) the command executed after each frame
    dt: float


def collision_runs(n: int, *, seed: int = 9100, image_size: int = 64, max_seconds: float = 15.0,
                   max_seeds: int = 200) -> list[CollisionRun]:
    """``n`` recorded runs of obstructed scenes (seeds from ``seed``), driven straight on at SPEED
    from the start pose until the robot touches the obstacle (runs that reach nothing within
    ``max_seconds`` are skipped)."""
    from hydra_sim.scene import generate_scenario
    from hydra_sim.world import SimWorld

    out: list[CollisionRun] = []
    for s in range(seed, seed + max_seeds):
        if len(out) >= n:
            break
        world = SimWorld(generate_scenario("obstructed", s, start_yaw_offset=0.0), image_size=image_size)
        try:
            world.reset()
            frames, poses, hit = [], [], False
            for _ in range(int(max_seconds / world.dt)):
                frames.append(world.render())
                poses.append(world.pose())
                if world.step(SPEED, 0.0).collided:
                    hit = True
                    break
            dt = world.dt
        finally:
            world.close()
        if not hit:
            continue
        T = len(frames)
        out.append(CollisionRun(s, torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).contiguous(),
                                torch.as_tensor(np.array(poses), dtype=torch.float64),
                                torch.tensor([[SPEED, 0.0]] * T, dtype=torch.float32), dt))
    return out


@torch.no_grad()
def run_signals(model, run: CollisionRun) -> dict[str, torch.Tensor]:
    """C_vq and C_ent (T,) at every step t of a run: the horizon mean over the teacher-forced future
    "straight on" imagined from the K frames up to t (earlier steps padded with the first, at rest)."""
    from ..model.geometry import to_frame
    from ..planning.costs import visual_entropy, visual_quantisation_error
    from ..planning.types import pixels

    c = model.config
    K, H = c.context_length, c.horizon
    lat = model.encode_images(pixels(run.images, "cpu")[None])[0]  # (T, C, h, w), each frame once
    T = lat.shape[0]
    pad = K - 1
    lat_p = torch.cat([lat[:1].expand(pad, -1, -1, -1), lat])  # (pad + T, C, h, w)
    pose_p = torch.cat([run.poses[:1].expand(pad, -1), run.poses])
    act_p = torch.cat([torch.zeros(pad + 1, 2), run.actions[:-1]])  # a_{t-1}: at rest before the first move
    idx = torch.arange(T)[:, None] + torch.arange(K)[None]  # (T, K) the window ending at each step
    hist_lat = lat_p[idx]  # (T, K, C, h, w)
    hist_pose = to_frame(pose_p[idx], pose_p[idx[:, -1]]).float()  # (T, K, 3) in the robot frame at t
    hist_act = act_p[idx]  # (T, K, 2)
    ctx = model.encode_history(hist_lat, hist_pose, hist_act)
    acts = torch.tensor([[SPEED, 0.0]] * H, dtype=torch.float32)[None].expand(T, -1, -1)  # (T, H, 2)
    it = model.decode_intents(ctx, model.intent_queries(actions=acts))
    return {"c_vq": visual_quantisation_error(it.image.error).mean(-1),
            "c_ent": visual_entropy(it.image.logits).mean(-1)}


def rise_thresholds(model, expert: dict[str, float]) -> dict[str, float]:
    """The level a run's C_vq / C_ent must pass: the expert futures' 95th percentile, and at least
    their median plus the smallest spread DLP's normalisation acts on (its floor, per step of the
    discounted horizon sum): a rise below that floor is noise to the planner."""
    from ..planning.costs import NORMALISE_FLOORS, KPCWeights, discount

    per_step = float(discount(KPCWeights().gamma, model.config.horizon).sum())
    return {k: max(expert[f"{k}_p95"], expert[f"{k}_median"] + NORMALISE_FLOORS[k.removeprefix("c_")] / per_step)
            for k in ("c_vq", "c_ent")}


@torch.no_grad()
def collision_run_report(model, expert: dict[str, float], n: int = 10, *, seed: int = 9100,
                         last_seconds: float = 1.0) -> dict:
    """Over ``n`` collision runs: does C_vq or C_ent over the last ``last_seconds`` before contact
    rise past :func:`rise_thresholds` of the expert futures (``expert``: ``c_vq_median``,
    ``c_vq_p95``, ``c_ent_median``, ``c_ent_p95``)?"""
    level = rise_thresholds(model, expert)
    per_run = []
    for run in collision_runs(n, seed=seed, image_size=model.config.image_size):
        sig = run_signals(model, run)
        last = max(1, int(round(last_seconds / run.dt)) + 1)  # the steps within last_seconds of contact
        peak = {k: float(v[-last:].max()) for k, v in sig.items()}
        early = {k: float(v[:-last].median()) if len(v) > last else float("nan") for k, v in sig.items()}
        fires_vq, fires_ent = peak["c_vq"] > level["c_vq"], peak["c_ent"] > level["c_ent"]
        per_run.append({"seed": run.seed, "steps": len(run.images), "peak_last_s": peak, "median_before": early,
                        "fires_vq": bool(fires_vq), "fires_ent": bool(fires_ent),
                        "fires": bool(fires_vq or fires_ent),
                        "c_vq": [round(float(x), 6) for x in sig["c_vq"]],
                        "c_ent": [round(float(x), 5) for x in sig["c_ent"]]})
    k = len(per_run)
    return {"runs": k, "fires": sum(r["fires"] for r in per_run), "fires_vq": sum(r["fires_vq"] for r in per_run),
            "fires_ent": sum(r["fires_ent"] for r in per_run), "expert": dict(expert), "thresholds": level,
            "last_seconds": last_seconds, "per_run": per_run}
