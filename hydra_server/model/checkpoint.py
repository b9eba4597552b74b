"""Safe checkpoints: one ``.safetensors`` file, configuration in its metadata, never a pickle.

A checkpoint travels between machines (training, serving, CI), so it must carry what builds its
model and must not be able to run code when loaded. The tensors are the model's full
``state_dict`` (the frozen VAE under ``vae.`` unless a VAE folder is referenced); the metadata
holds the format version and the model and VAE configs as JSON. Loading checks the whole header
(format, config, every key, shape and dtype) before copying a tensor, so a wrong file fails with
a message naming what is wrong, never as a half-loaded model; ``.pt`` files are refused
(``hydra-convert`` converts them once). The layout: docs/model.md §4.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from .config import HydraConfig, VAEConfig
from .redaction import ABSOLUTE_PATH, redact_paths
from .vae import VAEAdapter

if TYPE_CHECKING:
    from .hydra import HydraModel

__all__ = [
    "ABSOLUTE_PATH",
    "FORMAT",
    "FORMAT_VERSION",
    "MAX_DERIVED_BYTES",
    "MAX_HEADER_BYTES",
    "VAE_PREFIX",
    "CheckpointError",
    "atomic_save_safetensors",
    "check_state_compatible",
    "load_checkpoint",
    "looks_like_torch_save",
    "read_checkpoint_metadata",
    "redact_paths",
    "save_checkpoint",
]

log = logging.getLogger(__name__)

FORMAT = "hydra-nav"
FORMAT_VERSION = "1"
VAE_PREFIX = "vae."
EMBEDDED = "embedded"
_RESERVED_METADATA = ("format", "format_version", "model_config", "vae_config", "vae_source")
# Suffixes of pickle-based PyTorch/Lightning files; loading one would execute arbitrary code.
PICKLE_SUFFIXES = (".pt", ".pth", ".tar", ".ckpt", ".bin")
# How many key names an error lists before it says "and N more".
_MAX_LISTED = 20
# The JSON header (tensor table and metadata) is read whole before anything is checked, so its
# declared length is refused above this: the demo's is 53 kB, a tensor entry ~100 bytes, so 8 MiB
# holds a hundred times the paper preset's table and its training metadata.
MAX_HEADER_BYTES = 8 * 1024 * 1024
# Memory a config may add beyond the tensors its file holds (buffers not saved, such as position
# tables): the presets add well under 1 MiB. More would let a small file allocate without bound.
MAX_DERIVED_BYTES = 64 * 1024 * 1024
# Config fields that count modules: each module holds tensors, so a config with more than its file
# has tensors cannot describe it, and is refused before anything is built (building a million
# layers, even without memory for their weights, would take unbounded time).
_MODULE_COUNTS = ("encoder_layers", "decoder_layers", "pose_flow_depth", "action_flow_depth",
                  "visual_flow_depth")

_SAFETENSORS_DTYPES: dict[str, torch.dtype] = {
    name: getattr(torch, attr)
    for name, attr in {
        "F64": "float64", "F32": "float32", "F16": "float16", "BF16": "bfloat16",
        "F8_E4M3": "float8_e4m3fn", "F8_E5M2": "float8_e5m2",
        "I64": "int64", "I32": "int32", "I16": "int16", "I8": "int8",
        "U64": "uint64", "U32": "uint32", "U16": "uint16", "U8": "uint8", "BOOL": "bool",
    }.items()
    if hasattr(torch, attr)
}


class CheckpointError(ValueError):
    """A checkpoint file is missing, unsafe, corrupt, or does not fit the model it describes."""


def _convert_hint(path: Path) -> str:
    return (f"convert it once with: hydra-convert {path} --preset NAME (or --config CONFIG.json) "
            f"--out {path.with_suffix('.safetensors')}")


# --- saving ---------------------------------------------------------------------------------
def save_checkpoint(
    model: HydraModel,
    path: str | os.PathLike[str],
    extra_metadata: Mapping[str, str] | None = None,
    *,
    vae_folder: str | os.PathLike[str] | None = None,
    dtype: torch.dtype | None = None,
) -> Path:
    """Write ``model`` to one ``.safetensors`` file, atomically (a reader never sees half a file).

    Args:
        model: a ``HydraModel`` (``.config`` and a ``.vae`` VAEAdapter).
        path: destination; must end in ``.safetensors``.
        extra_metadata: more string metadata (e.g. training step, dataset); the format's own keys
            are reserved.
        dtype: store floating-point tensors in this dtype (e.g. ``torch.float16`` halves a shipped
            checkpoint); loading casts back to the model's dtype.
        vae_folder: reference this local diffusers folder instead of embedding the VAE weights.
            The model's VAE must be that folder's VAE, weight for weight, or the checkpoint would
            load a different model than was saved.

    Returns the path written.
    """
    path = Path(path)
    if path.suffix != ".safetensors":
        raise CheckpointError(f"checkpoint path {str(path)!r}: expected a .safetensors file name")
    config: HydraConfig = model.config
    vae: VAEAdapter = model.vae
    if vae.vae_config != config.vae:
        raise CheckpointError(f"model.vae.vae_config {vae.vae_config} differs from model.config.vae {config.vae}; "
                              f"the checkpoint could not rebuild this model")
    metadata = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model_config": config.to_json(),
        "vae_config": json.dumps(dataclasses.asdict(vae.vae_config), sort_keys=True),
        "vae_source": EMBEDDED,
    }
    for key, value in (extra_metadata or {}).items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise CheckpointError(f"extra_metadata[{key!r}]: expected str keys and values, "
                                  f"got {type(key).__name__} -> {type(value).__name__}")
        if key in _RESERVED_METADATA:
            raise CheckpointError(f"extra_metadata[{key!r}]: reserved by the checkpoint format")
        metadata[key] = value

    state = model.state_dict()
    if vae_folder is not None:
        folder = Path(vae_folder)
        _check_same_vae(vae, folder, config)
        state = {k: v for k, v in state.items() if not k.startswith(VAE_PREFIX)}
        metadata["vae_source"] = os.path.relpath(folder.resolve(), path.parent.resolve())

    tensors: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        if not isinstance(value, torch.Tensor):
            raise CheckpointError(f"state_dict[{key!r}] is a {type(value).__name__}, not a tensor; "
                                  f"safetensors stores tensors only")
        # A private contiguous CPU copy: safetensors refuses tensors that share storage (tied
        # weights, views), and the copy cannot change while it is being written.
        value = value.detach().to("cpu", copy=True).contiguous()
        if dtype is not None and value.is_floating_point():
            value = value.to(dtype)
        tensors[key] = value

    atomic_save_safetensors(tensors, path, metadata)
    return path


def atomic_save_safetensors(tensors: dict[str, torch.Tensor], path: str | os.PathLike[str],
                            metadata: dict[str, str]) -> None:
    """Write ``tensors`` to ``path`` so that a reader sees the old file or the whole new one, never
    a torn write (a temporary name, fsync, rename), with the mode the umask gives any new file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    # safetensors writes its files with mode 0600, which would hide the checkpoint from a server
    # running as another user; give it the mode the umask gives any new file instead.
    os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
    mode = tmp.stat().st_mode & 0o777
    try:
        save_file(tensors, str(tmp), metadata=metadata)
        os.chmod(tmp, mode)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _check_same_vae(vae: VAEAdapter, folder: Path, config: HydraConfig) -> None:
    try:
        reference = VAEAdapter.from_folder(folder, config_fallback=config.vae, image_size=config.image_size)
    except ValueError as e:
        raise CheckpointError(f"vae_folder: {e}") from None
    if reference.vae_config != vae.vae_config:
        raise CheckpointError(f"vae_folder {str(folder)!r} holds {reference.vae_config}, the model's VAE is "
                              f"{vae.vae_config}")
    ours, theirs = vae.state_dict(), reference.state_dict()
    for key, value in ours.items():
        if key not in theirs or not torch.equal(value.detach().cpu(), theirs[key]):
            raise CheckpointError(f"vae_folder {str(folder)!r}: VAE weight {key!r} differs from the model's; "
                                  f"embed the VAE (no vae_folder) or build the model with "
                                  f"VAEAdapter.from_folder({str(folder)!r})")


# --- reading --------------------------------------------------------------------------------
def looks_like_torch_save(path: str | os.PathLike[str]) -> bool:
    """Whether a file starts like a ``torch.save`` file: a zip archive, or a raw pickle
    (protocol >= 2, first byte 0x80) in the legacy format.

    A safetensors file starts with an 8-byte little-endian header length followed by ``{``; its
    first byte is the length's low byte and can be 0x80 too, so the JSON brace decides first."""
    with open(path, "rb") as f:
        magic = f.read(9)
    if len(magic) == 9 and magic[8:9] == b"{":
        return False
    return magic.startswith(b"PK\x03\x04") or magic[:1] == b"\x80"


def _open(path: str | os.PathLike[str]):
    """Open a safetensors file for reading, or raise CheckpointError saying why it is not one."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint file not found: {str(path)!r}")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} is not a file")
    if path.suffix.lower() in PICKLE_SUFFIXES:
        raise CheckpointError(f"checkpoint {str(path)!r} is a pickle-based PyTorch file ({path.suffix}); "
                              f"hydra-nav never unpickles checkpoints: {_convert_hint(path)}")
    if looks_like_torch_save(path):
        raise CheckpointError(f"checkpoint {str(path)!r} is a torch.save/pickle file despite its name; "
                              f"hydra-nav never unpickles checkpoints: {_convert_hint(path)}")
    _check_header_length(path)
    try:
        return safe_open(str(path), framework="pt", device="cpu")
    except (SafetensorError, OSError) as e:
        raise CheckpointError(f"checkpoint {str(path)!r} is truncated or corrupt (not a readable safetensors "
                              f"file: {e})") from None


def _check_header_length(path: Path) -> None:
    """Refuse a header longer than MAX_HEADER_BYTES (or than the file) before it is read."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
    if len(head) < 8:
        raise CheckpointError(f"checkpoint {str(path)!r} is truncated or corrupt: {size} bytes, shorter than the "
                              f"8-byte header length")
    n = int.from_bytes(head, "little")
    if n > MAX_HEADER_BYTES:
        raise CheckpointError(f"checkpoint {str(path)!r} is truncated or corrupt: header length {n} bytes, over the "
                              f"{MAX_HEADER_BYTES}-byte limit for a checkpoint's header")
    if 8 + n > size:
        raise CheckpointError(f"checkpoint {str(path)!r} is truncated or corrupt: header length {n} bytes, the file "
                              f"holds {size - 8} after the length")


def read_checkpoint_metadata(path: str | os.PathLike[str]) -> dict[str, str]:
    """The checkpoint's string metadata, from its header only (no tensor is read)."""
    with _open(path) as f:
        return dict(f.metadata() or {})


def _listed(keys: list[str]) -> str:
    shown = ", ".join(keys[:_MAX_LISTED])
    more = len(keys) - _MAX_LISTED
    return shown + (f", ... and {more} more" if more > 0 else "")


def check_state_compatible(
    expected: Mapping[str, tuple[tuple[int, ...], torch.dtype]],
    found: Mapping[str, tuple[tuple[int, ...], torch.dtype | None]],
    where: str,
    *,
    strict: bool = True,
    hint_missing: str = "",
) -> None:
    """Raise CheckpointError listing every way ``found`` does not fit ``expected``.

    Both map key -> (shape, dtype); a found dtype of None is one torch has no type for. Missing
    and unexpected keys are errors only when ``strict`` (otherwise logged); shape and dtype
    mismatches always are. A floating-point parameter accepts any floating dtype (the copy
    casts, so fp16/bf16 checkpoints load into fp32 models); anything else must match exactly.
    """
    problems: list[str] = []
    missing = [k for k in expected if k not in found]
    unexpected = [k for k in found if k not in expected]
    for kind, keys in (("missing", missing), ("unexpected", unexpected)):
        if keys:
            text = f"{len(keys)} {kind} key(s): {_listed(keys)}"
            if kind == "missing" and hint_missing:
                text += f" ({hint_missing})"
            if strict:
                problems.append(text)
            else:
                log.warning("%s: %s", where, text)
    for key, (shape, dtype) in expected.items():
        if key not in found:
            continue
        fshape, fdtype = found[key]
        if tuple(fshape) != tuple(shape):
            problems.append(f"key {key!r}: shape {tuple(fshape)} in the file, the model expects {tuple(shape)}")
        ok = fdtype is not None and (fdtype.is_floating_point if dtype.is_floating_point else fdtype == dtype)
        if not ok:
            want = "a floating-point dtype" if dtype.is_floating_point else str(dtype)
            have = fdtype if fdtype is not None else "unsupported"
            problems.append(f"key {key!r}: dtype {have} in the file, the model expects {want}")
    if problems:
        raise CheckpointError(f"{where} does not fit the model: " + "; ".join(problems))


def load_checkpoint(
    path: str | os.PathLike[str], device: str | torch.device = "cpu", strict: bool = True
) -> HydraModel:
    """Rebuild the model a checkpoint describes and load its weights; returned in eval mode.

    Args:
        path: a file written by :func:`save_checkpoint`.
        device: where the model goes once loaded.
        strict: missing or unexpected keys are errors (shapes and dtypes are always checked).

    Raises:
        CheckpointError (a ValueError) naming what is wrong: missing/pickle/corrupt file, wrong
        format or version, bad config, or keys, shapes and dtypes that do not fit the config.
    """
    from .hydra import HydraModel  # deferred: hydra.py may itself use this module

    path = Path(path)
    where = f"checkpoint {str(path)!r}"
    with _open(path) as f:
        metadata = f.metadata() or {}
        config = _config_from_metadata(metadata, path)
        found = {}
        for key in f.keys():  # noqa: SIM118 (a safe_open handle, not a dict)
            view = f.get_slice(key)
            found[key] = (tuple(view.get_shape()), _SAFETENSORS_DTYPES.get(view.get_dtype()))
        for name in _MODULE_COUNTS:
            if getattr(config, name) > len(found):
                raise CheckpointError(f"checkpoint model_config: {name}={getattr(config, name)} modules, the file holds "
                                      f"{len(found)} tensors (in {str(path)!r})")
        vae_source = metadata.get("vae_source", EMBEDDED)
        vae = None if vae_source == EMBEDDED else _vae_from_source(vae_source, path, config)
        # The header is checked against a model without memory (the meta device) first: a file
        # cannot make this allocate more than the tensors it holds and MAX_DERIVED_BYTES.
        probe = _build(HydraModel, config, vae, "meta", path)
        state = probe.state_dict()
        expected = {k: (tuple(v.shape), v.dtype) for k, v in state.items()
                    if vae_source == EMBEDDED or not k.startswith(VAE_PREFIX)}
        check_state_compatible(expected, found, where, strict=strict)
        derived = _nbytes([*probe.parameters(), *probe.buffers()]) - _nbytes(state.values())
        if derived > MAX_DERIVED_BYTES:
            raise CheckpointError(f"{where}: model_config needs {derived} bytes beyond the file's tensors, over the "
                                  f"{MAX_DERIVED_BYTES}-byte limit")
        del probe, state
        model = _build(HydraModel, config, vae, None, path)

        try:
            tensors = {k: f.get_tensor(k) for k in found if k in expected}
        except SafetensorError as e:
            raise CheckpointError(f"checkpoint {str(path)!r} is truncated or corrupt: {e}") from None
    model.load_state_dict(tensors, strict=False)  # completeness was checked above, with names
    return model.to(device).eval()


def _nbytes(tensors) -> int:
    return sum(t.numel() * t.element_size() for t in tensors)


def _build(cls, config: HydraConfig, vae: VAEAdapter | None, device: str | None, path: Path) -> HydraModel:
    """``cls(config, vae)`` (on ``device``), or CheckpointError when a config that passed its
    checks still does not build a model."""
    try:
        with torch.device(device) if device is not None else contextlib.nullcontext():
            return cls(config) if vae is None else cls(config, vae=vae)
    except Exception as e:  # noqa: BLE001 (whatever the layers raise for sizes they cannot take)
        raise CheckpointError(f"checkpoint model_config does not build a model: {type(e).__name__}: "
                              f"{' '.join(str(e).split())[:300]} (in {str(path)!r})") from None


def _config_from_metadata(metadata: Mapping[str, str], path: Path) -> HydraConfig:
    where = f"checkpoint {str(path)!r}"
    fmt = metadata.get("format")
    if fmt != FORMAT:
        raise CheckpointError(f"{where} is not a hydra-nav checkpoint: metadata format={fmt!r}, expected {FORMAT!r}")
    version = metadata.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{where}: format_version={version!r} is not supported: this hydra-nav reads "
                              f"format_version {FORMAT_VERSION!r}")
    if "model_config" not in metadata:
        raise CheckpointError(f"{where}: metadata has no model_config")
    try:
        config = HydraConfig.from_json(metadata["model_config"])
    except RecursionError:
        raise CheckpointError(f"checkpoint model_config: nested too deeply to be a config (in {str(path)!r})") from None
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"checkpoint model_config: {e} (in {str(path)!r})") from None
    if "vae_config" in metadata:
        # Redundant with model_config.vae; a disagreement means the file was edited or mis-made.
        try:
            vae_config = VAEConfig(**json.loads(metadata["vae_config"]))
        except RecursionError:
            raise CheckpointError(f"checkpoint vae_config: nested too deeply to be a config (in {str(path)!r})") from None
        except (ValueError, TypeError) as e:
            raise CheckpointError(f"checkpoint vae_config: {e} (in {str(path)!r})") from None
        if vae_config != config.vae:
            raise CheckpointError(f"{where}: vae_config {vae_config} disagrees with model_config.vae {config.vae}")
    return config


def _vae_from_source(source: str, path: Path, config: HydraConfig) -> VAEAdapter:
    folder = Path(source)
    if not folder.is_absolute():
        folder = path.parent / folder
    try:
        vae = VAEAdapter.from_folder(folder, config_fallback=config.vae, image_size=config.image_size)
    except ValueError as e:
        raise CheckpointError(f"checkpoint {str(path)!r}: vae_source: {e}") from None
    except OSError as e:  # a name no filesystem takes, a folder that cannot be read
        raise CheckpointError(f"checkpoint {str(path)!r}: vae_source {source[:200]!r}: {e.strerror or e}") from None
    if vae.vae_config != config.vae:
        raise CheckpointError(f"checkpoint {str(path)!r}: the VAE in {str(folder)!r} is {vae.vae_config}, "
                              f"model_config.vae is {config.vae}")
    return vae
