"""The AdamW state beside a checkpoint, as safetensors (never a pickle): ``OUT.optim.safetensors``.

Per parameter ``exp_avg``, ``exp_avg_sq`` and ``step`` tensors keyed by parameter name, the
param-group hyper-parameters and parameter names as JSON metadata, and any extra tensors (the
trainer's RNG states). docs/training.md describes the file and when a resume restores it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch

from ..model.checkpoint import atomic_save_safetensors
from .config import TrainError

__all__ = ["OPTIM_FORMAT", "OPTIM_FORMAT_VERSION", "load_optimizer_state", "optimizer_path", "save_optimizer_state"]

OPTIM_FORMAT = "hydra-nav-optimizer"
OPTIM_FORMAT_VERSION = "1"


def optimizer_path(checkpoint: str | os.PathLike[str]) -> Path:
    """``OUT.safetensors`` -> ``OUT.optim.safetensors``."""
    p = Path(checkpoint)
    return p.with_name(p.name[:-len(".safetensors")] + ".optim.safetensors" if p.name.endswith(".safetensors")
                       else p.name + ".optim.safetensors")



def _param_names(model: torch.nn.Module) -> dict[int, str]:
    return {id(p): name for name, p in model.named_parameters()}


def save_optimizer_state(optimizer: torch.optim.Optimizer, model: torch.nn.Module, path: str | os.PathLike[str],
                         *, metadata: dict[str, str] | None = None,
                         extra_tensors: dict[str, torch.Tensor] | None = None) -> Path:
    """Write the optimizer state as safetensors (tensors + JSON metadata), atomically."""
    path = Path(path)
    names = _param_names(model)
    tensors: dict[str, torch.Tensor] = {}
    groups = []
    for group in optimizer.param_groups:
        hyper = {k: v for k, v in group.items() if k != "params"}
        hyper = {k: (list(v) if isinstance(v, tuple) else v) for k, v in hyper.items()}
        groups.append({"hyper": hyper, "params": [names[id(p)] for p in group["params"]]})
        for p in group["params"]:
            for key, value in optimizer.state.get(p, {}).items():
                if not isinstance(value, torch.Tensor):
                    value = torch.tensor(value)
                tensors[f"state.{names[id(p)]}.{key}"] = value.detach().to("cpu", copy=True).contiguous()
    for key, value in (extra_tensors or {}).items():
        tensors[key] = value.detach().to("cpu", copy=True).contiguous()
    meta = {"format": OPTIM_FORMAT, "format_version": OPTIM_FORMAT_VERSION, "optimizer": type(optimizer).__name__,
            "param_groups": json.dumps(groups)}
    meta.update(metadata or {})
    atomic_save_safetensors(tensors, path, meta)
    return path


def load_optimizer_state(optimizer: torch.optim.Optimizer, model: torch.nn.Module,
                         path: str | os.PathLike[str]) -> tuple[dict[str, str], dict[str, torch.Tensor]]:
    """Restore what :func:`save_optimizer_state` wrote into ``optimizer`` (built over ``model``).
    Returns (metadata, extra tensors). Raises TrainError naming the mismatch."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta = dict(f.metadata() or {})
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open is not iterable)
    except (SafetensorError, OSError) as e:
        raise TrainError(f"optimizer state {str(path)!r} is not a readable safetensors file: {e}") from None
    if meta.get("format") != OPTIM_FORMAT or meta.get("format_version") != OPTIM_FORMAT_VERSION:
        raise TrainError(f"optimizer state {str(path)!r}: format {meta.get('format')!r} version "
                         f"{meta.get('format_version')!r}, expected {OPTIM_FORMAT!r} {OPTIM_FORMAT_VERSION!r}")
    if meta.get("optimizer") != type(optimizer).__name__:
        raise TrainError(f"optimizer state {str(path)!r} is for {meta.get('optimizer')}, "
                         f"not {type(optimizer).__name__}")
    try:
        groups = json.loads(meta["param_groups"])
    except (KeyError, json.JSONDecodeError) as e:
        raise TrainError(f"optimizer state {str(path)!r}: unreadable param_groups metadata ({e})") from None
    names = _param_names(model)
    if len(groups) != len(optimizer.param_groups):
        raise TrainError(f"optimizer state {str(path)!r}: {len(groups)} parameter groups, the optimizer has "
                         f"{len(optimizer.param_groups)}")
    state_dict: dict[str, Any] = {"state": {}, "param_groups": []}
    index = 0
    for saved, group in zip(groups, optimizer.param_groups):
        current = [names[id(p)] for p in group["params"]]
        if saved["params"] != current:
            diff = sorted(set(saved["params"]) ^ set(current))[:5]
            raise TrainError(f"optimizer state {str(path)!r} was saved for different parameters "
                             f"(e.g. {', '.join(diff) or 'a different order'})")
        hyper = dict(saved["hyper"])
        if "betas" in hyper:
            hyper["betas"] = tuple(hyper["betas"])
        ids = []
        for name, p in zip(current, group["params"]):
            entry = {}
            for key in ("step", "exp_avg", "exp_avg_sq", "max_exp_avg_sq"):
                t = tensors.get(f"state.{name}.{key}")
                if t is None:
                    continue
                if key != "step" and t.shape != p.shape:
                    raise TrainError(f"optimizer state {str(path)!r}: {name}.{key} has shape {tuple(t.shape)}, "
                                     f"the parameter {tuple(p.shape)}")
                entry[key] = t
            if entry:
                state_dict["state"][index] = entry
            ids.append(index)
            index += 1
        state_dict["param_groups"].append({**hyper, "params": ids})
    optimizer.load_state_dict(state_dict)
    extra = {k: v for k, v in tensors.items() if not k.startswith("state.")}
    return meta, extra
