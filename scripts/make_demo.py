"""Turn a ``hydra-train`` checkpoint into the shipped demo checkpoint
(``hydra_server/assets/demo.safetensors``, resolved by ``--checkpoint demo``).

Stores the weights in float16 (half the size; the server casts back to float32 on load) and adds
to the training metadata how the data was recorded, so ``reproduce`` rebuilds the demo from
nothing: ``hydra-sim record ... && hydra-train ... && python scripts/make_demo.py ...``.

    python scripts/make_demo.py --checkpoint run.safetensors --data DATA_DIR [--eval eval_results/table.md]

It refuses a checkpoint that misses a release gate (``hydra_server.diagnostics.checkpoint_health.RELEASE_GATES``:
a VAE at least as good as an area thumbnail with as many values, in PSNR and in a linear probe of
where walls and obstacles are; image-code usage and spread, image anchoring, the collision signal
at obstacles), measured on the validation split of DATA_DIR (or ``--health-data``) and on
simulated frames and obstacle approaches; the health report is stored in the metadata.
"""
from __future__ import annotations

import argparse
import json
import re
import shlex
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "hydra_server" / "assets" / "demo.safetensors"
MAX_MB = 40  # shipped inside the wheel: keep it small


def record_command(dataset_json: dict) -> str:
    """The ``hydra-sim record`` invocation that rebuilds the dataset ``dataset.json`` describes."""
    d = dataset_json
    args = ["hydra-sim", "record", "--out", "DATA", "--episodes", str(d["episodes_requested"]), "--seed", str(d["seed"]),
            "--families", *d["families"], "--image-size", str(d["image_size"]), "--max-attempts",
            str(d["max_attempts"]), "--supersample", str(d["supersample"])]
    return shlex.join(args)


def _placeholders(text: str, path: str, name: str) -> str:
    """``text`` with ``path`` (absolute, as typed, or as the trainer names it: DATA/<name>,
    RUNS/<name>) replaced by the placeholder ``name``."""
    rooted = f"{'DATA' if name == 'DATA' else 'RUNS'}/{Path(path).resolve().name}"
    return text.replace(rooted, name).replace(str(Path(path).resolve()), name).replace(path, name)


def scrub_metadata(meta: dict[str, str], placeholders: dict[str, str]) -> dict[str, str]:
    """``meta`` with the given paths (absolute or as typed) replaced by their placeholders and any
    other absolute path by its last component: the demo's metadata reaches every client."""
    from hydra_server.model.checkpoint import ABSOLUTE_PATH, redact_paths

    out = {}
    for k, v in meta.items():
        for path, name in placeholders.items():
            if path:
                v = v.replace(str(Path(path).resolve()), name).replace(path, name)
        out[k] = redact_paths(v)
        if ABSOLUTE_PATH.search(out[k]):  # a path form redact_paths does not know
            raise SystemExit(f"metadata {k!r} still names an absolute path: {out[k][:200]!r}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True, help="the hydra-train output")
    ap.add_argument("--data", required=True, help="the dataset folder it was trained on (holds dataset.json)")
    ap.add_argument("--eval", help="a Markdown evaluation table to store in the metadata (eval_table.py output)")
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--health-data", nargs="+", metavar="DIR",
                    help="held-out demonstrations for the release gates (default: the validation split of --data)")
    ap.add_argument("--sim-scenes", type=int, default=10, help="obstacle approaches for the collision-signal gate")
    ap.add_argument("--windows", type=int, default=64, help="held-out windows the gates are measured on")
    ap.add_argument("--dlp-windows", type=int, default=8, help="of those, how many DLP plans")
    args = ap.parse_args(argv)

    import torch

    from hydra_server.model.checkpoint import load_checkpoint, read_checkpoint_metadata, save_checkpoint

    from hydra_server.diagnostics.cli import health

    meta = read_checkpoint_metadata(args.checkpoint)
    if meta.get("trained") != "true":
        raise SystemExit(f"{args.checkpoint}: not a trained checkpoint (metadata trained={meta.get('trained')!r})")
    report = health(args.checkpoint, args.health_data or [args.data], split="all" if args.health_data else "val",
                    windows=args.windows, dlp_windows=args.dlp_windows, sim_scenes=args.sim_scenes)
    if report["release_gate_failures"]:
        raise SystemExit(f"{args.checkpoint}: refused, it misses release gates: "
                         + "; ".join(report["release_gate_failures"]))
    dataset = json.loads((Path(args.data) / "dataset.json").read_text())
    record = record_command(dataset)
    train = _placeholders(meta["reproduce"], args.data, "DATA")
    train = _placeholders(train, args.checkpoint, "OUT")
    # A VAE taken from another checkpoint (--vae FILE): rebuild that one first.
    vae_source = json.loads(meta.get("vae", "{}")).get("source", "")
    vae_ref = vae_source[len("checkpoint "):] if vae_source.startswith("checkpoint ") else ""
    if vae_ref:
        # RUNS/<name>: the trainer's name for a checkpoint it read; the demo's lie side by side.
        vae_path = (str(Path(args.checkpoint).parent / vae_ref[len("RUNS/"):]) if vae_ref.startswith("RUNS/")
                    else vae_ref)
        vae_meta = read_checkpoint_metadata(vae_path)
        fit = vae_meta.get("vae_fit_reproduce") or vae_meta.get("reproduce")
        if fit:
            fit = _placeholders(fit, args.data, "DATA")
            fit = re.sub(r"--out \S+", "--out VAE.safetensors", fit)
            train = f"{fit} && {train.replace(vae_ref, 'VAE.safetensors')}"
    extra = {k: v for k, v in meta.items()
             if k not in ("format", "format_version", "model_config", "vae_config", "vae_source")}
    extra.update({
        "data_recipe": record,
        "reproduce": f"{record} && {train} && python scripts/make_demo.py --checkpoint OUT --data DATA",
        "stored_dtype": "float16",
        "health": json.dumps({k: v for k, v in report.items() if k != "checkpoint"}, sort_keys=True),
    })
    if args.eval:
        extra["closed_loop_eval"] = Path(args.eval).read_text()
    extra = scrub_metadata(extra, {args.data: "DATA", args.checkpoint: "OUT", vae_ref: "VAE.safetensors"})
    model = load_checkpoint(args.checkpoint)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    out = save_checkpoint(model, args.out, extra, dtype=torch.float16)
    mb = out.stat().st_size / 2**20
    print(f"wrote {out} ({mb:.1f} MiB)")
    print(f"reproduce: {extra['reproduce']}")
    if mb > MAX_MB:
        print(f"warning: {mb:.1f} MiB is over the {MAX_MB} MiB the package should carry", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
