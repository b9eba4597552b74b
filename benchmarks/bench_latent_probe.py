"""Does a checkpoint's VAE latent hold where walls and obstacles are, as well as an area thumbnail
with as many values? (:mod:`hydra_server.diagnostics.latent_probe`; benchmarks/results/latent_probe.md)

    python benchmarks/bench_latent_probe.py [--checkpoint demo] [--train-frames 1200] [--test-frames 300]
        [--raw] [--json OUT]

Fits the linear probes on frames of training scenes, scores them on frames of held-out scenes and
prints, per representation, its values per frame, the PSNR of what it reconstructs (VAE decode, or
the thumbnail upsampled back) and the probes' R^2 / ROC AUC / balanced accuracy per target, then
the same scores on each frame source (expert routes, straight approaches) alone.
"""

from __future__ import annotations

import argparse
import json
import sys

from hydra_server.diagnostics.latent_probe import OCCUPIED, TARGETS, latent_probe_report
from hydra_server.model.checkpoint import load_checkpoint
from hydra_server.model.loading import checkpoint_path


def _db(v) -> str:
    return "-" if v is None else ("lossless" if v == float("inf") else f"{v:.1f} dB")


def _scores(s: dict) -> str:
    return f"{s['r2']:.3f} | {s['auc']:.3f} | {s['balanced_accuracy']:.3f}"


def table(r: dict) -> str:
    """The report as Markdown: one row per representation, then one per representation and source."""
    head = " | ".join(f"{t} R^2 | {t} AUC | {t} bal. acc." for t in TARGETS)
    rule = "|---" * (3 + 3 * len(TARGETS)) + "|"
    lines = [f"| representation | values | PSNR | {head} |", rule]
    for row in r["rows"]:
        lines.append(f"| {row['representation']} | {row['values']} | {_db(row['psnr_db'])} | "
                     + " | ".join(_scores(row[t]) for t in TARGETS) + " |")
    sources = list(r["rows"][0][next(iter(TARGETS))]["by_source"])
    lines += ["", f"| representation | frames | {head} |", "|---" * (2 + 3 * len(TARGETS)) + "|"]
    for src in sources:
        for row in r["rows"]:
            lines.append(f"| {row['representation']} | {src} | "
                         + " | ".join(_scores(row[t]["by_source"][src]) for t in TARGETS) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="demo")
    ap.add_argument("--train-frames", type=int, default=1200)
    ap.add_argument("--test-frames", type=int, default=300)
    ap.add_argument("--raw", action="store_true", help="also probe the raw frame (3 S^2 values)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    model = load_checkpoint(checkpoint_path(args.checkpoint), device="cpu").eval()
    r = latent_probe_report(model.vae, train_frames=args.train_frames, test_frames=args.test_frames, raw=args.raw)
    share = {t: r["rows"][0][t]["occupied_share"] for t in TARGETS}
    print(f"{r['train_frames']} training frames ({r['train_scenes']} scenes, seeds {r['seeds']['train']}), "
          f"{r['test_frames']} held-out ({r['test_scenes']} scenes, seeds {r['seeds']['test']}); "
          f"{r['grid']} x {r['grid']} cells, occupied >= {OCCUPIED:.0%} "
          f"({', '.join(f'{t} {v:.1%} of held-out cells' for t, v in share.items())}); "
          f"frames {r['seconds']['frames']:.1f} s, probe {r['seconds']['probe']:.1f} s\n")
    print(table(r))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"args": vars(args), **r}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
