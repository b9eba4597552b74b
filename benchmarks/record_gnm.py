"""A recording to replay: ``hydra-server --record`` on a checkpoint, planning on GNM episodes.

One in-process server (port 0) records every plan it answers; a HydraClient sends, for each of
``--plans`` episodes, the K observations up to frame t (the frame as JPEG, the odometry pose, the
last command) and, as the goal, where the demonstration is H steps later (odometry frame): the
Plan request a robot makes, with the server's default DLP settings and no seed.

    python benchmarks/record_gnm.py --checkpoint demo --data /path/to/gnm --plans 10 --out recordings/
    python -m hydra_server.serving.recording.replay recordings/hydra-*.mcap --checkpoint preset:small
"""

from __future__ import annotations

import argparse
import sys
import time

from hydra_client import HydraClient, observation
from hydra_server.model.loading import load_model
from hydra_server.serving.worker import run_in_fresh_thread
from hydra_server.testing.server_thread import ServerThread
from hydra_server.training.gnm import find_trajectories, load_image, load_trajectory


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="demo")
    ap.add_argument("--data", required=True, help="a folder of GNM trajectories")
    ap.add_argument("--plans", type=int, default=10, help="one plan per episode, this many episodes")
    ap.add_argument("--frame", type=int, default=20, help="plan at this frame of each episode (or the last that fits)")
    ap.add_argument("--out", required=True, help="the --record directory")
    args = ap.parse_args(argv)
    loaded = run_in_fresh_thread(load_model, args.checkpoint, "cpu")  # no OpenMP team left beside the worker's
    cfg = loaded.model.config
    K, H, S = cfg.context_length, cfg.horizon, cfg.image_size
    episodes = [load_trajectory(p) for p in find_trajectories(args.data)[:args.plans]]
    srv = ServerThread(loaded.model, record_dir=args.out, trained=loaded.trained)
    client = HydraClient(srv.address, timeout=60.0, robot_id="gnm")
    try:
        t0 = time.monotonic()
        for traj in episodes:
            t = min(args.frame, len(traj) - 1 - H)
            if t < 0:
                print(f"{traj.name}: {len(traj)} frames, fewer than H + 1 = {H + 1}: skipped", file=sys.stderr)
                continue
            frames = range(max(0, t - K + 1), t + 1)
            history = [observation(t0 + j * cfg.dt, load_image(traj.images[j], S), traj.poses[j],
                                   traj.actions[j - 1] if j else None) for j in frames]
            plan = client.plan(history, goal_xy=tuple(traj.positions[t + H]), goal_frame="odom")
            print(f"{traj.name} t={t}: {plan.iterations_done} iterations, {plan.timing['model_ms']:.0f} ms model")
    finally:
        client.close()
        srv.stop(grace=2.0)
    rec = srv.server.recorder
    print(f"recorded {rec.written} plans ({rec.dropped} dropped) to {', '.join(str(p) for p in rec.files)}")
    return 0 if rec.written and not rec.dropped and rec.failed is None else 1


if __name__ == "__main__":
    raise SystemExit(main())
