"""A run resumed from a checkpoint continues the curve the training code has always drawn: the
per-step losses of a short tiny-preset run (straight, and half + resume) match numbers recorded by
an earlier version of the trainer (tests/data/train_resume_golden.json), so checkpoints, metadata,
optimizer files, data order and generator states written by it still resume exactly.

The loss's noise is drawn by sample (training/noise.py), so a resume restores no loss generator;
torch's global generator (the VQ's dead-code restarts) is restored from the optimizer file.

Regenerate (only when the training numerics are meant to change) with
``PYTHONPATH=$PWD OMP_NUM_THREADS=1 python tests/test_train_resume.py``."""

import json
import sys
from pathlib import Path

import pytest

GOLDEN = Path(__file__).parent / "data" / "train_resume_golden.json"
STEPS = 6  # straight; the resumed pair runs STEPS // 2 + STEPS // 2
# Fixed so the straight run and the half run share the curriculum layout (the default is each run's end).
SCHEDULE_EPOCHS = 0.5
# Exact on the machine that recorded them; the tolerance covers other CPUs' kernels (a different
# thread count moves these float32 losses by a few parts in 10^7; a changed batch, generator state
# or AdamW moment moves them by far more).
REL = 1e-6
QUIET = {"progress": False, "log": lambda message: None}


def _run_curves(root: Path) -> dict:
    import torch

    from hydra_server.training.synthetic import write_synthetic_gnm

    data = root / "data"
    write_synthetic_gnm(data, n_trajectories=4, length=24, seed=0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the float sums' order depends on the thread count
    try:
        return _curves(root, data)
    finally:
        torch.set_num_threads(threads)


def _curves(root: Path, data: Path) -> dict:
    from safetensors import safe_open

    from hydra_server.model.checkpoint import read_checkpoint_metadata
    from hydra_server.training.config import TrainConfig
    from hydra_server.training.trainer import optimizer_path, train

    common = {"vae_steps": 2, "warmup_steps": 2, "val_every": STEPS, "seed": 0, "schedule_epochs": SCHEDULE_EPOCHS,
              **QUIET}
    straight = train("tiny", [data], root / "straight.safetensors", steps=STEPS, **common)
    half = train("tiny", [data], root / "half.safetensors", steps=STEPS // 2, **common)
    # (the TrainConfig form of the keyword calls above)
    resumed = train(TrainConfig(data_dirs=[data], out=root / "resumed.safetensors", steps=STEPS - STEPS // 2,
                                resume=half.checkpoint, warmup_steps=2, val_every=STEPS), **QUIET)
    with safe_open(str(optimizer_path(half.checkpoint)), framework="pt", device="cpu") as f:
        optim_meta, optim_keys = sorted(f.metadata()), sorted(f.keys())
    return {
        "straight": [h["loss"] for h in straight.train_history],
        "half": [h["loss"] for h in half.train_history],
        "resumed": [h["loss"] for h in resumed.train_history],
        "straight_val": straight.val_losses,
        "resumed_val": resumed.val_losses,
        # running averages of every loss term (a resumed run starts its own)
        "straight_terms": straight.train_losses,
        "resumed_terms": resumed.train_losses,
        "resumed_optimizer_restored": resumed.optimizer_restored,
        "checkpoint_metadata_keys": sorted(read_checkpoint_metadata(half.checkpoint)),
        "resumed_metadata_keys": sorted(read_checkpoint_metadata(resumed.checkpoint)),
        "optimizer_metadata_keys": optim_meta,
        "optimizer_tensor_keys": [k for k in optim_keys if not k.startswith("state.")],
        "optimizer_state_entries": len([k for k in optim_keys if k.startswith("state.")]),
    }


@pytest.fixture(scope="module")
def curves(tmp_path_factory):
    return _run_curves(tmp_path_factory.mktemp("resume_golden"))


def test_resume_reproduces_the_recorded_curve(curves):
    golden = json.loads(GOLDEN.read_text())
    assert curves["resumed_optimizer_restored"]
    for key in ("straight", "half", "resumed"):
        assert curves[key] == pytest.approx(golden[key], rel=0, abs=1e-6), key
    for key in ("straight_val", "resumed_val", "straight_terms", "resumed_terms"):
        assert curves[key] == pytest.approx(golden[key], rel=REL), key
    # half + resume continues the straight run's curve
    assert curves["half"] + curves["resumed"] == pytest.approx(curves["straight"], rel=0, abs=1e-6)


def test_checkpoint_and_optimizer_files_keep_their_keys(curves):
    golden = json.loads(GOLDEN.read_text())
    for key in ("checkpoint_metadata_keys", "resumed_metadata_keys", "optimizer_metadata_keys",
                "optimizer_tensor_keys", "optimizer_state_entries"):
        assert curves[key] == golden[key], key


def test_an_optimizer_file_with_a_loss_generator_state_still_resumes(tmp_path):
    """Files written before the loss noise went by sample hold ``rng.loss_generator``: it is read
    past, and the resumed run draws what the uninterrupted one does."""
    import torch
    from safetensors import safe_open

    from hydra_server.model.checkpoint import atomic_save_safetensors
    from hydra_server.training.synthetic import write_synthetic_gnm
    from hydra_server.training.trainer import optimizer_path, train

    data = tmp_path / "data"
    write_synthetic_gnm(data, n_trajectories=4, length=24, seed=0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        half = train("tiny", [data], tmp_path / "half.safetensors", steps=STEPS // 2, vae_steps=2, warmup_steps=2,
                     val_every=STEPS, seed=0, schedule_epochs=SCHEDULE_EPOCHS, **QUIET)
        path = optimizer_path(half.checkpoint)
        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
        tensors["rng.loss_generator"] = torch.Generator().manual_seed(99).get_state()
        atomic_save_safetensors(tensors, path, meta)
        resumed = train(None, [data], tmp_path / "resumed.safetensors", steps=STEPS - STEPS // 2,
                        resume=half.checkpoint, warmup_steps=2, val_every=STEPS, **QUIET)
    finally:
        torch.set_num_threads(threads)
    assert resumed.optimizer_restored
    golden = json.loads(GOLDEN.read_text())
    assert [h["loss"] for h in resumed.train_history] == pytest.approx(golden["resumed"], rel=0, abs=1e-6)


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        result = _run_curves(Path(tmp))
    text = json.dumps(result, indent=1)
    if "--print" in sys.argv:
        print(text)
    else:
        GOLDEN.write_text(text + "\n")
        print(f"wrote {GOLDEN}")
