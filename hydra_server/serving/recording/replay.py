"""``hydra-replay FILE.mcap --checkpoint X``: recorded plans planned again, and where they diverge.

Each plan of a ``hydra-server --record`` file carries its input (:mod:`.plan_input`). Replay
rebuilds the planner with the registry (the server's one factory), applies the overrides given
here, plans on the same history with the same draws, and compares with what the server answered:
end points, poses, the first action, every cost term and the plan time. With the recording's
checkpoint and settings it reproduces the recorded plans to floating-point rounding, so what
differs is the checkpoint's or the setting's doing. Output: a markdown table, ``--json FILE`` and
``--out-mcap FILE`` (the replayed plans as a recording to open beside the original). Bad input
is one line naming the file, the record and the field, exit 2. Measures and examples:
docs/recording.md §4; what a recording may hold: §6.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from hydra_client.command import run_command

from ...timing import percentile, sync
from .reader import MAX_PLANS, RecordedPlan, Recording

__all__ = ["Overrides", "replay_iter", "replay_plans", "summarise", "format_table", "main", "ReplayError"]

_MEASURES = (("end_distance_m", "end-point distance (m)"), ("mean_pose_distance_m", "mean pose distance (m)"),
             ("first_action_dv", "first action abs dv (m/s)"), ("first_action_dw", "first action abs dw (rad/s)"))


class ReplayError(ValueError):
    """The recording cannot be replayed with this checkpoint or these settings (the message says why)."""


@dataclasses.dataclass(frozen=True)
class Overrides:
    """What replay changes (None = as recorded)."""

    planner: str | None = None
    iterations: int | None = None
    candidates: int | None = None
    horizon: int | None = None
    omega: float | None = None
    weights: dict | None = None  # KPCWeights fields
    seed: int | None = None  # a fresh generator seeded so for every plan, instead of the recorded state
    precision: str | None = None  # None = the recorded one

    def __post_init__(self) -> None:
        from ...planning.registry import FOLLOWERS, PLANNERS

        if self.planner is not None and self.planner not in PLANNERS + FOLLOWERS:
            raise ValueError(f"planner={self.planner!r} is invalid: expected one of {', '.join(PLANNERS + FOLLOWERS)}")
        for name in ("iterations", "candidates", "horizon"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{name}={v!r} is invalid: expected an integer >= 1")
        if self.omega is not None and not (math.isfinite(self.omega) and self.omega > 0):
            raise ValueError(f"omega={self.omega!r} is invalid: expected a finite number > 0")
        if self.seed is not None and not (isinstance(self.seed, int) and 0 <= self.seed < 2**63):
            raise ValueError(f"seed={self.seed!r} is invalid: expected an integer in 0..2^63-1")
        if self.precision is not None:
            from ...model.precision import PRECISIONS

            if self.precision not in PRECISIONS:
                raise ValueError(f"precision={self.precision!r} is invalid: expected one of {', '.join(PRECISIONS)}")


def _planner_for(rec: RecordedPlan, model, motion, o: Overrides):
    """(name, registry overrides, planner) for one recorded plan."""
    from ...planning.costs import KPCWeights
    from ...planning.registry import build_planner

    inp = rec.inputs
    name = o.planner or inp.planner
    kw = inp.overrides()
    if name == inp.planner and o.iterations is None and rec.iterations_done < rec.iterations_requested:
        kw["iterations"] = max(1, rec.iterations_done)  # what the recorded search finished before its deadline
    for k in ("iterations", "candidates", "horizon", "omega"):
        if getattr(o, k) is not None:
            kw[k] = getattr(o, k)
    if o.weights:
        kw["weights"] = dataclasses.replace(kw["weights"] or KPCWeights(), **o.weights)
    try:
        return name, kw, build_planner(name, model, motion, **kw)
    except (TypeError, ValueError) as e:
        raise ReplayError(f"{rec.file}: plan at log time {rec.log_time_ns}: planner {name}: {e}") from None


def _distances(rec_poses: np.ndarray, rep_poses: np.ndarray) -> tuple[float, float]:
    end = float(np.hypot(*(rec_poses[-1, :2] - rep_poses[-1, :2])))
    n = min(len(rec_poses), len(rep_poses))
    mean = float(np.hypot(*(rec_poses[:n, :2] - rep_poses[:n, :2]).T).mean())
    return end, mean


def replay_iter(recording, model, overrides: Overrides | None = None, *, device=None, records: bool = False):
    """Replay every plan of ``recording`` (an iterable of :class:`RecordedPlan`) on ``model``,
    one at a time: yields ``(row, record)``, the row a dict of what diverged, the record the
    replayed plan's ``PlanRecord`` (for ``--out-mcap``; None without ``records``)."""
    import torch

    from ...model.precision import autocast_context, resolve_precision
    from ...planning.motion import CodeMotionTable
    from .. import wire
    from ..planners import PlannerChoice
    from .plan_input import capture
    from .recorder import plan_record

    cfg = model.config
    overrides = overrides or Overrides()
    device = device or next(model.parameters()).device
    motion = CodeMotionTable(model)
    for rec in recording:
        inp = rec.inputs
        where = f"{rec.file}: plan at log time {rec.log_time_ns}"
        if inp.image_size != cfg.image_size:
            raise ReplayError(f"{where}: the recording's frames are {inp.image_size}x{inp.image_size} px but the "
                              f"checkpoint takes {cfg.image_size}x{cfg.image_size} (image_size): replay with a "
                              f"checkpoint of the recording's image size")
        name, kw, planner = _planner_for(rec, model, motion, overrides)
        precision = overrides.precision or inp.precision
        try:
            autocast = autocast_context(resolve_precision(precision, device), device)
        except ValueError as e:
            raise ReplayError(f"{where}: {e}") from None
        constraints = inp.code_constraints()
        if overrides.seed is not None:
            generator = torch.Generator().manual_seed(overrides.seed)
        else:
            generator = inp.generator()
        state = None if generator is None else generator.get_state()
        entries, goal = inp.entries(), inp.goal()
        sync(device)
        t0 = time.perf_counter()
        try:
            history = wire.build_history(entries, cfg.image_size, cfg.context_length)
            with autocast():
                plan = planner.plan(history, goal, constraints=constraints, generator=generator)
        except ValueError as e:
            raise ReplayError(f"{where}: planner {name} refused the recorded input: {e}") from None
        sync(device)
        model_ms = (time.perf_counter() - t0) * 1e3
        rec_poses, rep_poses = np.asarray(rec.poses), np.asarray(plan.poses, dtype=np.float64)
        end, mean = _distances(rec_poses, rep_poses)
        a_rec, a_rep = rec.actions[0], [float(x) for x in plan.actions[0]]
        row = {
            "file": rec.file, "log_time_ns": rec.log_time_ns, "rpc": inp.rpc, "request_id": inp.request_id,
            "end_distance_m": end, "mean_pose_distance_m": mean,
            "first_action_dv": abs(a_rep[0] - a_rec[0]), "first_action_dw": abs(a_rep[1] - a_rec[1]),
            "recorded": {"planner": inp.planner, "iterations_done": rec.iterations_done,
                         "iterations_requested": rec.iterations_requested, "end": rec.poses[-1][:2],
                         "first_action": list(a_rec), "cost": rec.cost, "plan_ms": rec.timing_ms.get("model")},
            "replayed": {"planner": plan.planner, "iterations_done": int(plan.iterations_done),
                         "iterations_requested": int(plan.iterations_requested),
                         "end": [float(x) for x in plan.poses[-1][:2]], "first_action": a_rep,
                         "cost": {k: float(v) for k, v in plan.cost_terms.items()}, "plan_ms": model_ms},
        }
        r = None
        if records:
            t = plan.timing
            timing = {"queue": 0.0, "image_decode": 0.0, "model": model_ms, "vae": t.get("vae", 0.0) * 1e3,
                      "encode": t.get("encode", 0.0) * 1e3, "search": t.get("search", 0.0) * 1e3,
                      "decode": t.get("decode", 0.0) * 1e3, "total": model_ms}
            choice = PlannerChoice(planner, constraints, None, None if inp.budget_ms is None else inp.budget_ms / 1e3,
                                   name=name, overrides=kw, seed=inp.seed if overrides.seed is None else overrides.seed)
            inputs = capture(inp.rpc, inp.request_id, entries, goal, choice, generator_state=state,
                             precision=precision, model_config=cfg)
            r = plan_record(inp.rpc, inp.request_id, rec.robot_id, entries, goal, plan, timing, inputs)
            r.log_time_ns = rec.log_time_ns  # the recording's timeline, to compare in Foxglove
        yield row, r


def replay_plans(recording, model, overrides: Overrides | None = None, *, device=None) -> list[dict]:
    """Every row of :func:`replay_iter`; :class:`ReplayError` when there was no complete plan."""
    rows = [row for row, _ in replay_iter(recording, model, overrides, device=device)]
    if not rows:
        raise ReplayError("no complete plans (input and answer) in the recording")
    return rows


def _spread(xs) -> dict:
    xs = [x for x in xs if x is not None]
    return {"median": percentile(xs, 50), "p90": percentile(xs, 90), "max": max(xs) if xs else float("nan")}


def summarise(rows: list[dict]) -> dict:
    """Median / p90 / max of each divergence, each cost term recorded vs replayed, plan time."""
    out = {"plans": len(rows)}
    for key, _ in _MEASURES:
        out[key] = _spread([r[key] for r in rows])
    terms = sorted({k for r in rows for k in r["recorded"]["cost"]} | {k for r in rows for k in r["replayed"]["cost"]},
                   key=lambda k: (k != "total", k))
    out["cost"] = {}
    for k in terms:
        rec = [r["recorded"]["cost"].get(k) for r in rows]
        rep = [r["replayed"]["cost"].get(k) for r in rows]
        diff = [abs(b - a) for a, b in zip(rec, rep) if a is not None and b is not None]
        out["cost"][k] = {"recorded_median": percentile([x for x in rec if x is not None], 50),
                          "replayed_median": percentile([x for x in rep if x is not None], 50),
                          "abs_diff_median": percentile(diff, 50), "abs_diff_max": max(diff) if diff else float("nan")}
    out["plan_ms"] = {side: {"median": percentile([r[side]["plan_ms"] for r in rows if r[side]["plan_ms"] is not None], 50),
                             "p90": percentile([r[side]["plan_ms"] for r in rows if r[side]["plan_ms"] is not None], 90)}
                      for side in ("recorded", "replayed")}
    out["iterations_done"] = {side: percentile([r[side]["iterations_done"] for r in rows], 50)
                              for side in ("recorded", "replayed")}
    return out


def _f(x: float, fmt: str = ".3f") -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def format_table(summary: dict, rows: list[dict] | None = None, *, title: str = "") -> str:
    """Markdown: the divergences, the cost terms, plan time; with ``rows``, one line per plan."""
    lines = [title, ""] if title else []
    lines += ["| divergence, recorded vs replayed | median | p90 | max |", "|---|---:|---:|---:|"]
    lines += [f"| {label} | {_f(summary[key]['median'])} | {_f(summary[key]['p90'])} | {_f(summary[key]['max'])} |"
              for key, label in _MEASURES]
    lines += ["", "| cost term | recorded median | replayed median | median abs diff | max abs diff |",
              "|---|---:|---:|---:|---:|"]
    lines += [f"| {k} | {_f(c['recorded_median'])} | {_f(c['replayed_median'])} | {_f(c['abs_diff_median'])} | "
              f"{_f(c['abs_diff_max'])} |" for k, c in summary["cost"].items()]
    pm, it = summary["plan_ms"], summary["iterations_done"]
    lines += ["", "| plan time (ms) | median | p90 | iterations done (median) |", "|---|---:|---:|---:|",
              f"| recorded | {_f(pm['recorded']['median'], '.1f')} | {_f(pm['recorded']['p90'], '.1f')} | "
              f"{_f(it['recorded'], 'g')} |",
              f"| replayed | {_f(pm['replayed']['median'], '.1f')} | {_f(pm['replayed']['p90'], '.1f')} | "
              f"{_f(it['replayed'], 'g')} |"]
    if rows:
        lines += ["", "| # | rpc | end dist (m) | abs dv | abs dw | total cost rec / rep | plan ms rec / rep |",
                  "|---:|---|---:|---:|---:|---:|---:|"]
        for i, r in enumerate(rows):
            rc, pc = r["recorded"]["cost"].get("total"), r["replayed"]["cost"].get("total")
            lines.append(f"| {i} | {r['rpc']} | {_f(r['end_distance_m'])} | {_f(r['first_action_dv'])} | "
                         f"{_f(r['first_action_dw'])} | {_f(rc)} / {_f(pc)} | "
                         f"{_f(r['recorded']['plan_ms'], '.1f')} / {_f(r['replayed']['plan_ms'], '.1f')} |")
    return "\n".join(lines)


def _no_nan(x):
    """NaN (a statistic of no samples) as JSON null."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _no_nan(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_no_nan(v) for v in x]
    return x


def _shown(spec: str) -> str:
    """A checkpoint spec as the report shows it: a file by its name only (no machine's folders)."""
    return spec if spec == "demo" or spec.startswith("preset:") else Path(spec).name


def _weights(items: list[str] | None) -> dict | None:
    from ...planning.costs import KPCWeights

    if not items:
        return None
    names = {f.name for f in dataclasses.fields(KPCWeights)}
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in names:
            raise ValueError(f"--weight {item!r}: expected NAME=VALUE with NAME one of {', '.join(sorted(names))}")
        if key == "normalize":
            if value not in ("true", "false"):
                raise ValueError(f"--weight {item!r}: normalize takes true or false")
            out[key] = value == "true"
        else:
            try:
                out[key] = float(value)
            except ValueError:
                raise ValueError(f"--weight {item!r}: {value!r} is not a number") from None
    KPCWeights(**out)  # its own checks, naming the field
    return out


def _parser() -> argparse.ArgumentParser:
    # Nothing imported here (the planning package brings torch): --help and a missing file stay quick.
    ap = argparse.ArgumentParser(prog="hydra-replay", description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+", metavar="FILE.mcap", help="recordings (hydra-server --record)")
    ap.add_argument("--checkpoint", required=True, help="FILE.safetensors, demo, or preset:NAME (random weights)")
    ap.add_argument("--preset-seed", type=int, default=0, help="preset:NAME: the random weights' seed (default 0)")
    ap.add_argument("--device", default="cpu", help="cpu (default), cuda, cuda:N or auto")
    ap.add_argument("--planner", help="replay with this planner: dlp, cem, mppi, cfg or sampling (default: as recorded)")
    ap.add_argument("--iterations", type=int, help="N (default: as recorded)")
    ap.add_argument("--candidates", type=int, help="B (default: as recorded)")
    ap.add_argument("--horizon", type=int, help="h (default: as recorded)")
    ap.add_argument("--omega", type=float, help="path following guidance scale (default: as recorded)")
    ap.add_argument("--weight", action="append", metavar="NAME=VALUE",
                    help="a DLP cost weight (img, prior, ent, vq, gamma, normalize); repeatable")
    ap.add_argument("--seed", type=int, help="seed every plan's generator so, instead of the recorded state")
    ap.add_argument("--precision", help="auto, fp32 or bf16 (default: as recorded)")
    ap.add_argument("--limit", type=int, default=MAX_PLANS, help=f"replay at most this many plans ({MAX_PLANS})")
    ap.add_argument("--per-plan", action="store_true", help="a table row per plan too")
    ap.add_argument("--json", metavar="FILE", help="write the summary and every plan's row as JSON")
    ap.add_argument("--out-mcap", metavar="FILE", help="write the replayed plans as a new MCAP recording")
    ap.add_argument("--out-prefix", default="/replay", help="--out-mcap channel prefix (default /replay; '' = none)")
    return ap


def _fail(message: str) -> int:
    print(f"hydra-replay: error: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    """hydra-replay: 0, or 2 with one line on stderr (argparse's usage errors too)."""
    return run_command(_main, argv, prog="hydra-replay")


def _no_plans(recording: Recording) -> ReplayError:
    names = ", ".join(p.name for p in recording.paths)
    cut = "; ".join(f"{name} is cut short" + (f" at {recording.cut_at[name]}" if name in recording.cut_at else
                                               " (it ends without its footer)") for name in recording.cut_short)
    return ReplayError(f"no complete plans (input and answer) in {names}" + (f": {cut}" if cut else ""))


def _main(argv: list[str] | None) -> int:
    args = _parser().parse_args(argv)
    # Every error here is a ValueError (ReplayError, RecordingError, the wire's WireError,
    # ModelLoadError) or an OSError; the files are checked before the model loads.
    try:
        recording = Recording(args.files, limit=args.limit)
        overrides = Overrides(planner=args.planner, iterations=args.iterations, candidates=args.candidates,
                              horizon=args.horizon, omega=args.omega, weights=_weights(args.weight),
                              seed=args.seed, precision=args.precision)
    except ValueError as e:
        return _fail(str(e))
    if args.out_mcap is not None and Path(args.out_mcap).exists():
        return _fail(f"--out-mcap {args.out_mcap}: the file exists: expected a new file (nothing is overwritten)")
    if args.out_prefix and not args.out_prefix.startswith("/"):
        return _fail(f"--out-prefix {args.out_prefix!r}: expected '' or a topic prefix starting with '/'")
    from ...model.loading import load_model, resolve_device
    from .recorder import write_mcap

    try:
        device = resolve_device(args.device)
        loaded = load_model(args.checkpoint, device, seed=args.preset_seed)
    except ValueError as e:
        return _fail(str(e))
    rows: list[dict] = []

    def replayed():  # one plan in memory at a time, written as it is replayed
        for row, record in replay_iter(recording, loaded.model, overrides, device=device,
                                       records=args.out_mcap is not None):
            rows.append(row)
            if record is not None:
                yield record

    try:
        if args.out_mcap is not None:
            write_mcap(args.out_mcap, replayed(), prefix=args.out_prefix)
        else:
            for _ in replayed():
                pass
        if not rows:
            raise _no_plans(recording)
    except (ValueError, OSError) as e:
        if args.out_mcap is not None:  # no half-written comparison file left behind
            Path(args.out_mcap).unlink(missing_ok=True)
        if isinstance(e, OSError) and args.out_mcap is not None:  # reading the recording raises RecordingError
            return _fail(f"--out-mcap {args.out_mcap}: {e}")
        return _fail(str(e))
    summary = summarise(rows)
    settings = {k: v for k, v in dataclasses.asdict(overrides).items() if v is not None}
    names = sorted({r["file"] for r in rows})
    shown = _shown(args.checkpoint) + (f" (weights seed {args.preset_seed})"
                                       if args.checkpoint.startswith("preset:") else "")
    title = (f"hydra-replay: {len(rows)} plans of {', '.join(names)} replayed with checkpoint {shown} on {device}"
             + (f" ({', '.join(f'{k}={v}' for k, v in settings.items())})" if settings else " (recorded settings)")
             + (f"; {recording.skipped} incomplete plans skipped" if recording.skipped else "")
             + (f"; cut short (read up to the cut): {', '.join(recording.cut_short)}" if recording.cut_short else ""))
    print(format_table(summary, rows if args.per_plan else None, title=title))
    if args.json:
        doc = {"recording": names, "checkpoint": shown, "trained": loaded.trained,
               "device": str(device), "overrides": settings, "skipped": recording.skipped,
               "cut_short": recording.cut_short, "summary": summary,
               "plans": rows}
        try:
            Path(args.json).write_text(json.dumps(_no_nan(doc), indent=2, allow_nan=False) + "\n")
        except OSError as e:
            return _fail(f"--json {args.json}: {e}")
    return 0


def cli() -> int:
    """The ``hydra-replay`` console script (:func:`main` already runs inside
    :func:`hydra_client.command.run_command`)."""
    return main()


if __name__ == "__main__":
    raise SystemExit(cli())
