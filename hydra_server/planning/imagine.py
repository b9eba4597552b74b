"""Imagine: a teacher-forced rollout of commanded actions, streamed frame by frame
(Sec. "Generative Grounding and Temporal Consistency"; Sec. "Latent Collision Detection",
Fig. vq_energy_spike: C_vq and C_ent at each rollout step).

It shows what the model expects the camera to see if the robot drives the given commands, with
the two latent collision signals per step, so a user can watch them rise before an impending
collision. Each frame is decoded and yielded as soon as it is ready; past H steps the context
slides onto the predicted observations and is re-encoded. Details: docs/planners.md §5.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import torch

from ..model.geometry import integrate_deltas, to_frame, wrap_angle
from ..model.hydra import HydraModel
from .costs import visual_entropy, visual_quantisation_error
from .types import History, pixels

__all__ = ["ImaginedFrame", "imagine"]


@dataclass
class ImaginedFrame:
    step: int  # 1..S: the frame predicted for t + step
    image: torch.Tensor  # (3, S, S) float in [0, 1]
    latent: torch.Tensor  # (C, h, w) scaled VAE latent (visual flow head)
    pose: torch.Tensor  # (3,) deterministic pose prediction, robot frame at t
    c_vq: float  # C_vq at this step
    c_ent: float  # C_ent at this step (nats)


def _compose(origin: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
    """T_origin * T_pose: poses (T, 3) given in the frame of ``origin`` (3,) -> the outer frame."""
    c, s = torch.cos(origin[2]), torch.sin(origin[2])
    x = origin[0] + c * poses[:, 0] - s * poses[:, 1]
    y = origin[1] + s * poses[:, 0] + c * poses[:, 1]
    return torch.stack([x, y, wrap_angle(origin[2] + poses[:, 2])], dim=-1)


def _valid(mask: torch.Tensor | None, K: int, device) -> torch.Tensor:
    return torch.ones(K, dtype=torch.bool, device=device) if mask is None else mask.to(device).bool()


def imagine(model: HydraModel, history: History, actions: torch.Tensor, *, nfe: int | None = None,
            generator: torch.Generator | None = None) -> Iterator[ImaginedFrame]:
    """Yield one :class:`ImaginedFrame` per commanded action a_t..a_{t+S-1} (``actions`` (S, 2),
    v m/s, w rad/s), each as soon as it is decoded. ``nfe``: visual flow-head Euler steps
    (default the model's nfe_visual). Inputs are checked here, before the first frame. The frames'
    tensors are made under inference mode: ``.clone()`` one before editing it in place."""
    if not isinstance(model, HydraModel):
        raise ValueError(f"model: expected a HydraModel, got {type(model).__name__}")
    if not isinstance(history, History):
        raise ValueError(f"history: expected a History, got {type(history).__name__}")
    if not isinstance(actions, torch.Tensor):
        raise ValueError(f"actions: expected a tensor of shape (S, 2), got {type(actions).__name__}")
    if actions.dim() != 2 or actions.shape[1] != 2 or actions.shape[0] < 1:
        raise ValueError(f"actions: expected shape (S >= 1, 2), got {tuple(actions.shape)}")
    if not bool(torch.isfinite(actions).all()):
        raise ValueError("actions: expected finite values, got NaN or inf")
    if nfe is not None and not (isinstance(nfe, int) and not isinstance(nfe, bool) and nfe >= 1):
        raise ValueError(f"nfe={nfe!r} is invalid: expected an integer >= 1 or None")
    if generator is not None and not isinstance(generator, torch.Generator):
        raise ValueError(f"generator: expected a torch.Generator or None, got {type(generator).__name__}")
    c = model.config
    K = c.context_length
    for name in ("poses", "actions"):
        t = getattr(history, name)
        if t.dim() != 2 or t.shape != (K, 3 if name == "poses" else 2):
            raise ValueError(f"history.{name}: expected shape ({K}, {3 if name == 'poses' else 2}), "
                             f"got {tuple(t.shape)}")
    if history.latents is not None:
        name, t, expected = "history.latents", history.latents, (K, c.latent_channels, c.latent_size, c.latent_size)
    else:
        name, t, expected = "history.images", history.images, (K, 3, c.image_size, c.image_size)
    if tuple(t.shape) != expected:
        raise ValueError(f"{name}: expected shape {expected}, got {tuple(t.shape)}")
    return _frames(model, history, actions, nfe or c.nfe_visual, generator)


def _frames(model: HydraModel, history: History, actions: torch.Tensor, nfe: int,
            generator: torch.Generator | None) -> Iterator[ImaginedFrame]:
    # inference_mode is entered per block and left before each yield: a suspended generator must
    # not leave the consumer's code running in inference mode.
    c = model.config
    K, H = c.context_length, c.horizon
    dev = next(model.parameters()).device
    with torch.inference_mode():
        if history.latents is not None:
            lat = history.latents.to(dev).float()  # (K, C, h, w)
        else:
            lat = model.encode_images(pixels(history.images, dev)[None])[0]
        # The window of the last K observations, in the frame of its newest pose.
        win_lat, win_pose = lat, history.poses.to(dev).float()  # (K, C, h, w), (K, 3)
        win_act = history.actions.to(dev).float()  # (K, 2)
        win_valid = [_valid(getattr(history, f), K, dev) for f in ("image_valid", "pose_valid", "action_valid")]
        cmd = actions.to(dev).float()  # (S, 2)
        origin = torch.zeros(3, device=dev)  # the window frame's pose in the robot frame at t
    S, done = cmd.shape[0], 0
    while done < S:
        h = min(H, S - done)
        with torch.inference_mode():
            ctx = model.encode_history(win_lat[None], win_pose[None], win_act[None],
                                       *(v[None] for v in win_valid))  # (1, H*P, d)
            chunk_act = cmd[done:done + h]  # (h, 2)
            # Teacher forcing: the commanded actions are the conditions, the poses masked.
            it = model.decode_intents(ctx, model.intent_queries(actions=chunk_act[None]))
            deltas = model.decode_deterministic(it.pose.quantized, it.action.quantized).pose_deltas  # (1, h, 3)
            poses = integrate_deltas(deltas)[0]  # (h, 3) window frame
            poses_t = _compose(origin, poses)  # (h, 3) robot frame at t
            c_vq = visual_quantisation_error(it.image.error)[0]  # (h,)
            c_ent = visual_entropy(it.image.logits)[0]  # (h,)
        chunk_lat = []
        for k in range(h):
            with torch.inference_mode():
                latent = model.flow_decode_image(it.image.quantized[:, k:k + 1], nfe=nfe,
                                                 generator=generator)  # (1, 1, C, h_l, w_l)
                image = model.decode_latents(latent)[0, 0]  # (3, S, S)
                chunk_lat.append(latent[0, 0])
                frame = ImaginedFrame(step=done + k + 1, image=image, latent=latent[0, 0], pose=poses_t[k],
                                      c_vq=float(c_vq[k]), c_ent=float(c_ent[k]))
            yield frame
        done += h
        if done >= S:
            break
        with torch.inference_mode():
            # Slide: keep the last K of (old window + predicted frames); the action of a predicted
            # observation O_{t+j} is a_{t+j-1}, the command that led to it (History's convention).
            new_origin = poses[-1]  # (3,) newest predicted pose, window frame
            win_lat = torch.cat([win_lat, torch.stack(chunk_lat)])[-K:]  # (K, C, h, w)
            win_pose = to_frame(torch.cat([win_pose, poses])[-K:], new_origin)  # (K, 3) newest at origin
            win_act = torch.cat([win_act, chunk_act])[-K:]  # (K, 2)
            ones = torch.ones(h, dtype=torch.bool, device=dev)
            win_valid = [torch.cat([v, ones])[-K:] for v in win_valid]
            origin = _compose(origin, new_origin[None])[0]
