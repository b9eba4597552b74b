"""The Hydra World Action Model (Sec. "Hydra"; docs/DESIGN.md §3).

:class:`HydraModel` holds the VAE, the history encoder, the intent decoder, the three codebooks
and the deterministic and flow heads, and exposes each stage as its own call
(``encode_history``, ``intent_queries``, ``decode_intents``, ``decode_deterministic``,
``flow_decode_*``) so the planners can run the encoder once per request and the decoder once per
search iteration. ``decode_intents`` shares one context's memory among many candidate queries
(and several robots' contexts among theirs), which is the planners' hot path. Data flow and
tensor shapes: docs/model.md §2.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .anchor import GroundTruthEmbedding
from .config import HydraConfig
from .flow import PointwiseFlowHead, VisualFlowHead
from .normalizer import TargetNormalizer
from .tokenizer import EarlyFusionTokenizer, patchify, unpatchify
from .transformer import HistoryEncoder, IntentDecoder
from .vae import VAEAdapter
from .vq import VectorQuantizer, VQOutput

__all__ = ["HydraModel", "Intents", "DeterministicDecode"]


@dataclass
class Intents:
    """Decoder output for a batch of queries."""

    tokens: torch.Tensor  # (B, h, P, d) raw intent tokens z_e
    image: VQOutput | None  # z (B, h, P, D), logits (B, h, P, V_i), codes/error (B, h, P); None: not asked for
    pose: VQOutput  # z (B, h, D), logits (B, h, V_p), codes/error (B, h)
    action: VQOutput  # z (B, h, D), logits (B, h, V_a), codes/error (B, h)


@dataclass
class DeterministicDecode:
    pose_deltas: torch.Tensor  # (B, h, 3) body-frame per-step deltas (m, m, rad)
    actions: torch.Tensor  # (B, h, 2) (v m/s, w rad/s)
    latents: torch.Tensor  # (B, h, C, h_l, w_l) scaled VAE latents


def _check_shape(name: str, t: torch.Tensor, expected: tuple) -> None:
    """Raise ValueError naming the argument when a tensor's shape differs (None = any size)."""
    ok = t.dim() == len(expected) and all(e is None or e == s for e, s in zip(expected, t.shape))
    if not ok:
        exp = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ")"
        raise ValueError(f"{name}: expected shape {exp}, got {tuple(t.shape)}")


class HydraModel(nn.Module):
    def __init__(self, config: HydraConfig, vae: VAEAdapter | None = None):
        super().__init__()
        c = self.config = config
        d, D = c.d_model, c.code_dim
        self.vae = vae if vae is not None else VAEAdapter(c.vae, c.image_size)
        self.tokenizer = EarlyFusionTokenizer(c)
        # H*P learnable prediction tokens (docs/DESIGN.md §3): one per future step and spatial slot, so
        # each slot of the context can specialise. With these the paper preset lands on 143.2 M.
        self.prediction_tokens = nn.Parameter(torch.randn(c.horizon, c.tokens_per_frame, d) * 0.02)
        self.encoder = HistoryEncoder(d, c.n_heads, c.ff_dim, c.encoder_layers, c.dropout, c.attention_dropout)
        self.decoder = IntentDecoder(d, c.n_heads, c.ff_dim, c.decoder_layers, c.dropout, c.attention_dropout)
        # Deterministic linear anchoring: one linear projection per modality before its codebook
        # (App. "Information Bottleneck and Posterior Collapse"; a deep projection lowers perplexity).
        self.image_projection = nn.Linear(d, D)
        self.pose_projection = nn.Linear(d, D)
        self.action_projection = nn.Linear(d, D)
        vq = dict(decay=c.ema_decay, commitment=c.commitment, temperature=c.vq_temperature,
                  dead_threshold=c.dead_code_threshold)
        fit_targets = c.image_codebook_fit == "targets"
        self.image_codebook = VectorQuantizer(c.image_codebook_size, D, centre=c.image_vq_centering and not fit_targets,
                                              fit_on=c.image_codebook_fit,
                                              learn_temperature=c.image_code_ce_weight > 0, **vq)
        # The frozen embedding of the ground-truth future the image codes are fitted on (.anchor).
        self.image_target_embedding = (GroundTruthEmbedding(c.patch_dim, D, decay=c.ema_decay) if fit_targets
                                       else None)
        self.pose_codebook = VectorQuantizer(c.pose_codebook_size, D, **vq)
        self.action_codebook = VectorQuantizer(c.action_codebook_size, D, **vq)
        # Deterministic heads: quantised code -> signal, trained with MSE (weight 0.1). The pose
        # and action heads (deterministic and flow) work in standardised units (see .normalizer).
        self.pose_target = TargetNormalizer(3)
        self.action_target = TargetNormalizer(2)
        self.pose_det_head = nn.Linear(D, 3)
        self.action_det_head = nn.Linear(D, 2)
        self.image_det_head = nn.Linear(D, c.patch_dim)
        # Flow-matching heads.
        self.pose_flow_head = PointwiseFlowHead(3, D, c.flow_hidden, c.pose_flow_depth, c.flow_mlp_ratio)
        self.action_flow_head = PointwiseFlowHead(2, D, c.flow_hidden, c.action_flow_depth, c.flow_mlp_ratio)
        self.visual_flow_head = VisualFlowHead(c.patch_dim, D, c.flow_hidden, c.visual_flow_depth,
                                               c.visual_flow_heads, c.flow_mlp_ratio, c.grid_size)

    # --- VAE ----------------------------------------------------------------------------------
    def encode_images(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, T, 3, S, S) float in [0, 1] -> latents (B, T, C, h_l, w_l)."""
        c = self.config
        _check_shape("images", images, (None, None, 3, c.image_size, c.image_size))
        B, T = images.shape[:2]
        lat = self.vae.encode(images.reshape(B * T, *images.shape[2:]))  # (B*T, C, h_l, w_l)
        return lat.reshape(B, T, *lat.shape[1:])

    def decode_latents(self, latents: torch.Tensor) -> torch.Tensor:
        """latents (B, T, C, h_l, w_l) -> images (B, T, 3, S, S) in [0, 1]."""
        B, T = latents.shape[:2]
        img = self.vae.decode(latents.reshape(B * T, *latents.shape[2:]))  # (B*T, 3, S, S)
        return img.reshape(B, T, *img.shape[1:])

    # --- encoder ------------------------------------------------------------------------------
    def _step_times(self, start: int, count: int, device) -> torch.Tensor:
        return torch.arange(start, start + count, device=device)

    def encode_history(self, latents: torch.Tensor, poses: torch.Tensor, actions: torch.Tensor,
                       image_valid: torch.Tensor | None = None, pose_valid: torch.Tensor | None = None,
                       action_valid: torch.Tensor | None = None) -> torch.Tensor:
        """Encode the history once -> context tokens ctx (B, H*P, d).

        latents (B, K, C, h_l, w_l); poses (B, K, 3) in the robot frame at t (last = origin);
        actions (B, K, 2) = a_{t-K}..a_{t-1}; ``*_valid`` (B, K) bool, False = missing (mask embedding).
        """
        c = self.config
        B = latents.shape[0]
        K, H, P, d = c.context_length, c.horizon, c.tokens_per_frame, c.d_model
        _check_shape("latents", latents, (B, K, c.latent_channels, c.latent_size, c.latent_size))
        _check_shape("poses", poses, (B, K, 3))
        _check_shape("actions", actions, (B, K, 2))
        for name, m in (("image_valid", image_valid), ("pose_valid", pose_valid), ("action_valid", action_valid)):
            if m is not None:
                _check_shape(name, m, (B, K))
        hist = self.tokenizer.history_tokens(latents, poses, actions, image_valid, pose_valid, action_valid)
        hist = hist + self.tokenizer.positional_encoding(self._step_times(1 - K, K, latents.device))  # (B, K, P, d)
        pred = self.prediction_tokens[None] + self.tokenizer.positional_encoding(
            self._step_times(1, H, latents.device))  # (1, H, P, d)
        x = torch.cat([hist.reshape(B, K * P, d), pred.expand(B, H, P, d).reshape(B, H * P, d)], dim=1)
        out = self.encoder(x)  # (B, (K+H)*P, d)
        return out[:, K * P:]  # (B, H*P, d): the outputs at the prediction positions

    # --- decoder ------------------------------------------------------------------------------
    def intent_queries(self, poses: torch.Tensor | None = None, actions: torch.Tensor | None = None,
                       pose_valid: torch.Tensor | None = None, action_valid: torch.Tensor | None = None,
                       *, batch_size: int | None = None, horizon: int | None = None) -> torch.Tensor:
        """Continuous per-step intent queries q (B, h, d) from intended future poses (B, h, 3)
        (robot frame at t) and/or actions (B, h, 2) (a_t..a_{t+h-1}); None = masked. With both
        None this is the unconditional query of the unbiased expert prior (give batch_size/horizon)."""
        ref = poses if poses is not None else actions
        B = ref.shape[0] if ref is not None else (batch_size or 1)
        h = ref.shape[1] if ref is not None else (horizon or self.config.horizon)
        if not 1 <= h <= self.config.horizon:
            raise ValueError(f"horizon={h} is invalid: expected 1..{self.config.horizon}")
        if poses is not None:
            _check_shape("poses", poses, (B, h, 3))
        if actions is not None:
            _check_shape("actions", actions, (B, h, 2))
        return self.tokenizer.query_steps(poses, pose_valid, actions, action_valid, (B, h))

    def memory_kv(self, ctx: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per-layer cross-attention keys/values of ctx (Bm, H*P, d); compute once, decode many."""
        return self.decoder.memory_kv(ctx)

    def decode_intents(self, ctx: torch.Tensor | list, queries: torch.Tensor,
                       forbidden_pose: torch.Tensor | None = None,
                       forbidden_action: torch.Tensor | None = None, *, image: bool = True) -> Intents:
        """Decode queries (B, h, d) against ctx (Bm, H*P, d), Bm dividing B — or its precomputed
        :meth:`memory_kv` — into intent tokens and their per-modality quantisation. ``image=False``
        skips the visual codebook (``Intents.image`` is None): a pass read only for its pose codes
        needs no B*h*P x V_i similarity matrix."""
        c = self.config
        P, d = c.tokens_per_frame, c.d_model
        B, h, _ = queries.shape
        kv = ctx if isinstance(ctx, list) else self.memory_kv(ctx)
        pos = self.tokenizer.positional_encoding(self._step_times(1, h, queries.device))  # (h, P, d)
        x = (queries[:, :, None, :] + pos).reshape(B, h * P, d)  # (B, h*P, d)
        tokens = self.decoder(x, kv).reshape(B, h, P, d)  # (B, h, P, d)
        return Intents(tokens=tokens, **self.quantize_tokens(tokens, forbidden_pose, forbidden_action, image=image))

    def quantize_tokens(self, tokens: torch.Tensor, forbidden_pose: torch.Tensor | None = None,
                        forbidden_action: torch.Tensor | None = None, *, image: bool = True) -> dict:
        """Project and quantise intent tokens (B, h, P, d): image per slot (unless ``image`` is
        False: None), pose/action per step from the mean over the P slots."""
        step = tokens.mean(dim=2)  # (B, h, d)
        return dict(
            image=self.image_codebook(self.image_projection(tokens)) if image else None,
            pose=self.pose_codebook(self.pose_projection(step), forbidden_pose),
            action=self.action_codebook(self.action_projection(step), forbidden_action),
        )

    # --- decoding codes -----------------------------------------------------------------------
    def decode_deterministic(self, pose_code_vectors: torch.Tensor, action_code_vectors: torch.Tensor,
                             image_code_vectors: torch.Tensor | None = None) -> DeterministicDecode:
        """Linear anchoring heads: pose codes (B, h, D) -> deltas (B, h, 3); action codes (B, h, D)
        -> (B, h, 2); image codes (B, h, P, D) -> latents (B, h, C, h_l, w_l) (or None)."""
        c = self.config
        lat = None
        if image_code_vectors is not None:
            lat = unpatchify(self.image_det_head(image_code_vectors), c.patch_size, c.latent_channels)
        return DeterministicDecode(self.pose_det(pose_code_vectors), self.action_det(action_code_vectors), lat)

    def pose_det(self, pose_code_vectors: torch.Tensor) -> torch.Tensor:
        """Deterministic pose head in physical units: codes (..., D) -> body-frame deltas (..., 3)."""
        return self.pose_target.denormalize(self.pose_det_head(pose_code_vectors))

    def action_det(self, action_code_vectors: torch.Tensor) -> torch.Tensor:
        """Deterministic action head in physical units: codes (..., D) -> (v, w) (..., 2)."""
        return self.action_target.denormalize(self.action_det_head(action_code_vectors))

    def flow_decode_pose(self, pose_code_vectors: torch.Tensor, nfe: int | None = None,
                         generator: torch.Generator | None = None) -> torch.Tensor:
        """Pose flow head: codes (B, h, D) -> sampled deltas (B, h, 3), ``nfe`` Euler steps (default 10)."""
        B, h, D = pose_code_vectors.shape
        out = self.pose_flow_head.sample(pose_code_vectors.reshape(B * h, D), nfe or self.config.nfe_pose, generator)
        return self.pose_target.denormalize(out.reshape(B, h, 3))

    def flow_decode_action(self, action_code_vectors: torch.Tensor, nfe: int | None = None,
                           generator: torch.Generator | None = None) -> torch.Tensor:
        """Action flow head: codes (B, h, D) -> sampled actions (B, h, 2)."""
        B, h, D = action_code_vectors.shape
        out = self.action_flow_head.sample(action_code_vectors.reshape(B * h, D), nfe or self.config.nfe_action,
                                           generator)
        return self.action_target.denormalize(out.reshape(B, h, 2))

    def flow_decode_image(self, image_code_vectors: torch.Tensor, nfe: int | None = None,
                          generator: torch.Generator | None = None) -> torch.Tensor:
        """Visual DiT flow head: codes (B, h, P, D) -> latents (B, h, C, h_l, w_l), default 50 NFE."""
        c = self.config
        B, h, P, D = image_code_vectors.shape
        patches = self.visual_flow_head.sample(image_code_vectors.reshape(B * h, P, D), nfe or c.nfe_visual,
                                               generator)  # (B*h, P, patch_dim)
        return unpatchify(patches.reshape(B, h, P, c.patch_dim), c.patch_size, c.latent_channels)

    # --- bookkeeping --------------------------------------------------------------------------
    def trainable_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def patchify(self, latents: torch.Tensor) -> torch.Tensor:
        return patchify(latents, self.config.patch_size)
