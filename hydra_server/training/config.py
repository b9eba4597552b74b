"""What one training run is: its data, output, length, starting point, VAE and schedule.

``hydra-train`` builds one :class:`TrainConfig` from its flags and :func:`.trainer.train` runs it;
a bad setting fails here, before any data is read. docs/training.md describes a run.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..model.config import HydraConfig, get_preset
from ..model.precision import PRECISIONS

__all__ = ["AUTO_RESUME", "SCHEDULES", "TrainConfig", "TrainError"]

SCHEDULES = ("constant", "cosine")
# resume=AUTO_RESUME: resume from out when it exists, else start (a file named "auto": ./auto).
AUTO_RESUME = "auto"


class TrainError(ValueError):
    """Bad training input (data, options, resume files); the message says what and where."""


def _is_int(v: Any, low: int) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= low


def _is_positive(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0  # (nan > 0 is False)


@dataclass(frozen=True)
class TrainConfig:
    # GNM dataset directories (one folder per trajectory, see .gnm); a single path is one directory.
    data_dirs: Sequence[str | os.PathLike[str]] | str | os.PathLike[str]
    # The checkpoint to write (.safetensors); the optimizer state goes beside it (.optimizer_state).
    out: str | os.PathLike[str]
    # A HydraConfig or preset name; None with resume or init = the checkpoint's.
    model_config: HydraConfig | str | None = None
    # This run's length, at least one given; the first reached ends it. steps counts this run's
    # optimizer steps (a resumed run continues the count); minutes include the VAE fit and caching.
    steps: int | None = None
    minutes: float | None = None
    # Continue this checkpoint's run: weights, optimizer file, data position and generator state.
    # AUTO_RESUME: continue out when it exists (to the step its run aimed for: an elastic restart
    # carries on the interrupted attempt), else start as without resume (init and vae apply).
    resume: str | os.PathLike[str] | None = None
    # Start a new run from this checkpoint's weights (model and VAE): fresh optimizer and step count.
    init: str | os.PathLike[str] | None = None
    # With init: centre the image quantiser and refit its codebook on the model's own intents
    # (checkpoints trained without centring, such as the demo).
    recentre_image_codes: bool = False
    # With init: new values of the objective's weights (model.config.OBJECTIVE_FIELDS), e.g.
    # {"image_flow_weight": 0.1}: a recipe change of a run warm-started from a checkpoint, whose
    # config is otherwise kept.
    objective: dict[str, float] | None = None
    # The frozen VAE: a VAEAdapter, a hydra-nav checkpoint or a local diffusers folder; None = fit
    # one on the training frames (a resumed or warm-started run keeps its checkpoint's).
    vae: Any = None
    # The VAE fit's length; both None = trainer.DEFAULT_VAE_STEPS, within a share of minutes.
    vae_steps: int | None = None
    vae_minutes: float | None = None
    vae_batch_size: int = 32  # the VAE fit's batch (vae_fit.fit_vae's own default)
    seed: int = 0  # model init, VAE fit, data order and the loss generator
    device: Any = "auto"  # "auto" = CUDA when present; a name or torch.device (model.loading)
    batch_size: int | None = None  # None = the preset's
    # Keep every k-th frame of a dataset recorded at k x 4 Hz (the model's rate is 4 Hz).
    frame_step: int = 1
    # Held-out share of the trajectories, split by a seeded hash of the folder name (never by
    # window: neighbouring windows share frames).
    val_fraction: float = 0.1
    split_seed: int = 0
    val_every: int = 200  # steps between validations: a point of the curve, and a log line, per period
    checkpoint_minutes: float = 10.0  # a crash loses at most this much of the run
    # After the warmup: constant (a run bounded by minutes has no known end) or a cosine decay to
    # 10 % at the last step (needs steps).
    schedule: str = "constant"
    warmup_steps: int = 100  # linear learning-rate warmup: AdamW's moments settle first
    lr: float | None = None  # peak learning rate; None = the preset's
    # "auto": bf16 autocast on CUDA with bf16, else fp32 (a CPU trains the model in fp32); the VAE
    # fit takes bf16 wherever the device runs it natively.
    precision: str = "auto"
    # Epochs the infilling curriculum is laid out over; None = this run's end when steps is given
    # (resumed: the parent's), else the preset's epochs.
    schedule_epochs: float | None = None
    # Directory keeping each trajectory's latents for later runs with the same VAE (.latent_store).
    latent_store: str | os.PathLike[str] | None = None
    # The invocation recorded as the checkpoint's "command"; None = the reproduce command.
    command: str | None = None

    def __post_init__(self):
        dirs = self.data_dirs
        dirs = [dirs] if isinstance(dirs, (str, os.PathLike)) else list(dirs or ())
        if not dirs:
            raise TrainError("no data directory given")
        object.__setattr__(self, "data_dirs", tuple(Path(d) for d in dirs))
        if not isinstance(self.out, (str, os.PathLike)):
            raise TrainError(f"out={self.out!r} is invalid: expected a .safetensors file name")
        object.__setattr__(self, "out", Path(self.out))
        if self.out.suffix != ".safetensors":
            raise TrainError(f"out {str(self.out)!r}: expected a .safetensors file name")
        for name in ("resume", "init"):
            if getattr(self, name) is not None and not (name == "resume" and self.resume == AUTO_RESUME):
                object.__setattr__(self, name, Path(getattr(self, name)))
        if isinstance(self.model_config, str):
            try:
                object.__setattr__(self, "model_config", get_preset(self.model_config))
            except ValueError as e:
                raise TrainError(f"model_config: {e}") from None
        if not (self.model_config is None or isinstance(self.model_config, HydraConfig)):
            raise TrainError(f"model_config={self.model_config!r} is invalid: expected a HydraConfig, a preset "
                             "name or None")
        self._check_length()
        self._check_start()
        self._check_numbers()

    def _check_length(self) -> None:
        if self.steps is None and self.minutes is None:
            raise TrainError("give a training length: steps or minutes")
        if self.steps is not None and not _is_int(self.steps, 0):
            raise TrainError(f"steps={self.steps!r} is invalid: expected an integer >= 0")
        if self.minutes is not None and not _is_positive(self.minutes):
            raise TrainError(f"minutes={self.minutes!r} is invalid: expected a positive number")
        if self.schedule not in SCHEDULES:
            raise TrainError(f"schedule={self.schedule!r} is invalid: expected 'constant' or 'cosine'")
        if self.schedule == "cosine" and self.steps is None:
            raise TrainError("the cosine schedule needs steps (a run bounded by minutes only has no known end)")
        if self.schedule_epochs is not None and not (_is_positive(self.schedule_epochs)
                                                     and math.isfinite(self.schedule_epochs)):
            raise TrainError(f"schedule_epochs={self.schedule_epochs!r} is invalid: expected a number of epochs > 0")

    def _check_start(self) -> None:
        if self.objective is not None:
            from ..model.config import OBJECTIVE_FIELDS

            if self.init is None:
                raise TrainError("objective (--set with --init) needs --init: a resumed run keeps its checkpoint's "
                                 "objective, a fresh run takes the weights in its config")
            if not isinstance(self.objective, dict) or not set(self.objective) <= set(OBJECTIVE_FIELDS):
                raise TrainError(f"objective={self.objective!r} is invalid: with --init, --set changes only "
                                 f"{', '.join(OBJECTIVE_FIELDS)}")
        if self.recentre_image_codes and self.init is None:
            raise TrainError("--recentre-image-codes needs --init: it refits a warm-started model's image codebook "
                             "(a fresh model's config centres already, a resumed run keeps its codebook)")
        # (with resume=auto, init and vae are how a run that has not started yet starts)
        resume = None if self.resume == AUTO_RESUME else self.resume
        if self.init is not None and resume is not None:
            raise TrainError("--init cannot be combined with --resume: resume continues a run, init starts one")
        if resume is not None and self.vae is not None:
            raise TrainError("--vae cannot be combined with --resume: a resumed run keeps its checkpoint's VAE")
        if self.init is not None and self.vae is not None:
            raise TrainError("--vae cannot be combined with --init: the run starts from the checkpoint's VAE")
        if self.model_config is None and self.resume is None and self.init is None:
            raise TrainError("give a preset (or resume from a checkpoint)")

    def _check_numbers(self) -> None:
        for name, low in (("val_every", 1), ("vae_batch_size", 1), ("frame_step", 1), ("seed", 0),
                          ("split_seed", 0), ("warmup_steps", 0)):
            if not _is_int(getattr(self, name), low):
                raise TrainError(f"{name}={getattr(self, name)!r} is invalid: expected an integer >= {low}")
        for name in ("batch_size", "vae_steps"):
            v = getattr(self, name)
            if v is not None and not _is_int(v, 1):
                raise TrainError(f"{name}={v!r} is invalid: expected an integer >= 1")
        for name in ("vae_minutes", "lr", "checkpoint_minutes"):
            v = getattr(self, name)
            if (v is not None or name == "checkpoint_minutes") and not (_is_positive(v) and math.isfinite(v)):
                raise TrainError(f"{name}={v!r} is invalid: expected a positive finite number")
        if not (isinstance(self.val_fraction, (int, float)) and 0.0 <= self.val_fraction < 1.0):
            raise TrainError(f"val_fraction={self.val_fraction!r} is invalid: expected a float in [0, 1)")
        if self.precision not in PRECISIONS:
            raise TrainError(f"precision={self.precision!r} is invalid: expected one of {', '.join(PRECISIONS)}")
        if self.command is not None and not isinstance(self.command, str):
            raise TrainError(f"command={self.command!r} is invalid: expected a string or None")
