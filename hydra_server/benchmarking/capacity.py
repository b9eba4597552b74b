"""Capacity model: predicted plans per second and p95 plan latency of one hydra-server against the
number of robots R, for a device given by its matmul rate and memory bandwidth.

A prediction, not a measurement: ``deploy/README.md`` ("Sizing") uses it for GPUs nobody measured,
and ``hydra-bench --capacity --measure --compare bench.json`` checks it against the fleet rows
measured on the machine at hand. A model pass takes its roofline time plus its kernel launches
(E1, :func:`pass_time`); robots calling back to back follow Little's law (E3, :func:`closed_loop`);
robots planning at 4 Hz form a GI/D/1 queue under Kingman's approximation (E4, E5,
:func:`open_loop`), because their phases are independent, yet few robots arrive far more smoothly
than Poisson. The inputs, the equations E1-E5 and the byte estimates: docs/benchmarking.md §5.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, replace

from hydra_client.command import CommandParser, finite_float, non_negative_float, positive_float, positive_int, run_command

__all__ = ["Pass", "Device", "DEVICES", "pass_time", "batch_time", "closed_loop", "open_loop", "batch_fixed_point",
           "kingman_p95_wait", "plan_passes", "calibrate", "predict_table", "max_robots", "build_parser", "main"]

RATE_HZ = 4.0  # the control and model rate (docs/DESIGN.md §2)
P95_TAIL = 0.05


@dataclass(frozen=True)
class Pass:
    """One model pass of a plan: ``flops`` and ``act_bytes`` per robot, ``weight_bytes`` once per
    batch, ``count`` per plan, ``kernels`` launched per pass, ``kappa`` its calibrated fraction of
    roofline (1 = at the device's effective roofline)."""
    name: str
    flops: float
    weight_bytes: float
    act_bytes: float
    count: float = 1
    kernels: int = 0
    kappa: float = 1.0


@dataclass(frozen=True)
class Device:
    """Peak matmul rate (TFLOP/s) and bandwidth (GB/s), the efficiencies reached on them and the
    launch cost per kernel (us)."""
    name: str
    tflops: float
    gbps: float
    compute_efficiency: float = 0.5
    bandwidth_efficiency: float = 0.8
    launch_us: float = 10.0
    note: str = ""

    @property
    def rate(self) -> float:  # effective FLOP/s
        return self.tflops * 1e12 * self.compute_efficiency

    @property
    def bandwidth(self) -> float:  # effective B/s
        return self.gbps * 1e9 * self.bandwidth_efficiency


# Datasheet numbers: dense tensor-core bf16 (the datasheets' headline is twice this, with 2:4
# sparsity, which no model here uses) and fp32 without tensor cores (torch's default: no TF32 for
# matmuls). Efficiency 0.5 of dense peak: eager PyTorch transformer GEMMs of a few thousand
# tokens by 768 reach 40-60 % of it; 0.8 of bandwidth for streaming weights. Launch 10 us per
# kernel: eager PyTorch's per-op dispatch, which hides behind the GPU only when kernels are long.
DEVICES = {
    "a5000": {"bf16": Device("NVIDIA RTX A5000", 111.1, 768.0, note="datasheet: 222.2 TFLOPS tensor with sparsity, "
                                                                   "768 GB/s GDDR6"),
              "fp32": Device("NVIDIA RTX A5000 (fp32)", 27.8, 768.0, note="datasheet: 27.8 TFLOPS fp32")},
    "l4": {"bf16": Device("NVIDIA L4", 121.0, 300.0, note="datasheet: 242 TFLOPS bf16 with sparsity, 300 GB/s GDDR6"),
           "fp32": Device("NVIDIA L4 (fp32)", 30.3, 300.0, note="datasheet: 30.3 TFLOPS fp32")},
    "h100": {"bf16": Device("NVIDIA H100 SXM", 989.0, 3350.0, note="datasheet: 1979 TFLOPS bf16 with sparsity, "
                                                                  "3.35 TB/s HBM3"),
             "fp32": Device("NVIDIA H100 SXM (fp32)", 67.0, 3350.0, note="datasheet: 67 TFLOPS fp32")},
}


# --- the pure core ------------------------------------------------------------------------------

def pass_time(p: Pass, dev: Device, b: float = 1) -> float:
    """(E1) seconds of one pass over a batch of ``b`` robots."""
    compute = b * p.flops / dev.rate
    memory = (p.weight_bytes + b * p.act_bytes) / dev.bandwidth
    return max(compute, memory) / p.kappa + p.kernels * dev.launch_us * 1e-6


def batch_time(passes, dev: Device, b: float = 1, fixed_s: float = 0.0) -> float:
    """(E2) seconds of one batch of ``b`` plans on the model worker."""
    return sum(p.count * pass_time(p, dev, b) for p in passes) + b * fixed_s


def closed_loop(passes, dev: Device, R: int, batch_max: int = 1, fixed_s: float = 0.0,
                overhead_s: float = 0.0) -> dict:
    """(E3) R robots back to back: plans/s and the (deterministic, round-robin) latency."""
    b = min(batch_max, max(1, math.ceil(R / 2))) if batch_max > 1 else 1
    T = batch_time(passes, dev, b, fixed_s)
    X = min(b / T, R / (T + overhead_s))
    return {"robots": R, "batch_max_robots": batch_max, "batch": b, "batch_s": T, "plans_per_s": X,
            "latency_s_p50": R / X, "latency_s_p95": R / X}


def batch_fixed_point(passes, dev: Device, R: int, batch_max: int, fixed_s: float = 0.0, window_s: float = 0.0,
                      rate_hz: float = RATE_HZ, steps: int = 200) -> float:
    """(E4) the open-loop batch size: b = min(B_max, R, 1 + lambda (R-1) (w + T(b))), iterated
    from b = 1 (the right side grows with b, so the iteration climbs to the smallest fixed point)."""
    cap = min(batch_max, R)
    if cap <= 1:
        return 1.0
    b = 1.0
    for _ in range(steps):
        nb = min(cap, 1 + rate_hz * (R - 1) * (window_s + batch_time(passes, dev, b, fixed_s)))
        if abs(nb - b) < 1e-9:
            break
        b = nb
    return b


def kingman_p95_wait(rho: float, ca2: float, service_s: float) -> float:
    """(E5) the 95th percentile of the GI/D/1 wait: inf at rho >= 1, 0 when (almost) nobody waits."""
    if rho >= 1:
        return math.inf
    mean = rho / (1 - rho) * ca2 / 2 * service_s
    if rho <= P95_TAIL or mean <= 0:
        return 0.0
    return mean / rho * math.log(rho / P95_TAIL)


def open_loop(passes, dev: Device, R: int, batch_max: int = 1, fixed_s: float = 0.0, overhead_s: float = 0.0,
              window_s: float = 0.0, rate_hz: float = RATE_HZ) -> dict:
    """(E4)-(E5) R robots at ``rate_hz`` each: capacity, utilisation and p95 latency (inf when
    the offered load is at or over capacity)."""
    w = window_s if batch_max > 1 else 0.0
    b_star = min(batch_max, R)
    capacity = b_star / batch_time(passes, dev, b_star, fixed_s)
    offered = rate_hz * R
    b = batch_fixed_point(passes, dev, R, batch_max, fixed_s, w, rate_hz)
    T = batch_time(passes, dev, b, fixed_s)
    rho = offered * T / b
    saturated = offered >= capacity or rho >= 1
    wait = math.inf if saturated else kingman_p95_wait(rho, (1 - 1 / R) / b, T)
    return {"robots": R, "batch_max_robots": batch_max, "offered_per_s": offered, "capacity_per_s": capacity,
            "batch": b, "batch_s": T, "utilisation": rho, "saturated": saturated,
            "plans_per_s": min(offered, capacity),
            "latency_s_p95": math.inf if saturated else w + T + overhead_s + wait}


def max_robots(passes, dev: Device, batch_max: int = 1, fixed_s: float = 0.0, overhead_s: float = 0.0,
               window_s: float = 0.0, p95_budget_s: float = 0.25, rate_hz: float = RATE_HZ,
               limit: int = 1024) -> int:
    """The most robots at ``rate_hz`` with a finite p95 at or under ``p95_budget_s`` (0: not one)."""
    best = 0
    for R in range(1, limit + 1):
        row = open_loop(passes, dev, R, batch_max, fixed_s, overhead_s, window_s, rate_hz)
        if row["saturated"] or row["latency_s_p95"] > p95_budget_s:
            if R > best + 8:  # latency grows with R: a few past the first miss is enough
                break
            continue
        best = R
    return best


# --- the plan's passes --------------------------------------------------------------------------

def _vae_trace(config) -> tuple[int, int, int, int]:
    """(matmul FLOPs, output elements of its layers, encoder parameters, leaf modules) of one
    frame's VAE encode, on the meta device (no memory, no weights)."""
    import torch

    from ..model.hydra import HydraModel
    from .flops import counting

    with torch.device("meta"):
        model = HydraModel(config)
        ae = model.vae.autoencoder
        leaves = [m for m in ae.encoder.modules() if not list(m.children())] + [ae.quant_conv]
        outputs = [0]

        def hook(_m, _i, out):
            if isinstance(out, torch.Tensor):
                outputs[0] += out.numel()

        handles = [m.register_forward_hook(hook) for m in leaves]
        try:
            with counting() as fc:
                ae.encode(torch.zeros(1, 3, config.image_size, config.image_size))
        finally:
            for h in handles:
                h.remove()
        params = sum(p.numel() for p in ae.encoder.parameters()) + sum(p.numel() for p in ae.quant_conv.parameters())
    return int(fc.get_total_flops()), outputs[0], params, len(leaves)


def plan_passes(config, *, iterations: int = 3, candidates: int = 18, horizon: int | None = None,
                precision: str = "bf16", image_goal: bool = True, flow_decode: bool = False,
                vae: tuple | None = None) -> list[Pass]:
    """The passes of one DLP plan (N iterations x B candidates x h steps) of ``config``, in the
    order the planner runs them, with FLOPs from :mod:`.flops` (the same counts as hydra-bench's
    roofline) and byte estimates (docs/benchmarking.md §5). ``vae``: :func:`_vae_trace`'s tuple, to skip
    tracing again. ``flow_decode``: the winner is flow-decoded (DLPConfig ``execute="flow"``; the
    default executes it as scored, and the pass is there with count 0)."""
    from ..model.parameter_counts import describe
    from .flops import dlp_plan_flops, pointwise_flow_flops

    h = min(horizon or config.horizon, config.horizon)
    by = 2 if precision == "bf16" else 4
    comps = describe(config)["components"]
    vf, vout, vparams, vleaves = vae or _vae_trace(config)
    K, H, P, d, ff = config.context_length, config.horizon, config.tokens_per_frame, config.d_model, config.ff_dim
    an = dlp_plan_flops(config, iterations=iterations, candidates=candidates, horizon=h, image_goal=image_goal,
                        vae_flops=K * vf)
    enc_w = comps["encoder"] + comps["tokenizer"] + comps["prediction_tokens"]
    dec_w = comps["decoder"] + sum(comps[k] for k in ("image_projection", "pose_projection", "action_projection",
                                                      "pose_det_head", "action_det_head", "image_det_head"))

    def dec_act(batch):
        return by * 2 * config.decoder_layers * batch * h * P * (10 * d + ff)

    flow_w = comps["pose_flow_head"] + comps["action_flow_head"]
    flow_kernels = (config.nfe_pose * (6 * config.pose_flow_depth + 12)
                    + config.nfe_action * (6 * config.action_flow_depth + 12))
    dec_kernels = 16 * config.decoder_layers + 30
    return [
        Pass("vae_encode", K * vf, by * vparams, by * 2 * K * vout, 1, int(1.5 * vleaves)),
        Pass("history_encode", an["history_encode"], by * enc_w,
             by * 2 * config.encoder_layers * (K + H) * P * (7 * d + ff), 1, 10 * config.encoder_layers + 20),
        # The prior's pass and the rollout of iteration 0's candidates (which reuse it, Alg. 1).
        Pass("prior_decode", an["prior_decode"] + an["search"] - max(iterations - 1, 0) * an["search_per_iteration"],
             by * dec_w, dec_act(1), 1, dec_kernels),
        Pass("search", an["search_per_iteration"], by * dec_w, dec_act(candidates), max(iterations - 1, 0),
             dec_kernels + 20),
        # The winner's pose and action flow decode (h rows, NFE Euler steps each): tiny, launch-bound.
        Pass("flow_decode", pointwise_flow_flops(config, h, 3, config.pose_flow_depth, config.nfe_pose)
             + pointwise_flow_flops(config, h, 2, config.action_flow_depth, config.nfe_action), by * flow_w,
             by * 2 * h * 4 * config.flow_hidden, 1 if flow_decode else 0, flow_kernels),
    ]


STAGE_OF = {"vae_encode": "vae_encode", "history_encode": "history_encode", "prior_decode": "prior_decode",
            "search": "search", "flow_decode": "flow_decode"}


def calibrate(passes, dev: Device, stages: dict) -> tuple[list[Pass], float]:
    """Passes with kappa set so that (E1) at b = 1 gives the measured stage times (a hydra-bench
    ``stages`` section, ms), and the per-plan fixed work f in seconds: the plan's probed total less
    the passes (setup, scoring, finish). ``dev`` should carry the measured rates and no launch cost."""
    out = []
    passes_s = 0.0
    for p in passes:
        st = stages[STAGE_OF[p.name]]
        ms = st["decoder_ms"] if p.name == "search" else st["ms"]
        if p.count == 0 or ms <= 0:  # not run by this plan (flow decode of a winner executed as scored)
            out.append(replace(p, count=0, kernels=0))
            continue
        ideal = pass_time(replace(p, kappa=1.0, kernels=0), dev, 1)
        out.append(replace(p, kappa=ideal / (ms / 1e3 / p.count), kernels=0))
        passes_s += ms / 1e3
    fixed = max(0.0, stages["total"]["ms"] / 1e3 - passes_s - stages.get("probe_overhead_ms", 0.0) / 1e3)
    return out, fixed


def predict_table(passes, dev: Device, robots, batches, *, fixed_s: float, overhead_s: float, window_s: float,
                  rate_hz: float = RATE_HZ) -> list[dict]:
    """Closed- and open-loop predictions for every (batch setting, R)."""
    rows = []
    for bm in batches:
        for R in robots:
            cl = closed_loop(passes, dev, R, bm, fixed_s, overhead_s)
            ol = open_loop(passes, dev, R, bm, fixed_s, overhead_s, window_s, rate_hz)
            rows.append({"robots": R, "batch_max_robots": bm, "closed_plans_per_s": cl["plans_per_s"],
                         "closed_latency_ms": cl["latency_s_p95"] * 1e3, "open_capacity_per_s": ol["capacity_per_s"],
                         "open_offered_per_s": ol["offered_per_s"], "open_utilisation": ol["utilisation"],
                         "open_batch": ol["batch"], "open_latency_ms_p95": ol["latency_s_p95"] * 1e3,
                         "saturated": ol["saturated"]})
    return rows


# --- measuring this machine ---------------------------------------------------------------------

def measure_bandwidth(device: str = "cpu", mb: int = 256, repeats: int = 5) -> float:
    """Best-of-``repeats`` GB/s of one large tensor copy (bytes read + written)."""
    import time

    import torch

    from ..timing import sync

    dev = torch.device(device)
    n = mb * 2 ** 20 // 4
    a = torch.ones(n, device=dev)
    b = torch.empty_like(a)
    b.copy_(a)
    best = math.inf
    for _ in range(repeats):
        sync(dev)
        t0 = time.perf_counter()
        b.copy_(a)
        sync(dev)
        best = min(best, time.perf_counter() - t0)
    return 2 * n * 4 / best / 1e9


def _measured_device(rep: dict, gbps: float) -> Device:
    mm = rep["roofline"]["matmul"]
    return Device(f"measured {rep['device']} ({rep.get('device_name', '')})", mm["gflops"] / 1e3, gbps,
                  compute_efficiency=1.0, bandwidth_efficiency=1.0, launch_us=0.0,
                  note=f"matmul {mm['n']}^3 {mm['dtype']}, copy bandwidth")


# --- report and CLI -----------------------------------------------------------------------------

def _ms(x: float) -> str:
    return "unbounded" if not math.isfinite(x) else f"{x:.1f}"


def format_table(rows, measured=None) -> str:
    """The predictions; with ``measured`` (hydra-bench concurrency rows) the measurement beside them."""
    meas = {(r["robots"], r.get("batch_max_robots", 1)): r for r in (measured or [])}
    head = (f"{'R':>3}{'batch':>6}{'pred plans/s':>14}{'pred lat ms':>13}"
            + (f"{'meas plans/s':>14}{'meas p50':>10}{'meas p95':>10}{'meas batch':>12}" if meas else "")
            + f"{'4 Hz: load/s':>14}{'cap/s':>9}{'rho':>7}{'b':>6}{'p95 ms':>11}")
    lines = [head]
    for r in rows:
        line = (f"{r['robots']:>3}{r['batch_max_robots']:>6}{r['closed_plans_per_s']:>14.2f}"
                f"{r['closed_latency_ms']:>13.1f}")
        if meas:
            m = meas.get((r["robots"], r["batch_max_robots"]))
            if m:
                mb = m.get("mean_batch_robots")
                line += (f"{m['plans_per_s']:>14.2f}{m['latency_ms_p50']:>10.1f}{m['latency_ms_p95']:>10.1f}"
                         f"{(f'{mb:.2f}' if mb is not None else '-'):>12}")
            else:
                line += f"{'-':>14}{'-':>10}{'-':>10}{'-':>12}"
        line += (f"{r['open_offered_per_s']:>14.1f}{r['open_capacity_per_s']:>9.2f}"
                 f"{min(r['open_utilisation'], 99.99):>7.2f}{r['open_batch']:>6.2f}{_ms(r['open_latency_ms_p95']):>11}")
        lines.append(line)
    return "\n".join(lines)


_COMPARED = {"robots", "plans_per_s", "latency_ms_p50", "latency_ms_p95"}  # what format_table shows of a row


def _read_report(flag: str, path: str, keys) -> dict:
    """A hydra-bench --json report with ``keys``; ValueError naming ``flag`` and the file."""
    try:
        with open(path, encoding="utf-8") as f:
            report = json.load(f)
    except OSError as e:
        raise ValueError(f"{flag} {path}: {e.strerror or e}") from None
    except (ValueError, RecursionError) as e:  # JSONDecodeError, bad UTF-8, nesting
        raise ValueError(f"{flag} {path}: not JSON ({type(e).__name__}: {e})") from None
    missing = [k for k in keys if not isinstance(report, dict) or k not in report]
    if missing:
        raise ValueError(f"{flag} {path}: not a hydra-bench --json report with {', '.join(keys)} "
                         f"(no {', '.join(missing)})")
    return report


def build_parser() -> argparse.ArgumentParser:
    ap = CommandParser(prog="hydra-bench --capacity",
                                 description="Predicted plans/s and p95 latency against robots R "
                                             "(docs/benchmarking.md, section 5, has the equations).")
    ap.add_argument("--preset", default="paper", choices=["tiny", "small", "paper"])
    ap.add_argument("--precision", default="bf16", choices=["fp32", "bf16"])
    ap.add_argument("--iterations", type=positive_int, default=3)
    ap.add_argument("--candidates", type=positive_int, default=18)
    ap.add_argument("--horizon", type=positive_int, default=None, help="plan horizon h (default the preset's H)")
    ap.add_argument("--execute", default="scored", choices=["scored", "flow"],
                    help="DLPConfig.execute: flow adds the winner's flow decode pass (default scored)")
    ap.add_argument("--device-preset", choices=sorted(DEVICES), default=None,
                    help="a GPU's datasheet rate and bandwidth (bf16 dense tensor or fp32, by --precision)")
    ap.add_argument("--device-tflops", type=positive_float, default=None, help="peak matmul TFLOP/s (over the preset's)")
    ap.add_argument("--device-gbps", type=positive_float, default=None, help="memory bandwidth GB/s (over the preset's)")
    ap.add_argument("--efficiency", type=finite_float(0, 1, lo_open=True), default=None, help="fraction of the peak matmul rate reached "
                                                                    "(default 0.5)")
    ap.add_argument("--launch-us", type=non_negative_float, default=None, help="launch cost per kernel, us (default 10)")
    ap.add_argument("--measure", action="store_true",
                    help="measure this machine instead (hydra-bench stages + roofline on --measure-device, "
                         "copy bandwidth) and calibrate every pass to its measured time")
    ap.add_argument("--measure-device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--measured", metavar="FILE", help="a hydra-bench --json report with stages and roofline "
                                                       "(instead of measuring now)")
    ap.add_argument("--measured-gbps", type=positive_float, default=None, help="with --measured: this machine's bandwidth")
    ap.add_argument("--compare", metavar="FILE", help="a hydra-bench --json report with concurrency rows: "
                                                      "printed beside the prediction")
    ap.add_argument("--robots", default="1,2,4,8")
    ap.add_argument("--batch-max-robots", default="1,8")
    ap.add_argument("--batch-window-ms", type=finite_float(0, 1000), default=2.0)
    ap.add_argument("--fixed-ms", type=non_negative_float, default=None,
                    help="per-plan work on the model worker that does not batch (default 5 on a device preset; "
                         "measured with --measure)")
    ap.add_argument("--overhead-ms", type=non_negative_float, default=5.0,
                    help="per-plan time off the model worker: RPC, JPEG decode (default 5)")
    ap.add_argument("--rate-hz", type=positive_float, default=RATE_HZ)
    ap.add_argument("--p95-budget-ms", type=positive_float, default=250.0,
                    help="a robot is served when its p95 plan latency is within this (default 250 = one 4 Hz period)")
    ap.add_argument("--json", metavar="FILE")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    from .cli_common import int_list, write_json

    robots, batches = int_list(args.robots), int_list(args.batch_max_robots)
    if robots is None or batches is None:
        ap.error("--robots / --batch-max-robots: expected comma-separated integers >= 1")
    from ..model.config import get_preset

    config = get_preset(args.preset)
    rep: dict = {"preset": args.preset, "precision": args.precision, "iterations": args.iterations,
                 "candidates": args.candidates, "horizon": min(args.horizon or config.horizon, config.horizon)}
    passes = plan_passes(config, iterations=args.iterations, candidates=args.candidates, horizon=args.horizon,
                         precision=args.precision, flow_decode=args.execute == "flow")
    if args.measure or args.measured:
        if args.measured:
            bench = _read_report("--measured", args.measured, ("preset", "device", "stages", "roofline"))
            gbps = args.measured_gbps or bench.get("bandwidth_gbps") or measure_bandwidth(bench.get("device", "cpu"))
        else:
            from .bench import run_bench

            bench = run_bench(args.preset, args.measure_device, 3, ["dlp"], sections=["stages", "roofline"],
                              iterations=args.iterations, candidates=args.candidates,
                              horizon=args.horizon or config.horizon, precision=args.precision)
            gbps = measure_bandwidth(args.measure_device)
        if bench.get("preset") != args.preset:
            ap.error(f"--measured: a {bench.get('preset')} report, not {args.preset}")
        try:
            dev = _measured_device(bench, gbps)
            passes, fixed_s = calibrate(passes, dev, bench["stages"])
            rep["measured"] = {"stages_ms": {k: v["ms"] for k, v in bench["stages"].items() if isinstance(v, dict)
                                             and "ms" in v}, "matmul_gflops": bench["roofline"]["matmul_gflops"],
                               "bandwidth_gbps": gbps, "loadavg_1m": bench.get("loadavg_1m")}
        except (KeyError, TypeError, ValueError, ZeroDivisionError) as e:
            if not args.measured:  # this run's own measurement: a bug, reported as one
                raise
            raise ValueError(f"--measured {args.measured}: the report lacks what calibration needs "
                             f"({type(e).__name__}: {e}); expected hydra-bench --json with stages and roofline") from None
        if args.fixed_ms is not None:
            fixed_s = args.fixed_ms / 1e3
    else:
        if args.device_preset is None and (args.device_tflops is None or args.device_gbps is None):
            ap.error("give --device-preset, or both --device-tflops and --device-gbps, or --measure/--measured")
        dev = DEVICES[args.device_preset][args.precision] if args.device_preset else Device("custom", 0, 0)
        dev = replace(dev, tflops=args.device_tflops or dev.tflops, gbps=args.device_gbps or dev.gbps)
        fixed_s = (args.fixed_ms if args.fixed_ms is not None else 5.0) / 1e3
    if args.efficiency is not None:
        dev = replace(dev, compute_efficiency=args.efficiency)
    if args.launch_us is not None:
        dev = replace(dev, launch_us=args.launch_us)
    overhead_s, window_s = args.overhead_ms / 1e3, args.batch_window_ms / 1e3
    rows = predict_table(passes, dev, robots, batches, fixed_s=fixed_s, overhead_s=overhead_s, window_s=window_s,
                         rate_hz=args.rate_hz)
    fleet = {bm: max_robots(passes, dev, bm, fixed_s, overhead_s, window_s, args.p95_budget_ms / 1e3, args.rate_hz)
             for bm in batches}
    measured_rows = None
    if args.compare:
        measured_rows = _read_report("--compare", args.compare, ("concurrency",))["concurrency"] or []
        if not (isinstance(measured_rows, list) and all(isinstance(r, dict) and _COMPARED <= r.keys()
                                                         for r in measured_rows)):
            raise ValueError(f"--compare {args.compare}: its concurrency rows lack {', '.join(sorted(_COMPARED))}")
    plan_s = batch_time(passes, dev, 1, fixed_s)
    rep.update({"device": {"name": dev.name, "tflops": dev.tflops, "gbps": dev.gbps,
                           "compute_efficiency": dev.compute_efficiency,
                           "bandwidth_efficiency": dev.bandwidth_efficiency, "launch_us": dev.launch_us,
                           "note": dev.note},
                "passes": [{"name": p.name, "flops": p.flops, "weight_bytes": p.weight_bytes,
                            "act_bytes": p.act_bytes, "count": p.count, "kernels": p.kernels, "kappa": p.kappa,
                            "ms_at_1": pass_time(p, dev, 1) * 1e3,
                            "bound": ("compute" if p.flops / dev.rate >= (p.weight_bytes + p.act_bytes)
                                      / dev.bandwidth else "bandwidth")} for p in passes],
                "fixed_ms": fixed_s * 1e3, "overhead_ms": overhead_s * 1e3, "batch_window_ms": args.batch_window_ms,
                "plan_ms": plan_s * 1e3, "rate_hz": args.rate_hz, "p95_budget_ms": args.p95_budget_ms,
                "rows": rows, "max_robots": fleet, "compare": measured_rows})
    print(f"capacity model (a prediction): preset={args.preset} {args.precision}, N={args.iterations} "
          f"B={args.candidates} h={rep['horizon']} on {dev.name}: {dev.tflops:.3g} TFLOP/s x "
          f"{dev.compute_efficiency:g}, {dev.gbps:.4g} GB/s x {dev.bandwidth_efficiency:g}, launch {dev.launch_us:g} us")
    for p in rep["passes"]:
        print(f"  {p['name']:<15} x{p['count']:<3g} {p['flops'] / 1e9:>10.2f} GFLOP {p['weight_bytes'] / 1e6:>8.1f} MB "
              f"weights {p['act_bytes'] / 1e6:>9.1f} MB act  {p['ms_at_1']:>8.2f} ms ({p['bound']}-bound"
              + (f", {100 * p['kappa']:.0f} % of roofline measured" if p["kappa"] != 1.0 else "") + ")")
    print(f"  fixed per plan {fixed_s * 1e3:.1f} ms on the worker, {overhead_s * 1e3:.1f} ms off it; "
          f"one plan {plan_s * 1e3:.1f} ms")
    print("closed loop = R robots back to back (E3); 4 Hz = R robots at the control rate (E4, E5)")
    print(format_table(rows, measured_rows))
    for bm, n in fleet.items():
        print(f"robots served at {args.rate_hz:g} Hz with p95 <= {args.p95_budget_ms:g} ms, batch_max_robots={bm}: {n}")
    if args.json:
        write_json(args.json, rep)
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main, prog="hydra-bench --capacity"))
