"""Does the prior *want* to turn at an obstacle? Its probability mass on turning pose codes.

The health report's "prior / expert turn" reads the prior's deterministic rollout. Without the
goal an obstacle can be passed on either side, so a prior that sees it may put its mass on left
and right turns alike, and a single decode of that distribution (the codes nearest its intent)
then drives straight. This script reads the distribution itself: at the health's obstacle
approaches and its free-space control, the mean over the first ``--steps`` steps of

    p_turn = sum_{c : |w_c| > w_0} softmax(prior pose logits)_c,   w_c a code's decoded yaw rate,

and the same with the camera masked (grey frames), so the image's share shows.

    python benchmarks/prior_turn_mass.py --checkpoint CKPT [--scenes 10] [--steps 6] [--turn 0.2]
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch


def turn_mass(model, history, turning: torch.Tensor, steps: int) -> float:
    from hydra_server.planning.context import PlanningContext

    ctx = PlanningContext(model, history, model.config.horizon)
    p = torch.softmax(ctx.prior.pose.logits[0, :steps].float(), dim=-1)  # (steps, V)
    return float(p[:, turning].sum(-1).mean())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--steps", type=int, default=6, help="prior steps averaged (6 = 1.5 s at 4 Hz)")
    ap.add_argument("--turn", type=float, default=0.2, help="|yaw rate| (rad/s) above which a code turns")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)

    from hydra_server.diagnostics.obstacle_probes import obstacle_approaches
    from hydra_server.model.loading import load_model
    from hydra_server.planning import History
    from hydra_server.planning.motion import CodeMotionTable

    torch.set_grad_enabled(False)
    model = load_model(a.checkpoint, "cpu").model.eval()
    c = model.config
    turning = CodeMotionTable(model).pose_yaw_rate.abs() > a.turn  # (V,)
    rows = {}
    # The same scenes as the health report's probes (seeds 9000 and 9500).
    for name, family, seed in (("obstacle", "obstructed", 9000), ("control", "unobstructed", 9500)):
        seen, blind = [], []
        for ap_ in obstacle_approaches(a.scenes, seed=seed, context_length=c.context_length,
                                       image_size=c.image_size, family=family):
            h = ap_.history
            grey = History(poses=h.poses, actions=h.actions, images=torch.full_like(h.images, 128))
            seen.append(turn_mass(model, h, turning, a.steps))
            blind.append(turn_mass(model, grey, turning, a.steps))
        rows[name] = {"p_turn": float(np.mean(seen)), "p_turn_grey": float(np.mean(blind)),
                      "per_scene": [round(v, 4) for v in seen]}
    print(f"turning codes: {int(turning.sum())} of {turning.numel()} (|w| > {a.turn} rad/s); "
          f"prior mass over its first {a.steps} steps, mean of {a.scenes} scenes")
    for name, r in rows.items():
        print(f"  {name:<9} p_turn {r['p_turn']:.3f}   with grey frames {r['p_turn_grey']:.3f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"turning_codes": int(turning.sum()), **rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
