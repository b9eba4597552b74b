"""``hydra-model-info``: a preset's architecture and per-component parameter counts, or, with
``--health CHECKPOINT --data DIR``, a trained checkpoint's health (:mod:`.checkpoint_health`).

The description is :func:`hydra_server.model.parameter_counts.describe`; the health report runs
planners, the training objective and the simulator, so the command lives here, in diagnostics,
the layer that may import them all.
"""

from __future__ import annotations

import argparse
import json
import sys

import torch

from hydra_client.command import CommandParser, non_negative_int, positive_int, run_command

from ..model.config import get_preset, preset_names
from ..model.parameter_counts import _table, describe

__all__ = ["build_parser", "cli", "health", "main"]


def _health_table(d: dict, failures: list[str]) -> str:
    def f(v, fmt):
        return "-" if v is None else format(v, fmt)

    lines = [f"health of {d['checkpoint']} on {d['windows']} held-out windows ({d['data_split']} split)",
             f"{'VAE PSNR / area thumbnail':<34}{d['vae_psnr_db']:>10.2f} / "
             f"{d['thumbnail_psnr_db']:.2f} dB"]
    for name, cb in d["codebooks"].items():
        lines.append(f"{name + ' codes: perplexity / mean cos':<34}{cb['perplexity']:>10.1f} / {cb['mean_cosine']:.3f}"
                     f"  (of {cb['size']})")
    lines += [
        f"{'image codes: var between slots':<34}{d['image_between_slot_var']:>10.4f}",
        f"{'image codes: var between samples':<34}{d['image_between_sample_var']:>10.4f}",
        f"{'det_image MSE / latent variance':<34}{d['det_image_mse_ratio']:>10.3f}",
        f"{'image codes = ground truth (chance)':<34}{f(d.get('image_code_match'), '.3f'):>10} "
        f"({f(d.get('image_code_match_chance'), '.3f')})",
        f"{'prior ADE / FDE':<34}{d['prior_ade_m']:>10.3f} / {d['prior_fde_m']:.3f} m",
        f"{'DLP (goal = expert end) ADE / FDE':<34}{f(d['dlp_ade_m'], '10.3f')} / {f(d['dlp_fde_m'], '.3f')} m",
        f"{'grey frames move: prior / DLP end':<34}{d['grey_prior_shift_m']:>10.3f} / {f(d['grey_dlp_shift_m'], '.3f')} m",
        f"{'grey frames change the memory':<34}{d['grey_memory_change']:>10.4f} of its variance",
        f"{'image intents: mean-vector share':<34}{d['image_intent_mean_share']:>10.3f}",
    ]
    probe = d.get("obstacle_probe")
    if probe:
        lines += [
            f"{'at obstacles: collision signal fires':<34}{probe['collision_signal_fires']:>10} of {probe['scenes']} scenes",
            f"{'free space (control): it fires':<34}{probe['control_fires']:>10} of {probe['control_scenes']} scenes",
            f"{'image part of C_vq / C_ent: obstacle':<34}{f(probe.get('image_part', {}).get('c_vq'), '10.4f')} / "
            f"{f(probe.get('image_part', {}).get('c_ent'), '.3f')} nats",
            f"{'image part of C_vq / C_ent: control':<34}{f(probe.get('control_image_part', {}).get('c_vq'), '10.4f')} / "
            f"{f(probe.get('control_image_part', {}).get('c_ent'), '.3f')} nats",
            f"{'at obstacles: grey frames move prior':<34}{probe['grey_prior_shift_m']:>10.3f} m",
            f"{'at obstacles: prior / expert turn':<34}{probe['prior_turn_away_m']:>10.3f} / "
            f"{probe['expert_turn_away_m']:.3f} m lateral",
        ]
    lp = d.get("latent_probe")
    if lp:
        rows = {r["representation"]: r for r in lp["rows"]}
        for target in ("solid", "obstacle"):
            lat, thumb, prior = (rows[k][target] for k in ("latent", "thumbnail", "cell prior"))
            lines.append(f"{'cell ' + target + ' probe R^2 / AUC':<34}{lat['r2']:>10.3f} / {lat['auc']:.3f} latent, "
                         f"{thumb['r2']:.3f} / {thumb['auc']:.3f} thumbnail, {prior['auc']:.3f} AUC prior")
    runs = d.get("collision_runs")
    if runs:
        e = runs["thresholds"]
        lines.append(f"{'collision runs: signal rises':<34}{runs['fires']:>10} of {runs['runs']} runs "
                     f"(C_vq {runs['fires_vq']}, C_ent {runs['fires_ent']}; above {e['c_vq']:.4f} / "
                     f"{e['c_ent']:.3f} nats)")
    lines.append("release gates: " + ("all met" if not failures else "MISSED " + "; ".join(failures)))
    return "\n".join(lines)


def health(checkpoint: str, data: list[str], *, split: str = "val", windows: int = 64, dlp_windows: int = 8,
           sim_scenes: int = 10, probe_frames: tuple[int, int] = (512, 192), seed: int = 0,
           latent_store: str | None = None) -> dict:
    """:func:`~.checkpoint_health.health_report` of a checkpoint file (or ``demo``) on the trajectories in
    ``data``, plus ``sim_scenes`` obstacle probes (:mod:`.obstacle_probes`) and the latent probe
    on ``probe_frames`` (training, held-out) simulated frames (:mod:`.latent_probe`), when the
    simulator is installed and ``sim_scenes`` > 0, as a JSON-serialisable dict with its
    release-gate failures."""
    from ..model.checkpoint import load_checkpoint
    from ..model.loading import checkpoint_path
    from .checkpoint_health import gate_failures, gate_values, health_report, load_health_data

    path = checkpoint_path(checkpoint)
    model = load_checkpoint(path, device="cpu").eval()
    with torch.no_grad():
        dataset, frames = load_health_data(model, data, split=split, latent_store=latent_store)
    report = health_report(model, dataset, frames=frames, max_windows=windows, dlp_windows=dlp_windows, seed=seed)
    d = {"checkpoint": checkpoint if checkpoint == "demo" else str(checkpoint).rsplit("/", 1)[-1],
         "data_split": split, **report.to_dict()}
    if sim_scenes > 0:
        try:
            from .obstacle_probes import probe_report
        except ImportError as e:  # the simulator is an optional extra
            d["obstacle_probe"] = d["collision_runs"] = d["latent_probe"] = None
            print(f"hydra-model-info: obstacle probes skipped ({e}); pip install 'hydra-nav[sim]'", file=sys.stderr)
        else:
            from .latent_probe import latent_probe_report
            from .obstacle_probes import collision_run_report

            d["obstacle_probe"] = probe_report(model, sim_scenes)
            # PSNR off: the gated one is on the held-out demonstrations above
            d["latent_probe"] = latent_probe_report(model.vae, train_frames=probe_frames[0],
                                                    test_frames=probe_frames[1], psnr_db=False)
            d["collision_runs"] = collision_run_report(model, report.expert_signal, sim_scenes)
    d["release_gate_failures"] = gate_failures(gate_values(d))
    return d


def build_parser() -> argparse.ArgumentParser:
    ap = CommandParser(prog="hydra-model-info", description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper", choices=preset_names())
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ap.add_argument("--health", metavar="CHECKPOINT", help="report a trained checkpoint's health (file or demo)")
    ap.add_argument("--data", nargs="+", metavar="DIR", help="--health: GNM-format demonstrations")
    ap.add_argument("--split", default="val", choices=("val", "all"),
                    help="--health: the trainer's validation split of DIR (default) or every trajectory")
    ap.add_argument("--windows", type=positive_int, default=64, help="--health: held-out windows to score")
    ap.add_argument("--dlp-windows", type=non_negative_int, default=8, help="--health: of those, how many DLP plans (~1 s each)")
    ap.add_argument("--sim-scenes", type=non_negative_int, default=10,
                    help="--health: simulated obstacle approaches to probe (0: none; needs hydra-nav[sim])")
    ap.add_argument("--probe-frames", type=positive_int, nargs=2, default=(512, 192), metavar=("TRAIN", "HELD_OUT"),
                    help="--health: simulated frames the latent probe is fitted / scored on (with --sim-scenes > 0)")
    ap.add_argument("--latent-cache", metavar="DIR", help="--health: reuse (and keep) the frames' latents in DIR")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.health:
        if not args.data:
            ap.error("--health needs --data DIR (held-out demonstrations)")
        try:
            d = health(args.health, args.data, split=args.split, windows=args.windows, dlp_windows=args.dlp_windows,
                       sim_scenes=args.sim_scenes, probe_frames=tuple(args.probe_frames),
                       latent_store=args.latent_cache)
        except (ValueError, OSError) as e:
            print(f"hydra-model-info: error: {e}", file=sys.stderr)
            return 2
        print(json.dumps(d, indent=2) if args.json else _health_table(d, d["release_gate_failures"]))
        return 0
    info = describe(get_preset(args.preset))
    print(json.dumps(info, indent=2) if args.json else _table(info))
    return 0


def cli() -> int:
    """The ``hydra-model-info`` console script: :func:`main` inside :func:`hydra_client.command.run_command`."""
    return run_command(main, prog="hydra-model-info")


if __name__ == "__main__":
    sys.exit(cli())
