"""Training on several processes (torch.distributed, gloo on the CPU, tiny preset, a few steps):
2 ranks at batch B take the steps 1 process takes at 2B (with and without accumulation), with
codebooks equal on both ranks; a 1-process checkpoint resumed on 2 ranks continues its curve; and
under torchrun a rank killed mid-run is restarted and the run resumes from its last checkpoint.
The noise contract (training/noise.py) and the data share (training/step.py) are checked directly."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from hydra_server.model.checkpoint import load_checkpoint, read_checkpoint_metadata
from hydra_server.model.config import get_preset
from hydra_server.training.distributed import World, from_env, request_stop
from hydra_server.training.noise import SampleNoise
from hydra_server.training.objective import compute_losses
from hydra_server.training.step import Share
from hydra_server.training.synthetic import write_synthetic_gnm
from hydra_server.training.trainer import train

QUIET = {"progress": False, "log": lambda message: None}
B = 2  # per rank; one process runs at 2B
STEPS, HALF = 4, 2
# Float sums in another order (per-rank means averaged, all-reduced EMA statistics) are all that
# differs between the runs. Measured on 2 CPU cores after 4 steps: losses within 1.3e-7 relative;
# weights within 1.6e-6 absolute, but 9.2e-6 on the attention key biases, whose true gradient is
# zero (softmax ignores a shift shared by all keys), so AdamW scales their float noise up towards
# steps of the learning rate. The tolerances leave room for other CPUs' kernels.
LOSS_RTOL = 1e-5
WEIGHT_RTOL, WEIGHT_ATOL = 1e-4, 3e-5
COMMON = {"warmup_steps": 2, "val_every": 100, "seed": 0, "schedule_epochs": 0.5}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """Data, a VAE checkpoint (a 0-step run: every run below shares its VAE), and the 1-process runs."""
    root = tmp_path_factory.mktemp("ddp")
    data = root / "data"
    write_synthetic_gnm(data, n_trajectories=4, length=24, seed=0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        vae = train("tiny", [data], root / "vae.safetensors", steps=0, vae_steps=2, **QUIET).checkpoint
        one = {"straight": train("tiny", [data], root / "one.safetensors", steps=STEPS, batch_size=2 * B, vae=vae,
                                 **COMMON, **QUIET),
               "half": train("tiny", [data], root / "half.safetensors", steps=HALF, batch_size=2 * B, vae=vae,
                             **COMMON, **QUIET),
               "accum": train(get_preset("tiny").replace(grad_accum_steps=2), [data], root / "one_accum.safetensors",
                              steps=STEPS - 1, batch_size=2 * B, vae=vae, **COMMON, **QUIET)}
    finally:
        torch.set_num_threads(threads)
    return {"root": root, "data": data, "vae": vae, "one": one}


def _rank_main(rank: int, port: int, jobs: list[dict], out: str) -> None:
    """One of 2 spawned processes: join the group, run the jobs, write what rank 0 and 1 saw."""
    import torch.distributed as dist

    from hydra_server.model.vq import VectorQuantizer

    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "WORLD_SIZE": "2", "RANK": str(rank),
                       "LOCAL_RANK": str(rank)})
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=2)
    quantisers: list = []  # every VectorQuantizer the job trains, in the order they first run

    def note(module, args, output):
        if isinstance(module, VectorQuantizer) and module.training and all(module is not q for q in quantisers):
            quantisers.append(module)

    hook = torch.nn.modules.module.register_module_forward_hook(note)
    try:
        for job in jobs:
            quantisers.clear()
            name, stop_after = job.pop("name"), job.pop("sigterm_rank1_after_s", None)
            if stop_after is not None:  # as hydra-train under torchrun: a signal only asks to stop
                signal.signal(signal.SIGTERM, lambda signum, frame: request_stop())
                if rank == 1:
                    threading.Timer(stop_after, os.kill, (os.getpid(), signal.SIGTERM)).start()
            result = train(job.pop("model_config"), **job, **QUIET)
            books = {f"{i}.{k}": v.clone() for i, q in enumerate(quantisers) for k, v in q.state_dict().items()}
            torch.save({"losses": [h["loss"] for h in result.train_history], "books": books,
                        "steps": result.steps, "interrupted": result.interrupted}, Path(out) / f"{name}.rank{rank}.pt")
    finally:
        hook.remove()
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def two_ranks(rig):
    """The 2-rank runs, in one pair of spawned processes: straight, with accumulation, and resumed
    from the 1-process half run."""
    import torch.multiprocessing as mp

    root, data, vae = rig["root"], rig["data"], rig["vae"]
    jobs = [
        {"name": "straight", "model_config": "tiny", "data_dirs": [data], "out": root / "two.safetensors",
         "steps": STEPS, "batch_size": B, "vae": vae, **COMMON},
        {"name": "accum", "model_config": get_preset("tiny").replace(grad_accum_steps=2), "data_dirs": [data],
         "out": root / "two_accum.safetensors", "steps": STEPS - 1, "batch_size": B, "vae": vae, **COMMON},
        {"name": "resumed", "model_config": None, "data_dirs": [data], "out": root / "two_resumed.safetensors",
         "steps": STEPS - HALF, "batch_size": B, "resume": rig["one"]["half"].checkpoint,
         "warmup_steps": 2, "val_every": 100},
        # last: a SIGTERM to rank 1 alone, in a run bounded by minutes only
        {"name": "stopped", "model_config": "tiny", "data_dirs": [data], "out": root / "two_stopped.safetensors",
         "minutes": 10, "batch_size": B, "vae": vae, "sigterm_rank1_after_s": 1.0, **COMMON},
    ]
    out = root / "ranks"
    out.mkdir()
    t0 = time.monotonic()
    mp.start_processes(_rank_main, args=(_free_port(), jobs, str(out)), nprocs=2, join=True, start_method="spawn")
    seen = {(j["name"], r): torch.load(out / f"{j['name']}.rank{r}.pt") for j in jobs for r in (0, 1)}
    return {"seen": seen, "seconds": time.monotonic() - t0, "root": root}


def _max_rel(a, b) -> float:
    return max(abs(x - y) / max(abs(y), 1e-12) for x, y in zip(a, b))


def _weights_close(path_a: Path, path_b: Path) -> float:
    a, b = load_checkpoint(path_a).state_dict(), load_checkpoint(path_b).state_dict()
    assert a.keys() == b.keys()
    worst = 0.0
    for key in a:
        if a[key].is_floating_point():
            torch.testing.assert_close(a[key], b[key], rtol=WEIGHT_RTOL, atol=WEIGHT_ATOL, msg=key)
            worst = max(worst, float((a[key].double() - b[key].double()).abs().max()))
        else:
            assert torch.equal(a[key], b[key]), key
    return worst


@pytest.mark.parametrize("name", ["straight", "accum"])
def test_two_ranks_take_the_steps_of_one_process_at_twice_the_batch(rig, two_ranks, name):
    seen = two_ranks["seen"]
    one = rig["one"][name]
    two = seen[(name, 0)]["losses"]
    assert two == seen[(name, 1)]["losses"]  # every rank logs the losses averaged over the ranks
    assert two == pytest.approx([h["loss"] for h in one.train_history], rel=LOSS_RTOL)
    root = two_ranks["root"]
    worst = _weights_close(root / ("two.safetensors" if name == "straight" else "two_accum.safetensors"),
                           one.checkpoint)
    print(f"{name}: max loss rel diff {_max_rel(two, [h['loss'] for h in one.train_history]):.2e}, "
          f"max weight abs diff {worst:.2e}, 2-rank runs {two_ranks['seconds']:.1f} s")
    meta = read_checkpoint_metadata(root / ("two.safetensors" if name == "straight" else "two_accum.safetensors"))
    accum = 1 if name == "straight" else 2
    assert (meta["world_size"], meta["global_batch"]) == ("2", str(2 * B * accum))
    assert meta["samples_seen"] == read_checkpoint_metadata(one.checkpoint)["samples_seen"]
    assert meta["reproduce"].startswith("torchrun --nproc-per-node 2 --no-python hydra-train ")


def test_codebooks_stay_equal_on_every_rank(two_ranks):
    for name in ("straight", "accum", "resumed"):
        a, b = two_ranks["seen"][(name, 0)]["books"], two_ranks["seen"][(name, 1)]["books"]
        assert a and a.keys() == b.keys()
        assert any(k.endswith("usage") for k in a)
        for key in a:
            assert torch.equal(a[key], b[key]), (name, key)


def test_two_ranks_continue_a_one_process_checkpoint(rig, two_ranks):
    one = rig["one"]
    resumed = two_ranks["seen"][("resumed", 0)]["losses"]
    curve = [h["loss"] for h in one["half"].train_history] + resumed
    assert curve == pytest.approx([h["loss"] for h in one["straight"].train_history], rel=LOSS_RTOL)
    _weights_close(two_ranks["root"] / "two_resumed.safetensors", one["straight"].checkpoint)
    meta = read_checkpoint_metadata(two_ranks["root"] / "two_resumed.safetensors")
    assert meta["steps"] == str(STEPS) and meta["global_batch"] == str(2 * B)


def test_a_signal_to_one_rank_stops_both_at_one_step_and_rank_0_saves(two_ranks):
    a, b = two_ranks["seen"][("stopped", 0)], two_ranks["seen"][("stopped", 1)]
    assert a["interrupted"] and b["interrupted"] and a["steps"] == b["steps"]
    meta = read_checkpoint_metadata(two_ranks["root"] / "two_stopped.safetensors")
    assert meta["interrupted"] == "true" and meta["steps"] == str(a["steps"])
    assert "target_steps" not in meta  # (bounded by minutes only)


def _children(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry))
    return out


def _worker(pid: int, rank: int, restart: int) -> int | None:
    want = {f"RANK={rank}".encode(), f"TORCHELASTIC_RESTART_COUNT={restart}".encode()}
    for child in _children(pid):
        try:
            env = set(Path(f"/proc/{child}/environ").read_bytes().split(b"\0"))
        except OSError:
            continue
        if want <= env:
            return child
    return None


@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="finds torchrun's workers through /proc")
def test_torchrun_restarts_a_killed_rank_and_the_run_resumes(rig, tmp_path):
    """2 ranks (the VAE fitted and the latents encoded by both), a checkpoint every step; rank 1
    is SIGKILLed after the first one, torchrun restarts both, --resume auto carries on to the end."""
    bin_dir = Path(sys.executable).parent
    torchrun = [str(bin_dir / "torchrun")] if (bin_dir / "torchrun").exists() else [sys.executable, "-m",
                                                                                    "torch.distributed.run"]
    program = ([str(bin_dir / "hydra-train")] if (bin_dir / "hydra-train").exists()
               else [sys.executable, "-m", "hydra_server.training.cli"])
    out, steps = tmp_path / "elastic.safetensors", 20
    cmd = [*torchrun, "--nproc-per-node", "2", "--max-restarts", "1", "--rdzv-backend", "c10d",
           "--rdzv-endpoint", f"127.0.0.1:{_free_port()}", "--no-python", *program, "--data", str(rig["data"]),
           "--preset", "tiny", "--out", str(out), "--steps", str(steps), "--resume", "auto", "--vae-steps", "2",
           "--vae-batch-size", "4", "--batch-size", str(B), "--checkpoint-minutes", "0.001", "--val-every", "1000",
           "--warmup-steps", "2", "--no-progress"]
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join([str(root), os.environ.get(
        "PYTHONPATH", "")])}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        deadline = time.monotonic() + 120
        while not out.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        victim = _worker(proc.pid, 1, 0)
        assert victim is not None, "no rank 1 of the first attempt"
        at_kill = int(read_checkpoint_metadata(out)["steps"])
        os.kill(victim, signal.SIGKILL)
        log, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, log[-4000:]
    assert at_kill < steps  # killed mid-run
    assert "torchrun restart 1" in log and "--resume auto: resuming" in log, log[-4000:]
    assert "global batch 4 = 2 per rank x 2 ranks x 1 accumulation" in log
    meta = read_checkpoint_metadata(out)
    assert meta["steps"] == meta["target_steps"] == str(steps) and meta["world_size"] == "2"
    assert json.loads(meta["vae"])["parent"]["source"] == "fitted"  # the restart kept the first attempt's VAE
    assert json.loads(meta["resumed_from"])["digest"]


def test_sample_noise_split_over_processes_draws_what_one_draws():
    whole = SampleNoise(7, 100, 4, step=3, micro=1)
    parts = [SampleNoise(7, 100, 2, step=3, micro=1), SampleNoise(7, 102, 2, step=3, micro=1)]
    for draw in (lambda n: n.rand((len(n) * 5, 3)), lambda n: n.randn((len(n) * 5, 2, 2)),
                 lambda n: n.rand((len(n), 6))):
        assert torch.equal(draw(whole), torch.cat([draw(p) for p in parts]))
    probs = torch.tensor([0.4, 0.3, 0.2, 0.1])
    assert torch.equal(whole.multinomial(probs, 4), torch.cat([p.multinomial(probs, 2) for p in parts]))
    assert whole.randint(1, 13) == parts[0].randint(1, 13) == parts[1].randint(1, 13)  # (one per micro-batch)
    # rows are sample-major: sample i's rows are its own stream, whoever draws it
    assert torch.equal(SampleNoise(7, 100, 4, step=0, micro=0).rand((4 * 3,))[3:6],
                       SampleNoise(7, 101, 1, step=5, micro=2).rand((3,)))
    with pytest.raises(ValueError, match="multiple of the 4 samples"):
        whole.rand((6,))
    with pytest.raises(ValueError, match="first=-1"):
        SampleNoise(0, -1, 2, step=0, micro=0)


def test_each_rank_takes_a_disjoint_share_and_together_one_process_batch():
    base, accum = 40, 2
    shares = [Share(B, World(rank=r, size=2), accum) for r in (0, 1)]
    drawn = sorted(c for s in shares for i in range(accum) for c in range(s.first(base, i), s.first(base, i) + B))
    assert drawn == list(range(base, base + shares[0].global_batch)) and shares[0].global_batch == 2 * B * accum
    one = Share(2 * B, World(), accum)
    for i in range(accum):  # micro-batch i of the one process = rank 0's then rank 1's share of it
        assert list(range(one.first(base, i), one.first(base, i) + 2 * B)) == [
            c for s in shares for c in range(s.first(base, i), s.first(base, i) + B)]


@pytest.mark.parametrize("preset", ["tiny", "small"])
def test_every_trainable_parameter_reaches_the_loss(preset):
    """Why DistributedDataParallel runs with find_unused_parameters=False (training/step.py)."""
    from conftest import make_batch

    from hydra_server.model.hydra import HydraModel

    c = get_preset(preset)
    torch.manual_seed(0)
    model = HydraModel(c).train()
    for seed in range(3):  # one sample: whichever mask state it draws
        model.zero_grad(set_to_none=True)
        compute_losses(model, make_batch(c, 1, seed), generator=SampleNoise(seed, 0, 1, 0, 0))["loss"].backward()
        assert [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None] == []


def test_world_from_torchrun_environment():
    assert from_env({}) == World()
    w = from_env({"WORLD_SIZE": "4", "RANK": "3", "LOCAL_RANK": "1", "TORCHELASTIC_RESTART_COUNT": "2"})
    assert (w.rank, w.size, w.local_rank, w.restart, w.is_main, w.distributed) == (3, 4, 1, 2, False, True)
    with pytest.raises(ValueError, match="RANK='x'"):
        from_env({"WORLD_SIZE": "2", "RANK": "x"})
    with pytest.raises(ValueError, match="rank=2 is invalid"):
        from_env({"WORLD_SIZE": "2", "RANK": "2"})


def test_resume_auto_starts_then_resumes_to_the_target_step(rig, tmp_path, capsys):
    from hydra_server.training.cli import main

    out = tmp_path / "auto.safetensors"
    argv = ["--data", str(rig["data"]), "--preset", "tiny", "--out", str(out), "--steps", "2", "--resume", "auto",
            "--vae", str(rig["vae"]), "--warmup-steps", "2", "--schedule-epochs", "0.5", "--no-progress"]
    assert main(argv) == 0  # nothing at --out yet: a fresh run, with the --vae given
    meta = read_checkpoint_metadata(out)
    assert (meta["steps"], meta["target_steps"]) == ("2", "2") and "resumed_from" not in meta
    assert main(argv) == 0  # the run it continues aimed for step 2: done, nothing more
    meta = read_checkpoint_metadata(out)
    assert meta["steps"] == "2" and json.loads(meta["resumed_from"])["digest"]
    assert "(step 2" in capsys.readouterr().out


def test_under_torchrun_a_signal_only_asks_to_stop(monkeypatch):
    from hydra_server.training import cli, distributed

    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setitem(distributed._stop, "requested", False)
    previous = cli._stop_on_signals()
    try:
        signal.raise_signal(signal.SIGTERM)  # no KeyboardInterrupt: the loop stops every rank at one step
        assert distributed.stop_requested()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
