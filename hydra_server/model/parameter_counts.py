"""A preset's architecture and per-component parameter counts, what ``hydra-model-info`` prints.

The model is built on the meta device, so even the paper preset needs no memory and no weights.
Trainable parameters exclude the frozen VAE and the EMA codebooks (running means, updated without
gradients); both are listed separately.

The command itself also reports a trained checkpoint's health, which runs planners and the
training objective, so it lives above this layer, in diagnostics (docs/DESIGN.md, Layout).
"""

from __future__ import annotations

import torch

from .config import HydraConfig

__all__ = ["PAPER_PARAMETERS", "parameter_breakdown", "describe"]

# The paper's reported trainable size (Table global_planning).
PAPER_PARAMETERS = 143.29e6


def parameter_breakdown(model: torch.nn.Module) -> dict[str, int]:
    """Trainable parameters per top-level component (children and direct parameters)."""
    out: dict[str, int] = {}
    for name, child in model.named_children():
        n = sum(p.numel() for p in child.parameters() if p.requires_grad)
        if n:
            out[name] = n
    for name, p in model.named_parameters(recurse=False):
        if p.requires_grad:
            out[name] = p.numel()
    return out


def describe(config: HydraConfig) -> dict:
    """Everything ``hydra-model-info`` reports, as a JSON-serialisable dict."""
    from .hydra import HydraModel

    with torch.device("meta"):
        model = HydraModel(config)
    components = parameter_breakdown(model)
    codebooks = {name: mod.embedding.numel() for name, mod in model.named_children() if name.endswith("_codebook")}
    return {
        "preset": config.name,
        "trainable_parameters": sum(components.values()),
        "components": components,
        "vae_parameters": sum(p.numel() for p in model.vae.parameters()),
        "codebook_entries_ema": codebooks,
        "shapes": {
            "image_size": config.image_size, "latent": [config.latent_channels, config.latent_size,
                                                        config.latent_size],
            "tokens_per_frame": config.tokens_per_frame, "context_length": config.context_length,
            "horizon": config.horizon, "d_model": config.d_model, "code_dim": config.code_dim,
            "codebooks": {"image": config.image_codebook_size, "pose": config.pose_codebook_size,
                          "action": config.action_codebook_size},
        },
        "config": config.to_dict(),
    }


def _table(info: dict) -> str:
    lines = [f"Hydra preset {info['preset']!r}", f"{'component':<24}{'parameters':>16}"]
    for name, n in info["components"].items():
        lines.append(f"{name:<24}{n:>16,}")
    total = info["trainable_parameters"]
    lines.append(f"{'trainable total':<24}{total:>16,}  ({total / 1e6:.2f} M)")
    if info["preset"] == "paper":
        lines.append(f"{'paper reports':<24}{int(PAPER_PARAMETERS):>16,}  "
                     f"({100 * (total - PAPER_PARAMETERS) / PAPER_PARAMETERS:+.2f} %)")
    lines.append(f"{'frozen VAE (excluded)':<24}{info['vae_parameters']:>16,}")
    for name, n in info["codebook_entries_ema"].items():
        lines.append(f"{name + ' (EMA buffer)':<24}{n:>16,}")
    s = info["shapes"]
    lines.append(f"image {s['image_size']}^2 -> latent {'x'.join(map(str, s['latent']))}, "
                 f"P={s['tokens_per_frame']} tokens/frame, K={s['context_length']}, H={s['horizon']}, "
                 f"d={s['d_model']}, codebooks {s['codebooks']}")
    return "\n".join(lines)
