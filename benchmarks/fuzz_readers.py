"""Every file reader fuzzed at length: a corpus of mutants of real files through the reader and,
in this process, through its command; what was found, and the peak resident memory against the
documented bound.

    nice -n 15 env OMP_NUM_THREADS=1 python benchmarks/fuzz_readers.py recordings --json OUT.json

``recordings``: mutants of a small real recording (hydra_server.testing.fuzz_recordings: byte
mutants of it as written and uncompressed, JSON mutants of its messages, hand-made hostile files
with ``--large`` the ones at the limits' size) through the reader and ``hydra-replay`` (the
preset:tiny model, every plan replanned). The numbers: benchmarks/results/fuzz.md. The same run
at test scale: tests/test_fuzz_recordings.py (``-m slow``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], check=False, capture_output=True, text=True,
                              cwd=Path(__file__).parent, timeout=10).stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def recordings(args) -> dict:
    from hydra_server.testing import fuzz_recordings as fr

    with tempfile.TemporaryDirectory() as d:
        good = fr.record_session(Path(d) / "rec")
        mutants = fr.corpus(good, seed=args.seed, byte_cases=args.byte_cases, json_cases=args.json_cases,
                            large=args.large)
        run = fr.run_corpus(good, mutants, every=args.every)
        size = good.stat().st_size
    mib = 1 << 20
    return {
        "reader": "recordings", "seed": args.seed, "seed_file_bytes": size, "large": args.large,
        "cases": run.cases, "command_cases": run.command.cases, "seconds": round(run.seconds, 1),
        "outcomes": {"reader": dict(run.reader.counts), "command": dict(run.command.counts)},
        "command_exits": {str(k): n for k, n in sorted(run.exits.items())},
        "by_mutator": {f"{k} {o}": n for (k, o), n in sorted(run.reader.kinds.items())},
        "crashes": [list(c) for c in run.reader.crashes + run.command.crashes],
        "refusals": dict(run.reader.messages.most_common(25)),
        "baseline_rss_mib": round(run.baseline_rss / mib, 1), "peak_rss_mib": round(run.peak_rss / mib, 1),
        "growth_mib": round((run.peak_rss - run.baseline_rss) / mib, 1),
        "bound_mib": round(fr.replay_memory_bound() / mib, 1),
    }


READERS = {"recordings": recordings}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reader", choices=sorted(READERS))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--byte-cases", type=int, default=300, help="byte mutants per encoding, beside the truncations")
    ap.add_argument("--json-cases", type=int, default=240)
    ap.add_argument("--every", type=int, default=1, help="run the command on every N-th mutant (1 = all)")
    ap.add_argument("--large", action=argparse.BooleanOptionalAction, default=True,
                    help="hostile files at the limits' size (default on)")
    ap.add_argument("--json", type=Path, help="write the result here")
    args = ap.parse_args(argv)
    result = {"commit": _commit(), **READERS[args.reader](args)}
    text = json.dumps(result, indent=2) + "\n"
    if args.json:
        args.json.write_text(text)
    print(text, end="")
    ok = not result["crashes"] and result["growth_mib"] < result["bound_mib"]
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
