"""One prepared command for a GPU machine: tests, hydra-bench, the batched fleet, torchrun training, in 8 minutes.

    python benchmarks/gpu_check.py --out gpu_check/            # on the GPU machine (CUDA)
    python benchmarks/gpu_check.py --device cpu --quick --out /tmp/gc   # dry run, about 1 min on 2 cores

Steps, in this order (each a subprocess with its own timeout, so a hang costs only its step):

1. **tests**: ``pytest -m gpu`` (tests/test_gpu.py and anything else marked ``gpu``; without CUDA
   they skip, and the step says so).
2. **bench**: ``hydra-bench --sections planners,stages,roofline --planners dlp`` for the small and
   paper presets in fp32 and bf16, eager first, then the same four with ``--compile`` (compiling
   costs warm-up time, so those go last and are the first to fall to the budget).
3. **fleet**: ``hydra-bench --sections concurrency`` on the paper preset in bf16 with R = 1, 2, 4,
   8, 16 robots, once unbatched (one server, ``--batch-max-robots 1``) and once with a server per
   R at ``batch_max_robots = R`` (``--batch-max-robots R``), two runs; mean batch size where the server
   reports ``hydra_batch_robots``. Runs after the eager benches and before the compiled ones.
4. **train**: ``torchrun --standalone --nproc-per-node 1 --no-python hydra-train`` on the tiny preset
   and a small synthetic dataset (a VAE fit, then a few steps, ``--resume auto``): NCCL on one GPU,
   where CUDA is (on a CPU it is not run, and a note says so). Runs after the fleet.
5. **report**: ``gpu_check.json`` (every step's output, its command, its wall time, what was
   skipped and why) and ``gpu_check.md`` (the tables) under ``--out``.

A global budget (``--budget-s``, default 480 s) is kept: a step starts only if its estimated
minimum fits in what is left, and gets at most what is left as its timeout; a step that does not
fit is skipped with a note in both files. ``--quick`` (the CPU dry run) benches the tiny preset
only, keeps one repeat, measures R = 1, 2 and compiles only one run.

Imports only the standard library at module level; the steps run the project's own commands
(torch, numpy, grpcio and the project) in subprocesses.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# The top-level keys of gpu_check.json.
REPORT_KEYS = ("meta", "tests", "bench", "fleet", "train", "skipped", "notes")
# The torchrun training run: tiny preset, this many optimizer steps after a VAE fit of TRAIN_VAE_STEPS.
TRAIN_STEPS, TRAIN_VAE_STEPS = 20, 10


class Budget:
    """Seconds left of the global budget, with a reserve kept for writing the report."""

    def __init__(self, total_s: float, reserve_s: float = 10.0):
        self.t0, self.total, self.reserve = time.monotonic(), total_s, reserve_s

    def left(self) -> float:
        return self.total - self.reserve - (time.monotonic() - self.t0)

    def elapsed(self) -> float:
        return time.monotonic() - self.t0


def _run(cmd: list[str], timeout_s: float, log) -> dict:
    """``cmd`` with a timeout; its return code, wall time and the tail of its output."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    log(f"$ {' '.join(cmd)}  (timeout {timeout_s:.0f} s)")
    t0 = time.monotonic()
    try:
        p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=max(1.0, timeout_s))
        rc, out = p.returncode, p.stdout + p.stderr
    except subprocess.TimeoutExpired as e:
        rc = None
        out = ((e.stdout or b"").decode(errors="replace") if isinstance(e.stdout, bytes) else (e.stdout or "")) + \
              ((e.stderr or b"").decode(errors="replace") if isinstance(e.stderr, bytes) else (e.stderr or ""))
    return {"cmd": cmd, "rc": rc, "timed_out": rc is None, "wall_s": time.monotonic() - t0, "output_tail": out[-3000:]}


def _bench_cmd(args, preset: str, precision: str, compile_: bool, json_path: Path, quick: bool) -> list[str]:
    cmd = [sys.executable, "-m", "hydra_server.benchmarking.cli", "--preset", preset, "--device", args.device,
           "--precision", precision, "--sections", "planners,stages,roofline", "--planners", "dlp",
           "--repeats", "1" if quick else str(args.repeats), "--json", str(json_path)]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    return cmd + (["--compile"] if compile_ else [])


def _bench_row(rep: dict) -> dict:
    st = rep.get("stages") or {}
    rf = rep.get("roofline") or {}
    cp = rep.get("compile") or {}
    return {"dlp_ms_p50": (rep.get("plan_time_ms_p50") or {}).get("dlp"),
            "dlp_ms_p95": (rep.get("plan_time_ms_p95") or {}).get("dlp"),
            "stages_ms": {k: v["ms"] for k, v in st.items() if isinstance(v, dict) and "ms" in v},
            "matmul_tflops": rf["matmul_gflops"] / 1e3 if rf.get("matmul_gflops") else None,
            "plan_tflop": rf["flops"] / 1e12 if rf.get("flops") else None,
            "roofline_ratio": rep.get("roofline_ratio"), "device_name": rep.get("device_name"),
            "compile_graphs": cp.get("graphs"), "compile_failed": cp.get("failed"), "compile_warm_s": cp.get("warm_s")}


def _train_cmd(data: Path, out: Path, device: str) -> list[str]:
    """torchrun on one GPU running hydra-train (the console script beside this Python, else the module)."""
    script = Path(sys.executable).parent / "hydra-train"
    program = [str(script)] if script.exists() else [sys.executable, "-m", "hydra_server.training.cli"]
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "1", "--no-python",
            *program, "--data", str(data), "--preset", "tiny", "--out", str(out), "--steps", str(TRAIN_STEPS),
            "--vae-steps", str(TRAIN_VAE_STEPS), "--device", device, "--resume", "auto", "--val-every",
            str(TRAIN_STEPS), "--no-progress"]


def _train_run(args, out: Path, budget: Budget, log) -> dict:
    """Synthetic data, then the torchrun run; what its log says (the global batch, the speed)."""
    data, ckpt = (out / "train_data").resolve(), (out / "train_tiny.safetensors").resolve()  # (the runs start in ROOT)
    code = ("import sys; from hydra_server.training.synthetic import write_synthetic_gnm; "
            "write_synthetic_gnm(sys.argv[1], n_trajectories=8, length=40)")
    make = _run([sys.executable, "-c", code, str(data)], min(60.0, budget.left()), log)
    if make["rc"] != 0:
        return {"cmd": make["cmd"], "rc": make["rc"], "timed_out": make["timed_out"], "wall_s": make["wall_s"],
                "output_tail": make["output_tail"]}
    r = _run(_train_cmd(data, ckpt, args.device), min(args.step_timeout_s, budget.left()), log)
    row = {k: r[k] for k in ("cmd", "rc", "timed_out", "wall_s")}
    meta = _safetensors_metadata(ckpt) if ckpt.exists() else {}
    speed = re.search(r"\(\d+ steps this run, ([\d.]+) steps/s", r["output_tail"])
    row.update({"checkpoint": bool(meta), "steps": int(meta["steps"]) if "steps" in meta else None,
                "global_batch": int(meta["global_batch"]) if "global_batch" in meta else None,
                "world_size": int(meta["world_size"]) if "world_size" in meta else None,
                "steps_per_s": float(speed.group(1)) if speed else None})
    if r["rc"] != 0 or not meta:
        row["output_tail"] = r["output_tail"]
    return row


def _safetensors_metadata(path: Path) -> dict:
    """A safetensors file's string metadata (its header: an 8-byte little-endian length, then JSON)."""
    with open(path, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        return json.loads(f.read(n)).get("__metadata__") or {}


def _pytest_counts(text: str) -> dict:
    return {k: int(n) for n, k in re.findall(r"(\d+) (passed|failed|skipped|errors?|deselected)", text)}


def run_check(args) -> dict:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    budget = Budget(args.budget_s)
    quick = args.quick
    log = (lambda msg: print(f"[gpu_check {budget.elapsed():6.1f}s] {msg}", file=sys.stderr, flush=True))
    rep: dict = {"meta": {"device": args.device, "quick": quick, "budget_s": args.budget_s, "python": sys.version,
                          "platform": platform.platform(), "started": time.strftime("%Y-%m-%dT%H:%M:%SZ",
                                                                                      time.gmtime()),
                          "loadavg_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None},
                 "tests": None, "bench": [], "fleet": None, "train": None, "skipped": [], "notes": []}

    def fits(name: str, need_s: float) -> bool:
        if budget.left() >= need_s:
            return True
        rep["skipped"].append({"step": name, "why": f"budget: {budget.left():.0f} s left, needs about {need_s:.0f} s"})
        log(f"skip {name}: out of budget")
        return False

    # 1. tests marked gpu
    if "tests" in args.steps and fits("tests", 20):
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "gpu", *args.tests]
        r = _run(cmd, min(args.tests_timeout_s, budget.left()), log)
        r["counts"] = _pytest_counts(r["output_tail"])
        rep["tests"] = r
        if not args.device.startswith("cuda"):
            rep["notes"].append("tests: no CUDA device asked for; the gpu tests skip without one")

    # 2. hydra-bench: eager runs first, compiled last
    presets = args.presets or (["tiny"] if quick else ["small", "paper"])
    runs = [(p, prec, False) for p in presets for prec in args.precisions]
    if not args.no_compile:
        runs += ([(presets[0], args.precisions[0], True)] if quick else
                 [(p, prec, True) for p in presets for prec in args.precisions])
    eager, compiled = [r for r in runs if not r[2]], [r for r in runs if r[2]]

    def bench(batch):
        for preset, prec, comp in batch:
            name = f"bench {preset} {prec}{' compile' if comp else ''}"
            need = (45 if comp else 15) * (3 if preset == "paper" and not args.device.startswith("cuda") else 1)
            if "bench" not in args.steps or not fits(name, need):
                continue
            path = out / f"bench_{preset}_{prec}{'_compile' if comp else ''}.json"
            r = _run(_bench_cmd(args, preset, prec, comp, path, quick), min(args.step_timeout_s, budget.left()), log)
            row = {"preset": preset, "precision": prec, "compile": comp, **{k: r[k] for k in
                                                                           ("cmd", "rc", "timed_out", "wall_s")}}
            if r["rc"] == 0 and path.exists():
                row.update(_bench_row(json.loads(path.read_text())))
            else:
                row["output_tail"] = r["output_tail"]
            rep["bench"].append(row)

    bench(eager)

    # 3. the fleet, unbatched and with batch_max_robots = R: two runs, so a timeout in the second
    # keeps the first's rows
    if "fleet" in args.steps:
        preset = args.fleet_preset or ("tiny" if quick else "paper")
        robots = args.robots or ("1,2" if quick else "1,2,4,8,16")
        fleet = {"preset": preset, "precision": args.fleet_precision, "runs": [], "rows": []}
        for setting in ("1", "R"):
            if not fits(f"fleet batch_max_robots={setting}", 30):
                continue
            path = out / f"fleet_{setting}.json"
            cmd = [sys.executable, "-m", "hydra_server.benchmarking.cli", "--preset", preset, "--device",
                   args.device, "--precision", args.fleet_precision, "--sections", "concurrency", "--planners", "dlp",
                   "--robots", robots, "--batch-max-robots", setting, "--batch-window-ms", str(args.batch_window_ms),
                   "--concurrency-plans", str(4 if quick else args.fleet_plans), "--json", str(path)]
            if args.threads:
                cmd += ["--threads", str(args.threads)]
            r = _run(cmd, min(args.step_timeout_s, budget.left()), log)
            run = {k: r[k] for k in ("cmd", "rc", "timed_out", "wall_s")}
            if r["rc"] == 0 and path.exists():
                fleet["rows"] += [{k: row.get(k) for k in ("robots", "batch_max_robots", "plans", "plans_per_s",
                                                           "latency_ms_p50", "latency_ms_p95", "server_queue_ms_p50",
                                                           "mean_batch_robots")}
                                  for row in json.loads(path.read_text())["concurrency"]]
            else:
                run["output_tail"] = r["output_tail"]
            fleet["runs"].append(run)
        base = next((row["plans_per_s"] for row in fleet["rows"] if row["batch_max_robots"] == 1), None)
        for row in fleet["rows"]:  # against the unbatched R = 1 row
            row["speedup_vs_first"] = row["plans_per_s"] / base if base and row["plans_per_s"] else None
        if fleet["rows"] and all(row["mean_batch_robots"] is None for row in fleet["rows"]):
            rep["notes"].append("fleet: the server reports no hydra_batch_robots (no batching worker yet?): "
                                "batch_max_robots > 1 rows may have run unbatched")
        rep["fleet"] = fleet if fleet["runs"] else None

    # 4. hydra-train under torchrun on one GPU
    if "train" in args.steps:
        if not args.device.startswith("cuda"):
            rep["notes"].append("train: the torchrun run needs CUDA (NCCL on one GPU); not run without it")
        elif fits("train torchrun", 60):
            rep["train"] = _train_run(args, out, budget, log)

    bench(compiled)
    rep["meta"]["wall_s"] = budget.elapsed()
    return rep


def _f(x, fmt="{:.1f}") -> str:
    return "-" if x is None else fmt.format(x)


def format_markdown(rep: dict) -> str:
    m = rep["meta"]
    lines = [f"# gpu_check: {m['device']}{' (quick)' if m['quick'] else ''}", "",
             f"Started {m['started']}, {m.get('wall_s', 0):.0f} s of a {m['budget_s']:.0f} s budget, "
             f"load {_f(m.get('loadavg_1m'))} at start. {m['platform']}.", ""]
    t = rep.get("tests")
    lines += ["## Tests (`pytest -m gpu`)", ""]
    if t:
        counts = ", ".join(f"{n} {k}" for k, n in t["counts"].items()) or "no summary"
        lines.append(f"rc {t['rc']}{' (timed out)' if t['timed_out'] else ''}: {counts} in {t['wall_s']:.0f} s")
    else:
        lines.append("not run")
    lines += ["", "## hydra-bench DLP (N=3 B=18 h=12)", "",
              "| preset | precision | compile | DLP p50 ms | DLP p95 ms | plan TFLOP | matmul TFLOP/s | x roofline | "
              "device | note |", "|---|---|---|---|---|---|---|---|---|---|"]
    for b in rep["bench"]:
        note = ("timed out" if b["timed_out"] else f"rc {b['rc']}" if b["rc"] else
                (f"compile failed: {b['compile_failed']}" if b.get("compile_failed") else ""))
        lines.append(f"| {b['preset']} | {b['precision']} | {'yes' if b['compile'] else 'no'} | "
                     f"{_f(b.get('dlp_ms_p50'))} | {_f(b.get('dlp_ms_p95'))} | {_f(b.get('plan_tflop'), '{:.3g}')} | "
                     f"{_f(b.get('matmul_tflops'), '{:.3g}')} | {_f(b.get('roofline_ratio'), '{:.2f}')} | "
                     f"{b.get('device_name') or '-'} | {note} |")
    fl = rep.get("fleet")
    lines += ["", "## Fleet (R robots back to back, one server)", ""]
    if fl and fl.get("rows"):
        lines += [f"{fl['preset']} preset, {fl['precision']}; batch = the server's batch_max_robots "
                  "(1 = off); mean batch from hydra_batch_robots (- where the server has none).", "",
                  "| R | batch | plans | plans/s | x unbatched R=1 | p50 ms | p95 ms | queue p50 ms | mean batch |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in fl["rows"]:
            lines.append(f"| {r['robots']} | {r['batch_max_robots']} | {r['plans']} | {_f(r['plans_per_s'], '{:.2f}')} | "
                         f"{_f(r['speedup_vs_first'], '{:.2f}')} | {_f(r['latency_ms_p50'])} | "
                         f"{_f(r['latency_ms_p95'])} | {_f(r['server_queue_ms_p50'])} | "
                         f"{_f(r['mean_batch_robots'], '{:.2f}')} |")
    else:
        lines.append("not run" if not fl else "failed: " + "; ".join(
            f"rc {r['rc']}{', timed out' if r['timed_out'] else ''}" for r in fl["runs"]))
    tr = rep.get("train")
    lines += ["", "## hydra-train under torchrun (1 GPU, tiny preset)", ""]
    if tr:
        lines.append(f"rc {tr['rc']}{' (timed out)' if tr['timed_out'] else ''} in {tr['wall_s']:.0f} s; "
                     + (f"checkpoint at step {tr['steps']}, global batch {tr['global_batch']} on "
                        f"{tr['world_size']} rank(s), {_f(tr.get('steps_per_s'), '{:.2f}')} steps/s"
                        if tr.get("checkpoint") else "no checkpoint"))
    else:
        lines.append("not run")
    if rep["skipped"] or rep["notes"]:
        lines += ["", "## Skipped and notes", ""]
        lines += [f"- skipped {s['step']}: {s['why']}" for s in rep["skipped"]]
        lines += [f"- {n}" for n in rep["notes"]]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="directory for gpu_check.json, gpu_check.md and the raw reports")
    ap.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    ap.add_argument("--quick", action="store_true", help="CPU dry run: tiny for paper, 1 repeat, R in 1,2")
    ap.add_argument("--budget-s", type=float, default=480.0, help="global time budget (default 480 = 8 min)")
    ap.add_argument("--steps", default="tests,bench,fleet,train",
                    help="comma-separated subset of tests,bench,fleet,train")
    ap.add_argument("--tests", nargs="*", default=None, help="pytest paths (default tests/; tests/test_gpu.py "
                                                             "with --quick)")
    ap.add_argument("--tests-timeout-s", type=float, default=150.0)
    ap.add_argument("--step-timeout-s", type=float, default=180.0,
                    help="the most one bench run or one of the two fleet runs may take")
    ap.add_argument("--presets", default=None, help="comma-separated bench presets (default small,paper; "
                                                    "tiny with --quick)")
    ap.add_argument("--precisions", default="fp32,bf16")
    ap.add_argument("--no-compile", action="store_true", help="skip the --compile runs")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None, help="torch threads for every run (default torch's)")
    ap.add_argument("--fleet-preset", default=None, help="default paper (tiny with --quick)")
    ap.add_argument("--fleet-precision", default="bf16", choices=["fp32", "bf16"])
    ap.add_argument("--robots", default=None, help="fleet R values (default 1,2,4,8,16; 1,2 with --quick)")
    ap.add_argument("--fleet-plans", type=int, default=48, help="plans per R level (default 48)")
    ap.add_argument("--batch-window-ms", type=float, default=2.0)
    args = ap.parse_args(argv)
    args.steps = {s.strip() for s in args.steps.split(",") if s.strip()}
    if not args.steps <= {"tests", "bench", "fleet", "train"}:
        ap.error("--steps: expected some of tests,bench,fleet,train")
    args.presets = [p for p in args.presets.split(",") if p] if args.presets else None
    args.precisions = [p for p in args.precisions.split(",") if p]
    args.tests = args.tests or (["tests/test_gpu.py"] if args.quick else ["tests"])
    rep = run_check(args)
    out = Path(args.out)
    (out / "gpu_check.json").write_text(json.dumps(rep, indent=2, default=str))
    md = format_markdown(rep)
    (out / "gpu_check.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
