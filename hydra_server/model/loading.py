"""A checkpoint spec -> a model on a device, for every command that loads one.

A spec is a ``.safetensors`` file, ``demo`` (the checkpoint shipped in the package) or
``preset:NAME`` (random weights, reported as untrained). One device resolver serves the server,
the trainer, the benchmarks and the simulator, so ``--device`` means the same everywhere.
Torch is imported inside the functions: ``hydra-server --help`` and a missing demo file need none.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["load_model", "LoadedModel", "ModelLoadError", "resolve_device", "checkpoint_path", "DEMO_CHECKPOINT"]

log = logging.getLogger("hydra_server")

DEMO_CHECKPOINT = Path(__file__).resolve().parent.parent / "assets" / "demo.safetensors"
# Checkpoint metadata not echoed in ModelInfo: the configs are large JSON the other fields already
# describe.
_METADATA_HIDDEN = ("model_config", "vae_config")


class ModelLoadError(ValueError):
    """The checkpoint spec or device does not give a usable model (the message says why)."""


@dataclass
class LoadedModel:
    model: object  # HydraModel, on its device, eval mode
    trained: bool
    source: str  # what was loaded, for logs
    device: str
    metadata: dict[str, str] = field(default_factory=dict)


def resolve_device(name="auto"):
    """``auto`` -> ``cuda`` when available else ``cpu``, as a ``torch.device``; ``cuda`` without
    CUDA, or any other device type, is a :class:`ModelLoadError`."""
    import torch

    if str(name) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda"):
        raise ModelLoadError(f"--device {str(name)!r}: expected auto, cpu, cuda or cuda:N")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ModelLoadError(f"--device {name}: CUDA is not available on this machine (use --device cpu)")
    return dev


def checkpoint_path(spec: str | Path) -> Path:
    """A file spec -> its path; ``demo`` -> the shipped :data:`DEMO_CHECKPOINT`."""
    return DEMO_CHECKPOINT if str(spec) == "demo" else Path(spec)


def load_model(spec: str, device="auto", *, seed: int = 0) -> LoadedModel:
    """A checkpoint spec -> a model in eval mode on the resolved device.

    - ``preset:NAME``: a randomly initialised preset (seeded, so runs are reproducible); reported
      as untrained everywhere (ModelInfo.trained false, a WARNING here).
    - ``demo``: the checkpoint shipped at ``hydra_server/assets/demo.safetensors``.
    - anything else: a ``.safetensors`` checkpoint file (never a pickle; see model.checkpoint).
    """
    if spec == "demo" and not DEMO_CHECKPOINT.is_file():  # checked first: no torch import to say so
        raise ModelLoadError(f"--checkpoint demo: the demo checkpoint is not shipped yet ({DEMO_CHECKPOINT} "
                             f"does not exist); use --checkpoint preset:small for an untrained model, or a "
                             f".safetensors file")
    import torch

    from .checkpoint import CheckpointError, load_checkpoint, read_checkpoint_metadata, redact_paths
    from .config import get_preset
    from .hydra import HydraModel

    dev = str(resolve_device(device))
    if spec.startswith("preset:"):
        name = spec[len("preset:"):]
        try:
            config = get_preset(name)
        except ValueError as e:
            raise ModelLoadError(f"--checkpoint {spec}: {e}") from None
        torch.manual_seed(seed)
        model = HydraModel(config).to(dev).eval()
        log.warning("serving preset %r with RANDOM weights: plans are meaningless (untrained model)", name)
        return LoadedModel(model, False, spec, dev, {"source": spec, "trained": "false"})
    path = checkpoint_path(spec)
    try:
        metadata = read_checkpoint_metadata(path)
        model = load_checkpoint(path, device=dev)
    except CheckpointError as e:
        raise ModelLoadError(str(e)) from None
    # Every client reads this (GetModelInfo): no folder of the machine that trained it.
    shown = {k: redact_paths(v) for k, v in metadata.items() if k not in _METADATA_HIDDEN}
    # A checkpoint is trained unless its producer said otherwise.
    trained = metadata.get("trained", "true").lower() not in ("false", "0", "no")
    if not trained:
        log.warning("checkpoint %s says it is untrained (metadata trained=%s)", path, metadata.get("trained"))
    return LoadedModel(model, trained, str(path), dev, shown)
