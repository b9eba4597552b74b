"""Per-request planning state: the history encoded once, the unbiased expert prior, and the
decode helpers every planner shares.

All tensors carry a leading candidate axis B; the context itself has batch 1, and its memory
keys/values are computed once and shared by every decoder pass of the request. Its model calls
go through :mod:`.batching`, so several requests' contexts can share the encoder's pass.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import cached_property

import torch

from ..model.geometry import integrate_deltas
from ..model.hydra import HydraModel, Intents
from .batching import DecodeCall, EncodeCall, Steps
from .frame_cache import FrameCache
from .frame_latents import frame_latent
from .types import Goal, History

__all__ = ["PlanningContext", "Rollout"]


@dataclass
class Rollout:
    """Deterministic decode of B candidates' codes."""

    pose_codes: torch.Tensor  # (B, h)
    action_codes: torch.Tensor  # (B, h)
    poses: torch.Tensor  # (B, h, 3) robot frame at t
    actions: torch.Tensor  # (B, h, 2)


class PlanningContext:
    """Encodes a :class:`History` once and decodes the unconditional prior for ``horizon`` steps.

    ``forbidden_pose`` / ``forbidden_action`` (V,) bool are applied to every quantisation made
    through this context, so no planner can pick a masked code. ``frame_cache``: the robot's
    :class:`~.frame_cache.FrameCache`, so frames (and a goal image) it has seen are not encoded
    again; ``timing`` then counts the frames encoded and found (``vae_frames_*``).
    """

    def __init__(self, model: HydraModel, history: History, horizon: int,
                 forbidden_pose: torch.Tensor | None = None, forbidden_action: torch.Tensor | None = None,
                 frame_cache: FrameCache | None = None):
        from .batching import run_alone

        run_alone(model, self._build(model, history, horizon, forbidden_pose, forbidden_action, frame_cache))

    @classmethod
    def steps(cls, model: HydraModel, history: History, horizon: int, forbidden_pose: torch.Tensor | None = None,
              forbidden_action: torch.Tensor | None = None, frame_cache: FrameCache | None = None) -> Steps:
        """The context built as a generator of model calls (:mod:`.batching`): its history
        encode, then its prior's decode, each answered alone or batched with other requests'."""
        ctx = cls.__new__(cls)
        yield from ctx._build(model, history, horizon, forbidden_pose, forbidden_action, frame_cache)
        return ctx

    def _build(self, model: HydraModel, history: History, horizon: int, forbidden_pose: torch.Tensor | None,
               forbidden_action: torch.Tensor | None, frame_cache: FrameCache | None) -> Steps:
        c = model.config
        if not 1 <= horizon <= c.horizon:
            raise ValueError(f"horizon={horizon} is invalid: expected 1..{c.horizon}")
        self.model, self.horizon = model, horizon
        self.device = next(model.parameters()).device
        self.forbidden_pose, self.forbidden_action = forbidden_pose, forbidden_action
        self.frame_cache = frame_cache
        self.timing: dict[str, float] = {}
        t0 = time.perf_counter()
        # Per layer K/V, shared by every decode below.
        self.memory, vae_s, frames = yield self._encode_call(history)
        self.prior_query = model.intent_queries(batch_size=1, horizon=horizon)  # (1, h, d)
        self.prior = yield self.decode_call(self.prior_query)
        self.prior_rollout = self.rollout(self.prior.pose.codes, self.prior.action.codes)
        # Counts beside the seconds: where this plan's frame latents came from.
        self.timing.update(vae=vae_s, encode=time.perf_counter() - t0 - vae_s, vae_frames_encoded=frames.encoded,
                           vae_frames_cached=frames.cached)

    def _encode_call(self, history: History) -> EncodeCall:
        c, dev = self.model.config, self.device
        frames = history.latents if history.latents is not None else history.images
        if frames.shape[0] != c.context_length:
            raise ValueError(f"history: expected {c.context_length} observations, got {frames.shape[0]}")

        def opt(m):
            return None if m is None else m.to(dev)[None]  # (1, K)

        return EncodeCall(
            poses=history.poses.to(dev).float()[None], actions=history.actions.to(dev).float()[None],  # (1, K, .)
            latents=None if history.latents is None else history.latents.to(dev).float()[None],  # (1, K, C, h, w)
            images=None if history.images is None else history.images[None],  # (1, K, 3, S, S), scaled per frame
            image_valid=opt(history.image_valid), pose_valid=opt(history.pose_valid),
            action_valid=opt(history.action_valid), image_digests=history.image_digests,
            frame_cache=self.frame_cache)

    def goal_latent(self, goal: Goal) -> torch.Tensor | None:
        """The goal view as a latent (C, h, w), VAE-encoding a goal image if needed."""
        if goal.latent is not None:
            return goal.latent.to(self.device).float()
        if goal.image is not None:
            return frame_latent(self.model, goal.image, self.device, self.frame_cache)[0]
        return None

    def decode(self, queries: torch.Tensor) -> Intents:
        """One batched decoder pass for queries (B, h, d) against the shared memory."""
        return self.model.decode_intents(self.memory, queries, self.forbidden_pose, self.forbidden_action)

    def decode_call(self, queries: torch.Tensor, image: bool = True) -> DecodeCall:
        """:meth:`decode` as a call a batchable search yields (``it = yield ctx.decode_call(q)``);
        ``image=False`` when only its pose and action codes are read."""
        return DecodeCall(self.memory, queries, self.forbidden_pose, self.forbidden_action, image)

    def rollout(self, pose_codes: torch.Tensor, action_codes: torch.Tensor) -> Rollout:
        """Deterministic linear heads on codes (B, h) -> integrated poses and actions."""
        m = self.model
        dec = m.decode_deterministic(m.pose_codebook.lookup(pose_codes), m.action_codebook.lookup(action_codes))
        return Rollout(pose_codes, action_codes, integrate_deltas(dec.pose_deltas), dec.actions)

    def decode_pose_intents(self, pose_z: torch.Tensor) -> torch.Tensor:
        """Re-quantise continuous pose intents (B, h, D) through the pose codebook -> codes (B, h)."""
        return self.model.pose_codebook(pose_z, self.forbidden_pose).codes

    def action_codes_for(self, actions: torch.Tensor) -> torch.Tensor:
        """The allowed action codes whose deterministic decode is nearest each command (in the
        data's standardised (v, w) units): actions (B, h, 2) -> codes (B, h). No decoder pass:
        the codes of the commands the robot will execute, for C_prior to score."""
        table = self._action_table  # (V, 2)
        d = torch.cdist(self.model.action_target.normalize(actions.to(table)).flatten(0, -2), table)  # (B*h, V)
        if self.forbidden_action is not None:
            d = d.masked_fill(self.forbidden_action.to(d.device), float("inf"))
        return d.argmin(-1).reshape(actions.shape[:-1])

    @cached_property
    def _action_table(self) -> torch.Tensor:
        """Every action code's deterministic command, standardised: (V, 2), once per request."""
        m = self.model
        return m.action_target.normalize(m.action_det(m.action_codebook.codebook()))

    def rollout_actions(self, actions: torch.Tensor) -> Intents:
        """Forward kinodynamics: decode with actions (B, h, 2) given and poses masked."""
        return self.decode(self.model.intent_queries(actions=actions))

    def flow_decode(self, pose_codes: torch.Tensor, action_codes: torch.Tensor,
                    generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The flow heads (NFE from the config, 10 in the paper) on codes (B, h) -> integrated
        poses (B, h, 3) and actions (B, h, 2).

        Always in fp32, autocast or not: these are the commands the robot executes, and at the
        winner's batch of one the bf16 casts cost more than they save
        (benchmarks/results/runtime_options.md)."""
        m = self.model
        with torch.autocast(self.device.type, enabled=False):
            deltas = m.flow_decode_pose(m.pose_codebook.lookup(pose_codes), generator=generator)
            actions = m.flow_decode_action(m.action_codebook.lookup(action_codes), generator=generator)
        return integrate_deltas(deltas), actions
