"""``hydra-demo``: one command from checkpoint to picture.

Starts a ``hydra-server`` on the demo checkpoint (or ``--checkpoint``) on a loopback port, drives
one obstructed scenario through ``hydra_client`` exactly as ``hydra-sim eval`` does, prints the
summary and writes a PNG: the driven path beside the plans scored and executed, one plan's
candidate branch tree, and the robot's frames above the model's imagined ones. What each panel
shows: docs/simulator.md §6. The server side needs the ``[server]`` extra (torch); it is imported
only here.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import sys
import threading

import cv2
import numpy as np

from hydra_client import HydraClient
from hydra_client.command import CommandParser, finite_float, non_negative_int, run_command, seed
from hydra_client.planners import PLANNERS
from hydra_sim.evaluate import run_trial
from hydra_sim.scene import PAPER_START_YAW_OFFSETS

__all__ = ["build_parser", "cli", "main", "render_panels"]

GREEN, PURPLE, BLUE, RED, GREY = (60, 170, 60), (150, 40, 160), (40, 90, 220), (220, 50, 50), (90, 90, 90)


def _to_px(x, y, bounds, scale, height):
    xmin, ymin = bounds[0], bounds[1]
    return int(round((x - xmin) * scale)), int(round(height - 1 - (y - ymin) * scale))


def _robot_to_world(poses: np.ndarray, origin) -> np.ndarray:
    """Robot-frame (x, y) rows at world pose ``origin`` (x, y, yaw) -> world (x, y)."""
    ox, oy, oyaw = origin
    c, s = math.cos(oyaw), math.sin(oyaw)
    return np.stack([ox + c * poses[..., 0] - s * poses[..., 1], oy + s * poses[..., 0] + c * poses[..., 1]], -1)


def _label(img: np.ndarray, text: str, height: int = 22, scale: float = 0.45) -> np.ndarray:
    """``img`` with a white title bar above it."""
    bar = np.full((height, img.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (4, height - 7), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, img], 0)


def render_panels(scenario, path, tree, real_frames, imagined_frames, size: int = 420, *,
                  title: str = "", scored=()) -> np.ndarray:
    """Compose the PNG (RGB uint8). ``path``: driven world (x, y); ``tree`` = (origin world pose,
    candidate poses (M, h, 3), candidate costs (M,), elite poses (h, 3)) or None; ``scored``:
    world-frame (x, y) paths of the plans the robot executed, as scored."""
    grid = scenario.occupancy()
    xmin, ymin, xmax, ymax = scenario.bounds
    scale = size / max(xmax - xmin, ymax - ymin)
    H = int(math.ceil((ymax - ymin) * scale)) + 1
    W = int(math.ceil((xmax - xmin) * scale)) + 1

    def base():
        img = np.full((H, W, 3), 255, np.uint8)
        ys, xs = np.mgrid[0:H, 0:W]
        wx = xmin + (xs + 0.5) / scale
        wy = ymin + (H - 1 - ys + 0.5) / scale
        img[grid.occupied(wx, wy)] = (40, 40, 40)
        sx, sy, _ = scenario.start
        cv2.circle(img, _to_px(sx, sy, scenario.bounds, scale, H), 5, BLUE, -1)
        gx, gy = scenario.goal
        cv2.circle(img, _to_px(gx, gy, scenario.bounds, scale, H), int(0.5 * scale), RED, 2)
        return img

    top = base()
    for sp in scored:
        q = [_to_px(x, y, scenario.bounds, scale, H) for x, y in sp]
        if len(q) > 1:
            cv2.polylines(top, [np.array(q, np.int32)], False, PURPLE, 1)
    pts = [_to_px(x, y, scenario.bounds, scale, H) for x, y in path]
    for a, b in zip(pts, pts[1:]):
        cv2.line(top, a, b, BLUE, 2)
    legend = np.full((20, W, 3), 255, np.uint8)
    x = 4
    for colour, text in ((BLUE, "driven"), (PURPLE, "scored plans"), (RED, "goal 0.5 m"), ((40, 40, 40), "walls")):
        cv2.line(legend, (x, 10), (x + 16, 10), colour, 3)
        cv2.putText(legend, text, (x + 20, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
        x += 26 + 8 * len(text)
    top = np.concatenate([top, legend], 0)
    branch = base()
    if tree is not None:
        origin, cand, costs, elite = tree
        for poses in _robot_to_world(cand[..., :2], origin):
            q = [_to_px(x, y, scenario.bounds, scale, H) for x, y in poses]
            q.insert(0, _to_px(origin[0], origin[1], scenario.bounds, scale, H))
            cv2.polylines(branch, [np.array(q, np.int32)], False, GREEN, 1)
        q = [_to_px(x, y, scenario.bounds, scale, H) for x, y in _robot_to_world(elite[..., :2], origin)]
        q.insert(0, _to_px(origin[0], origin[1], scenario.bounds, scale, H))
        cv2.polylines(branch, [np.array(q, np.int32)], False, PURPLE, 2)
    top = _label(top, "top-down: driven path and the plans it executed")
    branch = _label(np.concatenate([branch, np.full((20, W, 3), 255, np.uint8)], 0),
                    "one plan's search: candidates (green), elite (purple)")
    maps = np.concatenate([top, np.full((top.shape[0], 8, 3), 255, np.uint8), branch], axis=1)
    n = max(len(real_frames), len(imagined_frames), 1)
    tile = max(32, min(96, maps.shape[1] // n))

    def strip(frames):
        row = np.full((tile, n * tile, 3), 255, np.uint8)
        for i, f in enumerate(frames):
            row[:, i * tile:(i + 1) * tile] = cv2.resize(f, (tile, tile), interpolation=cv2.INTER_NEAREST)
        return row

    strips = np.concatenate([_label(strip(real_frames), "ego camera after that plan (real)"),
                             _label(strip(imagined_frames), "the model's imagination of the same commands")], 0)
    width = max(maps.shape[1], strips.shape[1])

    def pad(img):
        return np.pad(img, ((0, 0), (0, width - img.shape[1]), (0, 0)), constant_values=255)

    out = np.concatenate([pad(maps), np.full((8, width, 3), 255, np.uint8), pad(strips)], 0)
    return _label(out, title, height=28, scale=0.55) if title else out


def build_parser() -> argparse.ArgumentParser:
    ap = CommandParser(prog="hydra-demo", description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="demo", help="FILE, preset:NAME or demo (the shipped checkpoint)")
    ap.add_argument("--planner", default="dlp", choices=PLANNERS)
    ap.add_argument("--seed", type=seed, default=7, help="obstructed scene seed")
    ap.add_argument("--out", default="hydra-demo.png")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--tree-plan", type=non_negative_int, default=2,
                    help="which plan's branch tree and imagination to draw")
    ap.add_argument("--max-time", type=finite_float(0, 3600, lo_open=True), default=180.0,
                    help="simulated seconds, at most an hour (paper: 3 minutes)")
    return ap


def _check_out(path: str) -> None:
    """--out names an image file cv2 can write, in a folder that exists: checked before the drive."""
    folder = os.path.dirname(path) or "."
    if not os.path.isdir(folder):
        raise ValueError(f"--out {path}: no folder {folder!r} to write it in")
    if os.path.isdir(path) or not cv2.haveImageWriter(path):
        raise ValueError(f"--out {path}: expected an image file name (.png)")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    _check_out(args.out)

    try:
        from hydra_server.model.loading import ModelLoadError, load_model
        from hydra_server.serving.server import create_server
    except ImportError as e:  # pragma: no cover - needs the [server] extra
        raise SystemExit(f"hydra-demo needs the server extra (pip install 'hydra-nav[server]'): {e}")
    try:
        loaded = load_model(args.checkpoint, args.device)
    except ModelLoadError as e:
        raise SystemExit(f"hydra-demo: error: {e}")
    loop = asyncio.new_event_loop()
    threading.Thread(target=loop.run_forever, daemon=True).start()
    server, port = asyncio.run_coroutine_threadsafe(
        create_server(loaded.model, port=0, reflection=False, trained=loaded.trained,
                      checkpoint_metadata=loaded.metadata), loop).result(300)
    captured: dict = {}
    scored: list = []
    frames: list[np.ndarray] = []
    executed: list[tuple[float, float]] = []

    def on_plan(world, history, plan):
        frames.append(world.render())
        scored.append(_robot_to_world(plan.poses[:, :2], tuple(world.world_pose())))
        if len(frames) > 1:
            executed.append(tuple(world.velocity))
        if len(frames) - 1 == args.tree_plan:
            captured.update(origin=tuple(world.world_pose()), plan=plan, history=history,
                            scenario=world.scenario)

    try:
        with HydraClient(f"127.0.0.1:{port}", timeout=300.0) as client:
            info = client.model_info()
            res = run_trial(client, "obstructed", args.seed, PAPER_START_YAW_OFFSETS[1], planner=args.planner,
                            image_size=info.image_size, context_length=info.context_length, on_plan=on_plan,
                            max_time=args.max_time)
            status = res.outcome
            print(f"hydra-demo: {args.planner} on obstructed seed {args.seed} ({info.preset}, "
                  f"{'trained' if info.trained else 'UNTRAINED'}): {status} in {res.time_s:.1f} s, {res.plans} plans, "
                  f"final distance {res.final_distance_m:.2f} m, plan time p50 "
                  f"{float(np.median(res.plan_time_ms)):.0f} ms")
            tree, real, imagined = None, [], []
            if captured:
                plan = captured["plan"]
                tree = (captured["origin"], plan.candidate_poses, plan.candidate_costs, plan.poses)
                j = args.tree_plan
                acts = np.array(executed[j:j + info.horizon] or [(0.0, 0.0)], np.float32)
                real = frames[j + 1:j + 1 + len(acts)]
                imagined = [f.image for f in client.imagine(captured["history"], acts, steps=len(real) or 1)]
            scenario = captured.get("scenario") or _scenario(args.seed)
    finally:
        asyncio.run_coroutine_threadsafe(server.stop(grace=1.0), loop).result(60)
        loop.call_soon_threadsafe(loop.stop)
    title = (f"hydra-demo: {args.planner} on obstructed seed {args.seed} ({info.preset}"
             f"{'' if info.trained else ', UNTRAINED'}): {res.outcome} in {res.time_s:.1f} s, closest "
             f"{res.closest_approach_m:.2f} m, {res.plans} plans")
    png = render_panels(scenario, res.driven, tree, real, imagined, title=title, scored=scored)
    if not cv2.imwrite(args.out, cv2.cvtColor(png, cv2.COLOR_RGB2BGR)):
        raise OSError(f"--out {args.out}: cannot write the image")
    print(f"hydra-demo: wrote {args.out}")
    return 0


def _scenario(seed):
    from hydra_sim.scene import generate_scenario

    return generate_scenario("obstructed", seed, start_yaw_offset=PAPER_START_YAW_OFFSETS[1])


def cli() -> int:
    """The ``hydra-demo`` console script: :func:`main` inside :func:`hydra_client.command.run_command`."""
    return run_command(main, prog="hydra-demo")


if __name__ == "__main__":
    sys.exit(cli())
