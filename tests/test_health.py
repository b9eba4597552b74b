"""Checkpoint health (hydra-model-info --health): each measure on cases with a known answer, the
report and its release gates end to end on a tiny model, and the simulator's obstacle probes."""

import json
import math

import numpy as np
import pytest
import torch

from hydra_server.diagnostics.checkpoint_health import (RELEASE_GATES, code_variances, displacement_errors, gate_failures,
                                              gate_values, mean_pairwise_cosine, thumbnail_psnr, usage_perplexity,
                                              vae_psnr)


def test_usage_perplexity_counts_the_codes_in_use():
    assert usage_perplexity(torch.arange(8).repeat(5), 512) == pytest.approx(8.0)
    assert usage_perplexity(torch.zeros(100, dtype=torch.long), 512) == pytest.approx(1.0)
    skewed = torch.cat([torch.zeros(90, dtype=torch.long), torch.arange(1, 11)])
    assert 1.0 < usage_perplexity(skewed, 512) < 11.0


def test_mean_pairwise_cosine_of_collapsed_and_spread_codebooks():
    assert mean_pairwise_cosine(torch.eye(16)) == pytest.approx(0.0, abs=1e-9)
    collapsed = torch.ones(32, 8) + 1e-3 * torch.randn(32, 8, generator=torch.Generator().manual_seed(0))
    assert mean_pairwise_cosine(collapsed) > 0.99
    assert mean_pairwise_cosine(torch.tensor([[1.0, 0.0], [-1.0, 0.0]])) == pytest.approx(-1.0)


def test_code_variances_separate_slots_from_samples():
    g = torch.Generator().manual_seed(0)
    same = torch.randn(1, 1, 1, 4, generator=g).expand(6, 3, 5, 4)  # one code everywhere
    assert code_variances(same) == pytest.approx((0.0, 0.0), abs=1e-12)
    per_slot = torch.randn(1, 1, 5, 4, generator=g).expand(6, 3, 5, 4)  # slots differ, scenes do not
    slot, sample = code_variances(per_slot)
    assert slot > 0.1 and sample == pytest.approx(0.0, abs=1e-12)
    per_sample = torch.randn(6, 1, 1, 4, generator=g).expand(6, 3, 5, 4)
    slot, sample = code_variances(per_sample)
    assert slot == pytest.approx(0.0, abs=1e-12) and sample > 0.1


def test_displacement_errors():
    pred = torch.zeros(2, 4, 2)
    true = torch.zeros(2, 4, 2)
    true[0, :, 0] = torch.tensor([1.0, 1.0, 1.0, 3.0])
    ade, fde = displacement_errors(pred, true)
    assert ade == pytest.approx(6.0 / 8) and fde == pytest.approx(1.5)


def test_vae_psnr_of_an_identity_and_a_blur():
    class Identity(torch.nn.Module):
        def encode(self, x):
            return x

        def decode(self, z):
            return z

    class Grey(Identity):
        def decode(self, z):
            return torch.full_like(z, 0.5)

    x = torch.rand(4, 3, 8, 8, generator=torch.Generator().manual_seed(0))
    assert vae_psnr(Identity(), x) > 100
    mse = float((x - 0.5).pow(2).mean())
    assert vae_psnr(Grey(), x) == pytest.approx(10 * math.log10(1 / mse))


def test_gates_name_what_is_missed():
    good = {"vae_psnr_db": 22.0, "thumbnail_psnr_db": 21.5, "latent_probe_r2": 0.40, "thumbnail_probe_r2": 0.35,
            "image_perplexity": 100.0, "image_mean_cosine": 0.2, "det_image_mse_ratio": 0.3,
            "collision_signal_fraction": 0.7, "collision_run_fraction": 0.6,
            "collision_signal_control_fraction": 0.1}
    assert gate_failures(good) == []
    bad = {**good, "image_mean_cosine": 0.997, "collision_signal_fraction": None, "vae_psnr_db": float("nan")}
    missed = gate_failures(bad)
    assert len(missed) == 3 and any(m.startswith("image_mean_cosine=0.997 (expected <= 0.5)") for m in missed)
    assert any(m.startswith("collision_signal_fraction=None") for m in missed)
    assert gate_failures({**good, "collision_signal_fraction": 0.5}) != []  # "most" scenes: more than half
    assert gate_failures({**good, "collision_run_fraction": 0.5}) != []
    assert gate_failures({**good, "collision_signal_control_fraction": 0.3}) != []
    references = {t for _, t in RELEASE_GATES.values() if isinstance(t, str)}
    assert set(RELEASE_GATES) | references == set(good)


def test_the_vae_gates_compare_with_the_thumbnail_measured_beside_it():
    good = {"vae_psnr_db": 22.0, "thumbnail_psnr_db": 21.5, "latent_probe_r2": 0.40, "thumbnail_probe_r2": 0.35}
    vae_gates = {k: RELEASE_GATES[k] for k in ("vae_psnr_db", "latent_probe_r2")}
    assert gate_failures(good, vae_gates) == []
    assert gate_failures({**good, "vae_psnr_db": 21.5}, vae_gates) == []  # as good as the thumbnail passes
    assert gate_failures({**good, "vae_psnr_db": 17.2, "latent_probe_r2": 0.30}, vae_gates) == [
        "vae_psnr_db=17.2 (expected >= thumbnail_psnr_db=21.5)",
        "latent_probe_r2=0.3 (expected >= thumbnail_probe_r2=0.35)"]
    # no reference measured (no simulator): the gate is missed, not waved through
    assert gate_failures({**good, "latent_probe_r2": None, "thumbnail_probe_r2": None}, vae_gates) == [
        "latent_probe_r2=None (expected >= thumbnail_probe_r2=None)"]
    # gate_values reads the probe's gated target and score out of a report
    probe = {"rows": [{"representation": name, "solid": {"r2": r2}, "obstacle": {"r2": -1.0}}
                      for name, r2 in (("latent", 0.4), ("thumbnail", 0.35), ("cell prior", 0.0))]}
    d = {"vae_psnr_db": 22.0, "thumbnail_psnr_db": 21.5, "latent_probe": probe, "det_image_mse_ratio": 0.3,
         "codebooks": {"image": {"perplexity": 100.0, "mean_cosine": 0.2}}}
    v = gate_values(d)
    assert (v["latent_probe_r2"], v["thumbnail_probe_r2"]) == (0.4, 0.35)
    assert gate_values({**d, "latent_probe": None})["latent_probe_r2"] is None


def test_thumbnail_psnr_is_the_area_thumbnail_upsampled_back():
    from hydra_server.diagnostics.latent_probe import psnr, thumbnail

    frames = torch.randint(0, 256, (3, 3, 64, 64), generator=torch.Generator().manual_seed(0)).float() / 255
    uint8 = (frames.permute(0, 2, 3, 1) * 255).round().to(torch.uint8).numpy()
    expected = psnr(uint8, np.stack([thumbnail(f, 9) for f in uint8]))  # 3 x 9 x 9 = 243 <= 256 values
    assert thumbnail_psnr(frames, 256) == pytest.approx(expected)
    assert thumbnail_psnr(torch.full((2, 3, 64, 64), 0.5), 256) > 100  # flat frames: a thumbnail is exact


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    from hydra_server.model.checkpoint import save_checkpoint
    from hydra_server.model.config import get_preset
    from hydra_server.model.hydra import HydraModel
    from hydra_server.training.synthetic import write_synthetic_gnm

    root = tmp_path_factory.mktemp("health")
    write_synthetic_gnm(root / "data", n_trajectories=3, length=40, seed=0)
    torch.manual_seed(0)
    path = save_checkpoint(HydraModel(get_preset("tiny")).eval(), root / "tiny.safetensors", {"trained": "true"})
    return path, root / "data"


def test_health_cli_reports_every_measure_and_the_missed_gates(tiny_checkpoint, capsys):
    from hydra_server.diagnostics.cli import main

    path, data = tiny_checkpoint
    assert main(["--health", str(path), "--data", str(data), "--split", "all", "--windows", "6",
                 "--dlp-windows", "1", "--sim-scenes", "0", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["windows"] == 6 and d["data_split"] == "all" and d["checkpoint"] == "tiny.safetensors"
    for name in ("image", "pose", "action"):
        cb = d["codebooks"][name]
        assert 1.0 <= cb["perplexity"] <= cb["size"] and -1.0 <= cb["mean_cosine"] <= 1.0
    assert math.isfinite(d["vae_psnr_db"]) and math.isfinite(d["thumbnail_psnr_db"]) and d["det_image_mse_ratio"] > 0
    assert d["prior_ade_m"] >= 0 and d["prior_fde_m"] >= 0 and d["dlp_ade_m"] is not None
    assert d["grey_prior_shift_m"] >= 0 and d["grey_dlp_shift_m"] >= 0 and d["grey_memory_change"] > 0
    assert 0 <= d["image_intent_mean_share"] <= 1
    e = d["expert_signal"]  # the expert futures' C_vq / C_ent: a median below its 95th percentile
    assert 0 <= e["c_vq_median"] <= e["c_vq_p95"] <= 2 and 0 <= e["c_ent_median"] <= e["c_ent_p95"]
    # An untrained model passes no gate that needs training, and the probes were not run.
    assert d.get("obstacle_probe") is None and d.get("latent_probe") is None
    assert any(m.startswith("vae_psnr_db=") and "thumbnail_psnr_db=" in m for m in d["release_gate_failures"])
    assert "latent_probe_r2=None (expected >= thumbnail_probe_r2=None)" in d["release_gate_failures"]
    assert any(m.startswith("collision_signal_fraction=None") for m in d["release_gate_failures"])
    assert main(["--health", str(path), "--data", str(data), "--split", "all", "--windows", "4",
                 "--dlp-windows", "0", "--sim-scenes", "0"]) == 0
    table = capsys.readouterr().out
    assert "VAE PSNR" in table and "release gates: MISSED" in table


def test_health_cli_runs_the_latent_probe_with_the_simulator(tiny_checkpoint, capsys):
    pytest.importorskip("pybullet")
    from hydra_server.diagnostics.cli import main

    path, data = tiny_checkpoint
    assert main(["--health", str(path), "--data", str(data), "--split", "all", "--windows", "2",
                 "--dlp-windows", "0", "--sim-scenes", "1", "--probe-frames", "24", "12", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    p = d["latent_probe"]
    assert p["train_frames"] == 24 and p["test_frames"] == 12 and p["gated"] == {"target": "solid", "score": "r2"}
    assert all(math.isfinite(r["solid"]["r2"]) for r in p["rows"])
    assert not any(m.startswith("latent_probe_r2=None") for m in d["release_gate_failures"])
    from hydra_server.diagnostics.cli import _health_table

    assert "cell solid probe R^2 / AUC" in _health_table(d, d["release_gate_failures"])


def test_health_cli_errors_name_the_problem(tiny_checkpoint, tmp_path, capsys):
    from hydra_server.diagnostics.cli import main

    path, _ = tiny_checkpoint
    (tmp_path / "empty").mkdir()
    assert main(["--health", str(path), "--data", str(tmp_path / "empty"), "--sim-scenes", "0"]) == 2
    assert "no trajectory" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--health", str(path)])
    assert "--health needs --data" in capsys.readouterr().err


def test_obstacle_probe_on_the_simulator(tiny_model):
    pytest.importorskip("pybullet")
    from hydra_server.diagnostics.obstacle_probes import SPEED, collision_signal, obstacle_approaches, probe_report

    (a,) = obstacle_approaches(1, context_length=tiny_model.config.context_length,
                               image_size=tiny_model.config.image_size)
    K = tiny_model.config.context_length
    assert a.history.images.shape == (K, 3, tiny_model.config.image_size, tiny_model.config.image_size)
    # Driving straight at the obstacle: it is 1-3 s ahead, the history's poses run straight up to the origin.
    assert SPEED <= a.ahead_m <= 3 * SPEED
    assert torch.equal(a.history.poses[-1], torch.zeros(3)) and float(a.history.poses[0, 0]) < 0
    assert abs(float(a.history.poses[:, 1].abs().max())) < 1e-4
    assert abs(a.expert_lateral_m) > 0.3  # the expert's route turns to pass the obstacle
    sig = collision_signal(tiny_model, a.history)
    assert set(sig) == {"straight", "left", "right"}
    assert sig["straight"] != sig["left"]  # the commanded future changes the decode
    # Without the camera (every frame the mask embedding) the same futures decode differently ...
    blind = collision_signal(tiny_model, a.history, mask_images=True)
    assert blind["straight"] != sig["straight"]
    r = probe_report(tiny_model, 1)
    assert r["scenes"] == 1 and r["collision_signal_fires"] in (0, 1) and r["per_scene"][0]["seed"] == a.seed
    # ... and the report's image-dependent part is exactly that difference.
    for t in ("c_vq", "c_ent"):
        assert r["image_part"][t] == pytest.approx(sig["straight"][t] - blind["straight"][t], rel=1e-5, abs=1e-7)
        assert r["control_image_part"][t] is not None
    assert r["control_scenes"] == 1 and r["control_fires"] in (0, 1)
    # the free-space control drives K frames straight with nothing within 3 s ahead
    (free,) = obstacle_approaches(1, seed=9500, context_length=K, image_size=tiny_model.config.image_size,
                                  family="unobstructed")
    assert free.ahead_m > 3 * SPEED and float(free.history.poses[0, 0]) < 0
    with pytest.raises(ValueError, match="family='corner'"):
        obstacle_approaches(1, family="corner")


def test_collision_runs_end_in_contact_and_score_every_step(tiny_model):
    pytest.importorskip("pybullet")
    from hydra_server.diagnostics.obstacle_probes import collision_run_report, collision_runs, run_signals

    (run,) = collision_runs(1, image_size=tiny_model.config.image_size)
    T = len(run.images)
    assert T >= 4 and run.poses.shape == (T, 3) and run.actions.shape == (T, 2)
    # driven straight: the heading never changes, and the run moved forward until contact
    assert float((run.poses[:, 2] - run.poses[0, 2]).abs().max()) < 1e-3
    assert float(torch.linalg.vector_norm(run.poses[-1, :2] - run.poses[0, :2])) > 0.5
    sig = run_signals(tiny_model, run)
    assert sig["c_vq"].shape == (T,) and sig["c_ent"].shape == (T,)
    assert not torch.allclose(sig["c_ent"][:1], sig["c_ent"][-1:])  # the frames change the decode
    never = {"c_vq_p95": 10.0, "c_ent_p95": 1e9, "c_vq_median": 0.0, "c_ent_median": 0.0}  # unreachable
    always = {"c_vq_p95": -1.0, "c_ent_p95": -1.0, "c_vq_median": -1.0, "c_ent_median": -1e3}
    assert collision_run_report(tiny_model, never, 1)["fires"] == 0
    r = collision_run_report(tiny_model, always, 1)
    assert r["runs"] == 1 and r["fires"] == 1 and len(r["per_run"][0]["c_vq"]) == T
    # A rise within DLP's normalisation floor above the expert median does not count, however
    # far it is above a noise-level 95th percentile.
    from hydra_server.diagnostics.obstacle_probes import rise_thresholds

    e = {"c_vq_p95": 1e-4, "c_vq_median": 9e-5, "c_ent_p95": 6.23771, "c_ent_median": 6.23770}
    level = rise_thresholds(tiny_model, e)
    assert level["c_vq"] > 5e-4 and level["c_ent"] > 6.2377 + 5e-3


def test_make_demo_refuses_a_checkpoint_below_the_gates(tiny_checkpoint, tmp_path):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("make_demo", Path(__file__).parent.parent / "scripts" / "make_demo.py")
    make_demo = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make_demo)
    path, data = tiny_checkpoint
    out = tmp_path / "demo.safetensors"
    with pytest.raises(SystemExit, match="refused, it misses release gates: vae_psnr_db="):
        make_demo.main(["--checkpoint", str(path), "--data", str(data), "--out", str(out), "--sim-scenes", "0",
                        "--windows", "4", "--dlp-windows", "0"])
    assert not out.exists()
    # What it would store: the data, output and VAE paths as placeholders, no other absolute path.
    scrubbed = make_demo.scrub_metadata(
        {"command": f"hydra-train --data {data} --out {path} --vae /home/bob/vae.safetensors",
         "note": "0.8 m/s"}, {str(data): "DATA", str(path): "OUT", "/home/bob/vae.safetensors": "VAE.safetensors"})
    assert scrubbed == {"command": "hydra-train --data DATA --out OUT --vae VAE.safetensors", "note": "0.8 m/s"}


def test_batched_prior_measures_match_the_planners_prior(tiny_checkpoint):
    # The report decodes the prior for a batch of windows at once; a planner's PlanningContext
    # decodes it for one history. Both must give the same plan, with real and with grey frames.
    from hydra_server.diagnostics.checkpoint_health import displacement_errors, health_report, load_health_data
    from hydra_server.model.checkpoint import load_checkpoint
    from hydra_server.planning import History
    from hydra_server.planning.context import PlanningContext

    path, data = tiny_checkpoint
    model = load_checkpoint(path).eval()
    dataset, frames = load_health_data(model, [data], split="all")
    report = health_report(model, dataset, frames=frames, max_windows=1, dlp_windows=0)
    assert report.dlp_ade_m is None and report.grey_dlp_shift_m is None
    (w,) = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(0))[:1].tolist()
    b = dataset.batch([w])
    c = model.config
    grey = model.encode_images(torch.full((1, c.context_length, 3, c.image_size, c.image_size), 0.5))[0]
    with torch.no_grad():
        xy = [PlanningContext(model, History(poses=b["hist_poses"][0], actions=b["hist_actions"][0], latents=lat),
                              c.horizon).prior_rollout.poses[:, :, :2] for lat in (b["hist_latents"][0], grey)]
    ade, fde = displacement_errors(xy[0], b["fut_poses"][:, :c.horizon, :2])
    assert ade > 0.01 and report.prior_ade_m == pytest.approx(ade, abs=1e-5)
    assert report.prior_fde_m == pytest.approx(fde, abs=1e-5)
    assert report.grey_prior_shift_m == pytest.approx(float(torch.linalg.vector_norm(xy[0][0, -1] - xy[1][0, -1])),
                                                      abs=1e-5)


def test_code_agreement_counts_matches_against_chance():
    from hydra_server.diagnostics.checkpoint_health import code_agreement

    truth = torch.tensor([0, 1, 2, 3] * 4)
    assert code_agreement(truth, truth, 8) == pytest.approx((1.0, 0.25))
    shifted = (truth + 1) % 4  # the same histogram, never the same code
    assert code_agreement(shifted, truth, 8) == pytest.approx((0.0, 0.25))


def test_ground_truth_image_codes_of_both_codebook_forms(tiny_config):
    from hydra_server.diagnostics.checkpoint_health import ground_truth_image_codes
    from hydra_server.model.hydra import HydraModel

    torch.manual_seed(0)
    c = tiny_config
    targets = HydraModel(c).eval()  # fitted on ground-truth futures: the code nearest the embedding
    patches = torch.randn(3, 4, c.patch_dim)
    book = targets.image_codebook.codebook()
    expected = (targets.image_target_embedding(patches) @ book.t()).argmax(-1)
    assert torch.equal(ground_truth_image_codes(targets, patches), expected)
    legacy = HydraModel(c.replace(image_codebook_fit="intents", anchor_weight=0.0, image_code_ce_weight=0.0)).eval()
    # A codebook of the model's intents: the code whose deterministic decode is the patch itself.
    decoded = legacy.image_det_head(legacy.image_codebook.codebook())  # (V, patch_dim)
    picks = torch.tensor([[3, 7], [0, 5]])
    with torch.no_grad():
        assert torch.equal(ground_truth_image_codes(legacy, decoded[picks]), picks)
