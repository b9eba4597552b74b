"""DLP against CEM at the model's visual NFE and at NWM's 250, with CEM's per-candidate costs.

    python benchmarks/bench_cem_nfe.py [--preset small] [--nfe 250] [--threads N]

CEM (NWM-style) renders every candidate's future: a decoder pass (actions given), the visual flow
head at ``visual_nfe`` Euler steps over the P latent patches of each of h steps, and the VAE
decoder per frame. The per-candidate time of each part is measured by timing the model methods
CEM calls (``decode_intents``, ``flow_decode_image``, ``decode_latents``) during one plan, so the
DLP:CEM ratio can be read off them: DLP decodes candidates in code space and flow-decodes only the
winner's poses and actions.
"""
from __future__ import annotations

import argparse
import time
from collections import defaultdict

import torch

from hydra_server.benchmarking.workloads import build_planners, random_history
from hydra_server.model.config import get_preset
from hydra_server.model.hydra import HydraModel
from hydra_server.planning.registry import build_planner
from hydra_server.planning.types import Goal

_TIMED = ("decode_intents", "flow_decode_image", "decode_latents")


def _timed_plan(model, planner, history, goal):
    """One plan; seconds spent in each of _TIMED (wrapped on the instance, then restored)."""
    spent: dict[str, float] = defaultdict(float)
    originals = {name: getattr(model, name) for name in _TIMED}

    def wrap(name, fn):
        def timed(*a, **kw):
            t0 = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                spent[name] += time.perf_counter() - t0
        return timed

    for name, fn in originals.items():
        setattr(model, name, wrap(name, fn))
    try:
        t0 = time.perf_counter()
        with torch.inference_mode():
            planner.plan(history, goal, generator=torch.Generator().manual_seed(1))
        total = time.perf_counter() - t0
    finally:
        for name in _TIMED:
            delattr(model, name)
    return total, dict(spent)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--nfe", type=int, default=250, help="NWM's visual NFE (default 250)")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = get_preset(args.preset)
    torch.manual_seed(0)
    model = HydraModel(cfg).eval()
    N, B, h = 3, 18, cfg.horizon
    history = random_history(cfg, "cpu", torch.Generator().manual_seed(0))
    goal = Goal(position=[6.0, 1.0])
    dlp = build_planners(model, ["dlp"], N, B, h)["dlp"]
    _timed_plan(model, dlp, history, goal)  # warm-up
    t_dlp, _ = _timed_plan(model, dlp, history, goal)
    print(f"preset={args.preset} threads={torch.get_num_threads()} N={N} B={B} h={h}")
    print(f"DLP plan {t_dlp * 1e3:10.1f} ms")
    for nfe in (cfg.nfe_visual, args.nfe):
        cem = build_planner("cem", model, iterations=N, candidates=B, horizon=h, elites=4, visual_nfe=nfe)
        t, spent = _timed_plan(model, cem, history, goal)
        per = {k: v / (N * B) * 1e3 for k, v in spent.items()}  # ms per candidate
        other = (t - sum(spent.values())) / (N * B) * 1e3
        print(f"CEM nfe={nfe:<4} plan {t * 1e3:10.1f} ms = {t / t_dlp:7.1f}x DLP;  per candidate: decoder "
              f"{per.get('decode_intents', 0):.2f} ms, visual flow {per.get('flow_decode_image', 0):.1f} ms "
              f"({per.get('flow_decode_image', 0) / nfe:.2f} ms/NFE), VAE decode {per.get('decode_latents', 0):.1f} ms, "
              f"rest {other:.2f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
