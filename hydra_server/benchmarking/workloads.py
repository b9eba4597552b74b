"""The inputs every benchmark plans on: the paper's search budget, a synthetic history, and the
planners, built by :mod:`hydra_server.planning.registry` exactly as the server builds them.

Plan *time* depends on the architecture and on what each planner decodes, not on the weights, so
a random history on a random-weight model is a fair workload.
"""

from __future__ import annotations

import torch

__all__ = ["PAPER_ITERATIONS", "PAPER_CANDIDATES", "PAPER_HORIZON", "random_history", "build_planners"]

# Table global_planning: the same search budget for every planner.
PAPER_ITERATIONS, PAPER_CANDIDATES, PAPER_HORIZON = 3, 18, 12


def random_history(config, device, generator: torch.Generator, images: bool = False):
    """K random latents (or, with ``images``, K random frames in [0, 1], which the plan then
    VAE-encodes) with a straight 0.5 m/s drive as the pose/action history (robot frame at t)."""
    from ..planning.types import History

    K, C, L, dt = config.context_length, config.latent_channels, config.latent_size, config.dt
    v = 0.5
    x = -v * dt * torch.arange(K - 1, -1, -1, dtype=torch.float32)  # (K,) last = origin
    poses = torch.stack([x, torch.zeros(K), torch.zeros(K)], dim=-1)  # (K, 3)
    actions = torch.tensor([[v, 0.0]]).expand(K, 2).clone()  # (K, 2)
    if images:
        S = config.image_size
        frames = torch.rand(K, 3, S, S, generator=generator)
        return History(poses=poses.to(device), actions=actions.to(device), images=frames.to(device))
    latents = torch.randn(K, C, L, L, generator=generator)
    return History(poses=poses.to(device), actions=actions.to(device), latents=latents.to(device))


def build_planners(model, names, iterations: int, candidates: int, horizon: int) -> dict:
    """The named search planners on one model, sharing one code motion table, each at
    ``iterations`` x ``candidates`` x ``horizon`` except MPPI: VertiFormer's MPPI runs one
    iteration (Table global_planning), whatever N the others use."""
    from ..planning.motion import CodeMotionTable
    from ..planning.registry import PLANNERS, build_planner

    motion = CodeMotionTable(model)
    out = {}
    for name in names:
        if name not in PLANNERS:
            raise ValueError(f"planners: unknown planner {name!r}: expected some of {', '.join(PLANNERS)}")
        out[name] = build_planner(name, model, motion, iterations=None if name == "mppi" else iterations,
                                  candidates=candidates, horizon=horizon)
    return out
