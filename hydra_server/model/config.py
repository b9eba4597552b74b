"""Model configuration: `HydraConfig`, the VAE's `VAEConfig`, and the named presets.

Every default carries the reason it has that value. Paper values come from the Hydra paper's
Table "hyperparameters" (App. "Architecture and Implementation Details"); the rest are choices
this project fixes where the paper is silent (see ``docs/DESIGN.md`` §3). The presets
(``paper``, ``small``, ``small-p4``, ``tiny``) and what each is for: docs/model.md §1
(``hydra-model-info --preset NAME`` prints their parameter counts).
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
from dataclasses import dataclass, field
from typing import Any, Iterable, get_type_hints

__all__ = ["VAEConfig", "HydraConfig", "PRESETS", "get_preset", "preset_names", "parse_overrides"]


def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _check(cond: bool, name: str, value: Any, expected: str) -> None:
    if not cond:
        shown = repr(value)
        shown = shown if len(shown) <= 200 else f"{shown[:200]}... ({len(shown)} characters)"  # a file's value
        raise ValueError(f"{name}={shown} is invalid: expected {expected}")


@dataclass(frozen=True)
class VAEConfig:
    """Architecture of the frozen AutoencoderKL that maps images to latents (diffusers).

    The fields are the subset of ``diffusers.AutoencoderKL``'s constructor that differ between
    presets; everything else keeps the diffusers default (which equals Stable Diffusion's).
    """

    # SD-VAE-FT-EMA (the paper's visual backbone) has 4 blocks: 8x downsampling, 224 -> 28.
    block_out_channels: tuple[int, ...] = (128, 256, 512, 512)
    # SD's VAE uses 2 ResNet layers per block.
    layers_per_block: int = 2
    # 4 latent channels: with 2x2 patches each token carries a 16-dim latent patch.
    latent_channels: int = 4
    # GroupNorm groups; SD uses 32. Small VAEs need fewer (must divide every block width).
    norm_num_groups: int = 32
    # SD's scaling factor, so that latents have roughly unit variance.
    scaling_factor: float = 0.18215
    # Self-attention in the VAE mid block; SD has it. Small presets drop it for CPU speed.
    mid_block_add_attention: bool = True

    def __post_init__(self) -> None:
        # Types first: a config read from a file may hold anything where a number belongs.
        channels = self.block_out_channels
        _check(isinstance(channels, (tuple, list)) and all(_is_int(c) for c in channels), "vae.block_out_channels",
               channels, "a list of integers")
        object.__setattr__(self, "block_out_channels", tuple(int(c) for c in channels))
        for name in ("layers_per_block", "latent_channels", "norm_num_groups"):
            value = getattr(self, name)
            _check(_is_int(value) and value >= 1, f"vae.{name}", value, "an integer >= 1")
        _check(len(self.block_out_channels) >= 1, "vae.block_out_channels", self.block_out_channels,
               "at least one block")
        for c in self.block_out_channels:
            _check(c > 0 and c % self.norm_num_groups == 0, "vae.block_out_channels", self.block_out_channels,
                   f"positive widths divisible by vae.norm_num_groups={self.norm_num_groups}")
        _check(isinstance(self.scaling_factor, (int, float)) and not isinstance(self.scaling_factor, bool)
               and self.scaling_factor > 0 and math.isfinite(self.scaling_factor), "vae.scaling_factor",
               self.scaling_factor, "a positive finite float")
        _check(isinstance(self.mid_block_add_attention, bool), "vae.mid_block_add_attention",
               self.mid_block_add_attention, "true or false")

    @property
    def downsample(self) -> int:
        """Spatial downsampling factor: one 2x per block after the first."""
        return 2 ** (len(self.block_out_channels) - 1)

    def diffusers_kwargs(self, image_size: int) -> dict[str, Any]:
        """Constructor arguments for ``diffusers.AutoencoderKL``."""
        n = len(self.block_out_channels)
        return dict(
            in_channels=3,
            out_channels=3,
            down_block_types=("DownEncoderBlock2D",) * n,
            up_block_types=("UpDecoderBlock2D",) * n,
            block_out_channels=self.block_out_channels,
            layers_per_block=self.layers_per_block,
            latent_channels=self.latent_channels,
            norm_num_groups=self.norm_num_groups,
            sample_size=image_size,
            scaling_factor=self.scaling_factor,
            mid_block_add_attention=self.mid_block_add_attention,
        )


@dataclass(frozen=True)
class HydraConfig:
    """Hydra World Action Model hyper-parameters (paper values by default)."""

    name: str = "paper"

    # --- data -----------------------------------------------------------------------------
    # Ego camera resolution fed to the VAE (paper: 224x224).
    image_size: int = 224
    # Frozen AutoencoderKL architecture (paper: SD-VAE-FT-EMA).
    vae: VAEConfig = field(default_factory=VAEConfig)
    # 2x2 latent patches (paper) -> 28/2 = 14, P = 196 tokens per frame.
    patch_size: int = 2
    # Observation length H_obs: 8 steps = 2 s of history at 4 Hz (paper).
    context_length: int = 8
    # Prediction length H_pred: 12 steps = 3 s at 4 Hz (paper).
    horizon: int = 12
    # Variable target horizon: training samples 4..12 steps (paper: 1 to 3 s).
    min_target_horizon: int = 4
    # Control/model period in seconds (4 Hz, GNM data rate).
    dt: float = 0.25

    # --- unified transformer -------------------------------------------------------------
    d_model: int = 768
    n_heads: int = 12
    ff_dim: int = 2048
    # Residual and feed-forward dropout (paper: 0.1).
    dropout: float = 0.1
    # Dropout on attention weights: off. It forces scaled_dot_product_attention onto its math
    # path, which materialises an L x L mask per head; on the small preset that was 28 % of a CPU
    # training step. The paper's 0.1 applies to the residual and feed-forward paths above.
    attention_dropout: float = 0.0
    encoder_layers: int = 6
    decoder_layers: int = 6
    # Fourier feature mapping of pose/action scalars: frequencies log-spaced between these
    # bounds (cycles per metre, per radian, per m/s ...). 1/64 resolves ~64 m of range without
    # aliasing, 8 resolves ~6 cm details; 16 bands keep the mapping cheap (NeRF-style).
    fourier_bands: int = 16
    fourier_min_freq: float = 1.0 / 64.0
    fourier_max_freq: float = 8.0

    # --- vector quantisation --------------------------------------------------------------
    image_codebook_size: int = 2048
    pose_codebook_size: int = 64
    action_codebook_size: int = 64
    code_dim: int = 768
    commitment: float = 0.25
    ema_decay: float = 0.99
    # Temperature of the cosine-similarity logits: cos in [-1, 1] divided by 0.1 gives
    # logits in [-10, 10], a categorical that can be sharp but not degenerate.
    vq_temperature: float = 0.1
    # A code whose EMA usage count falls below this is restarted on a recent encoder output.
    dead_code_threshold: float = 1e-2
    # Match image intents after subtracting their running mean (see .vq): without it the image
    # codebook of a trained small model collapsed onto the intents' common direction. Checkpoints
    # whose config predates the field load with False (they were trained without it).
    image_vq_centering: bool = True
    # What the image codebook's EMA is fitted on: "targets" = embeddings of the ground-truth future
    # patches (.anchor), so every code is a future the data showed and C_vq can flag an unseen one;
    # "intents" = the model's own intents (van den Oord et al.; the only form before this field, and
    # what older checkpoints load with). Centring (above) applies to the "intents" form only: the
    # ground-truth embedding is centred already.
    image_codebook_fit: str = "targets"
    # REPA-style anchor (App. "Learning Perspective"): 1 - cos(image intent, ground-truth embedding),
    # summed over a step's P slots like the flow's squared norm, times this weight. REPA's lambda.
    anchor_weight: float = 0.5
    # Cross-entropy of the image logits (cos / a learned temperature) against the ground-truth
    # future's code, summed over slots: makes C_ent the entropy of a fitted categorical (the paper:
    # "each predicted future intent is a draw from a categorical"). 0 = fixed temperature, no CE.
    image_code_ce_weight: float = 1.0
    # Flow losses: "sum" = the paper's squared norm ||v - u||^2 over each prediction's values (a
    # step's whole latent for the visual head, 3 pose / 2 action values), mean over predictions;
    # "mean" = mean over elements (weighs 3 pose values like a frame's 256 latent values; older
    # checkpoints).
    flow_loss_reduction: str = "sum"
    # Weight of the visual flow loss in the total. 1 = the paper's sum of the three flow losses.
    # Under the squared norm a frame's latent outweighs the 3 pose values by two orders of
    # magnitude, and the shared trunk then serves the image term; a weight below 1 gives the
    # kinodynamic prior's losses a larger share of its gradient (benchmarks/results/demo_training.md).
    image_flow_weight: float = 1.0

    # --- heads ----------------------------------------------------------------------------
    # Flow-matching heads' hidden width (paper: 512).
    flow_hidden: int = 512
    # Depths chosen so that the paper preset lands on the paper's 143.29 M parameters.
    pose_flow_depth: int = 3
    action_flow_depth: int = 3
    visual_flow_depth: int = 8
    visual_flow_heads: int = 8
    # MLP expansion inside flow-head blocks (DiT uses 4).
    flow_mlp_ratio: float = 4.0
    # Euler steps (paper: 50 visual, 10 pose/action).
    nfe_visual: int = 50
    nfe_pose: int = 10
    nfe_action: int = 10
    # Weight of the deterministic anchoring MSE (paper: 0.1).
    det_loss_weight: float = 0.1

    # --- training -------------------------------------------------------------------------
    learning_rate: float = 2e-4
    weight_decay: float = 0.08
    grad_clip: float = 1.0
    batch_size: int = 8
    grad_accum_steps: int = 32
    epochs: int = 60
    # Infilling curriculum: p_joint decays 0.5 -> 0.1 over 10 epochs (cosine), paper App.
    curriculum_warmup_epochs: int = 10
    p_joint_start: float = 0.5
    p_joint_end: float = 0.1
    # Unconditional state (both future modalities masked): trains the "unbiased expert prior"
    # that planning starts from. Taken off the top before the curriculum splits the rest.
    p_unconditional: float = 0.1
    # History telemetry dropout (missing pose/action at a history step), per step.
    history_pose_dropout: float = 0.1
    history_action_dropout: float = 0.1

    def __post_init__(self) -> None:
        if isinstance(self.vae, dict):
            object.__setattr__(self, "vae", VAEConfig(**self.vae))
        _check(isinstance(self.vae, VAEConfig), "vae", self.vae, "a VAEConfig")
        _check(isinstance(self.name, str) and self.name != "", "name", self.name, "a non-empty string")
        for f in ("image_size", "patch_size", "context_length", "horizon", "min_target_horizon", "d_model",
                  "n_heads", "ff_dim", "encoder_layers", "decoder_layers", "fourier_bands",
                  "image_codebook_size", "pose_codebook_size", "action_codebook_size", "code_dim",
                  "flow_hidden", "pose_flow_depth", "action_flow_depth", "visual_flow_depth",
                  "visual_flow_heads", "nfe_visual", "nfe_pose", "nfe_action", "batch_size",
                  "grad_accum_steps", "epochs", "curriculum_warmup_epochs"):
            v = getattr(self, f)
            _check(isinstance(v, int) and not isinstance(v, bool) and v >= 1, f, v, "an integer >= 1")
        _check(self.image_size % self.vae.downsample == 0, "image_size", self.image_size,
               f"a multiple of the VAE downsampling factor {self.vae.downsample}")
        _check(self.latent_size % self.patch_size == 0, "patch_size", self.patch_size,
               f"a divisor of the latent size {self.latent_size}")
        _check(self.min_target_horizon <= self.horizon, "min_target_horizon", self.min_target_horizon,
               f"at most horizon={self.horizon}")
        _check(self.d_model % self.n_heads == 0, "n_heads", self.n_heads,
               f"a divisor of d_model={self.d_model}")
        _check(self.d_model >= 6 and self.d_model % 2 == 0, "d_model", self.d_model,
               "an even integer >= 6 (3-D sinusoidal encoding needs sin/cos pairs per axis)")
        _check(self.flow_hidden % self.visual_flow_heads == 0, "visual_flow_heads", self.visual_flow_heads,
               f"a divisor of flow_hidden={self.flow_hidden}")
        _check(self.image_codebook_size >= 2, "image_codebook_size", self.image_codebook_size, "at least 2")
        _check(isinstance(self.image_vq_centering, bool), "image_vq_centering", self.image_vq_centering,
               "true or false")
        _check(self.image_codebook_fit in ("targets", "intents"), "image_codebook_fit", self.image_codebook_fit,
               "'targets' or 'intents'")
        _check(self.flow_loss_reduction in ("sum", "mean"), "flow_loss_reduction", self.flow_loss_reduction,
               "'sum' or 'mean'")
        for f in ("anchor_weight", "image_code_ce_weight"):
            v = getattr(self, f)
            _check(isinstance(v, (int, float)) and math.isfinite(v) and v >= 0, f, v, "a finite number >= 0")
            _check(v == 0 or self.image_codebook_fit == "targets", f, v,
                   "0 unless image_codebook_fit='targets' (it needs the ground-truth embedding)")
        _check(self.image_codebook_fit == "intents" or self.code_dim >= self.patch_dim, "code_dim", self.code_dim,
               f"at least the latent patch's {self.patch_dim} values with image_codebook_fit='targets'")
        for f in ("dropout", "attention_dropout", "history_pose_dropout", "history_action_dropout",
                  "p_unconditional"):
            v = getattr(self, f)
            _check(0.0 <= v < 1.0, f, v, "a float in [0, 1)")
        for f in ("p_joint_start", "p_joint_end"):
            v = getattr(self, f)
            _check(0.0 <= v <= 1.0, f, v, "a probability in [0, 1]")
        _check(0.0 < self.ema_decay < 1.0, "ema_decay", self.ema_decay, "a float in (0, 1)")
        for f in ("commitment", "vq_temperature", "dt", "learning_rate", "grad_clip", "flow_mlp_ratio",
                  "fourier_min_freq", "fourier_max_freq"):
            v = getattr(self, f)
            _check(isinstance(v, (int, float)) and math.isfinite(v) and v > 0, f, v, "a positive finite number")
        _check(self.fourier_max_freq >= self.fourier_min_freq, "fourier_max_freq", self.fourier_max_freq,
               f">= fourier_min_freq={self.fourier_min_freq}")
        for f in ("weight_decay", "det_loss_weight", "dead_code_threshold", "image_flow_weight"):
            v = getattr(self, f)
            _check(isinstance(v, (int, float)) and math.isfinite(v) and v >= 0, f, v, "a finite number >= 0")

    # --- derived shapes -------------------------------------------------------------------
    @property
    def latent_size(self) -> int:
        """Side of the VAE latent grid (paper: 224 / 8 = 28)."""
        return self.image_size // self.vae.downsample

    @property
    def latent_channels(self) -> int:
        return self.vae.latent_channels

    @property
    def grid_size(self) -> int:
        """Side of the token grid per frame (paper: 28 / 2 = 14)."""
        return self.latent_size // self.patch_size

    @property
    def tokens_per_frame(self) -> int:
        """P, spatial tokens per frame (paper: 196)."""
        return self.grid_size ** 2

    @property
    def patch_dim(self) -> int:
        """Values per latent patch (paper: 4 * 2 * 2 = 16)."""
        return self.latent_channels * self.patch_size ** 2

    # --- (de)serialisation ----------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["vae"]["block_out_channels"] = list(self.vae.block_out_channels)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "HydraConfig":
        """Build from a dict; an unknown field is an error that names it."""
        if not isinstance(d, dict):
            raise ValueError(f"model config must be a JSON object, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown model config field(s): {', '.join(unknown)}")
        d = dict(d)
        # Configs written before these fields existed: what those checkpoints were trained with.
        for key, value in LEGACY_DEFAULTS.items():
            d.setdefault(key, value)
        if "vae" in d:
            v = d["vae"]
            if not isinstance(v, dict):
                raise ValueError(f"model config field 'vae' must be an object, got {type(v).__name__}")
            vknown = {f.name for f in dataclasses.fields(VAEConfig)}
            vunknown = sorted(set(v) - vknown)
            if vunknown:
                raise ValueError(f"unknown vae config field(s): {', '.join(vunknown)}")
            d["vae"] = VAEConfig(**v)
        return cls(**d)

    @classmethod
    def from_json(cls, s: str) -> "HydraConfig":
        try:
            d = json.loads(s)
        except json.JSONDecodeError as e:
            raise ValueError(f"model config is not valid JSON: {e}") from None
        return cls.from_dict(d)

    def replace(self, **changes: Any) -> "HydraConfig":
        return dataclasses.replace(self, **changes)


# Fields that only weigh the training objective's terms: a warm-started run (hydra-train --init)
# may change them, as nothing the checkpoint computes at inference depends on them.
OBJECTIVE_FIELDS = ("image_flow_weight", "det_loss_weight")

# Fields added after checkpoints were first written, with the value those checkpoints mean.
LEGACY_DEFAULTS: dict[str, Any] = {"image_vq_centering": False, "image_codebook_fit": "intents",
                                   "anchor_weight": 0.0, "image_code_ce_weight": 0.0,
                                   "flow_loss_reduction": "mean"}

# Named presets. The paper preset is the dataclass default.
PRESETS: dict[str, HydraConfig] = {
    "paper": HydraConfig(name="paper"),
    "small": HydraConfig(
        name="small",
        image_size=64,
        # 8x downsampling as in SD: 64 -> 8x8 latents -> P = 16 tokens per frame, which keeps a
        # (8 + 12) * 16 = 320-token encoder sequence trainable on two CPU cores.
        vae=VAEConfig(block_out_channels=(32, 64, 128, 128), layers_per_block=1, norm_num_groups=16,
                      mid_block_add_attention=False),
        d_model=192,
        n_heads=6,
        ff_dim=512,
        # CPU runs see at most a few epochs, where regularisation is not the bottleneck, and the
        # dropout masks' random numbers cost ~15 % of a CPU training step.
        dropout=0.0,
        encoder_layers=4,
        decoder_layers=4,
        image_codebook_size=512,
        pose_codebook_size=64,
        action_codebook_size=64,
        code_dim=192,
        flow_hidden=192,
        pose_flow_depth=2,
        action_flow_depth=2,
        visual_flow_depth=4,
        visual_flow_heads=6,
        batch_size=32,
        grad_accum_steps=1,
        learning_rate=5e-4,
    ),
    "tiny": HydraConfig(
        name="tiny",
        image_size=16,
        vae=VAEConfig(block_out_channels=(8, 16), layers_per_block=1, norm_num_groups=8,
                      mid_block_add_attention=False),
        patch_size=2,
        context_length=3,
        horizon=4,
        min_target_horizon=2,
        d_model=48,
        n_heads=4,
        ff_dim=96,
        dropout=0.0,
        encoder_layers=2,
        decoder_layers=2,
        fourier_bands=8,
        image_codebook_size=32,
        pose_codebook_size=16,
        action_codebook_size=16,
        code_dim=32,
        flow_hidden=48,
        pose_flow_depth=1,
        action_flow_depth=1,
        visual_flow_depth=1,
        visual_flow_heads=4,
        nfe_visual=4,
        nfe_pose=4,
        nfe_action=4,
        batch_size=4,
        grad_accum_steps=1,
        epochs=2,
        curriculum_warmup_epochs=1,
        learning_rate=1e-3,
    ),
}

# ``small`` with 4x4 latent patches (DiT's "/4"): P = 4 tokens a frame instead of 16, an 80-token
# encoder sequence instead of 320, the same widths and depths: the preset the demo is trained with
# on two CPU cores, where attention and the per-token layers dominate a step.
PRESETS["small-p4"] = PRESETS["small"].replace(name="small-p4", patch_size=4)


def preset_names() -> list[str]:
    return list(PRESETS)


def get_preset(name: str) -> HydraConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}: expected one of {', '.join(PRESETS)}") from None


# What each overridable field type's text must look like; a bool is spelled true or false.
_OVERRIDE_KINDS: dict[type, str] = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}


def parse_overrides(items: Iterable[str]) -> dict[str, Any]:
    """``KEY=VALUE`` strings -> ``{field: value}`` of HydraConfig fields, each value parsed with its
    field's type (an int, a float, ``true``/``false`` for a bool, a str as written); a later item
    wins over an earlier one with the same key. ``name`` and ``vae`` come with the preset and are
    not overridable. A ValueError names the bad item and what was expected (an unknown field, a
    missing ``=``, a value not of the field's type). Ranges are checked where the values are used:
    ``get_preset(name).replace(**parse_overrides(items))`` raises HydraConfig's own error naming
    the field (``patch_size=3 is invalid: ...``)."""
    types = get_type_hints(HydraConfig)
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ValueError(f"{item!r}: expected KEY=VALUE")
        kind = types.get(key)
        if kind is None:
            raise ValueError(f"{item}: unknown HydraConfig field {key!r}")
        if key in ("name", "vae") or kind not in _OVERRIDE_KINDS:
            raise ValueError(f"{item}: {key} is not overridable (it comes with the preset)")
        try:
            out[key] = {"true": True, "false": False}[text.lower()] if kind is bool else kind(text)
        except (KeyError, ValueError):
            raise ValueError(f"{item}: {key} expects {_OVERRIDE_KINDS[kind]}, got {text!r}") from None
    return out
