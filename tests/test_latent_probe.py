"""The latent probe (hydra_server.diagnostics.latent_probe): the ridge probe and its scores on
cases with a known answer, the occupancy targets and the thumbnail's size, and one small run on
simulated frames."""

import math

import numpy as np
import pytest

from hydra_server.diagnostics.latent_probe import (balanced_accuracy, cell_occupancy, fit_ridge,
                                                    r2_score, roc_auc, thumbnail_side, thumbnail_values)


def _occupancy(n: int, rng) -> np.ndarray:
    return rng.beta(0.5, 1.5, size=(n, 64))  # (n, 64 cells) in [0, 1], mostly low


def test_the_probe_recovers_a_planted_linear_signal_and_nothing_from_noise():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(64, 256))  # occupancy -> a 256-value "latent"
    groups = np.arange(600) // 6  # 100 "scenes" of 6 frames
    Y, Y_test = _occupancy(600, rng), _occupancy(300, rng)
    model, _ = fit_ridge(Y @ A + 0.1 * rng.normal(size=(600, 256)), Y, groups)
    assert r2_score(Y_test, model.predict(Y_test @ A + 0.1 * rng.normal(size=(300, 256)))) > 0.97
    model, alpha = fit_ridge(rng.normal(size=(600, 256)), Y, groups)
    assert r2_score(Y_test, model.predict(rng.normal(size=(300, 256)))) <= 0.01
    assert alpha >= 1.0  # pure noise: the validation split picks heavy shrinkage
    with pytest.raises(ValueError, match="validation split"):
        fit_ridge(Y[:10], Y[:10], np.zeros(10, int))  # one group: no validation rows


def test_r2_is_zero_for_the_per_cell_mean():
    Y = np.random.default_rng(0).random((50, 4))
    assert r2_score(Y, np.broadcast_to(Y.mean(0), Y.shape)) == pytest.approx(0.0, abs=1e-12)
    assert r2_score(Y, Y) == 1.0


def test_roc_auc_matches_the_pairwise_definition():
    rng = np.random.default_rng(0)
    pos = rng.random(200) < 0.3
    score = np.round(rng.random(200) + 0.3 * pos, 1)  # rounded: many ties
    pairs = score[pos][:, None] - score[~pos][None, :]
    expected = float(((pairs > 0) + 0.5 * (pairs == 0)).mean())
    assert roc_auc(pos, score) == pytest.approx(expected, abs=1e-12)
    assert roc_auc(pos, pos.astype(float)) == 1.0 and roc_auc(pos, -pos.astype(float)) == 0.0
    assert roc_auc(pos, np.zeros(200)) == 0.5
    assert math.isnan(roc_auc(np.zeros(5, bool), np.arange(5.0)))


def test_balanced_accuracy():
    truth = np.array([1, 1, 0, 0, 0, 0], bool)
    assert balanced_accuracy(truth, truth) == 1.0
    assert balanced_accuracy(truth, np.ones(6, bool)) == 0.5  # always "occupied"
    assert balanced_accuracy(truth, np.array([1, 0, 1, 0, 0, 0], bool)) == pytest.approx((0.5 + 0.75) / 2)


def test_thumbnail_has_at_most_the_latents_values():
    assert thumbnail_side(256) == 9 and thumbnail_side(4 * 16 * 16) == 18 and thumbnail_side(3) == 1
    frames = np.random.default_rng(0).integers(0, 256, (5, 64, 64, 3), dtype=np.uint8)
    assert thumbnail_values(frames, thumbnail_side(256)).shape == (5, 243)
    with pytest.raises(ValueError):
        thumbnail_side(2)


def test_cell_occupancy_counts_single_label_pixels():
    pytest.importorskip("pybullet")
    from hydra_sim.world import LABEL_MIXED, LABEL_OBSTACLE, LABEL_OTHER, LABEL_WALL

    lab = np.full((1, 4, 4), LABEL_OTHER, np.int8)  # 2 x 2 cells of 2 x 2 pixels
    lab[0, 0, 0] = LABEL_OBSTACLE
    lab[0, 0, 1] = LABEL_MIXED  # left out: the top-left cell's share is 1 of 3
    lab[0, 0, 2:] = LABEL_WALL
    obstacle = cell_occupancy(lab, 2, ("obstacle",))
    solid = cell_occupancy(lab, 2, ("obstacle", "wall"))
    np.testing.assert_allclose(obstacle, [[1 / 3, 0, 0, 0]])
    np.testing.assert_allclose(solid, [[1 / 3, 0.5, 0, 0]])


def test_a_small_probe_on_simulated_frames():
    pytest.importorskip("pybullet")
    from hydra_server.diagnostics.latent_probe import TARGETS, latent_probe_report
    from hydra_server.model.config import get_preset
    from hydra_server.model.hydra import HydraModel
    import torch

    torch.manual_seed(0)
    vae = HydraModel(get_preset("tiny")).eval().vae
    r = latent_probe_report(vae, train_frames=32, test_frames=16)
    assert r["train_frames"] == 32 and r["test_frames"] == 16 and r["test_scenes"] >= 4
    rows = {row["representation"]: row for row in r["rows"]}
    assert rows["thumbnail"]["values"] <= rows["latent"]["values"] == math.prod(vae.latent_shape)
    assert math.isfinite(rows["latent"]["psnr_db"]) and math.isfinite(rows["thumbnail"]["psnr_db"])
    for row in r["rows"]:
        for t in TARGETS:
            s = row[t]
            assert math.isfinite(s["r2"]) and 0.0 <= s["auc"] <= 1.0 and 0.0 <= s["balanced_accuracy"] <= 1.0
            assert set(s["by_source"]) == {"route", "approach"}
