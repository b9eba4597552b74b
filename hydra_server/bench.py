"""``hydra-bench``: plan time of DLP against the CEM (NWM) and MPPI (VertiFormer) baselines on
the same model, with the same N iterations x B candidates x h steps (Table global_planning:
3 x 18 x 12, h capped at the preset's horizon).

The model has random weights: plan *time* does not depend on what the weights are, only on the
architecture and on what each planner decodes (DLP: latent search, one flow decode of the winner;
CEM: visual flow head + VAE decode of every candidate; MPPI: deterministic heads only).

    hydra-bench --preset small --repeats 5 --json bench.json

Ratios are speedups of DLP: ``dlp_cem_ratio`` = p50(CEM) / p50(DLP) (the paper's ">500x" is
NWM's >500 s over DLP's ~0.9 s), ``dlp_mppi_ratio`` = p50(MPPI) / p50(DLP) (~0.7 / 0.9 in the paper).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time

import numpy as np
import torch

__all__ = ["build_planners", "random_history", "run_bench", "main"]

# Table global_planning: the same search budget for every planner.
PAPER_ITERATIONS, PAPER_CANDIDATES, PAPER_HORIZON = 3, 18, 12
PLANNERS = ("dlp", "cem", "mppi")


def random_history(config, device, generator: torch.Generator):
    """K random latents with a straight 0.5 m/s drive as the pose/action history (robot frame at t)."""
    from .planning.types import History

    K, C, L, dt = config.context_length, config.latent_channels, config.latent_size, config.dt
    v = 0.5
    x = -v * dt * torch.arange(K - 1, -1, -1, dtype=torch.float32)  # (K,) last = origin
    poses = torch.stack([x, torch.zeros(K), torch.zeros(K)], dim=-1)  # (K, 3)
    actions = torch.tensor([[v, 0.0]]).expand(K, 2).clone()  # (K, 2)
    latents = torch.randn(K, C, L, L, generator=generator)
    return History(poses=poses.to(device), actions=actions.to(device), latents=latents.to(device))


def build_planners(model, names, iterations: int, candidates: int, horizon: int) -> dict:
    """The requested planners on one model, sharing one code motion table. DLP is imported lazily:
    the baselines do not depend on it."""
    from .planning.motion import CodeMotionTable

    motion = CodeMotionTable(model)
    out = {}
    for name in names:
        if name == "dlp":
            from .planning.dlp import DiscreteLatentPlanner, DLPConfig

            out[name] = DiscreteLatentPlanner(model, DLPConfig(iterations=iterations, candidates=candidates,
                                                               horizon=horizon), motion=motion)
        elif name == "cem":
            from .planning.cem import CEMConfig, CEMPlanner

            out[name] = CEMPlanner(model, CEMConfig(iterations=iterations, candidates=candidates,
                                                    horizon=horizon, elites=min(4, candidates)), motion=motion)
        elif name == "mppi":
            from .planning.mppi import MPPIConfig, MPPIPlanner

            # VertiFormer's MPPI runs one iteration (Table global_planning), whatever N the others use.
            out[name] = MPPIPlanner(model, MPPIConfig(candidates=candidates, horizon=horizon), motion=motion)
        else:
            raise ValueError(f"planners: unknown planner {name!r}: expected some of {', '.join(PLANNERS)}")
    return out


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def run_bench(preset: str, device: str = "cpu", repeats: int = 5, planners=PLANNERS, seed: int = 0,
              warmup: int = 1, iterations: int = PAPER_ITERATIONS, candidates: int = PAPER_CANDIDATES,
              horizon: int = PAPER_HORIZON) -> dict:
    """Time ``repeats`` plans per planner (after ``warmup`` untimed ones); the report as a dict."""
    from .model.config import get_preset
    from .model.hydra import HydraModel
    from .planning.types import Goal

    if not (isinstance(repeats, int) and repeats >= 1):
        raise ValueError(f"repeats={repeats!r} is invalid: expected an integer >= 1")
    if not (isinstance(warmup, int) and warmup >= 0):
        raise ValueError(f"warmup={warmup!r} is invalid: expected an integer >= 0")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("device='cuda' is invalid: CUDA is not available")
    config = get_preset(preset)
    torch.manual_seed(seed)
    model = HydraModel(config).to(dev).eval()
    h = min(horizon, config.horizon)
    built = build_planners(model, planners, iterations, candidates, h)
    g = torch.Generator().manual_seed(seed)
    history = random_history(config, dev, g)
    # A goal with a position and a (visible) goal view, so every cost term of every planner runs.
    goal = Goal(position=[6.0, 1.0], latent=torch.randn(config.latent_channels, config.latent_size,
                                                        config.latent_size, generator=g), visible=True)
    # Every planner gets a seeded CPU generator: planners and flow heads draw noise on the CPU
    # and move it, so the same seed gives the same candidates on any device.
    times: dict[str, list[float]] = {}
    iters_done: dict[str, int] = {}
    for name, planner in built.items():
        gen = torch.Generator().manual_seed(seed)
        runs = []
        for r in range(warmup + repeats):
            _sync(dev)
            t0 = time.perf_counter()
            plan = planner.plan(history, goal, generator=gen)
            _sync(dev)
            if r >= warmup:
                runs.append((time.perf_counter() - t0) * 1e3)
        times[name] = runs
        iters_done[name] = plan.iterations_done
    p50 = {k: float(np.percentile(v, 50)) for k, v in times.items()}
    p95 = {k: float(np.percentile(v, 95)) for k, v in times.items()}

    def ratio(other):
        return p50[other] / p50["dlp"] if "dlp" in p50 and other in p50 and p50["dlp"] > 0 else None

    return {
        "preset": preset, "device": str(dev),
        "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else platform.processor() or "cpu",
        "torch": torch.__version__, "trainable_parameters": model.trainable_parameters(),
        "iterations": iterations, "candidates": candidates, "horizon": h,
        "iterations_done": iters_done, "visual_nfe_cem": getattr(built.get("cem"), "visual_nfe", None),
        "repeats": repeats, "warmup": warmup,
        "plan_time_ms": times, "plan_time_ms_p50": p50, "plan_time_ms_p95": p95,
        "dlp_cem_ratio": ratio("cem"), "dlp_mppi_ratio": ratio("mppi"),
    }


def _table(rep: dict) -> str:
    lines = [f"hydra-bench preset={rep['preset']} device={rep['device']} ({rep['device_name']}), "
             f"N={rep['iterations']} B={rep['candidates']} h={rep['horizon']}, {rep['repeats']} repeats",
             f"{'planner':<8}{'p50 ms':>12}{'p95 ms':>12}{'iters':>7}"]
    for name in rep["plan_time_ms_p50"]:
        lines.append(f"{name:<8}{rep['plan_time_ms_p50'][name]:>12.1f}{rep['plan_time_ms_p95'][name]:>12.1f}"
                     f"{rep['iterations_done'][name]:>7}")
    for key, label in (("dlp_cem_ratio", "CEM / DLP"), ("dlp_mppi_ratio", "MPPI / DLP")):
        if rep[key] is not None:
            lines.append(f"{label:<12}{rep[key]:>8.2f}x  (p50 plan time)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="hydra-bench", description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny", choices=["tiny", "small", "paper"],
                    help="model preset (random weights); paper needs a GPU to finish in reasonable time")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--repeats", type=int, default=5, help="timed plans per planner (default 5)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed plans per planner first (default 1)")
    ap.add_argument("--planners", default=",".join(PLANNERS),
                    help="comma-separated subset of dlp,cem,mppi (default all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", metavar="FILE", help="also write the report as JSON to FILE")
    args = ap.parse_args(argv)
    names = [n.strip() for n in args.planners.split(",") if n.strip()]
    bad = [n for n in names if n not in PLANNERS]
    if bad or not names:
        ap.error(f"--planners: unknown planner(s) {', '.join(bad) or '(none given)'}: "
                 f"expected some of {', '.join(PLANNERS)}")
    if args.repeats < 1:
        ap.error("--repeats: expected an integer >= 1")
    if args.warmup < 0:
        ap.error("--warmup: expected an integer >= 0")
    if args.device == "cuda" and not torch.cuda.is_available():
        ap.error("--device cuda: CUDA is not available")
    rep = run_bench(args.preset, args.device, args.repeats, names, args.seed, args.warmup)
    print(_table(rep))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rep, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
