"""How a run names the files it read in what it writes: under a named root or as a name and a
digest, never as a path of this machine.

A checkpoint's metadata and a converted dataset's ``dataset.json`` travel to other machines, and
the metadata to every client (GetModelInfo). So a command line writes a dataset directory as
``DATA/<name>`` and a checkpoint, VAE or cache as ``RUNS/<name>`` (``demo`` for the shipped
checkpoint), and a JSON field names a file or folder as ``{"name", "digest"}`` (SHA-256 of its
bytes; a folder's over its files' relative names and bytes). The roots and the fields:
docs/training.md §3. Text a run copies from elsewhere (a parent checkpoint's ``reproduce``, an
invocation as typed) has its machine paths rewritten the same way, then passes the redactor.
No torch: the bag converter uses this module too.
"""

from __future__ import annotations

import hashlib
import os
import shlex
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from ..model.redaction import ABSOLUTE_PATH, HOME, REDACTED, redact_paths

__all__ = ["DATA_ROOT", "RUNS_ROOT", "dataset_refs", "digest_of", "file_ref", "in_root", "portable_command"]

DATA_ROOT = "DATA"  # the folder holding the dataset directories a run read
RUNS_ROOT = "RUNS"  # the folder holding checkpoints, VAE folders and latent caches
# hydra-train's flags whose values are paths, and the root each is written under.
_PATH_FLAGS = {"--data": DATA_ROOT, "--out": RUNS_ROOT, "--resume": RUNS_ROOT, "--init": RUNS_ROOT,
               "--vae": RUNS_ROOT, "--latent-cache": RUNS_ROOT}
_CHUNK = 1 << 20  # hashing reads this much at a time: memory stays flat for any file size


def _hash_file(h: Any, path: Path) -> None:
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)


def digest_of(path: str | os.PathLike[str]) -> str:
    """``sha256:<hex>`` of a file's bytes, or of a folder's files (relative names and bytes, in
    name order; links are not followed out of it)."""
    path = Path(path)
    h = hashlib.sha256()
    if path.is_dir():
        for sub in sorted(p for p in path.rglob("*") if p.is_file() and not p.is_symlink()):
            rel = sub.relative_to(path).as_posix().encode()
            h.update(len(rel).to_bytes(8, "little") + rel + sub.stat().st_size.to_bytes(8, "little"))
            _hash_file(h, sub)
    else:
        _hash_file(h, path)
    return f"sha256:{h.hexdigest()}"


def _name(path: str | os.PathLike[str]) -> str:
    return Path(path).resolve().name or "root"


def file_ref(path: str | os.PathLike[str], digest: str | None = None) -> dict[str, str]:
    """``{"name", "digest"}`` of a file or folder (``digest`` when the caller computed it)."""
    return {"name": _name(path), "digest": digest or digest_of(path)}


def dataset_refs(data_dirs: Iterable[str | os.PathLike[str]], trajectories: Iterable[Any]) -> list[dict[str, Any]]:
    """``{"name", "digest", "trajectories"}`` of each dataset directory, from the trajectories read
    from it (``gnm.Trajectory``: name, folder, digest); a trajectory two directories share counts
    in the first."""
    trajectories = list(trajectories)
    folders = [t.folder.resolve() for t in trajectories]
    taken: set[int] = set()
    refs = []
    for d in data_dirs:
        root = Path(d).resolve()
        mine = [i for i, f in enumerate(folders) if i not in taken and (f == root or f.parent == root)]
        taken.update(mine)
        h = hashlib.sha256()
        for i in mine:
            h.update(f"{trajectories[i].name}\0{trajectories[i].digest}\n".encode())
        refs.append({"name": _name(d), "digest": f"sha256:{h.hexdigest()}", "trajectories": len(mine)})
    return refs


def in_root(path: str | os.PathLike[str], root: str) -> str:
    """``ROOT/<name>`` for a command line; ``demo`` for the shipped demo checkpoint."""
    from ..model.loading import DEMO_CHECKPOINT

    if Path(path).resolve() == DEMO_CHECKPOINT:
        return "demo"
    return f"{root}/{_name(path)}"


def _machine_path(value: str) -> bool:
    """Whether a flag's value names this machine's layout (absolute, ~, .., a URL, user@host:)."""
    m = ABSOLUTE_PATH.match(value)
    return m is not None and m.start() == 0


def _rooted(value: str, root: str) -> str:
    if not _machine_path(value):
        return value  # relative to where the command ran, or already under a root
    name = redact_paths(value)
    return root if name in (HOME, REDACTED) else f"{root}/{name}"


def _portable_args(args: Iterable[str]) -> list[str]:
    out: list[str] = []
    root, many = None, False  # the root of the flag whose value comes next; --data takes several
    for arg in args:
        if arg.startswith("-"):
            flag, eq, value = arg.partition("=")
            root, many = _PATH_FLAGS.get(flag), flag == "--data"
            if eq and root:
                out.append(f"{flag}={_rooted(value, root)}")
                root = None
            else:
                out.append(arg)
        elif root is not None:
            out.append(_rooted(arg, root))
            root = root if many else None
        else:
            out.append(arg)
    return out


def portable_command(text: str) -> str:
    """A command line (or several joined by ``&&``) with each ``hydra-train`` path flag's machine
    path written under its root, and any other machine path redacted to its name."""
    parts = []
    for segment in text.split(" && "):
        command, hash_, comment = segment.partition("  # ")
        try:
            args = shlex.split(command)
        except ValueError:  # unbalanced quotes: no argument structure to keep
            parts.append(redact_paths(segment))
            continue
        if args and args[0] == "hydra-train":
            command = shlex.join(_portable_args(args))
        parts.append(redact_paths(command + hash_ + comment))
    return " && ".join(parts)
