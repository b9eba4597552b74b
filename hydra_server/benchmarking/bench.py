"""``hydra-bench``'s run (the command and its sections are described in :mod:`.cli`): one
random-weight model on one device, each section a function adding its part to the report dict.
"""

from __future__ import annotations

import os
import platform
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch

from ..model.loading import resolve_device
from ..planning.registry import PLANNERS, build_planner
from ..serving.worker import run_in_fresh_thread
from ..timing import percentile, sync
from .workloads import (
    PAPER_CANDIDATES,
    PAPER_HORIZON,
    PAPER_ITERATIONS,
    build_planners,
    random_history,
)

__all__ = ["DLP_SECTIONS", "SECTIONS", "STAGES", "run_bench"]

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

def _stages(model, planner, history, goal, dev, repeats: int, warmup: int, seed: int, probe) -> dict:
    """Median stage times over ``repeats`` probed plans (see :mod:`.call_timing`), each plan
    between two matmul probes (:mod:`.paired`): per plan its stage shares and the matmul rate
    around it, for the paired shares and rates (``paired``)."""
    from .call_timing import ModelProbe, dlp_stages
    from .paired import interleaved, spread

    gen = torch.Generator().manual_seed(seed)
    with ModelProbe(model) as model_calls:
        def plan():
            model_calls.reset()
            return planner.plan(history, goal, generator=gen), model_calls.calls
        pairs = interleaved(plan, probe, repeats, warmup)
    runs = [dlp_stages(p.value[1], p.t0, p.t1, p.value[0].iterations_done) for p in pairs]
    out = {name: {"ms": float(np.median([run[name]["ms"] for run in runs]))} for name in (*STAGES, "total")}
    for key in ("decoder_ms", "scoring_ms"):
        out["search"][key] = float(np.median([run["search"][key] for run in runs]))
    n_it = min(len(run["search"]["iterations"]) for run in runs)
    out["search"]["iterations"] = [
        {k: float(np.median([run["search"]["iterations"][i][k] for run in runs]))
         for k in ("ms", "decoder_ms", "scoring_ms")} for i in range(n_it)]
    # Per plan: each stage's share of that plan (and the search's decoder and scoring parts).
    parts = {name: [run[name]["ms"] for run in runs] for name in (*STAGES, "total")}
    parts.update({f"search.{k}": [run["search"][k] for run in runs] for k in ("decoder_ms", "scoring_ms")})
    totals = parts["total"]
    out["paired"] = {"matmul_gflops": [p.gflops for p in pairs], "ms": parts,
                     "share": {k: spread(v / t for v, t in zip(vs, totals)) for k, vs in parts.items() if k != "total"}}
    out["repeats"] = repeats
    return out


def _steady_vae(model, planner, history, goal, s: _Setup, stages: dict) -> dict:
    """The VAE stage of a Drive session at steady state: plans on a window sliding one new frame
    at a time, with a frame cache (planning.frame_cache) warmed by the first window; against the
    cold plans' VAE stage (``stages``), whose K frames were all encoded."""
    from dataclasses import replace

    from ..planning.frame_cache import FrameCache
    from .call_timing import ModelProbe, dlp_stages

    K, S = model.config.context_length, model.config.image_size
    g = torch.Generator().manual_seed(s.seed + 2)
    frames = torch.cat([history.images, torch.rand(s.repeats, 3, S, S, generator=g).to(history.images)])
    cache, gen, runs = FrameCache(), torch.Generator().manual_seed(s.seed), []
    with ModelProbe(model) as calls:
        for i in range(s.repeats + 1):  # the first window fills the cache
            calls.reset()
            sync(s.dev)
            t0 = time.perf_counter()
            plan = planner.plan(replace(history, images=frames[i:i + K]), goal, generator=gen, frame_cache=cache)
            sync(s.dev)
            if i:
                runs.append((dlp_stages(calls.calls, t0, time.perf_counter(), plan.iterations_done)["vae_encode"]["ms"],
                             plan.timing["vae_frames_encoded"]))
    ms = float(np.median([r[0] for r in runs]))
    cold = stages["vae_encode"]["ms"]
    return {"ms": ms, "frames_encoded": [r[1] for r in runs], "cold_ms": cold,
            "of_cold": ms / cold if cold > 0 else None, "context_length": K}


def _count_plan(model, planner, history, goal, seed: int) -> dict:
    """One DLP plan under the FLOP-counting probe: counted FLOPs per stage and in all; and the
    stock FlopCounterMode's total of the same plan (which misses CPU attention)."""
    from torch.utils.flop_counter import FlopCounterMode

    from .call_timing import ModelProbe, dlp_stages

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
    """Run the requested ``sections`` (see :mod:`.cli`); the report as a dict.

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
    from ..model.precision import autocast_context, resolve_precision

    if not (isinstance(repeats, int) and repeats >= 1):
        raise ValueError(f"repeats={repeats!r} is invalid: expected an integer >= 1")
    if not (isinstance(warmup, int) and warmup >= 0):
        raise ValueError(f"warmup={warmup!r} is invalid: expected an integer >= 0")
    bad = [s for s in sections if s not in SECTIONS]
    if bad:
        raise ValueError(f"sections: unknown section(s) {', '.join(bad)}: expected some of {', '.join(SECTIONS)}")
    dev = resolve_device(device)
    config = get_preset(preset)
    prec = resolve_precision(precision, dev)
    setup = _Setup(dev, prec, iterations, candidates, min(horizon, config.horizon), repeats, warmup, seed, quick,
                   progress)
    skipped = [s for s in sections if s in DLP_SECTIONS and "dlp" not in planners]
    todo = [s for s in sections if s not in skipped]
    t_run = time.perf_counter()
    rep: dict = {}

    def compute():
        with autocast_context(prec, dev)():  # thread-local: entered on the thread that computes
            return _in_process_sections(rep, setup, config, preset=preset, planners=planners, todo=todo,
                                        skipped=skipped, compile=compile, horizon_cap=horizon, matmul_n=matmul_n)

    model = run_in_fresh_thread(compute)
    if "grpc" in todo or "concurrency" in todo:
        _loopback_sections(rep, setup, model, config, todo, robots=robots, batch_max_robots=batch_max_robots,
                           batch_window_ms=batch_window_ms, grpc_repeats=grpc_repeats,
                           concurrency_plans=concurrency_plans)
    if "client" in todo:
        _client_section(rep, setup, config)
    rep["wall_s"] = time.perf_counter() - t_run
    return rep


@dataclass(frozen=True)
class _Setup:
    """What every section reads."""

    dev: torch.device
    prec: str         # the resolved precision: "fp32" or "bf16"
    iterations: int   # N of the plan timed
    candidates: int   # B
    h: int            # the plan horizon: the one asked for, capped at the preset's H
    repeats: int      # timed plans per planner and point
    warmup: int       # untimed plans first
    seed: int
    quick: bool       # the smoke run's smaller grids (run_bench)
    progress: bool    # say on stderr which section runs


def _in_process_sections(rep: dict, s: _Setup, config, *, preset: str, planners, todo: list, skipped: list,
                         compile: bool, horizon_cap: int, matmul_n: int | None):
    """Model build and the sections 1-4 (planners, stages, roofline, sweep) into ``rep``; the model.

    Run on their own thread, which ends before the loopback server's model worker starts: one
    OpenMP team at a time, as in hydra-server (see hydra_server.serving.worker); two would slow
    every plan on both."""
    from ..planning.frame_latents import batch_invariant
    from .flops import MatmulProbe

    model, history, goal = _inputs(config, s)
    rep.update(_run_info(model, s, preset=preset, todo=todo, skipped=skipped))
    with torch.inference_mode():  # as hydra-server does at start-up, not inside a timed plan
        rep["vae_batch_invariant"] = batch_invariant(model, s.dev)
    built, p50 = _planners_section(rep, s, model, history, goal, planners=planners, todo=todo, compile=compile)
    dlp = built.get("dlp")
    probe = None
    if "stages" in todo or "roofline" in todo:  # the matmul the stages and the roofline are paired with
        probe = MatmulProbe(s.dev, matmul_n or (512 if s.quick and s.dev.type == "cpu" else None),
                            torch.bfloat16 if s.prec == "bf16" else torch.float32, repeats=2 if s.quick else 3)
    if "stages" in todo:
        _log(s.progress, "stages")
        rep["stages"] = _stages(model, dlp, history, goal, s.dev, s.repeats, s.warmup, s.seed, probe)
        rep["stages"]["vae_encode_steady"] = _steady_vae(model, dlp, history, goal, s, rep["stages"])
    if "stages" in rep and "dlp" in p50:
        # What the probe's wrappers (and, on CUDA, its syncs) add to a plan.
        rep["stages"]["probe_overhead_ms"] = rep["stages"]["total"]["ms"] - p50["dlp"]
    if "roofline" in todo:  # before the sweep: it needs only a few plans and the matmul
        _roofline_section(rep, s, model, dlp, history, goal, p50, probe, horizon_cap=horizon_cap)
    if "sweep" in todo:
        rep["sweep"] = _sweep(model, history, goal, s.dev, base=(s.iterations, s.candidates, s.h),
                              grid=_sweep_grid(s, config.horizon), repeats=s.repeats,
                              warmup=0 if s.quick else s.warmup, seed=s.seed, progress=s.progress)
    return model


def _inputs(config, s: _Setup) -> tuple:
    """The model (random weights), a history with images, and a goal with a position and a
    (visible) goal view, so every cost term of every planner runs."""
    from ..model.hydra import HydraModel
    from ..planning.types import Goal

    torch.manual_seed(s.seed)
    model = HydraModel(config).to(s.dev).eval()
    g = torch.Generator().manual_seed(s.seed)
    history = random_history(config, s.dev, g, images=True)
    goal = Goal(position=[6.0, 1.0], latent=torch.randn(config.latent_channels, config.latent_size,
                                                        config.latent_size, generator=g), visible=True)
    return model, history, goal


def _run_info(model, s: _Setup, *, preset: str, todo: list, skipped: list) -> dict:
    """What ran where; called on the computing thread (the autocast state is per thread)."""
    dev = s.dev
    return {
        "preset": preset, "device": str(dev), "precision": s.prec,
        "autocast": torch.is_autocast_enabled(dev.type),  # what the sections really ran under
        "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else platform.processor() or "cpu",
        "torch": torch.__version__, "threads": torch.get_num_threads(),
        "trainable_parameters": model.trainable_parameters(),
        "iterations": s.iterations, "candidates": s.candidates, "horizon": s.h,
        "repeats": s.repeats, "warmup": s.warmup, "quick": s.quick, "sections": todo, "sections_skipped": skipped,
        "history": "images", "cpu_count": os.cpu_count(),
        # Other jobs on the machine: read the times against this (1-minute load average).
        "loadavg_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }


def _planners_section(rep: dict, s: _Setup, model, history, goal, *, planners, todo: list,
                      compile: bool) -> tuple[dict, dict]:
    """1. planners: the planners built (DLP alone where only later sections need it), compiled
    first with ``compile``, and timed when the section is asked for; (built, p50 ms per planner)."""
    times: dict[str, list[float]] = {}
    iters_done: dict[str, int] = {}
    built = {}
    if "planners" in todo or "dlp" in planners:
        built = build_planners(model, planners if "planners" in todo else ["dlp"], s.iterations, s.candidates, s.h)
    if compile:
        rep["compile"] = _compile(model, built, history, goal, s)
    if "planners" in todo:
        for name, planner in built.items():
            _log(s.progress, f"planner {name}")
            times[name], plan = _time_plans(planner, history, goal, s.dev, s.repeats, s.warmup, s.seed)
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
    return built, p50


def _compile(model, built: dict, history, goal, s: _Setup) -> dict:
    """torch.compile the intent decoder, warmed on the DLP plan; the report's ``compile`` entry."""
    from ..serving.compile import compile_decoder

    _log(s.progress, "compiling the intent decoder")
    cd = compile_decoder(model)
    t0 = time.perf_counter()
    if "dlp" in built:
        cd.warm(lambda: built["dlp"].plan(history, goal, generator=torch.Generator().manual_seed(s.seed)))
    return {"mode": cd.mode, "warm_s": time.perf_counter() - t0, "graphs": cd.graphs, "failed": cd.failed}


def _roofline_section(rep: dict, s: _Setup, model, dlp, history, goal, p50: dict, probe, *,
                      horizon_cap: int) -> None:
    """4. roofline: DLP's FLOPs over the matmul rate, against its p50 (timed here when the
    planners section did not run) and, paired, plan by plan between matmul probes (.paired); the
    stages get their FLOPs too when they ran."""
    from .decoder_ceiling import decoder_ceiling
    from .paired import interleaved, spread

    _log(s.progress, "roofline: FLOP count and matmul rate")
    roof = _roofline(model, dlp, history, goal, s.dev, s.seed, iterations=s.iterations, candidates=s.candidates,
                     horizon=s.h, horizon_cap=horizon_cap, image_goal=goal.visible and dlp.config.weights.img > 0,
                     matmul_n=probe.n, matmul_repeats=3 if s.quick else 5, matmul_dtype=probe.dtype)
    if "dlp" in p50:
        dlp_ms = p50["dlp"]
    else:  # the planners section was not run: time DLP here
        dlp_ms = percentile(_time_plans(dlp, history, goal, s.dev, s.repeats, s.warmup, s.seed)[0], 50)
    roof["plan_time_ms_p50"] = dlp_ms
    roof["roofline_ratio"] = dlp_ms / roof["roofline_ms"]
    roof["achieved_gflops"] = roof["flops"] / (dlp_ms * 1e6)
    _log(s.progress, "roofline: plans paired with matmul probes")
    gen = torch.Generator().manual_seed(s.seed)
    pairs = interleaved(lambda: dlp.plan(history, goal, generator=gen), probe, s.repeats, s.warmup)
    ratios = [p.ms / (roof["flops"] / (p.gflops * 1e9) * 1e3) for p in pairs]
    roof["paired"] = {"ratio": spread(ratios), "plan_ms": spread(p.ms for p in pairs),
                      "matmul_gflops": spread(p.gflops for p in pairs), "ratios": ratios,
                      "plans_ms": [p.ms for p in pairs], "matmuls_gflops": [p.gflops for p in pairs]}
    _log(s.progress, "roofline: the decoder's attention alone (.decoder_ceiling)")
    roof["decoder_ceiling"] = decoder_ceiling(model.config, s.candidates, s.h, probe, repeats=3 if s.quick else 7)
    rep["roofline"] = roof
    rep["roofline_ratio"] = roof["paired"]["ratio"]["median"]  # the measure that holds on a shared machine
    if "stages" in rep:
        _stage_flops(rep["stages"], roof, dlp)


def _stage_flops(stages: dict, roof: dict, dlp) -> None:
    """Per-stage FLOPs and rate against the measured matmul peak, into ``stages``; with the
    stages' paired runs also per plan against the rate around it (``pct_of_matmul_paired``)."""
    from .paired import spread

    paired = stages.get("paired")

    def pct_paired(flops: int, ms_runs: list[float]) -> dict | None:
        if paired is None or not flops or not all(ms > 0 for ms in ms_runs):
            return None
        return spread(100 * flops / (ms * 1e6) / g for ms, g in zip(ms_runs, paired["matmul_gflops"]))

    for name, comp in roof["components"].items():
        st = stages[name]
        st["flops"] = comp["analytic"]
        st["gflops"] = comp["analytic"] / (st["ms"] * 1e6) if st["ms"] > 0 else None
        st["pct_of_matmul"] = 100 * st["gflops"] / roof["matmul_gflops"] if st["gflops"] else None
        if paired is not None:
            st["pct_of_matmul_paired"] = pct_paired(comp["analytic"], paired["ms"][name])
    se = stages["search"]
    # Iteration 0 reuses the prior's decode: its only pass is the rollouts' pass for the image
    # terms (DLPConfig.safety_from="executed"); later iterations add Site 1's pass.
    per_iter = roof["analytic"]["search_decoder_per_iteration"]
    dec = roof["analytic"]["search_decoder_iteration0"] + per_iter * max(len(se["iterations"]) - 1, 0)
    se["decoder_flops"] = dec
    se["decoder_gflops"] = dec / (se["decoder_ms"] * 1e6) if se["decoder_ms"] > 0 else None
    se["decoder_pct_of_matmul"] = (100 * se["decoder_gflops"] / roof["matmul_gflops"]
                                   if se["decoder_gflops"] else None)
    if paired is not None:
        se["decoder_pct_of_matmul_paired"] = pct_paired(dec, paired["ms"]["search.decoder_ms"])


def _sweep_grid(s: _Setup, H: int) -> dict:
    """3. sweep: the B, N and h values around the plan timed (which is always among them), h <= H."""
    grid = ({"candidates": [6, s.candidates], "iterations": [1, s.iterations], "horizon": _horizon_grid(s.h, True)}
            if s.quick else
            {"candidates": [6, 18, 54], "iterations": [1, 3, 6], "horizon": _horizon_grid(s.h, False)})
    for axis, base_v in (("candidates", s.candidates), ("iterations", s.iterations), ("horizon", s.h)):
        grid[axis] = sorted({v for v in grid[axis] if v >= 1 and (axis != "horizon" or v <= H)} | {base_v})
    return grid


def _server_runs(robots, batch_max_robots, todo: list) -> list[tuple]:
    """(batch_max_robots, R levels) per loopback server: one per batching setting, and for "R" one
    per R with batch_max_robots = R; only the first when no concurrency rows are asked for."""
    runs = []
    for b in batch_max_robots or (1,):
        runs += [(R, (R,)) for R in robots] if b == "R" else [(b, robots)]
    return runs if "concurrency" in todo else runs[:1]


def _loopback_sections(rep: dict, s: _Setup, model, config, todo: list, *, robots, batch_max_robots,
                       batch_window_ms: float, grpc_repeats: int | None, concurrency_plans: int | None) -> None:
    """5./6. gRPC overhead (on the first server) and concurrency, on loopback servers."""
    from .rpc_floor import bare_grpc_floor, tcp_floor
    from .serving import LoopbackServer, concurrency, grpc_overhead

    robots = tuple(robots or ((1, 2) if s.quick else (1, 2, 4, 8)))
    for i, (batch, levels) in enumerate(_server_runs(robots, batch_max_robots, todo)):
        _log(s.progress, f"starting the loopback server (batch_max_robots={batch})")
        with LoopbackServer(model, max_queue=max(16, 2 * max(robots)), precision=s.prec, batch_max_robots=batch,
                            batch_window_ms=batch_window_ms) as server:
            if "grpc" in todo and i == 0:
                _log(s.progress, "grpc overhead")
                n = grpc_repeats or (3 if s.quick else max(20, s.repeats))
                rep["grpc"] = grpc_overhead(model, server, iterations=s.iterations, candidates=s.candidates,
                                            horizon=s.h, repeats=n, warmup=1 if s.quick else 2, seed=s.seed + 1,
                                            precision=s.prec)
                rep["grpc_overhead_ms_p50"] = rep["grpc"]["overhead_per_call_ms_p50"]
                # The host's own floors under it, idle as long as a plan takes (.rpc_floor).
                gap, idle_n = min(1.0, rep["grpc"]["grpc_ms_p50"] / 1e3), 3 if s.quick else 7
                rep["grpc"]["floors"] = {"bare_grpc": bare_grpc_floor(gap, after_idle=idle_n),
                                         "tcp": tcp_floor(gap, after_idle=idle_n)}
            if "concurrency" in todo:
                _log(s.progress, f"concurrency R in {levels}, batch_max_robots={batch}")
                rep.setdefault("concurrency", []).extend(
                    concurrency(server, robots=levels, plans=concurrency_plans or (4 if s.quick else 32),
                                iterations=s.iterations, candidates=s.candidates, horizon=s.h, config=config,
                                seed=s.seed + 1))
    if "R" in (batch_max_robots or ()):  # speed-ups of the per-R servers against the first unbatched row
        base = next((r["plans_per_s"] for r in rep.get("concurrency", []) if r["batch_max_robots"] == 1), None)
        for r in rep.get("concurrency", []):
            r["speedup_vs_first"] = r["plans_per_s"] / base if base else None


def _client_section(rep: dict, s: _Setup, config) -> None:
    """7. client: the robot-side cost of an observation and of a PlanRequest."""
    from .serving import client_cost

    _log(s.progress, "client cost")
    rep["client"] = client_cost(config, repeats=5 if s.quick else 50, iterations=s.iterations,
                                candidates=s.candidates, horizon=s.h)
