"""``hydra-convert``: turn a plain PyTorch state dict into a hydra-nav ``.safetensors`` checkpoint.

    hydra-convert IN.pt --preset NAME | --config CONFIG.json --out OUT.safetensors [--vae-folder DIR]

This is the one place a ``torch.save`` file is read, and it is read with
``torch.load(weights_only=True)``, which restores tensors and plain containers but refuses to
construct arbitrary objects. The server itself only ever reads safetensors. The input may be a
bare state dict or a training checkpoint holding it under ``"state_dict"`` or ``"model"``; keys
and shapes are checked against the model the config describes before any real model is built.
"""

from __future__ import annotations

import pickle
import sys
from pathlib import Path
from typing import Any, Sequence

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file

from hydra_client.command import CommandParser, run_command

from .checkpoint import VAE_PREFIX, CheckpointError, check_state_compatible, looks_like_torch_save, save_checkpoint
from .config import HydraConfig, get_preset, preset_names
from .hydra import HydraModel
from .vae import VAEAdapter

__all__ = ["cli", "convert", "main"]

# DataParallel / DistributedDataParallel wrap the model and prefix every key with this.
_WRAPPER_PREFIX = "module."


def _extract_state_dict(obj: Any, source: str) -> dict[str, torch.Tensor]:
    """The state dict inside a loaded file: bare, or under "state_dict" / "model"."""
    if isinstance(obj, dict) and obj and not all(isinstance(v, torch.Tensor) for v in obj.values()):
        for key in ("state_dict", "model"):
            if isinstance(obj.get(key), dict):
                obj = obj[key]
                break
    if not isinstance(obj, dict) or not obj:
        raise CheckpointError(f"{source}: expected a state dict (or a dict holding one under 'state_dict' or "
                              f"'model'), got {type(obj).__name__}")
    for key, value in obj.items():
        if not isinstance(key, str) or not isinstance(value, torch.Tensor):
            raise CheckpointError(f"{source}: state dict entry {key!r} is a {type(value).__name__}, expected a tensor")
    if all(k.startswith(_WRAPPER_PREFIX) for k in obj):
        obj = {k[len(_WRAPPER_PREFIX):]: v for k, v in obj.items()}
    return obj


def _load_plain(path: Path) -> Any:
    if path.suffix == ".safetensors":
        try:
            return load_file(str(path))
        except SafetensorError as e:
            raise CheckpointError(f"{path}: not a readable safetensors file, truncated or corrupt ({e})") from None
    if not looks_like_torch_save(path):
        raise CheckpointError(f"{path}: not a torch.save file (truncated or corrupt)")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        # torch's message is a page of advice to pass weights_only=False; keep only the cause.
        cause = str(e).partition("WeightsUnpickler error:")[2].strip().split("\n")[0].strip() or str(e).split("\n")[0]
        if "Unsupported global" in cause:
            culprit = cause.split(" was not an allowed global")[0]  # drop the advice to allowlist it
            raise CheckpointError(f"{path}: holds objects other than tensors and plain containers, which "
                                  f"hydra-convert refuses to unpickle ({culprit})") from None
        raise CheckpointError(f"{path}: not a readable torch.save file, truncated or corrupt ({cause})") from None
    except Exception as e:  # torch.load reports a damaged file as RuntimeError, EOFError, KeyError, ...
        raise CheckpointError(f"{path}: not a readable torch.save file, truncated or corrupt "
                              f"({type(e).__name__}: {e})") from None


def convert(
    input_path: str | Path,
    config: HydraConfig,
    out: str | Path,
    *,
    vae_folder: str | Path | None = None,
) -> Path:
    """Convert ``input_path`` to a checkpoint at ``out``; returns ``out``.

    With ``vae_folder`` the VAE comes from that local diffusers folder and is referenced, not
    embedded; ``vae.`` keys in the input are then optional (if present they must equal the
    folder's weights).
    """
    input_path, out = Path(input_path), Path(out)
    if not input_path.is_file():
        raise CheckpointError(f"input file not found: {str(input_path)!r}")
    if out.suffix != ".safetensors":
        raise CheckpointError(f"--out {str(out)!r}: expected a .safetensors file name")
    state = _extract_state_dict(_load_plain(input_path), str(input_path))

    # Shapes only: a meta-device model allocates nothing, so a wrong file fails in milliseconds.
    with torch.device("meta"):
        reference = HydraModel(config).state_dict()
    expected = {k: (tuple(v.shape), v.dtype) for k, v in reference.items()
                if vae_folder is None or not k.startswith(VAE_PREFIX) or k in state}
    found = {k: (tuple(v.shape), v.dtype) for k, v in state.items()}
    hint = ""
    if vae_folder is None and any(k.startswith(VAE_PREFIX) for k in expected if k not in found):
        hint = "if the VAE weights are kept apart, pass --vae-folder DIR"
    check_state_compatible(expected, found, str(input_path), hint_missing=hint)

    vae = None
    if vae_folder is not None:
        vae = VAEAdapter.from_folder(vae_folder, config_fallback=config.vae, image_size=config.image_size)
    model = HydraModel(config, vae=vae)
    model.load_state_dict(state, strict=False)  # completeness was checked above, with names
    return save_checkpoint(model, out, {"converted_from": input_path.name}, vae_folder=vae_folder)


def _one_line(error: BaseException) -> str:
    return " ".join(str(error).split()) or type(error).__name__


def main(argv: Sequence[str] | None = None) -> int:
    parser = CommandParser(
        prog="hydra-convert",
        description="Convert a plain PyTorch state dict (.pt/.pth) into a hydra-nav .safetensors checkpoint.",
    )
    parser.add_argument("input", metavar="IN", help="state dict file written by torch.save")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--preset", choices=preset_names(), help="model configuration preset")
    source.add_argument("--config", metavar="JSONFILE", help="model configuration as JSON (HydraConfig)")
    parser.add_argument("--out", required=True, metavar="OUT.safetensors", help="checkpoint to write")
    parser.add_argument("--vae-folder", metavar="DIR",
                        help="reference this local diffusers AutoencoderKL folder instead of embedding the VAE")
    args = parser.parse_args(argv)
    try:
        if args.preset is not None:
            config = get_preset(args.preset)
        else:
            try:
                config = HydraConfig.from_json(Path(args.config).read_text())
            except (OSError, ValueError, TypeError) as e:
                raise CheckpointError(f"--config {args.config}: {e}") from None
        out = convert(args.input, config, args.out, vae_folder=args.vae_folder)
    except (ValueError, OSError) as e:  # CheckpointError is a ValueError
        print(f"hydra-convert: error: {_one_line(e)}", file=sys.stderr)
        return 2
    print(f"hydra-convert: wrote {out} (config {config.name!r})")
    return 0


def cli() -> int:
    """The ``hydra-convert`` console script: :func:`main` inside :func:`hydra_client.command.run_command`."""
    return run_command(main, prog="hydra-convert")


if __name__ == "__main__":
    sys.exit(cli())
