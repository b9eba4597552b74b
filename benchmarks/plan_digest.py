"""Digests of plans on fixed seeds, through a real server and client: the check that a refactor
changed no behaviour. Run it before and after on the same machine and compare the two outputs
(``diff``); every line must match.

    python benchmarks/plan_digest.py [--checkpoint demo] > before.txt
"""
from __future__ import annotations

import argparse
import hashlib

import numpy as np
import torch

from hydra_client import HydraClient, observation
from hydra_client.planners import FOLLOW_MODES, PLANNERS
from hydra_server.model.loading import load_model
from hydra_server.testing.server_thread import ServerThread


def digest(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.shape).encode() + str(a.dtype).encode() + a.tobytes())
    return h.hexdigest()[:16]


def history(n: int, size: int, seed: int) -> list:
    rng = np.random.default_rng(seed)
    return [observation(100.0 + 0.25 * i, rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
                        (0.15 * i, 0.01 * i, 0.02 * i), (0.6, 0.05)) for i in range(n)]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default="demo")
    p.add_argument("--seeds", type=int, default=3)
    args = p.parse_args(argv)
    torch.manual_seed(0)
    model = load_model(args.checkpoint, "cpu").model
    srv = ServerThread(model)  # warmed up: the client only calls a server reporting SERVING
    client = HydraClient(srv.address, timeout=600.0, robot_id="digest")
    try:
        info = client.model_info()
        path = np.stack([np.linspace(0.4, 3.0, 8), 0.3 * np.sin(np.linspace(0, 2, 8))], 1)
        for seed in range(1, args.seeds + 1):
            hist = history(info.context_length, info.image_size, seed)
            calls = {f"plan-{name}": (lambda name=name: client.plan(
                         hist, goal_xy=(2.5, -0.8 + 0.4 * seed), planner=name, seed=seed, budget_ms=600_000))
                     for name in PLANNERS}
            calls |= {f"follow-{mode}": (lambda mode=mode: client.follow_path(
                          hist, path=path, mode=mode, seed=seed, budget_ms=600_000))
                      for mode in FOLLOW_MODES}
            for label, call in calls.items():
                r = call()
                print(f"seed {seed} {label:16s} {digest(r.actions, r.poses, r.candidate_costs)} "
                      f"first action {np.round(r.actions[0], 6).tolist()}", flush=True)
            frames = list(client.imagine(hist, np.tile([0.5, 0.1], (3, 1)), seed=seed, format="png"))
            print(f"seed {seed} imagine          {digest(*[f.image for f in frames], *[f.pose for f in frames])}",
                  flush=True)
    finally:
        client.close()
        srv.stop()


if __name__ == "__main__":
    main()
