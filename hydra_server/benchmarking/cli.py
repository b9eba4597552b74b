"""``hydra-bench``: where a plan's time goes, measured against the paper and the hardware limit.

One run, on one random-weight model (plan time depends on the architecture, not the weights) and
one device, with the planners the server builds (:mod:`.workloads`). Sections:

1. **planners**: p50/p95 plan time of DLP, CEM (NWM) and MPPI (VertiFormer) at the same N x B x h
   (Table global_planning: 3 x 18 x 12), and DLP's speed-ups over them.
2. **stages**: DLP's plan split into VAE encode, history encode, prior decode, each search
   iteration and the winner's flow decode (:mod:`.probe`).
3. **sweep**: DLP plan time against B, N and h, one factor at a time, with a line per factor.
4. **roofline**: one plan's matmul FLOPs, analytic and counted, over the measured matmul rate
   (:mod:`.flops`).
5. **grpc**: the same request in-process and over loopback gRPC, interleaved (:mod:`.serving`).
6. **concurrency**: R robots calling Plan back to back on one server; with ``--batch-max-robots
   1,8`` the rows are measured once per setting (a server each: cross-robot batching off, then up
   to 8 plans per model pass), with the mean batch size where the server reports it.
7. **client**: the robot-side cost of an observation and of a PlanRequest.

    hydra-bench --preset small --repeats 5 --json bench.json
    hydra-bench --quick                      # smoke run: 1 repeat, small sweep, R in 1, 2
    hydra-bench --preset small --sections concurrency --planners dlp --robots 1,2,4,8 --batch-max-robots 1,8
    hydra-bench --capacity --device-preset h100 --preset paper   # predicted fleet size (.capacity)

``--sections`` runs a subset; all but planners and client need DLP among ``--planners``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time

import numpy as np
import torch

from ..model.loading import ModelLoadError, resolve_device
from ..planning.registry import PLANNERS, build_planner
from ..serving.worker import run_in_fresh_thread
from .timing import percentile, sync
from .workloads import PAPER_CANDIDATES, PAPER_HORIZON, PAPER_ITERATIONS, build_planners, random_history

__all__ = ["run_bench", "format_report", "main", "SECTIONS"]

SECTIONS = ("planners", "stages", "sweep", "roofline", "grpc", "concurrency", "client")
DLP_SECTIONS = ("stages", "sweep", "roofline", "grpc", "concurrency")
STAGES = ("setup", "vae_encode", "history_encode", "prior_decode", "search", "flow_decode", "finish")


def _time_plans(planner, history, goal, dev, repeats: int, warmup: int, seed: int):
    """Wall-clock ms of ``repeats`` plans after ``warmup`` untimed ones, and the last plan."""
    gen = torch.Generator().manual_seed(seed)
    runs, plan = [], None
    for r in range(warmup + repeats):
        sync(dev)
        t0 = time.perf_counter()
        plan = planner.plan(history, goal, generator=gen)
        sync(dev)
        if r >= warmup:
            runs.append((time.perf_counter() - t0) * 1e3)
    return runs, plan


def _log(progress, msg: str) -> None:
    if progress:
        print(f"[hydra-bench] {msg}", file=sys.stderr, flush=True)


# --- sections ------------------------------------------------------------------------------------

def _stages(model, planner, history, goal, dev, repeats: int, warmup: int, seed: int) -> dict:
    """Median stage times over ``repeats`` probed plans (see :mod:`.probe`)."""
    from .probe import ModelProbe, dlp_stages

    gen = torch.Generator().manual_seed(seed)
    runs = []
    with ModelProbe(model) as probe:
        for r in range(warmup + repeats):
            probe.reset()
            sync(dev)
            t0 = time.perf_counter()
            plan = planner.plan(history, goal, generator=gen)
            sync(dev)
            t1 = time.perf_counter()
            if r >= warmup:
                runs.append(dlp_stages(probe.calls, t0, t1, plan.iterations_done))
    out = {name: {"ms": float(np.median([run[name]["ms"] for run in runs]))} for name in (*STAGES, "total")}
    for key in ("decoder_ms", "scoring_ms"):
        out["search"][key] = float(np.median([run["search"][key] for run in runs]))
    n_it = min(len(run["search"]["iterations"]) for run in runs)
    out["search"]["iterations"] = [
        {k: float(np.median([run["search"]["iterations"][i][k] for run in runs]))
         for k in ("ms", "decoder_ms", "scoring_ms")} for i in range(n_it)]
    out["repeats"] = repeats
    return out


def _count_plan(model, planner, history, goal, seed: int) -> dict:
    """One DLP plan under the FLOP-counting probe: counted FLOPs per stage and in all; and the
    stock FlopCounterMode's total of the same plan (which misses CPU attention)."""
    from torch.utils.flop_counter import FlopCounterMode

    from .probe import ModelProbe, dlp_stages

    with ModelProbe(model, count_flops=True) as probe:
        t0 = time.perf_counter()
        plan = planner.plan(history, goal, generator=torch.Generator().manual_seed(seed))
        t1 = time.perf_counter()
        total = probe.total_flops()
    st = dlp_stages(probe.calls, t0, t1, plan.iterations_done)
    with FlopCounterMode(display=False) as stock:
        planner.plan(history, goal, generator=torch.Generator().manual_seed(seed))
    return {"total": total, "stock_total": int(stock.get_total_flops()), "iterations_done": plan.iterations_done,
            "stages": {k: st[k]["flops"] for k in ("setup", "vae_encode", "history_encode", "prior_decode", "search",
                                                     "flow_decode")}}


def _roofline(model, planner, history, goal, dev, seed: int, *, iterations: int, candidates: int, horizon: int,
              horizon_cap: int, image_goal: bool, matmul_n: int | None, matmul_repeats: int,
              matmul_dtype: torch.dtype = torch.float32) -> dict:
    from ..model.config import get_preset
    from .flops import dlp_plan_flops, matmul_gflops

    counted = _count_plan(model, planner, history, goal, seed)
    cs = counted["stages"]
    an = dlp_plan_flops(model.config, iterations=counted["iterations_done"], candidates=candidates,
                        horizon=horizon, image_goal=image_goal, vae_flops=cs["vae_encode"],
                        executed_pass=planner.config.safety_from == "executed")
    components = {k: {"analytic": an[k], "counted": cs[k]}
                  for k in ("vae_encode", "history_encode", "prior_decode", "search", "flow_decode")}
    mm = matmul_gflops(dev, matmul_n, matmul_repeats, matmul_dtype)
    paper = get_preset("paper")
    paper_h = min(horizon_cap, paper.horizon)
    roofline_ms = an["total"] / (mm["gflops"] * 1e9) * 1e3
    return {
        "flops": an["total"], "flops_model": an["model_total"], "vae_flops": an["vae_encode"],
        "flops_counted": counted["total"], "flops_counted_model": counted["total"] - cs["vae_encode"],
        "flops_counted_stock": counted["stock_total"],
        "relative_error": abs(an["total"] - counted["total"]) / counted["total"] if counted["total"] else None,
        "relative_error_model": (abs(an["model_total"] - (counted["total"] - cs["vae_encode"]))
                                 / max(1, counted["total"] - cs["vae_encode"])),
        "components": components,
        "analytic": {k: v for k, v in an.items() if k not in components},
        "matmul": mm, "matmul_gflops": mm["gflops"], "roofline_ms": roofline_ms,
        # For scale: the paper preset's model FLOPs at the same N x B and the requested horizon
        # (analytic, VAE excluded: counting it needs the 224^2 SD VAE built and run).
        "paper_horizon": paper_h,
        "paper_model_flops": dlp_plan_flops(paper, iterations=iterations, candidates=candidates, horizon=paper_h,
                                            image_goal=image_goal)["model_total"],
    }


def _sweep(model, history, goal, dev, *, base: tuple[int, int, int], grid: dict, repeats: int, warmup: int,
           seed: int, progress) -> dict:
    """DLP p50 plan time one factor at a time around ``base`` = (N, B, h); the base point once."""
    cache: dict[tuple[int, int, int], tuple[float, float]] = {}

    def point(N, B, h):
        if (N, B, h) not in cache:
            runs, _ = _time_plans(build_planner("dlp", model, iterations=N, candidates=B, horizon=h), history, goal, dev, repeats, warmup, seed)
            cache[(N, B, h)] = (percentile(runs, 50), percentile(runs, 95))
        return cache[(N, B, h)]

    N0, B0, h0 = base
    rows, fits = [], {}
    for axis in ("candidates", "iterations", "horizon"):
        xs, ys = [], []
        for v in grid[axis]:
            N, B, h = (v, B0, h0) if axis == "iterations" else (N0, v, h0) if axis == "candidates" else (N0, B0, v)
            _log(progress, f"sweep {axis}={v} (N={N} B={B} h={h})")
            p50, p95 = point(N, B, h)
            rows.append({"axis": axis, "value": v, "iterations": N, "candidates": B, "horizon": h,
                         "p50_ms": p50, "p95_ms": p95})
            xs.append(v)
            ys.append(p50)
        if len(set(xs)) >= 2:
            slope, intercept = np.polyfit(np.asarray(xs, float), np.asarray(ys, float), 1)
            fits[axis] = {"slope_ms": float(slope), "intercept_ms": float(intercept)}
    return {"base": {"iterations": N0, "candidates": B0, "horizon": h0}, "grid": grid, "rows": rows, "fits": fits,
            "repeats": repeats, "warmup": warmup}


def _horizon_grid(H: int, quick: bool) -> list[int]:
    fracs = (0.5, 1.0) if quick else (1 / 3, 2 / 3, 1.0)
    return sorted({max(1, round(H * f)) for f in fracs})


# --- the run -------------------------------------------------------------------------------------

def run_bench(preset: str, device: str = "cpu", repeats: int = 5, planners=PLANNERS, seed: int = 0,
              warmup: int = 1, iterations: int = PAPER_ITERATIONS, candidates: int = PAPER_CANDIDATES,
              horizon: int = PAPER_HORIZON, *, sections=SECTIONS, quick: bool = False, grpc_repeats: int | None = None,
              robots=None, concurrency_plans: int | None = None, matmul_n: int | None = None,
              progress: bool = False, compile: bool = False, precision: str = "fp32",
              batch_max_robots=(1,), batch_window_ms: float = 2.0) -> dict:
    """Run the requested ``sections`` (see the module docstring); the report as a dict.

    ``precision``: "fp32" (the reference), "bf16" or "auto" as hydra-server --precision: every
    section's model calls run under it (the loopback server's too) and the roofline divides by the
    matmul rate in that dtype.

    ``compile``: torch.compile the intent decoder (:mod:`.serving.compile`), warmed on the DLP
    plan at N x B x h before anything is timed; every section then runs with it (shapes that were
    not warmed, such as the sweep's other points, run eager), and so does the loopback server.

    ``batch_max_robots``: the concurrency rows once per value, each on its own loopback server
    with ServerConfig's cross-robot batching at that setting and ``batch_window_ms`` (1 = off);
    the value "R" gives each R its own server with batch_max_robots = R. The gRPC section runs on
    the first server.

    ``quick`` shrinks what ``repeats``/``warmup`` do not cover: a 2 x 2 x 2 sweep, R in (1, 2)
    with 4 plans per level, 3 gRPC pairs, a 512^3 matmul on CPU.
    """
    from ..model.config import get_preset
    from ..model.hydra import HydraModel
    from ..planning.types import Goal

    if not (isinstance(repeats, int) and repeats >= 1):
        raise ValueError(f"repeats={repeats!r} is invalid: expected an integer >= 1")
    if not (isinstance(warmup, int) and warmup >= 0):
        raise ValueError(f"warmup={warmup!r} is invalid: expected an integer >= 0")
    bad = [s for s in sections if s not in SECTIONS]
    if bad:
        raise ValueError(f"sections: unknown section(s) {', '.join(bad)}: expected some of {', '.join(SECTIONS)}")
    dev = resolve_device(device)
    from ..model.precision import autocast_context, resolve_precision

    config = get_preset(preset)
    prec = resolve_precision(precision, dev)
    h = min(horizon, config.horizon)
    run_dlp = "dlp" in planners
    skipped = [s for s in sections if s in DLP_SECTIONS and not run_dlp]
    todo = [s for s in sections if s not in skipped]
    t_run = time.perf_counter()
    rep: dict = {}

    def compute():
        with autocast_context(prec, dev)():  # thread-local: entered on the thread that computes
            return sections()

    def sections():
        # Model build and the in-process sections on their own thread, which ends before the
        # loopback server's model worker starts: one OpenMP team at a time, as in hydra-server
        # (see hydra_server.serving.worker); two would slow every plan on both.
        torch.manual_seed(seed)
        model = HydraModel(config).to(dev).eval()
        g = torch.Generator().manual_seed(seed)
        history = random_history(config, dev, g, images=True)
        # A goal with a position and a (visible) goal view, so every cost term of every planner runs.
        goal = Goal(position=[6.0, 1.0], latent=torch.randn(config.latent_channels, config.latent_size,
                                                            config.latent_size, generator=g), visible=True)
        rep.update({
            "preset": preset, "device": str(dev), "precision": prec,
            "autocast": torch.is_autocast_enabled(dev.type),  # what the sections really ran under
            "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else platform.processor() or "cpu",
            "torch": torch.__version__, "threads": torch.get_num_threads(),
            "trainable_parameters": model.trainable_parameters(),
            "iterations": iterations, "candidates": candidates, "horizon": h,
            "repeats": repeats, "warmup": warmup, "quick": quick, "sections": todo, "sections_skipped": skipped,
            "history": "images", "cpu_count": os.cpu_count(),
            # Other jobs on the machine: read the times against this (1-minute load average).
            "loadavg_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        })

        # 1. planners
        times: dict[str, list[float]] = {}
        iters_done: dict[str, int] = {}
        built = {}
        if "planners" in todo or run_dlp:
            built = build_planners(model, planners if "planners" in todo else ["dlp"], iterations, candidates, h)
        if compile:
            from ..serving.compile import compile_decoder

            _log(progress, "compiling the intent decoder")
            cd = compile_decoder(model)
            t0 = time.perf_counter()
            if "dlp" in built:
                cd.warm(lambda: built["dlp"].plan(history, goal, generator=torch.Generator().manual_seed(seed)))
            rep["compile"] = {"mode": cd.mode, "warm_s": time.perf_counter() - t0, "graphs": cd.graphs,
                              "failed": cd.failed}
        if "planners" in todo:
            for name, planner in built.items():
                _log(progress, f"planner {name}")
                times[name], plan = _time_plans(planner, history, goal, dev, repeats, warmup, seed)
                iters_done[name] = plan.iterations_done
        p50 = {k: percentile(v, 50) for k, v in times.items()}
        p95 = {k: percentile(v, 95) for k, v in times.items()}

        def ratio(other):
            return p50[other] / p50["dlp"] if "dlp" in p50 and other in p50 and p50["dlp"] > 0 else None

        rep.update({
            "iterations_done": iters_done, "visual_nfe_cem": getattr(built.get("cem"), "visual_nfe", None),
            "plan_time_ms": times, "plan_time_ms_p50": p50, "plan_time_ms_p95": p95,
            "dlp_cem_ratio": ratio("cem"), "dlp_mppi_ratio": ratio("mppi"),
            "roofline_ratio": None, "grpc_overhead_ms_p50": None,
        })
        dlp = built.get("dlp")

        # 2. stages
        if "stages" in todo:
            _log(progress, "stages")
            rep["stages"] = _stages(model, dlp, history, goal, dev, repeats, warmup, seed)

        if "stages" in rep and "dlp" in p50:
            # What the probe's wrappers (and, on CUDA, its syncs) add to a plan.
            rep["stages"]["probe_overhead_ms"] = rep["stages"]["total"]["ms"] - p50["dlp"]

        # 4. roofline (before the sweep: it needs only one plan and the matmul)
        if "roofline" in todo:
            _log(progress, "roofline: FLOP count and matmul rate")
            roof = _roofline(model, dlp, history, goal, dev, seed, iterations=iterations, candidates=candidates,
                             horizon=h, horizon_cap=horizon, image_goal=goal.visible and dlp.config.weights.img > 0,
                             matmul_n=matmul_n or (512 if quick and dev.type == "cpu" else None),
                             matmul_repeats=3 if quick else 5,
                             matmul_dtype=torch.bfloat16 if prec == "bf16" else torch.float32)
            if "dlp" in p50:
                dlp_ms = p50["dlp"]
            else:  # the planners section was not run: time DLP here
                dlp_ms = percentile(_time_plans(dlp, history, goal, dev, repeats, warmup, seed)[0], 50)
            roof["plan_time_ms_p50"] = dlp_ms
            roof["roofline_ratio"] = dlp_ms / roof["roofline_ms"]
            roof["achieved_gflops"] = roof["flops"] / (dlp_ms * 1e6)
            rep["roofline"] = roof
            rep["roofline_ratio"] = roof["roofline_ratio"]
            if "stages" in rep:  # per-stage FLOPs and rate against the measured matmul peak
                for name, comp in roof["components"].items():
                    st = rep["stages"][name]
                    st["flops"] = comp["analytic"]
                    st["gflops"] = comp["analytic"] / (st["ms"] * 1e6) if st["ms"] > 0 else None
                    st["pct_of_matmul"] = 100 * st["gflops"] / roof["matmul_gflops"] if st["gflops"] else None
                se = rep["stages"]["search"]
                # Iteration 0 reuses the prior's decode: its only pass is the rollouts' pass for the
                # image terms (DLPConfig.safety_from="executed"); later iterations add Site 1's pass.
                per_iter = roof["analytic"]["search_decoder_per_iteration"]
                first = per_iter // 2 if dlp.config.safety_from == "executed" else 0
                dec = first + per_iter * max(len(se["iterations"]) - 1, 0)
                se["decoder_flops"] = dec
                se["decoder_gflops"] = dec / (se["decoder_ms"] * 1e6) if se["decoder_ms"] > 0 else None
                se["decoder_pct_of_matmul"] = (100 * se["decoder_gflops"] / roof["matmul_gflops"]
                                               if se["decoder_gflops"] else None)

        # 3. sweep
        if "sweep" in todo:
            H = config.horizon
            grid = ({"candidates": [6, candidates], "iterations": [1, iterations], "horizon": _horizon_grid(h, True)}
                    if quick else
                    {"candidates": [6, 18, 54], "iterations": [1, 3, 6], "horizon": _horizon_grid(h, False)})
            for axis, base_v in (("candidates", candidates), ("iterations", iterations), ("horizon", h)):
                grid[axis] = sorted({v for v in grid[axis] if v >= 1 and (axis != "horizon" or v <= H)} | {base_v})
            rep["sweep"] = _sweep(model, history, goal, dev, base=(iterations, candidates, h), grid=grid,
                                  repeats=repeats, warmup=0 if quick else warmup, seed=seed, progress=progress)

        return model

    model = run_in_fresh_thread(compute)

    # 5./6. gRPC overhead and concurrency, on one loopback server
    if "grpc" in todo or "concurrency" in todo:
        from .serving import LoopbackServer, concurrency, grpc_overhead

        robots = tuple(robots or ((1, 2) if quick else (1, 2, 4, 8)))
        # One server per batching setting; "R": a server per R with batch_max_robots = R.
        runs = []
        for b in batch_max_robots or (1,):
            runs += [(R, (R,)) for R in robots] if b == "R" else [(b, robots)]
        if "concurrency" not in todo:
            runs = runs[:1]
        for i, (batch, levels) in enumerate(runs):
            _log(progress, f"starting the loopback server (batch_max_robots={batch})")
            with LoopbackServer(model, max_queue=max(16, 2 * max(robots)), precision=prec, batch_max_robots=batch,
                                batch_window_ms=batch_window_ms) as server:
                if "grpc" in todo and i == 0:
                    _log(progress, "grpc overhead")
                    n = grpc_repeats or (3 if quick else max(20, repeats))
                    rep["grpc"] = grpc_overhead(model, server, iterations=iterations, candidates=candidates,
                                                horizon=h, repeats=n, warmup=1 if quick else 2, seed=seed + 1,
                                                precision=prec)
                    rep["grpc_overhead_ms_p50"] = rep["grpc"]["overhead_per_call_ms_p50"]
                if "concurrency" in todo:
                    _log(progress, f"concurrency R in {levels}, batch_max_robots={batch}")
                    rep.setdefault("concurrency", []).extend(
                        concurrency(server, robots=levels, plans=concurrency_plans or (4 if quick else 32),
                                    iterations=iterations, candidates=candidates, horizon=h, config=config,
                                    seed=seed + 1))
        if "R" in (batch_max_robots or ()):  # speed-ups of the per-R servers against the first unbatched row
            base = next((r["plans_per_s"] for r in rep.get("concurrency", []) if r["batch_max_robots"] == 1), None)
            for r in rep.get("concurrency", []):
                r["speedup_vs_first"] = r["plans_per_s"] / base if base else None

    # 7. client
    if "client" in todo:
        from .serving import client_cost

        _log(progress, "client cost")
        rep["client"] = client_cost(config, repeats=5 if quick else 50, iterations=iterations,
                                    candidates=candidates, horizon=h)
    rep["wall_s"] = time.perf_counter() - t_run
    return rep


# --- report --------------------------------------------------------------------------------------

def _g(x: float) -> str:
    """FLOPs with an SI prefix."""
    for unit, scale in (("T", 1e12), ("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if abs(x) >= scale:
            return f"{x / scale:.3g} {unit}"
    return f"{x:.3g} "


def format_report(rep: dict) -> str:
    """The report as readable tables."""
    lines = [f"hydra-bench preset={rep['preset']} device={rep['device']} ({rep['device_name']}) "
             f"{rep.get('precision', 'fp32')}, "
             f"N={rep['iterations']} B={rep['candidates']} h={rep['horizon']}, {rep['repeats']} repeats, "
             f"{rep['threads']} torch threads"
             + (f", load {rep['loadavg_1m']:.1f} on {rep['cpu_count']} cores" if rep.get("loadavg_1m") is not None
                else "")]
    if "malloc_tuning" in rep:
        lines.append("glibc malloc: " + ("tuned as hydra-server (serving.malloc)" if rep["malloc_tuning"]
                                         else "defaults"))
    cp = rep.get("compile")
    if cp:
        lines.append(f"intent decoder compiled ({cp['mode']}): {cp['graphs']} graph(s), warm-up {cp['warm_s']:.1f} s"
                     + (f"; FAILED, eager: {cp['failed']}" if cp["failed"] else ""))
    if rep["plan_time_ms_p50"]:
        lines += ["", "== plan time (history = K frames, VAE encode included)",
                  f"{'planner':<8}{'p50 ms':>12}{'p95 ms':>12}{'iters':>7}"]
        for name in rep["plan_time_ms_p50"]:
            if name in rep["plan_time_ms_p95"]:
                lines.append(f"{name:<8}{rep['plan_time_ms_p50'][name]:>12.1f}{rep['plan_time_ms_p95'][name]:>12.1f}"
                             f"{rep['iterations_done'][name]:>7}")
        for key, label in (("dlp_cem_ratio", "CEM / DLP"), ("dlp_mppi_ratio", "MPPI / DLP")):
            if rep[key] is not None:
                lines.append(f"{label:<12}{rep[key]:>8.2f}x  (p50 plan time)")
    st = rep.get("stages")
    if st:
        total = st["total"]["ms"]
        lines += ["", "== DLP stages (probed model calls; median of repeats)",
                  f"{'stage':<22}{'ms':>9}{'share':>8}{'FLOPs':>11}{'GFLOP/s':>10}{'% matmul':>10}"]

        def row(label, s, ms):
            fl = s.get("flops")
            gf = s.get("gflops")
            pct = s.get("pct_of_matmul")
            lines.append(f"{label:<22}{ms:>9.2f}{100 * ms / total:>7.1f}%"
                         f"{(_g(fl) if fl is not None else '-'):>11}{(f'{gf:.2f}' if gf else '-'):>10}"
                         f"{(f'{pct:.1f}' if pct else '-'):>10}")
        for name in STAGES:
            row(name, st[name], st[name]["ms"])
            if name == "search":
                se = st["search"]
                row("  decoder passes", {"flops": se.get("decoder_flops"), "gflops": se.get("decoder_gflops"),
                                         "pct_of_matmul": se.get("decoder_pct_of_matmul")}, se["decoder_ms"])
                row("  scoring", {}, st["search"]["scoring_ms"])
                for i, it in enumerate(st["search"]["iterations"]):
                    lines.append(f"{f'  iteration {i}':<22}{it['ms']:>9.2f}   (decoder {it['decoder_ms']:.2f}, "
                                 f"scoring {it['scoring_ms']:.2f})")
        lines.append(f"{'total':<22}{total:>9.2f}" + (f"   (unprobed p50 {total - st['probe_overhead_ms']:.2f})"
                                                      if "probe_overhead_ms" in st else ""))
    sw = rep.get("sweep")
    if sw:
        b = sw["base"]
        lines += ["", f"== DLP plan time sweep (one factor at a time around N={b['iterations']} "
                      f"B={b['candidates']} h={b['horizon']})",
                  f"{'factor':<12}{'value':>6}{'p50 ms':>10}{'p95 ms':>10}{'x base':>8}"]
        base_ms = next(r["p50_ms"] for r in sw["rows"] if (r["iterations"], r["candidates"], r["horizon"])
                       == (b["iterations"], b["candidates"], b["horizon"]))
        for r in sw["rows"]:
            lines.append(f"{r['axis']:<12}{r['value']:>6}{r['p50_ms']:>10.1f}{r['p95_ms']:>10.1f}"
                         f"{r['p50_ms'] / base_ms:>8.2f}")
        for axis, f in sw["fits"].items():
            unit = {"candidates": "candidate", "iterations": "iteration", "horizon": "step"}[axis]
            lines.append(f"fit {axis:<11} {f['slope_ms']:.2f} ms per {unit} + {f['intercept_ms']:.1f} ms")
    rf = rep.get("roofline")
    if rf:
        lines += ["", "== roofline (matmul FLOPs of one DLP plan)",
                  f"{'component':<16}{'analytic':>12}{'counted':>12}"]
        for name, c in rf["components"].items():
            lines.append(f"{name:<16}{_g(c['analytic']):>12}{_g(c['counted']):>12}")
        lines += [f"{'total':<16}{_g(rf['flops']):>12}{_g(rf['flops_counted']):>12}   "
                  f"(|analytic - counted| / counted = {100 * rf['relative_error']:.2f} %; VAE counted in both)",
                  f"stock FlopCounterMode: {_g(rf['flops_counted_stock'])}FLOP (no attention on CPU)",
                  f"matmul {rf['matmul']['n']}^3 {rf['matmul']['dtype']}: {rf['matmul_gflops']:.1f} GFLOP/s -> roofline "
                  f"{rf['roofline_ms']:.3f} ms; plan p50 {rf['plan_time_ms_p50']:.1f} ms = "
                  f"{rf['roofline_ratio']:.1f}x roofline ({rf['achieved_gflops']:.2f} GFLOP/s achieved)",
                  f"(paper preset at N={rep['iterations']} B={rep['candidates']} h={rf['paper_horizon']}: "
                  f"{_g(rf['paper_model_flops'])}FLOP without the VAE = "
                  f"{rf['paper_model_flops'] / (rf['matmul_gflops'] * 1e9):.3g} s at this matmul rate)"]
    gr = rep.get("grpc")
    if gr:
        lines += ["", f"== gRPC loopback vs in-process ({gr['repeats']} interleaved pairs, "
                      f"request {gr['request_bytes']} B)",
                  f"in-process plan   p50 {gr['in_process_ms_p50']:8.1f} ms  p95 {gr['in_process_ms_p95']:8.1f} ms",
                  f"gRPC Plan         p50 {gr['grpc_ms_p50']:8.1f} ms  p95 {gr['grpc_ms_p95']:8.1f} ms  "
                  f"(server total p50 {gr['server_total_ms_p50']:.1f} ms)",
                  f"overhead          p50 {gr['overhead_per_call_ms_p50']:8.2f} ms  p95 "
                  f"{gr['overhead_per_call_ms_p95']:8.2f} ms  (per call: round trip - decode - model job; "
                  f"transport {gr['transport_ms_p50']:.2f} ms)",
                  f"paired difference p50 {gr['overhead_ms_p50']:8.2f} ms  ({gr['overhead_pct']:+.1f} %; "
                  f"difference of medians {gr['overhead_median_diff_ms']:.2f} ms)",
                  f"empty RPC floor   p50 {gr['empty_rpc_ms_p50']:8.2f} ms back to back, "
                  f"{gr['empty_rpc_after_idle_ms_p50']:.2f} ms after idling one plan's time (GetModelInfo)"]
    cc = rep.get("concurrency")
    if cc:
        lines += ["", "== concurrent robots (one server, one model worker; batch = --batch-max-robots, "
                      "mean batch from hydra_batch_robots, - without it)",
                  f"{'R':>3}{'batch':>6}{'plans':>7}{'plans/s':>10}{'x R=1':>7}{'p50 ms':>10}{'p95 ms':>10}"
                  f"{'queue p50':>11}{'mean batch':>12}"]
        for r in cc:
            mb = r.get("mean_batch_robots")
            lines.append(f"{r['robots']:>3}{r.get('batch_max_robots', 1):>6}{r['plans']:>7}{r['plans_per_s']:>10.1f}"
                         f"{r['speedup_vs_first']:>7.2f}{r['latency_ms_p50']:>10.1f}{r['latency_ms_p95']:>10.1f}"
                         f"{r['server_queue_ms_p50']:>11.1f}{(f'{mb:.2f}' if mb is not None else '-'):>12}")
    cl = rep.get("client")
    if cl:
        lines += ["", "== client cost per plan (robot side, microseconds)",
                  f"{'S':>5}{'JPEG B':>8}{'obs build':>11}{'req build':>11}{'serialize':>11}{'req B':>8}"
                  f"{'per plan':>10}"]
        for r in cl:
            lines.append(f"{r['image_size']:>5}{r['jpeg_bytes']:>8}{r['observation_build_us']:>11.1f}"
                         f"{r['request_build_us']:>11.1f}{r['request_serialize_us']:>11.1f}{r['request_bytes']:>8}"
                         f"{r['per_plan_us']:>10.1f}")
    if rep.get("sections_skipped"):
        lines.append(f"(skipped without DLP: {', '.join(rep['sections_skipped'])})")
    return "\n".join(lines)


def _finite_json(x):
    """NaN/inf -> None, so the JSON is strict."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite_json(v) for v in x]
    return x


def write_json(path, rep: dict) -> None:
    """``rep`` as strict JSON (NaN/inf as null) to ``path``."""
    with open(path, "w") as f:
        json.dump(_finite_json(rep), f, indent=2)


def _int_list(text: str) -> list[int] | None:
    """"1,2,4" -> [1, 2, 4]; None if any entry is not an integer >= 1 or there are none."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        return None
    return values if values and min(values) >= 1 else None


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--capacity" in argv:  # the capacity model has its own flags (.capacity)
        from .capacity import main as capacity_main

        return capacity_main([a for a in argv if a != "--capacity"])
    ap = argparse.ArgumentParser(prog="hydra-bench", description=__doc__.splitlines()[0])
    ap.add_argument("--capacity", action="store_true",
                    help="predict plans/s and p95 latency against the number of robots for a device instead "
                         "(its own flags: hydra-bench --capacity --help)")
    ap.add_argument("--preset", default="tiny", choices=["tiny", "small", "paper"],
                    help="model preset (random weights); paper needs a GPU to finish in reasonable time")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--repeats", type=int, default=None, help="timed plans per planner and point (default 5; "
                                                                  "1 with --quick)")
    ap.add_argument("--warmup", type=int, default=None, help="untimed plans first (default 1)")
    ap.add_argument("--planners", default=",".join(PLANNERS),
                    help="comma-separated subset of dlp,cem,mppi (default all)")
    ap.add_argument("--sections", default=",".join(SECTIONS),
                    help=f"comma-separated subset of {','.join(SECTIONS)} (default all)")
    ap.add_argument("--quick", action="store_true",
                    help="reduced run for smoke tests: 1 repeat, 2x2x2 sweep, R in 1,2, few plans")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--grpc-repeats", type=int, default=None, help="interleaved gRPC/in-process pairs (default 20)")
    ap.add_argument("--robots", default=None, help="comma-separated R values for the concurrency rows "
                                                   "(default 1,2,4,8)")
    ap.add_argument("--concurrency-plans", type=int, default=None, help="plans per R level (default 32)")
    ap.add_argument("--batch-max-robots", default="1",
                    help="comma-separated hydra-server --batch-max-robots settings: the concurrency rows once per "
                         "setting, each on its own server; R = a server per R with that many (default 1 = no "
                         "cross-robot batching)")
    ap.add_argument("--batch-window-ms", type=float, default=2.0,
                    help="hydra-server --batch-window-ms for the batched settings (default 2)")
    ap.add_argument("--precision", default="fp32", choices=("auto", "fp32", "bf16"),
                    help="model arithmetic for every section, as hydra-server --precision (default fp32, "
                         "the reference; hydra-server defaults to auto)")
    ap.add_argument("--compile", action="store_true",
                    help="torch.compile the intent decoder first (warmed on the DLP plan), as hydra-server --compile")
    ap.add_argument("--no-tune-malloc", action="store_true",
                    help="keep glibc malloc's defaults instead of hydra-server's tuning (serving.malloc)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", metavar="FILE", help="also write the report as JSON to FILE")
    ap.add_argument("--progress", action="store_true", help="say on stderr which section runs")
    args = ap.parse_args(argv)
    names = [n.strip() for n in args.planners.split(",") if n.strip()]
    bad = [n for n in names if n not in PLANNERS]
    if bad or not names:
        ap.error(f"--planners: unknown planner(s) {', '.join(bad) or '(none given)'}: "
                 f"expected some of {', '.join(PLANNERS)}")
    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    bad = [s for s in sections if s not in SECTIONS]
    if bad or not sections:
        ap.error(f"--sections: unknown section(s) {', '.join(bad) or '(none given)'}: "
                 f"expected some of {', '.join(SECTIONS)}")
    repeats = args.repeats if args.repeats is not None else (1 if args.quick else 5)
    warmup = args.warmup if args.warmup is not None else 1
    if repeats < 1:
        ap.error("--repeats: expected an integer >= 1")
    if warmup < 0:
        ap.error("--warmup: expected an integer >= 0")
    for flag, v in (("--threads", args.threads), ("--grpc-repeats", args.grpc_repeats),
                    ("--concurrency-plans", args.concurrency_plans)):
        if v is not None and v < 1:
            ap.error(f"{flag}: expected an integer >= 1")
    robots = None
    if args.robots is not None:
        robots = _int_list(args.robots)
        if robots is None:
            ap.error("--robots: expected comma-separated integers >= 1")
    batches = [t if t == "R" else _int_list(t) for t in (t.strip() for t in args.batch_max_robots.split(",")) if t]
    if not batches or None in batches:
        ap.error("--batch-max-robots: expected comma-separated integers >= 1 (or R: batch_max_robots = R)")
    batches = [b if b == "R" else b[0] for b in batches]
    try:  # ServerConfig's own bounds, before anything runs
        from ..serving.config import ServerConfig

        for b in batches:
            for v in ((robots or [1, 2, 4, 8]) if b == "R" else [b]):
                ServerConfig(batch_max_robots=v, batch_window_ms=args.batch_window_ms)
    except ValueError as e:
        ap.error(str(e))
    try:
        resolve_device(args.device)
    except ModelLoadError as e:
        ap.error(str(e))
    malloc = None
    if not args.no_tune_malloc:  # as hydra-server runs (process-wide, so not undone at return)
        from ..serving.malloc import tune_malloc

        malloc = tune_malloc()
    threads_before = torch.get_num_threads()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    try:
        rep = run_bench(args.preset, args.device, repeats, names, args.seed, warmup, sections=sections,
                        quick=args.quick, grpc_repeats=args.grpc_repeats, robots=robots,
                        concurrency_plans=args.concurrency_plans, progress=args.progress, compile=args.compile,
                        precision=args.precision, batch_max_robots=batches, batch_window_ms=args.batch_window_ms)
    finally:  # main() is also called in-process (tests): leave torch as it was
        torch.set_num_threads(threads_before)
    rep["malloc_tuning"] = malloc
    print(format_report(rep))
    if args.json:
        write_json(args.json, rep)
    return 0


if __name__ == "__main__":
    sys.exit(main())
