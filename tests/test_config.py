import dataclasses
import json
import re

import pytest

from hydra_server.model import parameter_counts
from hydra_server.model.config import HydraConfig, VAEConfig, get_preset, parse_overrides, preset_names


def test_paper_preset_has_the_table_values():
    c = get_preset("paper")
    assert (c.image_size, c.latent_channels, c.latent_size, c.patch_size) == (224, 4, 28, 2)
    assert c.tokens_per_frame == 196 and c.patch_dim == 16
    assert (c.context_length, c.horizon, c.d_model, c.n_heads, c.ff_dim, c.dropout) == (8, 12, 768, 12, 2048, 0.1)
    assert (c.encoder_layers, c.decoder_layers) == (6, 6)
    assert (c.image_codebook_size, c.pose_codebook_size, c.action_codebook_size, c.code_dim) == (2048, 64, 64, 768)
    assert (c.commitment, c.ema_decay, c.flow_hidden) == (0.25, 0.99, 512)
    assert (c.nfe_visual, c.nfe_pose, c.nfe_action, c.det_loss_weight) == (50, 10, 10, 0.1)
    assert (c.learning_rate, c.weight_decay, c.grad_clip) == (2e-4, 0.08, 1.0)
    assert c.vae.scaling_factor == 0.18215 and c.vae.block_out_channels == (128, 256, 512, 512)


def test_paper_parameter_count_matches_the_paper():
    d = parameter_counts.describe(get_preset("paper"))
    assert abs(d["trainable_parameters"] - 143.29e6) / 143.29e6 < 0.02
    assert d["trainable_parameters"] == sum(d["components"].values())
    # The frozen VAE is reported but excluded.
    assert d["vae_parameters"] > 80e6 and "vae" not in d["components"]


def test_small_preset_is_small():
    assert parameter_counts.describe(get_preset("small"))["trainable_parameters"] <= 10e6


def test_model_info_cli_json(capsys):
    from hydra_server.diagnostics.cli import main

    assert main(["--preset", "tiny", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["preset"] == "tiny" and out["trainable_parameters"] > 0
    assert {"encoder", "decoder", "visual_flow_head", "pose_flow_head", "action_flow_head"} <= set(out["components"])


@pytest.mark.parametrize("field,value,needle", [
    ("n_heads", 7, "n_heads=7"),
    ("dropout", 1.5, "dropout=1.5"),
    ("min_target_horizon", 20, "min_target_horizon=20"),
    ("image_size", 100, "image_size=100"),
    ("d_model", 0, "d_model=0"),
    ("ema_decay", 1.0, "ema_decay=1.0"),
])
def test_validation_names_the_bad_field(field, value, needle):
    with pytest.raises(ValueError, match=needle):
        dataclasses.replace(get_preset("paper"), **{field: value})


def test_vae_validation_names_the_field():
    with pytest.raises(ValueError, match="vae.block_out_channels"):
        VAEConfig(block_out_channels=(30, 64), norm_num_groups=32)


def test_json_round_trip_and_unknown_field():
    for name in preset_names():
        c = get_preset(name)
        assert HydraConfig.from_json(c.to_json()) == c
    d = get_preset("tiny").to_dict()
    d["warp_drive"] = True
    with pytest.raises(ValueError, match="warp_drive"):
        HydraConfig.from_dict(d)
    d = get_preset("tiny").to_dict()
    d["vae"]["flux"] = 1
    with pytest.raises(ValueError, match="flux"):
        HydraConfig.from_dict(d)


def test_config_without_centering_field_loads_as_trained_without_it():
    d = get_preset("small").to_dict()
    assert d["image_vq_centering"] is True
    del d["image_vq_centering"]  # a checkpoint written before the field existed
    assert HydraConfig.from_dict(d).image_vq_centering is False


def test_unknown_preset():
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        get_preset("huge")


def test_overrides_parse_with_the_field_type():
    got = parse_overrides(["patch_size=4", "dropout=0.1", "anchor_weight=0", "image_vq_centering=false",
                           "flow_loss_reduction=mean", "history_pose_dropout=1e-2", "image_vq_centering=True"])
    assert got == {"patch_size": 4, "dropout": 0.1, "anchor_weight": 0.0, "image_vq_centering": True,
                   "flow_loss_reduction": "mean", "history_pose_dropout": 0.01}  # a later item wins
    assert type(got["patch_size"]) is int and type(got["anchor_weight"]) is float
    assert parse_overrides([]) == {}
    c = get_preset("tiny").replace(**parse_overrides(["anchor_weight=0", "flow_loss_reduction=mean"]))
    assert (c.anchor_weight, c.flow_loss_reduction, c.name) == (0.0, "mean", "tiny")


@pytest.mark.parametrize("item, needle", [
    ("patch_size", "'patch_size': expected KEY=VALUE"),  # no '='
    ("=4", "expected KEY=VALUE"),
    ("warp_drive=1", "unknown HydraConfig field 'warp_drive'"),
    ("patch_size=two", "patch_size expects an integer, got 'two'"),
    ("patch_size=4.0", "patch_size expects an integer"),
    ("dropout=lots", "dropout expects a number, got 'lots'"),
    ("image_vq_centering=1", "image_vq_centering expects true or false, got '1'"),
    ("name=mine", "name is not overridable"),
    ("vae=x", "vae is not overridable"),
])
def test_bad_overrides_name_the_item_and_what_was_expected(item, needle):
    with pytest.raises(ValueError, match=re.escape(needle)):
        parse_overrides(["patch_size=4", item])


def test_overridden_values_are_checked_by_the_config():
    overrides = parse_overrides(["patch_size=3", "flow_loss_reduction=median"])  # parse: ranges are not its job
    with pytest.raises(ValueError, match="patch_size=3 is invalid"):
        get_preset("tiny").replace(**overrides)
