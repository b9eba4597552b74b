"""Training smoke run (tiny preset, synthetic GNM data): the loss goes down, the checkpoint loads
with its provenance, resume continues exactly, and hydra-train's command line."""

import json

import pytest
import torch

from hydra_server.model.checkpoint import load_checkpoint, read_checkpoint_metadata
from hydra_server.training.synthetic import write_synthetic_gnm
from hydra_server.training.trainer import (
    TrainError,
    load_optimizer_state,
    lr_factor,
    optimizer_path,
    save_optimizer_state,
    train,
)

STEPS = 150
QUIET = {"progress": False, "log": lambda message: None}


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("gnm_train")
    write_synthetic_gnm(root, n_trajectories=8, length=40, seed=0)
    return root


@pytest.fixture(scope="module")
def first_run(data_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "hydra.safetensors"
    result = train("tiny", [data_dir], out, steps=STEPS, vae_steps=40, warmup_steps=5, val_every=50, seed=0, **QUIET)
    return result


def test_training_lowers_the_losses(first_run):
    r = first_run
    assert r.steps == STEPS and r.start_step == 0 and not r.interrupted
    first_val, last_val = r.val_history[0], r.val_history[-1]
    assert first_val["step"] == 0 and last_val["step"] == STEPS
    assert last_val["losses"]["loss"] < 0.6 * first_val["losses"]["loss"], r.val_history
    train_losses = [h["loss"] for h in r.train_history]
    # Standardised pose/action flow losses have a floor near 1 each, so the total falls by less
    # than the validation loss (measured: 0.63 of the start at 150 steps).
    assert sum(train_losses[-20:]) / 20 < 0.75 * sum(train_losses[:20]) / 20
    assert r.data["trajectories"] == 8 and r.data["val"]["trajectories"] >= 1
    assert r.vae["source"] == "fitted" and r.vae["val_psnr_db"] > 10


def test_checkpoint_loads_with_its_provenance(first_run):
    path = first_run.checkpoint
    model = load_checkpoint(path)
    meta = read_checkpoint_metadata(path)
    for key in ("trained", "command", "seed", "data", "val_losses", "steps", "wall_time_s", "reproduce",
                "samples_seen", "vae", "optimizer", "train_losses"):
        assert key in meta, key
    assert meta["trained"] == "true" and meta["steps"] == str(STEPS) and meta["seed"] == "0"
    data = json.loads(meta["data"])
    for key in ("dirs", "trajectories", "windows", "frames", "dropped_backward_windows"):
        assert key in data, key
    assert data["frames"] == 320 and data["windows"] == 8 * (40 - 3 - 4)
    val = json.loads(meta["val_losses"])
    assert val["loss"] == pytest.approx(first_run.val_losses["loss"])
    assert float(meta["wall_time_s"]) > 0
    assert "--steps 150" in meta["reproduce"] and "--vae-steps 40" in meta["reproduce"]
    assert "--preset tiny" in meta["reproduce"]
    # The fitted VAE's data-derived scaling factor travels in the model config.
    fitted = json.loads(meta["vae"])["scaling_factor"]
    assert model.config.vae.scaling_factor == fitted != 0.18215
    assert model.vae.scaling_factor == fitted
    assert optimizer_path(path).exists()


def test_resume_continues_exactly(first_run, data_dir, tmp_path):
    # 150 steps + resume 20 == 170 uninterrupted: same batches, RNG and AdamW moments.
    resumed = train(None, [data_dir], tmp_path / "resumed.safetensors", steps=20, resume=first_run.checkpoint,
                    warmup_steps=5, val_every=50, **QUIET)
    assert resumed.start_step == STEPS and resumed.steps == STEPS + 20 and resumed.optimizer_restored
    meta = read_checkpoint_metadata(resumed.checkpoint)
    assert meta["steps"] == str(STEPS + 20)
    assert " && " in meta["reproduce"] and "--resume" in meta["reproduce"]
    assert float(meta["wall_time_s"]) > float(read_checkpoint_metadata(first_run.checkpoint)["wall_time_s"])
    # A resumed run keeps its parent's curriculum layout (the first run's end); the straight run is
    # given the same one.
    layout = float(read_checkpoint_metadata(first_run.checkpoint)["schedule_epochs"])
    assert meta["schedule_epochs"] == read_checkpoint_metadata(first_run.checkpoint)["schedule_epochs"]
    straight = train("tiny", [data_dir], tmp_path / "straight.safetensors", steps=STEPS + 20, vae_steps=40,
                     warmup_steps=5, val_every=50, seed=0, schedule_epochs=layout, **QUIET)
    a = load_checkpoint(resumed.checkpoint).state_dict()
    b = load_checkpoint(straight.checkpoint).state_dict()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=1e-6, msg=key)

    # The optimizer file holds the AdamW state at step 170, tensors only.
    model = load_checkpoint(resumed.checkpoint)
    from hydra_server.training.objective import build_optimizer

    opt = build_optimizer(model)
    ometa, extra = load_optimizer_state(opt, model, optimizer_path(resumed.checkpoint))
    assert ometa["steps"] == str(STEPS + 20) and "rng.torch" in extra  # (the loss noise needs no state)
    steps = {float(s["step"]) for s in opt.state_dict()["state"].values()}
    assert steps == {float(STEPS + 20)}


def test_curriculum_is_laid_out_over_the_run_and_precision_recorded(first_run):
    meta = read_checkpoint_metadata(first_run.checkpoint)
    # Default: the run's own end, so the curriculum's warm-up (10 of 60 epochs) completes in it.
    assert float(meta["schedule_epochs"]) == pytest.approx(float(meta["epochs"]), rel=1e-4)
    assert meta["precision"] == "fp32"  # auto trains in fp32 on a CPU, AMX or not
    assert f"--schedule-epochs {meta['schedule_epochs']}" in meta["reproduce"] and "--precision fp32" in meta["reproduce"]


def test_curriculum_clock_reaches_the_end_of_warmup():
    from hydra_server.model.config import get_preset
    from hydra_server.training.objective import curriculum_probabilities

    c = get_preset("small")
    # 3 epochs laid out as the whole schedule: at half an epoch the curriculum is past warm-up.
    scale = c.epochs / 3.0
    done = curriculum_probabilities(1.0 + 0.5 * scale, c)
    end = curriculum_probabilities(1.0 + c.curriculum_warmup_epochs, c)
    assert done == pytest.approx(end)
    assert curriculum_probabilities(1.0 + 0.5, c)["joint"] > end["joint"] + 0.05  # unscaled: still warming up


def test_init_warm_starts_a_new_run(first_run, data_dir, tmp_path):
    start = train(None, [data_dir], tmp_path / "init0.safetensors", steps=0, init=first_run.checkpoint, **QUIET)
    a, b = load_checkpoint(start.checkpoint).state_dict(), load_checkpoint(first_run.checkpoint).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in b)  # 0 steps: exactly the init's weights, VAE included
    # A 0-step run keeps the config's curriculum layout, and its recipe stays runnable.
    zero = read_checkpoint_metadata(start.checkpoint)
    assert float(zero["schedule_epochs"]) == load_checkpoint(start.checkpoint).config.epochs
    assert "--schedule-epochs 0 " not in zero["reproduce"]
    tuned = train(None, [data_dir], tmp_path / "init.safetensors", steps=10, init=first_run.checkpoint,
                  warmup_steps=2, **QUIET)
    assert tuned.start_step == 0 and tuned.steps == 10 and not tuned.optimizer_restored
    meta = read_checkpoint_metadata(tuned.checkpoint)
    parent = read_checkpoint_metadata(first_run.checkpoint)["reproduce"]
    assert meta["reproduce"].startswith(parent + " && ") and "--init" in meta["reproduce"]
    assert "init checkpoint" in json.loads(meta["vae"])["source"] and meta["steps"] == "10"
    assert not torch.equal(load_checkpoint(tuned.checkpoint).state_dict()["prediction_tokens"], b["prediction_tokens"])
    with pytest.raises(TrainError, match="--init cannot be combined with --resume"):
        train(None, [data_dir], tmp_path / "x.safetensors", steps=1, init=first_run.checkpoint,
              resume=first_run.checkpoint, **QUIET)
    # A warm start may change the objective's weights (a recipe change), nothing else of the config.
    light = train(None, [data_dir], tmp_path / "light.safetensors", steps=2, init=first_run.checkpoint,
                  objective={"image_flow_weight": 0.1}, **QUIET)
    light_meta = read_checkpoint_metadata(light.checkpoint)
    assert load_checkpoint(light.checkpoint).config == load_checkpoint(first_run.checkpoint).config.replace(
        image_flow_weight=0.1)
    assert "--init" in light_meta["reproduce"] and "--set image_flow_weight=0.1" in light_meta["reproduce"]
    with pytest.raises(TrainError, match="changes only image_flow_weight"):
        train(None, [data_dir], tmp_path / "x.safetensors", steps=1, init=first_run.checkpoint,
              objective={"nfe_pose": 3}, **QUIET)
    with pytest.raises(TrainError, match="image_flow_weight=-1"):
        train(None, [data_dir], tmp_path / "x.safetensors", steps=1, init=first_run.checkpoint,
              objective={"image_flow_weight": -1.0}, **QUIET)
    with pytest.raises(TrainError, match="schedule_epochs=0"):
        train("tiny", [data_dir], tmp_path / "x.safetensors", steps=1, schedule_epochs=0, **QUIET)


def test_recentre_refits_a_collapsed_image_codebook(first_run, data_dir, tmp_path):
    from hydra_server.model.config import get_preset

    legacy = get_preset("tiny").replace(image_vq_centering=False, image_codebook_fit="intents", anchor_weight=0.0,
                                        image_code_ce_weight=0.0)  # as the demo was trained
    plain = train(legacy, [data_dir], tmp_path / "plain.safetensors", steps=20, vae_steps=5, warmup_steps=2, **QUIET)
    before = load_checkpoint(plain.checkpoint)
    assert not before.config.image_vq_centering
    out = train(None, [data_dir], tmp_path / "recentred.safetensors", steps=0, init=plain.checkpoint,
                recentre_image_codes=True, **QUIET)
    after = load_checkpoint(out.checkpoint)  # loads: the centring buffers are in the file
    assert after.config.image_vq_centering and float(after.image_codebook.centre_ready) == 1.0
    book = after.image_codebook.codebook()
    n = len(book)
    assert float((book @ book.t())[~torch.eye(n, dtype=torch.bool)].mean()) < 0.3
    # everything but the image codebook is the init's
    a, b = after.state_dict(), before.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in b if not k.startswith("image_codebook."))
    meta = read_checkpoint_metadata(out.checkpoint)
    assert "--recentre-image-codes" in meta["reproduce"]
    assert json.loads(meta["recentred_image_codes"])["perplexity_after"] > 1
    with pytest.raises(TrainError, match="fitted on 'targets'"):  # ground-truth codes: nothing to recentre
        train(None, [data_dir], tmp_path / "y.safetensors", steps=0, init=first_run.checkpoint,
              recentre_image_codes=True, **QUIET)
    with pytest.raises(TrainError, match="--recentre-image-codes needs --init"):
        train("tiny", [data_dir], tmp_path / "x.safetensors", steps=1, recentre_image_codes=True, **QUIET)


def test_resume_without_optimizer_file_starts_fresh(first_run, data_dir, tmp_path):
    import shutil

    ckpt = tmp_path / "copy.safetensors"
    shutil.copy(first_run.checkpoint, ckpt)  # no copy.optim.safetensors beside it
    r = train(None, [data_dir], tmp_path / "next.safetensors", steps=2, resume=ckpt, warmup_steps=0, **QUIET)
    assert r.steps == STEPS + 2 and not r.optimizer_restored


def test_optimizer_state_round_trip(tiny_model, tiny_batch, tmp_path):
    from hydra_server.training.objective import build_optimizer, optimizer_step

    opt = build_optimizer(tiny_model)
    optimizer_step(tiny_model, opt, tiny_batch, generator=torch.Generator().manual_seed(0))
    path = save_optimizer_state(opt, tiny_model, tmp_path / "x.optim.safetensors", metadata={"steps": "1"})
    assert path.read_bytes()[:1] != b"\x80"  # safetensors, not a pickle
    fresh = build_optimizer(tiny_model)
    meta, _ = load_optimizer_state(fresh, tiny_model, path)
    assert meta["steps"] == "1"
    a, b = opt.state_dict(), fresh.state_dict()
    assert a["param_groups"] == b["param_groups"]
    for i, entry in a["state"].items():
        for k, v in entry.items():
            torch.testing.assert_close(b["state"][i][k], v)
    with pytest.raises(TrainError, match="not a readable safetensors"):
        (tmp_path / "bad.safetensors").write_bytes(b"junk")
        load_optimizer_state(fresh, tiny_model, tmp_path / "bad.safetensors")


def test_lr_schedule():
    assert lr_factor(0, warmup_steps=10, schedule="constant", total_steps=None) == pytest.approx(0.1)
    assert lr_factor(50, warmup_steps=10, schedule="constant", total_steps=None) == 1.0
    assert lr_factor(100, warmup_steps=0, schedule="cosine", total_steps=100) == pytest.approx(0.1)
    assert lr_factor(50, warmup_steps=0, schedule="cosine", total_steps=100) == pytest.approx(0.55)


def test_train_errors(data_dir, tmp_path):
    with pytest.raises(TrainError, match="steps or minutes"):
        train("tiny", [data_dir], tmp_path / "x.safetensors", **QUIET)
    with pytest.raises(TrainError, match="expected a .safetensors"):
        train("tiny", [data_dir], tmp_path / "x.pt", steps=1, **QUIET)
    with pytest.raises(TrainError, match="cosine schedule needs steps"):
        train("tiny", [data_dir], tmp_path / "x.safetensors", minutes=1, schedule="cosine", **QUIET)


def test_train_config_names_the_bad_field(data_dir, tmp_path):
    from hydra_server.training.config import TrainConfig

    ok = {"data_dirs": [data_dir], "out": tmp_path / "x.safetensors", "model_config": "tiny", "steps": 1}
    for bad, needle in [({"batch_size": 0}, "batch_size=0 "), ({"val_fraction": 1.0}, "val_fraction=1.0 "),
                        ({"precision": "fp16"}, "precision='fp16' "), ({"lr": -1.0}, "lr=-1.0 "),
                        ({"schedule": "step"}, "schedule='step' "), ({"vae_steps": 0}, "vae_steps=0 "),
                        ({"checkpoint_minutes": None}, "checkpoint_minutes=None "),
                        ({"model_config": "huge"}, "unknown preset 'huge'"), ({"data_dirs": []}, "no data directory"),
                        ({"out": None}, "out=None "), ({"vae": "v", "resume": "r.safetensors"}, "--vae cannot")]:
        with pytest.raises(TrainError, match=needle):
            TrainConfig(**{**ok, **bad})
    config = TrainConfig(**{**ok, "data_dirs": str(data_dir)})
    assert config.data_dirs == (data_dir,) and config.model_config.name == "tiny"
    with pytest.raises(TypeError, match="takes no other settings"):
        train(config, steps=2, **QUIET)


def test_cli_trains_takes_a_vae_and_reports_errors(first_run, data_dir, tmp_path, capsys):
    from hydra_server.training.cli import main

    out = tmp_path / "cli.safetensors"
    rc = main(["--data", str(data_dir), "--preset", "tiny", "--out", str(out), "--steps", "3", "--vae",
               str(first_run.checkpoint), "--warmup-steps", "0", "--no-progress"])
    assert rc == 0 and out.exists()
    meta = read_checkpoint_metadata(out)
    assert meta["command"].startswith("hydra-train --data") and "--vae" in meta["reproduce"]
    a, b = load_checkpoint(out).vae.state_dict(), load_checkpoint(first_run.checkpoint).vae.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    capsys.readouterr()

    def error(argv):
        with pytest.raises(SystemExit) as e:
            rc = main(argv)
            raise SystemExit(rc)
        err = capsys.readouterr().err.strip()
        return e.value.code, err

    code, err = error(["--data", str(tmp_path / "missing"), "--preset", "tiny", "--out", str(out), "--steps", "1"])
    assert code == 2 and len(err.splitlines()) == 1 and "does not exist" in err
    assert err.startswith("hydra-train: error:")
    code, err = error(["--data", str(data_dir), "--preset", "tiny", "--out", str(out)])
    assert code == 2 and "--minutes or --steps" in err and len(err.splitlines()) == 1
    code, err = error(["--data", str(data_dir), "--out", str(out), "--steps", "1", "--resume", str(out),
                       "--vae", str(out)])
    assert code == 2 and "--vae cannot be combined with --resume" in err


def test_cli_set_overrides_the_preset_and_reproduce_rebuilds_it(first_run, data_dir, tmp_path, capsys):
    import shlex

    from hydra_server.model.config import get_preset, parse_overrides
    from hydra_server.training.cli import main

    out = tmp_path / "set.safetensors"
    rc = main(["--data", str(data_dir), "--preset", "tiny", "--out", str(out), "--steps", "2", "--vae",
               str(first_run.checkpoint), "--warmup-steps", "0", "--no-progress",
               "--set", "anchor_weight=0", "flow_loss_reduction=mean", "image_vq_centering=false", "nfe_pose=3"])
    assert rc == 0, capsys.readouterr().err
    config, meta = load_checkpoint(out).config, read_checkpoint_metadata(out)
    assert (config.name, config.anchor_weight, config.flow_loss_reduction) == ("tiny", 0.0, "mean")
    assert (config.image_vq_centering, config.nfe_pose) == (False, 3)
    # reproduce: --preset tiny --set <every field that differs from the preset>, which rebuilds this config
    reproduce = shlex.split(meta["reproduce"].split("  #")[0])
    assert "# NOTE" not in meta["reproduce"] and "--preset" in reproduce and "--set" in reproduce
    items = reproduce[reproduce.index("--set") + 1:]
    assert sorted(items) == ["anchor_weight=0.0", "flow_loss_reduction=mean", "image_vq_centering=false",
                             "nfe_pose=3"]
    rebuilt = get_preset(reproduce[reproduce.index("--preset") + 1]).replace(**parse_overrides(items))
    assert rebuilt.replace(vae=config.vae) == config
    capsys.readouterr()

    def error(argv):
        with pytest.raises(SystemExit) as e:
            raise SystemExit(main(["--data", str(data_dir), "--out", str(tmp_path / "x.safetensors"), "--steps", "1",
                                   *argv]))
        return e.value.code, capsys.readouterr().err.strip()

    for argv, needle in [
        (["--resume", str(out), "--set", "nfe_pose=3"], "--set cannot be combined with --resume"),
        (["--init", str(out), "--set", "nfe_pose=3"], "--set with --init changes only the objective's weights"),
        (["--init", str(out), "--set", "image_flow_weight=-1"], "--set: image_flow_weight=-1"),
        (["--preset", "tiny", "--set", "nfe_pose=many"], "--set: nfe_pose=many: nfe_pose expects an integer"),
        (["--preset", "tiny", "--set", "patch_size=3"], "--set: patch_size=3 is invalid"),
        (["--preset", "tiny", "--set", "warp=1"], "unknown HydraConfig field 'warp'"),
    ]:
        code, err = error(argv)
        assert code == 2 and len(err.splitlines()) == 1 and err.startswith("hydra-train: error:"), err
        assert needle in err, err


def test_checkpoints_survive_the_0x80_header_length(tiny_model, tmp_path):
    # A safetensors file starts with its little-endian header length; when its low byte is 0x80
    # the file must still not be mistaken for a raw pickle (about 1 in 32 checkpoints).
    from hydra_server.model.checkpoint import save_checkpoint

    path = tmp_path / "m.safetensors"
    for n in range(64):
        meta = {"note": "x" * n}
        save_checkpoint(tiny_model, path, meta)
        if path.read_bytes()[:1] == b"\x80":
            break
    else:
        pytest.skip("no metadata length gave a 0x80 header length")
    assert read_checkpoint_metadata(path)["note"] == meta["note"]
    load_checkpoint(path)


def test_targets_are_standardised_on_the_data(first_run, data_dir):
    """The pose/action heads work in standardised units fit on the training data; decoded in
    physical units, and saved with the checkpoint."""
    model = load_checkpoint(first_run.checkpoint)
    stats = json.loads(read_checkpoint_metadata(first_run.checkpoint)["target_statistics"])
    assert stats["pose_deltas"]["std"] == pytest.approx(model.pose_target.std.tolist(), rel=1e-4)
    assert stats["actions"]["mean"] == pytest.approx(model.action_target.mean.tolist(), rel=1e-4, abs=1e-6)
    # Not the identity: the synthetic robot moves ~0.1-0.3 m per step, far from N(0, 1).
    assert 0.0 < model.pose_target.std[0] < 0.5 and model.action_target.mean[0] > 0.05
    codes = model.pose_codebook.lookup(torch.arange(4)[None])  # (1, 4, D)
    with torch.no_grad():
        raw = model.pose_det_head(codes)
        det = model.decode_deterministic(codes, model.action_codebook.lookup(torch.arange(4)[None])).pose_deltas
    assert torch.allclose(det, raw * model.pose_target.std + model.pose_target.mean)


@pytest.mark.slow
def test_pose_codes_span_the_demonstrated_motions(data_dir, tmp_path):
    """Codebook collapse guard: after a few hundred steps the pose codes decode to distinct
    motions, not one "straight ahead" (raw-unit targets gave a yaw spread of 2% of the data's after
    400 steps of the small preset; standardised ones reach ~26% here at 600 tiny steps)."""
    r = train("tiny", [data_dir], tmp_path / "long.safetensors", steps=600, vae_steps=40, warmup_steps=5,
              val_every=600, seed=0, **QUIET)
    model = load_checkpoint(r.checkpoint)
    with torch.no_grad():
        deltas = model.pose_det(model.pose_codebook.codebook())  # (V, 3)
    spread = deltas.std(0) / model.pose_target.std
    assert spread[2] > 0.15, spread  # yaw: the codes cover part of the data's turning range
    assert r.val_history[-1]["losses"]["det_pose"] < 0.8 * r.val_history[0]["losses"]["det_pose"]


def test_sigterm_saves_a_checkpoint_and_exits_130(first_run, data_dir, tmp_path):
    # A background run is ended by SIGTERM (and starts with SIGINT ignored): it must save where it is.
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "bg.safetensors"
    cmd = [sys.executable, "-c", "from hydra_server.training.cli import main; raise SystemExit(main())",
           "--data", str(data_dir), "--preset", "tiny", "--out", str(out), "--minutes", "10", "--vae",
           str(first_run.checkpoint), "--val-every", "5", "--no-progress"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))  # noqa: PLW1509
    log = []
    for line in proc.stderr:  # wait until it trains (a validation line after step 5)
        log.append(line)
        if "step 5:" in line:
            break
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    rest = proc.stderr.read()
    assert proc.wait(timeout=60) == 130, "".join(log) + rest
    meta = read_checkpoint_metadata(out)
    assert meta["interrupted"] == "true" and int(meta["steps"]) >= 5
    assert "samples/s" in "".join(log)  # the per-validation log line a background run is read by
