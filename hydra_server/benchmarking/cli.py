"""``hydra-bench``: where a plan's time goes, measured against the paper and the hardware limit.

One run, on one random-weight model (plan time depends on the architecture, not the weights) and
one device, with the planners the server builds (:mod:`.workloads`), so it measures what the
server runs. Sections: planners, stages (:mod:`.call_timing`), sweep, roofline (:mod:`.flops`),
grpc and concurrency (:mod:`.serving`), client; ``--sections`` runs a subset. ``--capacity`` runs
the capacity model (:mod:`.capacity`, its own flags) instead. Each section and example commands:
docs/benchmarking.md §1.

    hydra-bench --preset small --repeats 5 --json bench.json
"""

from __future__ import annotations

import argparse
import sys

import torch

from hydra_client.command import CommandParser, finite_float, int_in, non_negative_int, positive_int, run_command, seed

from ..model.loading import ModelLoadError, resolve_device
from ..planning.registry import PLANNERS
from .bench import SECTIONS, STAGES, run_bench
from .cli_common import int_list, write_json

__all__ = ["SECTIONS", "build_parser", "cli", "format_report", "main", "run_bench"]

MAX_THREADS = 1024  # torch intra-op threads: more than any machine has cores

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
        lines += _stage_lines(st)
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
                  f"stock FlopCounterMode: {_g(rf['flops_counted_stock'])}FLOP (no CPU attention, no direct oneDNN convolutions)",
                  f"matmul {rf['matmul']['n']}^3 {rf['matmul']['dtype']}: {rf['matmul_gflops']:.1f} GFLOP/s -> roofline "
                  f"{rf['roofline_ms']:.3f} ms; plan p50 {rf['plan_time_ms_p50']:.1f} ms = "
                  f"{rf['roofline_ratio']:.1f}x roofline ({rf['achieved_gflops']:.2f} GFLOP/s achieved)",
                  f"(paper preset at N={rep['iterations']} B={rep['candidates']} h={rf['paper_horizon']}: "
                  f"{_g(rf['paper_model_flops'])}FLOP without the VAE = "
                  f"{rf['paper_model_flops'] / (rf['matmul_gflops'] * 1e9):.3g} s at this matmul rate)"]
        pr = rf.get("paired")
        if pr:
            r, g = pr["ratio"], pr["matmul_gflops"]
            lines.append(f"paired ({r['n']} plans, each between two matmul probes): {r['median']:.2f}x roofline "
                         f"median, IQR {r['q25']:.2f}-{r['q75']:.2f}x, range {r['min']:.2f}-{r['max']:.2f}x; "
                         f"matmul {g['median']:.1f} GFLOP/s median ({g['min']:.1f}-{g['max']:.1f})")
        dc = rf.get("decoder_ceiling")
        if dc:
            a = dc["attention_of_matmul"]
            lines.append(f"decoder ceiling: attention alone (head dim {dc['head_dim']}, the pass's shapes) runs at "
                         f"{100 * a['median']:.1f} % of the matmul rate (IQR {100 * a['q25']:.1f}-{100 * a['q75']:.1f}) "
                         f"and is {100 * dc['attention_share_of_pass_flops']:.1f} % of a pass's FLOPs: with every "
                         f"other FLOP at the matmul rate and nothing else taking time, a pass reaches at most "
                         f"{100 * dc['pass_ceiling_of_matmul']:.1f} %")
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
        fl = gr.get("floors")
        if fl:
            b, t = fl["bare_grpc"], fl["tcp"]
            lines.append(f"host floors       p50 {b['back_to_back_ms_p50']:8.2f} ms back to back, "
                         f"{b['after_idle_ms_p50']:.2f} ms after idling (an empty Check on a bare grpc.aio server); "
                         f"TCP echo {t['back_to_back_ms_p50']:.3f} / {t['after_idle_ms_p50']:.3f} ms")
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


def _stage_lines(st: dict) -> list[str]:
    """The DLP stage table: median ms; median and IQR of the per-plan shares; % of the matmul rate,
    per plan against the probes around it (.paired; the single probe's where not paired)."""
    total = st["total"]["ms"]
    share = st.get("paired", {}).get("share", {})
    lines = ["", "== DLP stages (probed model calls; median of repeats; share IQR and % matmul paired per plan)",
             f"{'stage':<22}{'ms':>9}{'share':>8}{'IQR':>13}{'FLOPs':>11}{'GFLOP/s':>10}{'% matmul':>10}{'IQR':>13}"]

    def iqr(d: dict | None, scale: float = 1.0) -> str:
        return f"{scale * d['q25']:.1f}-{scale * d['q75']:.1f}" if d else "-"

    def row(label, s, ms, key):
        fl, gf = s.get("flops"), s.get("gflops")
        pp = s.get("pct_of_matmul_paired")
        pct = pp["median"] if pp else s.get("pct_of_matmul")
        part = 100 * (share[key]["median"] if key in share else ms / total)
        lines.append(f"{label:<22}{ms:>9.2f}{part:>7.1f}%{iqr(share.get(key), 100):>13}"
                     f"{(_g(fl) if fl is not None else '-'):>11}{(f'{gf:.2f}' if gf else '-'):>10}"
                     f"{(f'{pct:.1f}' if pct else '-'):>10}{iqr(pp):>13}")
    for name in STAGES:
        row(name, st[name], st[name]["ms"], name)
        if name == "search":
            se = st["search"]
            row("  decoder passes", {"flops": se.get("decoder_flops"), "gflops": se.get("decoder_gflops"),
                                     "pct_of_matmul": se.get("decoder_pct_of_matmul"),
                                     "pct_of_matmul_paired": se.get("decoder_pct_of_matmul_paired")},
                se["decoder_ms"], "search.decoder_ms")
            row("  scoring", {}, se["scoring_ms"], "search.scoring_ms")
            for i, it in enumerate(se["iterations"]):
                lines.append(f"{f'  iteration {i}':<22}{it['ms']:>9.2f}   (decoder {it['decoder_ms']:.2f}, "
                             f"scoring {it['scoring_ms']:.2f})")
    lines.append(f"{'total':<22}{total:>9.2f}" + (f"   (unprobed p50 {total - st['probe_overhead_ms']:.2f})"
                                                  if "probe_overhead_ms" in st else ""))
    sv = st.get("vae_encode_steady")
    if sv and sv["of_cold"] is not None:
        lines.append(f"vae_encode at a Drive session's steady state (window sliding one frame, frame cache): "
                     f"{sv['ms']:.2f} ms = {sv['of_cold']:.2f} of the cold plan's = {sv['of_cold'] * sv['context_length']:.2f}/K")
    return lines


def build_parser() -> argparse.ArgumentParser:
    ap = CommandParser(prog="hydra-bench", description=__doc__.splitlines()[0])
    ap.add_argument("--capacity", action="store_true",
                    help="predict plans/s and p95 latency against the number of robots for a device instead "
                         "(its own flags: hydra-bench --capacity --help)")
    ap.add_argument("--preset", default="tiny", choices=["tiny", "small", "paper"],
                    help="model preset (random weights); paper needs a GPU to finish in reasonable time")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--repeats", type=positive_int, default=None, help="timed plans per planner and point (default 5; "
                                                                  "1 with --quick)")
    ap.add_argument("--warmup", type=non_negative_int, default=None, help="untimed plans first (default 1)")
    ap.add_argument("--planners", default=",".join(PLANNERS),
                    help="comma-separated subset of dlp,cem,mppi (default all)")
    ap.add_argument("--sections", default=",".join(SECTIONS),
                    help=f"comma-separated subset of {','.join(SECTIONS)} (default all)")
    ap.add_argument("--quick", action="store_true",
                    help="reduced run for smoke tests: 1 repeat, 2x2x2 sweep, R in 1,2, few plans")
    ap.add_argument("--threads", type=int_in(1, MAX_THREADS), default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--grpc-repeats", type=positive_int, default=None, help="interleaved gRPC/in-process pairs (default 20)")
    ap.add_argument("--robots", default=None, help="comma-separated R values for the concurrency rows "
                                                   "(default 1,2,4,8)")
    ap.add_argument("--concurrency-plans", type=positive_int, default=None, help="plans per R level (default 32)")
    ap.add_argument("--batch-max-robots", default="1",
                    help="comma-separated hydra-server --batch-max-robots settings: the concurrency rows once per "
                         "setting, each on its own server; R = a server per R with that many (default 1 = no "
                         "cross-robot batching)")
    ap.add_argument("--batch-window-ms", type=finite_float(0, 1000), default=2.0,
                    help="hydra-server --batch-window-ms for the batched settings (default 2)")
    ap.add_argument("--precision", default="fp32", choices=("auto", "fp32", "bf16"),
                    help="model arithmetic for every section, as hydra-server --precision (default fp32, "
                         "the reference; hydra-server defaults to auto)")
    ap.add_argument("--compile", action="store_true",
                    help="torch.compile the intent decoder first (warmed on the DLP plan), as hydra-server --compile")
    ap.add_argument("--no-tune-malloc", action="store_true",
                    help="keep glibc malloc's defaults instead of hydra-server's tuning (serving.malloc)")
    ap.add_argument("--seed", type=seed, default=0)
    ap.add_argument("--json", metavar="FILE", help="also write the report as JSON to FILE")
    ap.add_argument("--progress", action="store_true", help="say on stderr which section runs")
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--capacity" in argv:  # the capacity model has its own flags (.capacity)
        from .capacity import main as capacity_main

        return capacity_main([a for a in argv if a != "--capacity"])
    ap = build_parser()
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
    robots = None
    if args.robots is not None:
        robots = int_list(args.robots)
        if robots is None:
            ap.error("--robots: expected comma-separated integers >= 1")
    batches = [t if t == "R" else int_list(t) for t in (t.strip() for t in args.batch_max_robots.split(",")) if t]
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


def cli() -> int:
    """The ``hydra-bench`` console script: :func:`main` inside :func:`hydra_client.command.run_command`."""
    return run_command(main, prog="hydra-bench")


if __name__ == "__main__":
    sys.exit(cli())
