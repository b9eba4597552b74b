"""The Hydra World Action Model: configuration, network, training objective, checkpoints.

    from hydra_server.model import HydraConfig, HydraModel, save_checkpoint, load_checkpoint
"""

from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .config import PRESETS, HydraConfig, VAEConfig, get_preset, preset_names
from .hydra import DeterministicDecode, HydraModel, Intents

__all__ = ["HydraConfig", "VAEConfig", "PRESETS", "get_preset", "preset_names", "HydraModel", "Intents",
           "DeterministicDecode", "save_checkpoint", "load_checkpoint", "CheckpointError"]
