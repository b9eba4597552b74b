"""``hydra-train``: train a Hydra checkpoint on GNM-format datasets.

    hydra-train --data DIR [DIR ...] --preset small --out FILE.safetensors (--minutes M | --steps S)
                [--set KEY=VALUE ...] [--resume FILE] [--vae FILE|DIR] [--vae-steps N] [--batch-size B] [--seed S]
                [--device auto|cpu|cuda] [--frame-step 1]

``--steps`` counts this run's optimizer steps (a resumed run continues the step count); with both
``--steps`` and ``--minutes`` the first limit reached ends the run. ``--vae`` takes the VAE from an
existing hydra-nav checkpoint (or a local diffusers AutoencoderKL folder) instead of fitting one.
Ctrl-C, SIGINT and SIGTERM save a checkpoint and exit with status 130. Any error is one line on stderr and exit
status 2. ``torchrun --nproc-per-node N --no-python hydra-train ...`` trains on N processes (one per GPU);
``--resume auto`` resumes --out when it exists, so torchrun's restarts carry on. docs/training.md
describes what is trained and recorded.
"""

from __future__ import annotations

import argparse
import logging
import shlex
import signal
import sys
from collections.abc import Sequence

from hydra_client.command import (
    CommandParser,
    fraction,
    non_negative_int,
    positive_float,
    positive_int,
    run_command,
    seed,
)

from ..model.config import OBJECTIVE_FIELDS, get_preset, parse_overrides, preset_names

__all__ = ["build_parser", "cli", "main"]


# The names hydra-data (.data_cli) imports its parser and flag types by.
_Parser, _positive_int, _positive_float = CommandParser, positive_int, positive_float


def build_parser() -> argparse.ArgumentParser:
    p = CommandParser(prog="hydra-train", description="Train a Hydra navigation World Action Model on GNM-format data "
                                               "(one folder per trajectory: 0.jpg..T.jpg + traj_data.pkl).")
    p.add_argument("--data", nargs="+", required=True, metavar="DIR", help="GNM dataset directories")
    p.add_argument("--preset", choices=preset_names(), default=None,
                   help="model preset (default: small; with --resume, the checkpoint's)")
    p.add_argument("--set", nargs="+", metavar="KEY=VALUE", dest="overrides",
                   help="change model config fields of the preset, e.g. --set anchor_weight=0 "
                        "flow_loss_reduction=mean: for ablations. Not with --resume (it keeps its checkpoint's "
                        "config); with --init only the objective's weights, e.g. image_flow_weight=0.1")
    p.add_argument("--out", required=True, metavar="FILE.safetensors", help="checkpoint to write")
    p.add_argument("--minutes", type=positive_float, help="wall-time budget of this run (VAE fit included)")
    p.add_argument("--steps", type=non_negative_int, help="optimizer steps of this run")
    p.add_argument("--resume", metavar="FILE|auto",
                   help="continue from this checkpoint (and FILE.optim.safetensors); auto: from --out when it exists, "
                        "to the step its run aimed for, else start as without --resume (for torchrun's restarts)")
    p.add_argument("--init", metavar="FILE|demo",
                   help="start from this checkpoint's weights (model and VAE), with a fresh optimizer and step count "
                        "(fine-tuning, or a new schedule warm-started from the shipped demo)")
    p.add_argument("--recentre-image-codes", action="store_true",
                   help="with --init: centre the image quantiser and refit its codebook by k-means on the model's "
                        "centred image intents (for checkpoints trained without centring, such as the demo)")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto",
                   help="auto (default): bf16 autocast on CUDA with bf16, else fp32 (on a CPU, even with AMX, "
                        "bf16 autocast trained slower)")
    p.add_argument("--schedule-epochs", type=positive_float, metavar="E",
                   help="epochs the infilling curriculum is laid out over (its warm-up takes the config's 10/60 "
                        "share); default: this run's end with --steps, else the config's epochs")
    p.add_argument("--vae", metavar="FILE|DIR",
                   help="take the VAE from this hydra-nav checkpoint (or a local diffusers folder) "
                        "instead of fitting one")
    p.add_argument("--vae-steps", type=positive_int, help="VAE fit steps (default 2000, capped at 20%% of --minutes)")
    p.add_argument("--vae-minutes", type=positive_float, help="VAE fit wall-time budget")
    p.add_argument("--vae-batch-size", type=positive_int, default=32, help="VAE fit batch size (default 32)")
    p.add_argument("--batch-size", type=positive_int, help="training batch size (default: the preset's)")
    p.add_argument("--seed", type=seed, default=0, help="random seed (default 0)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="default auto (CUDA if present)")
    p.add_argument("--frame-step", type=positive_int, default=1,
                   help="keep every k-th frame of a dataset recorded at k x 4 Hz (default 1)")
    p.add_argument("--lr", type=positive_float, help="peak learning rate (default: the preset's)")
    p.add_argument("--lr-schedule", choices=("constant", "cosine"), default="constant",
                   help="after warmup: constant (default) or cosine to 10%% at the last step (needs --steps)")
    p.add_argument("--warmup-steps", type=non_negative_int, default=100, help="linear lr warmup (default 100)")
    p.add_argument("--val-every", type=positive_int, default=200, help="validation period in steps (default 200)")
    p.add_argument("--val-fraction", type=fraction, default=0.1, help="held-out trajectory fraction (default 0.1)")
    p.add_argument("--split-seed", type=seed, default=0, help="seed of the train/val split hash")
    p.add_argument("--checkpoint-minutes", type=positive_float, default=10.0,
                   help="save a checkpoint this often (default 10)")
    p.add_argument("--latent-cache", metavar="DIR",
                   help="keep each trajectory's VAE latents in DIR and reuse them in later runs with the same VAE "
                        "(encoding the frames is the slowest part of starting a CPU run)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def _one_line(error: BaseException) -> str:
    return " ".join(str(error).split()) or type(error).__name__


def _stop_on_signals() -> dict:
    """SIGTERM (a session or a scheduler ending the run) and SIGINT stop training the way Ctrl-C
    does: a checkpoint at the current step, then status 130. SIGINT is re-armed because a
    background job starts with it ignored, and Python then never raises KeyboardInterrupt.
    Under torchrun (several processes) a signal only asks to stop: the processes stop together at
    the next step and rank 0 saves (raising inside a collective would leave the others waiting
    in it); torchrun's own SIGKILL, after its shutdown timeout, is the hard stop."""
    from .distributed import from_env, request_stop

    def stop(signum, frame):
        raise KeyboardInterrupt

    def ask(signum, frame):
        request_stop()

    several = from_env().distributed
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    signal.signal(signal.SIGTERM, ask if several else stop)
    signal.signal(signal.SIGINT, ask if several else signal.default_int_handler)
    return previous


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    prog = parser.prog
    if args.minutes is None and args.steps is None:
        parser.error("give --minutes or --steps")
    # --resume auto starts as without --resume when --out does not exist yet: --init, --vae and --set apply then.
    resume = None if args.resume == "auto" else args.resume
    if resume is not None and args.vae is not None:
        parser.error("--vae cannot be combined with --resume (a resumed run keeps its checkpoint's VAE)")
    if args.init is not None and (resume is not None or args.vae is not None):
        parser.error("--init cannot be combined with --resume or --vae (it starts from the checkpoint's weights and VAE)")
    if args.overrides is not None and resume is not None:
        parser.error("--set cannot be combined with --resume (a resumed run keeps its checkpoint's config)")
    objective = None
    if args.overrides is not None and args.init is not None:
        # A warm-started run keeps its checkpoint's config but for the objective's weights.
        try:
            objective = parse_overrides(args.overrides)
        except ValueError as e:
            parser.error(f"--set: {e}")
        if not set(objective) <= set(OBJECTIVE_FIELDS):
            parser.error(f"--set with --init changes only the objective's weights ({', '.join(OBJECTIVE_FIELDS)}), "
                         f"not {', '.join(sorted(set(objective) - set(OBJECTIVE_FIELDS)))}")
    if args.recentre_image_codes and args.init is None:
        parser.error("--recentre-image-codes needs --init")
    if args.lr_schedule == "cosine" and args.steps is None:
        parser.error("--lr-schedule cosine needs --steps")
    # A preset name, or with --set the preset's HydraConfig with the overrides (train takes either).
    preset = args.preset if args.preset is not None else (None if resume or args.init else "small")
    if args.overrides is not None and objective is None:
        try:  # parse_overrides' errors name the item, HydraConfig's the field
            preset = get_preset(preset).replace(**parse_overrides(args.overrides))
        except ValueError as e:
            parser.error(f"--set: {e}")
    logging.basicConfig(level=logging.INFO, format=f"{prog}: %(message)s")
    command = shlex.join([prog, *(sys.argv[1:] if argv is None else list(argv))])
    previous = _stop_on_signals()
    try:
        from .config import TrainConfig
        from .trainer import train

        if args.init == "demo":
            from ..model.loading import DEMO_CHECKPOINT

            args.init = str(DEMO_CHECKPOINT)
        config = TrainConfig(
            data_dirs=args.data, out=args.out, model_config=preset, steps=args.steps, minutes=args.minutes,
            resume=args.resume, init=args.init, recentre_image_codes=args.recentre_image_codes, objective=objective,
            vae=args.vae,
            vae_steps=args.vae_steps, vae_minutes=args.vae_minutes, vae_batch_size=args.vae_batch_size,
            seed=args.seed, device=args.device, batch_size=args.batch_size, frame_step=args.frame_step,
            val_fraction=args.val_fraction, split_seed=args.split_seed, val_every=args.val_every,
            checkpoint_minutes=args.checkpoint_minutes, schedule=args.lr_schedule, warmup_steps=args.warmup_steps,
            lr=args.lr, precision=args.precision, schedule_epochs=args.schedule_epochs,
            latent_store=args.latent_cache, command=command)
        result = train(config, progress=not args.no_progress)
    except (ValueError, OSError) as e:  # TrainError, GNMError, CheckpointError are ValueErrors
        print(f"{prog}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except RuntimeError as e:
        from .distributed import from_env

        w = from_env()
        if not w.distributed:
            raise
        # (a collective fails as a RuntimeError when another process of the run has died)
        print(f"{prog}: error: rank {w.rank}: {_one_line(e)}; if another process of the run failed first, its "
              "error is above", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    finally:  # main() may run inside another program (the tests): give its handlers back
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    val = result.val_losses["loss"] if result.val_losses else None
    print(f"{prog}: wrote {result.checkpoint} (step {result.steps}, "
          f"val loss {val:.4f})" if val is not None else f"{prog}: wrote {result.checkpoint} (step {result.steps})")
    return 130 if result.interrupted else 0


def cli() -> int:
    """The ``hydra-train`` console script: :func:`main` inside :func:`hydra_client.command.run_command`."""
    return run_command(main, prog="hydra-train")


if __name__ == "__main__":
    sys.exit(cli())
