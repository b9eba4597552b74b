"""Every file reader against mutated real files: bags (convert-bag), safetensors checkpoints
(load_checkpoint, read_checkpoint_metadata), GNM trajectory pickles (the restricted unpickler)
and dataset folders (load_trajectories).

Each case must end in success or in the reader's own ValueError subclass (BagError,
CheckpointError, GNMError) with a one-line message naming the file; any other exception is a
bug. A failed conversion must leave no output folder. Peak resident memory may grow by at most
``RSS_BOUND_MIB`` over a harness. The default run takes a short deterministic corpus per reader;
``-m slow`` runs ``SLOW_CASES`` (HYDRA_FUZZ_FILES overrides) per reader and prints the outcome
counts and the memory measured (benchmarks/results/fuzz_data_readers.md).
"""

from __future__ import annotations

import collections
import json
import os
import pickle
import random
import shutil
import struct
import time
from pathlib import Path

import numpy as np
import pytest
from fuzz_files import byte_mutation, corpus, json_mutation, peak_rss_mib, text_mutation

FAST_CASES = 40
SLOW_CASES = int(os.environ.get("HYDRA_FUZZ_FILES", "1000"))
SIZES = [pytest.param(FAST_CASES, id="short"), pytest.param(SLOW_CASES, id="long", marks=pytest.mark.slow)]
# Peak RSS growth allowed over one harness: the readers cap what they allocate (header, metadata,
# pickle and .npy sizes), so what remains is the model a checkpoint builds and Python's heap.
RSS_BOUND_MIB = 400


class Report:
    """Outcomes of one harness: counts by exception type, and the cases that broke the rules."""

    def __init__(self, name: str):
        self.name, self.counts, self.bugs = name, collections.Counter(), []
        self.rss_start, self.t_start = peak_rss_mib(), time.monotonic()

    def check(self, i: int, label: str, path: Path, allowed: type, call) -> None:
        try:
            call()
        except allowed as e:
            self.counts[type(e).__name__] += 1
            text = str(e)
            if "\n" in text or (str(path) not in text and path.name not in text):
                self.bugs.append(f"#{i} {label}: {type(e).__name__} message not one line naming {path.name}: "
                                 f"{text[:300]!r}")
        except (Exception, RecursionError, MemoryError) as e:  # noqa: BLE001 (any other is the bug looked for)
            self.counts[type(e).__name__] += 1
            self.bugs.append(f"#{i} {label}: {type(e).__name__}: {str(e)[:300]}")
        else:
            self.counts["ok"] += 1

    def finish(self, cases: int) -> None:
        growth = peak_rss_mib() - self.rss_start
        print(f"\nfuzz {self.name}: {cases} cases in {time.monotonic() - self.t_start:.0f} s, "
              f"{dict(sorted(self.counts.items()))}, peak RSS {peak_rss_mib():.0f} MiB (+{growth:.0f} MiB over the "
              f"harness), {len(self.bugs)} bugs")
        assert sum(self.counts.values()) == cases
        assert not self.bugs, "\n".join(self.bugs[:40])
        assert growth <= RSS_BOUND_MIB, f"peak RSS grew by {growth:.0f} MiB"


# --- safetensors checkpoints -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def checkpoint_seed(tmp_path_factory):
    import torch

    from hydra_server.model.checkpoint import save_checkpoint
    from hydra_server.model.config import get_preset
    from hydra_server.model.hydra import HydraModel

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt_seed") / "seed.safetensors"
    save_checkpoint(HydraModel(get_preset("tiny")), path, {
        "trained": "true", "steps": "3", "data": json.dumps({"dirs": [{"name": "d", "digest": "sha256:00"}]}),
        "reproduce": "hydra-train --data DATA/d --preset tiny --out RUNS/seed.safetensors"}, dtype=torch.float16)
    return path.read_bytes()


def _split_safetensors(data: bytes) -> tuple[dict, bytes]:
    (n,) = struct.unpack("<Q", data[:8])
    return json.loads(data[8:8 + n]), data[8 + n:]


def _join_safetensors(header, body: bytes) -> bytes:
    text = (header if isinstance(header, str) else json.dumps(header)).encode()
    return struct.pack("<Q", len(text)) + text + body


def _checkpoint_case(seed: bytes):
    def make(rng: random.Random):
        from hydra_server.model.checkpoint import MAX_HEADER_BYTES

        header, body = _split_safetensors(seed)
        kind = rng.random()
        if kind < 0.3:  # bytes anywhere in the header (where every check lives), else anywhere
            n = 8 + struct.unpack("<Q", seed[:8])[0]
            if rng.random() < 0.8:
                label, head = byte_mutation(seed[:n], rng)
                return f"header-bytes:{label}", head + body
            label, data = byte_mutation(seed, rng)
            return f"bytes:{label}", data
        if kind < 0.55:  # the tensor table
            key = rng.choice(sorted(k for k in header if k != "__metadata__"))
            label, entry = json_mutation(header[key], rng)
            if isinstance(entry, str) and entry.startswith("["):
                return f"tensor {key}:{label}", _join_safetensors(header | {key: "@"}, body).replace(
                    b'"@"', entry.encode())
            return f"tensor {key}:{label}", _join_safetensors(header | {key: entry}, body)
        if kind < 0.85:  # the metadata, the configs inside it too
            meta = dict(header["__metadata__"])
            key = rng.choice(sorted(meta))
            if key in ("model_config", "vae_config", "data") and rng.random() < 0.7:
                label, inner = json_mutation(json.loads(meta[key]), rng)
                meta[key] = inner if isinstance(inner, str) else json.dumps(inner)
            else:
                label, meta[key] = json_mutation(meta[key], rng)
            return f"metadata {key}:{label}", _join_safetensors(header | {"__metadata__": meta}, body)
        # the header length itself, at and around the limits
        n = rng.choice((0, 1, 7, len(json.dumps(header)) - 1, len(json.dumps(header)) + 1, MAX_HEADER_BYTES,
                        MAX_HEADER_BYTES + 1, 2**63, 2**64 - 1))
        return f"header-length={n}", struct.pack("<Q", n) + seed[8:]
    return make


def _fuzz_checkpoints(seed: bytes, root: Path, cases: int) -> None:
    from hydra_server.model.checkpoint import (
        CheckpointError,
        load_checkpoint,
        read_checkpoint_metadata,
    )

    report = Report("checkpoints")
    path = root / "case.safetensors"
    for i, label, data in corpus(_checkpoint_case(seed), cases, seed=26):
        path.write_bytes(data)
        report.check(i, label, path, CheckpointError, lambda: (read_checkpoint_metadata(path), load_checkpoint(path)))
    report.finish(cases)


@pytest.mark.parametrize("cases", SIZES)
def test_fuzz_checkpoints(checkpoint_seed, tmp_path, cases):
    _fuzz_checkpoints(checkpoint_seed, tmp_path, cases)


# --- GNM trajectory pickles ----------------------------------------------------------------------------
N_FRAMES = 30


@pytest.fixture(scope="module")
def trajectory_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("traj") / "traj"
    folder.mkdir()
    for t in range(N_FRAMES):
        (folder / f"{t}.jpg").write_bytes(b"")  # load_trajectory checks that each frame exists, no more
    return folder


def _hostile_array(rng: random.Random):
    n = N_FRAMES
    return rng.choice((
        ("float32", np.zeros((n, 2), np.float32)), ("int", np.arange(2 * n).reshape(n, 2)),
        ("bool", np.ones((n, 2), bool)), ("complex", np.zeros((n, 2), complex)),
        ("object", np.array([None] * n, dtype=object)), ("strings", np.array(["a"] * n)),
        ("nan", np.full((n, 2), np.nan)), ("inf", np.full((n,), np.inf)), ("0-d", np.float64(1.0)),
        ("3-d", np.zeros((n, 2, 2))), ("short", np.zeros((1, 2))), ("empty", np.zeros((0, 2))),
        ("column", np.zeros((n, 1))), ("long", np.zeros((4 * n, 2))), ("big", np.zeros((900_000, 2))),
        ("list", [[0.0, 0.0]] * n), ("str", "position"), ("none", None), ("dict", {"x": 1}),
        ("fortran", np.asfortranarray(np.zeros((n, 2)))), ("big-endian", np.zeros((n, 2), ">f8")),
        ("structured", np.zeros(n, dtype=[("x", "f8"), ("y", "f8")])),
    ))


_DEEP_PICKLE = b"\x80\x02" + b"]" * 200_000 + b"." + b"\x80\x02" + b"(" * 200_000 + b"l."


def _pickle_case(rng: random.Random):
    from hydra_server.training.synthetic import unicycle_rollout

    poses = unicycle_rollout(np.full((N_FRAMES, 2), (0.5, 0.1)))
    good = {"position": poses[:, :2], "yaw": poses[:, 2]}
    protocol = rng.choice((0, 2, 4, 5))
    kind = rng.random()
    if kind < 0.4:
        label, data = byte_mutation(pickle.dumps(good, protocol=protocol), rng)
        return f"p{protocol}-bytes:{label}", data
    if kind < 0.8:
        value = dict(good)
        key = rng.choice(("position", "yaw", "other"))
        what, value[key] = _hostile_array(rng)
        if what == "big" and protocol == 0:
            protocol = 2  # (protocol 0 would write 86 MB: the harness's memory, not the reader's)
        if rng.random() < 0.2:
            del value[rng.choice(("position", "yaw"))]
            what += "+missing"
        try:
            return f"p{protocol}-{key}={what}", pickle.dumps(value, protocol=protocol)
        except (pickle.PicklingError, ValueError):
            return f"p{protocol}-{key}={what}", pickle.dumps(value, protocol=4)
    hostile = rng.choice((
        ("not-a-dict", pickle.dumps([good["position"]], protocol=protocol)),
        ("os.system", b"cos\nsystem\n(S'true'\ntR."),
        ("builtins.eval", b"\x80\x04\x95\x1d\x00\x00\x00\x00\x00\x00\x00\x8c\x08builtins\x94\x8c\x04eval\x94\x93\x94."),
        ("deep", _DEEP_PICKLE[:rng.choice((len(_DEEP_PICKLE) // 2, len(_DEEP_PICKLE)))]),
        ("ndarray-call", b"\x80\x02cnumpy\nndarray\n(K\x00tR."),
        ("huge-binunicode", b"\x80\x04X\xff\xff\xff\x7fabc."),
        ("empty", b""),
    ))
    return f"crafted:{hostile[0]}", hostile[1]


def _fuzz_pickles(folder: Path, cases: int) -> None:
    from hydra_server.training.gnm import GNMError, load_traj_data, load_trajectory

    report = Report("trajectory pickles")
    pkl = folder / "traj_data.pkl"
    for i, label, data in corpus(_pickle_case, cases, seed=26):
        pkl.write_bytes(data)
        report.check(i, label, pkl, GNMError, lambda: (load_traj_data(pkl), load_trajectory(folder)))
    report.finish(cases)


@pytest.mark.parametrize("cases", SIZES)
def test_fuzz_trajectory_pickles(trajectory_folder, cases):
    _fuzz_pickles(trajectory_folder, cases)


# --- dataset folders --------------------------------------------------------------------------------------
def _npy_bytes(header: str, payload: bytes = b"") -> bytes:
    text = header.encode() + b" " * (-(len(header) + 11) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text)) + text + payload


def _dataset_case(rng: random.Random):
    """A mutation of a dataset folder, applied to a fresh copy: (label, edit(folder))."""
    def pick(folder: Path, pattern: str) -> Path:
        files = sorted(folder.rglob(pattern))
        return files[rng.randrange(len(files))]

    kind = rng.randrange(9)
    if kind == 0:
        def edit(root):
            f = pick(root, rng.choice(("*.jpg", "traj_data.pkl", "actions.npy", "perturbed.npy")))
            f.unlink()
            return f"remove {f.relative_to(root)}"
    elif kind == 1:
        def edit(root):
            f = pick(root, rng.choice(("*.jpg", "traj_data.pkl", "actions.npy", "perturbed.npy")))
            f.unlink()
            f.mkdir()
            return f"dir-for {f.relative_to(root)}"
    elif kind in (2, 3):
        def edit(root):
            f = pick(root, rng.choice(("traj_data.pkl", "actions.npy", "perturbed.npy")))
            label, data = byte_mutation(f.read_bytes(), rng)
            f.write_bytes(data)
            return f"bytes {f.relative_to(root)}:{label}"
    elif kind == 4:
        header = rng.choice((
            "{'descr': '<f8', 'fortran_order': False, 'shape': (1000000000000, 2), }",
            "{'descr': '<f8', 'fortran_order': False, 'shape': (-1, 2), }",
            "{'descr': '|O', 'fortran_order': False, 'shape': (24, 2), }",
            "{'descr': '<c16', 'fortran_order': False, 'shape': (24, 2), }",
            "{'descr': '<f8', 'fortran_order': True, 'shape': (24, 2), }",
            "{'descr': '<f8', 'fortran_order': False, 'shape': (), }",
            "{'descr': '|b1', 'fortran_order': False, 'shape': (24,), }",
            "{'descr': [('x', '<f8')], 'fortran_order': False, 'shape': (24,), }",
            "{'descr': '<f8', 'fortran_order': False, 'shape': (" + "1, " * 1000 + "), }",
            "{'descr': '<f8', 'fortran_order': False, 'shape': (24, 2), 'extra': __import__('os'), }",
            "[" * 5000,
        ))

        def edit(root):
            f = pick(root, rng.choice(("actions.npy", "perturbed.npy")))
            f.write_bytes(_npy_bytes(header, rng.randbytes(rng.choice((0, 8, 384)))))
            return f"npy-header {f.relative_to(root)}:{header[:40]}"
    elif kind == 5:
        def edit(root):
            f = pick(root, rng.choice(("traj_data.pkl", "actions.npy", "perturbed.npy")))
            with open(f, "r+b") as h:  # sparse: an oversized file costs no disk
                h.truncate(rng.choice((16 * 1024 * 1024, 16 * 1024 * 1024 + 1, 1024 * 1024 + 1, 1 << 34)))
            return f"oversized {f.relative_to(root)} {f.stat().st_size}"
    elif kind == 6:
        def edit(root):
            f = pick(root, "*.jpg")
            f.unlink()
            f.symlink_to(rng.choice((f.name, "/nonexistent/frame.jpg")))
            return f"symlink {f.relative_to(root)}"
    elif kind == 7:
        def edit(root):
            for p in sorted(root.iterdir()):
                if p.is_dir() and rng.random() < 0.7:
                    shutil.rmtree(p)
            (root / "stray.txt").write_text("x")
            return "trajectories removed"
    else:
        def edit(root):
            f = pick(root, "traj_data.pkl")
            what, value = _hostile_array(rng)
            f.write_bytes(pickle.dumps({"position": value, "yaw": np.zeros(len(list(f.parent.glob("*.jpg"))))}))
            return f"pickle {f.relative_to(root)}: position={what}"
    return f"kind{kind}", edit


def _fuzz_datasets(seed_dir: Path, root: Path, cases: int) -> None:
    from hydra_server.training.gnm import GNMError, load_trajectories

    report = Report("dataset folders")
    for i, _, edit in corpus(_dataset_case, cases, seed=26):
        data = root / f"case{i}"
        shutil.copytree(seed_dir, data, symlinks=True)
        label = edit(data)
        report.check(i, label, data, GNMError, lambda data=data: load_trajectories([data], dt=0.25))
        shutil.rmtree(data)
    report.finish(cases)


@pytest.fixture(scope="module")
def dataset_seed(tmp_path_factory):
    from hydra_server.training.synthetic import write_synthetic_gnm

    root = tmp_path_factory.mktemp("gnm_seed") / "data"
    write_synthetic_gnm(root, n_trajectories=3, length=23, seed=0, width=8, height=6)
    for traj in root.iterdir():
        np.save(traj / "perturbed.npy", np.zeros(24, bool))
    return root


@pytest.mark.parametrize("cases", SIZES)
def test_fuzz_dataset_folders(dataset_seed, tmp_path, cases):
    _fuzz_datasets(dataset_seed, tmp_path, cases)


# --- bags ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bag_seeds(tmp_path_factory):
    pytest.importorskip("rosbags")
    from bagfactory import write_bag

    root = tmp_path_factory.mktemp("bag_seeds")
    seeds = {}
    for fmt, name, compressed in (("ros1", "r1.bag", False), ("sqlite3", "r2sql", True), ("mcap", "r2mcap", False)):
        write_bag(root / name, fmt, duration=6.0, size=16, compressed=compressed)
        seeds[fmt] = root / name
    return seeds


def _bag_case(seeds):
    def make(rng: random.Random):
        fmt = rng.choice(sorted(seeds))

        def edit(dst: Path) -> str:
            src = seeds[fmt]
            if src.is_dir():
                shutil.copytree(src, dst)
                data_file = next(p for p in dst.iterdir() if p.name != "metadata.yaml")
                meta = dst / "metadata.yaml"
                r = rng.random()
                if r < 0.35:
                    label, text = text_mutation(meta.read_text(), rng)
                    meta.write_text(text)
                    return f"{fmt} metadata.yaml:{label}"
                if r < 0.45:
                    victim = rng.choice((data_file, meta))
                    victim.unlink()
                    return f"{fmt} remove {victim.name}"
            else:
                shutil.copy(src, dst)
                data_file = dst
            data = data_file.read_bytes()
            # Headers, schemas, indexes and footers sit at the ends: half the mutations go there.
            lo, hi = rng.choice(((0, len(data)), (0, 4096), (max(0, len(data) - 4096), len(data))))
            label, part = byte_mutation(data[lo:hi], rng)
            data_file.write_bytes(data[:lo] + part + data[hi:])
            return f"{fmt} {data_file.name}[{lo}:{hi}]:{label}"
        return fmt, edit
    return make


def _fuzz_bags(seeds: dict, root: Path, cases: int) -> None:
    from hydra_server.training.bags import BagError, convert_bags

    report = Report("bags")
    left_behind = []
    for i, fmt, edit in corpus(_bag_case(seeds), cases, seed=26):
        bag = root / (f"case{i}.bag" if fmt == "ros1" else f"case{i}")
        out = root / f"out{i}"
        label = edit(bag)
        report.check(i, label, bag, BagError, lambda bag=bag, out=out: convert_bags([bag], out))
        if out.exists() and not (out / "dataset.json").exists():
            left_behind.append(f"#{i} {label}: {sorted(p.name for p in out.iterdir())}")
        shutil.rmtree(out, ignore_errors=True)
        shutil.rmtree(bag) if bag.is_dir() else bag.unlink(missing_ok=True)
    assert not left_behind, "a failed conversion left its output:\n" + "\n".join(left_behind[:20])
    report.finish(cases)


@pytest.mark.parametrize("cases", SIZES)
def test_fuzz_bags(bag_seeds, tmp_path, cases):
    _fuzz_bags(bag_seeds, tmp_path, cases)


def test_the_corpus_is_the_same_every_run():
    one = [(i, label) for i, label, _ in corpus(_pickle_case, 20, seed=26)]
    assert one == [(i, label) for i, label, _ in corpus(_pickle_case, 20, seed=26)]
    assert one[:10] == [(i, label) for i, label, _ in corpus(_pickle_case, 10, seed=26)]
    assert len({label for _, label in one}) > 10


# --- what the fuzz found (each a case of its own; the caps' boundaries: tests/test_reader_limits.py) ----------
def test_a_pickle_error_spread_over_lines_is_one_line(trajectory_folder):
    from hydra_server.training.gnm import GNMError, load_traj_data

    pkl = trajectory_folder / "traj_data.pkl"
    pkl.write_bytes(b"\x80\x04P0\n.")  # a persistent id: pickle's message has a newline in it
    with pytest.raises(GNMError, match="persistent id instruction was encountered, but no") as err:
        load_traj_data(pkl)
    assert "\n" not in str(err.value) and str(pkl) in str(err.value)
