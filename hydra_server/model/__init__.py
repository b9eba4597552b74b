"""The Hydra World Action Model for inference: configuration, network, checkpoints, loading.

    from hydra_server.model import HydraConfig, HydraModel, save_checkpoint, load_checkpoint

Attributes are imported on first use, so ``hydra_server.model.config`` and the commands' ``--help``
need no torch import.
"""

__all__ = ["HydraConfig", "VAEConfig", "PRESETS", "get_preset", "preset_names", "HydraModel", "Intents",
           "DeterministicDecode", "save_checkpoint", "load_checkpoint", "CheckpointError", "load_model",
           "LoadedModel", "ModelLoadError"]

_HOMES = {
    "CheckpointError": "checkpoint", "load_checkpoint": "checkpoint", "save_checkpoint": "checkpoint",
    "PRESETS": "config", "HydraConfig": "config", "VAEConfig": "config", "get_preset": "config",
    "preset_names": "config",
    "DeterministicDecode": "hydra", "HydraModel": "hydra", "Intents": "hydra",
    "load_model": "loading", "LoadedModel": "loading", "ModelLoadError": "loading",
}


def __getattr__(name):
    if name in _HOMES:
        import importlib

        return getattr(importlib.import_module(f".{_HOMES[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
