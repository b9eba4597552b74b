import json
import os

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from hydra_server.model.checkpoint import (
    CheckpointError,
    load_checkpoint,
    read_checkpoint_metadata,
    save_checkpoint,
)
from hydra_server.model.config import get_preset
from hydra_server.model.convert import main as convert_main
from hydra_server.model.hydra import HydraModel


@pytest.fixture
def model(tiny_model):
    # Non-default buffer values, so the test also shows that EMA state travels with the weights.
    tiny_model.pose_codebook.usage.fill_(3.0)
    return tiny_model


@pytest.fixture
def ckpt(model, tmp_path):
    return save_checkpoint(model, tmp_path / "model.safetensors", {"step": "7"})


def _outputs(model, batch):
    """Everything deterministic the model computes from one batch."""
    torch.manual_seed(0)
    with torch.no_grad():
        ctx = model.encode_history(batch["hist_latents"], batch["hist_poses"], batch["hist_actions"])
        intents = model.decode_intents(ctx, model.intent_queries(batch["fut_poses"], batch["fut_actions"]))
        det = model.decode_deterministic(intents.pose.quantized, intents.action.quantized, intents.image.quantized)
    return [ctx, intents.tokens, intents.image.logits, intents.pose.codes, det.pose_deltas, det.actions, det.latents]


def _assert_same_model(a, b, batch):
    sa, sb = a.state_dict(), b.state_dict()
    assert list(sa) == list(sb)
    for key in sa:
        assert sa[key].dtype == sb[key].dtype and torch.equal(sa[key], sb[key]), key
    for x, y in zip(_outputs(a, batch), _outputs(b, batch)):
        assert torch.equal(x, y)
    images = torch.rand(2, 3, a.config.image_size, a.config.image_size, generator=torch.Generator().manual_seed(2))
    assert torch.equal(a.vae.encode(images), b.vae.encode(images))


def _rewrite(src, dst, tensors=None, metadata=None):
    """Copy a checkpoint, letting the test edit its tensors and metadata (a hand-made bad file)."""
    with safe_open(str(src), framework="pt") as f:
        t = {k: f.get_tensor(k) for k in f.keys()}
        m = dict(f.metadata())
    if tensors:
        tensors(t)
    if metadata:
        metadata(m)
    save_file(t, str(dst), metadata=m)
    return dst


# --- round trip -----------------------------------------------------------------------------
def test_round_trip_is_bit_identical(model, ckpt, tiny_batch):
    loaded = load_checkpoint(ckpt)
    assert loaded.config == model.config
    assert not loaded.training
    _assert_same_model(model, loaded, tiny_batch)


def test_metadata(model, ckpt, tmp_path):
    meta = read_checkpoint_metadata(ckpt)
    assert meta["format"] == "hydra-nav" and meta["format_version"] == "1"
    assert meta["model_config"] == model.config.to_json()
    assert json.loads(meta["vae_config"])["block_out_channels"] == list(model.config.vae.block_out_channels)
    assert meta["vae_source"] == "embedded" and meta["step"] == "7"
    with safe_open(str(ckpt), framework="pt") as f:
        assert any(k.startswith("vae.") for k in f.keys())
    assert [p.name for p in tmp_path.iterdir()] == ["model.safetensors"]  # no temp file left behind
    umask = os.umask(0)
    os.umask(umask)
    assert ckpt.stat().st_mode & 0o777 == 0o666 & ~umask  # readable by a server running as another user


def test_save_refuses_bad_arguments(model, tmp_path):
    with pytest.raises(CheckpointError, match="expected a .safetensors file name"):
        save_checkpoint(model, tmp_path / "model.pt")
    with pytest.raises(CheckpointError, match="reserved"):
        save_checkpoint(model, tmp_path / "m.safetensors", {"format": "other"})
    with pytest.raises(CheckpointError, match="expected str"):
        save_checkpoint(model, tmp_path / "m.safetensors", {"step": 7})
    assert list(tmp_path.iterdir()) == []


def test_half_precision_file_loads_into_float_model(ckpt, tmp_path):
    half = _rewrite(ckpt, tmp_path / "half.safetensors",
                    tensors=lambda t: t.update({k: v.half() for k, v in t.items() if v.is_floating_point()}))
    loaded = load_checkpoint(half)
    assert loaded.pose_det_head.weight.dtype == torch.float32


def test_vae_folder_round_trip(model, tmp_path, tiny_batch):
    model.vae.autoencoder.save_pretrained(tmp_path / "vae")
    (tmp_path / "ckpts").mkdir()
    path = save_checkpoint(model, tmp_path / "ckpts" / "model.safetensors", vae_folder=tmp_path / "vae")
    assert read_checkpoint_metadata(path)["vae_source"] == os.path.join("..", "vae")
    with safe_open(str(path), framework="pt") as f:
        assert not any(k.startswith("vae.") for k in f.keys())
    _assert_same_model(model, load_checkpoint(path), tiny_batch)


def test_vae_folder_must_hold_the_models_vae(model, tmp_path):
    torch.manual_seed(123)
    HydraModel(model.config).vae.autoencoder.save_pretrained(tmp_path / "other")
    with pytest.raises(CheckpointError, match="differs from the model's"):
        save_checkpoint(model, tmp_path / "m.safetensors", vae_folder=tmp_path / "other")


# --- bad checkpoints ------------------------------------------------------------------------
def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nothing.safetensors")


def test_pickle_files_are_refused_naming_hydra_convert(model, tmp_path):
    torch.save(model.state_dict(), tmp_path / "model.pt")
    with pytest.raises(CheckpointError, match="never unpickles.*hydra-convert"):
        load_checkpoint(tmp_path / "model.pt")
    # The content decides too, not only the name.
    os.replace(tmp_path / "model.pt", tmp_path / "renamed.safetensors")
    with pytest.raises(CheckpointError, match="hydra-convert"):
        load_checkpoint(tmp_path / "renamed.safetensors")


def test_truncated_file(ckpt, tmp_path):
    data = ckpt.read_bytes()
    for name, content in (("short.safetensors", data[:-100]), ("header.safetensors", data[:50]),
                          ("junk.safetensors", b"not a checkpoint")):
        bad = tmp_path / name
        bad.write_bytes(content)
        with pytest.raises(CheckpointError, match="truncated or corrupt") as err:
            load_checkpoint(bad)
        assert str(bad) in str(err.value)


def test_missing_key_is_listed_by_name(ckpt, tmp_path):
    bad = _rewrite(ckpt, tmp_path / "bad.safetensors", tensors=lambda t: t.pop("pose_det_head.weight"))
    with pytest.raises(CheckpointError, match=r"1 missing key\(s\): pose_det_head.weight"):
        load_checkpoint(bad)
    assert load_checkpoint(bad, strict=False) is not None  # strict=False tolerates it


def test_many_missing_keys_are_counted(ckpt, tmp_path):
    def drop(t):
        for k in [k for k in t if k.startswith("vae.")]:
            del t[k]
    bad = _rewrite(ckpt, tmp_path / "bad.safetensors", tensors=drop)
    with pytest.raises(CheckpointError, match=r"missing key\(s\): vae\..*, \.\.\. and \d+ more"):
        load_checkpoint(bad)


def test_unexpected_key(ckpt, tmp_path):
    bad = _rewrite(ckpt, tmp_path / "bad.safetensors", tensors=lambda t: t.update({"extra.weight": torch.zeros(2)}))
    with pytest.raises(CheckpointError, match=r"1 unexpected key\(s\): extra.weight"):
        load_checkpoint(bad)


def test_shape_mismatch_names_both_shapes(model, ckpt, tmp_path):
    shape = tuple(model.pose_det_head.weight.shape)
    bad = _rewrite(ckpt, tmp_path / "bad.safetensors",
                   tensors=lambda t: t.update({"pose_det_head.weight": torch.zeros(shape[0] + 1, shape[1])}))
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(bad)
    msg = str(err.value)
    assert "'pose_det_head.weight'" in msg and str((shape[0] + 1, shape[1])) in msg and str(shape) in msg


def test_integer_tensor_for_a_float_parameter(ckpt, tmp_path):
    bad = _rewrite(ckpt, tmp_path / "bad.safetensors",
                   tensors=lambda t: t.update({"pose_det_head.bias": t["pose_det_head.bias"].long()}))
    with pytest.raises(CheckpointError, match="'pose_det_head.bias': dtype torch.int64 .* floating-point"):
        load_checkpoint(bad)


def test_unknown_config_field(ckpt, tmp_path):
    def edit(m):
        cfg = json.loads(m["model_config"])
        cfg["warp_drive"] = True
        m["model_config"] = json.dumps(cfg)
    bad = _rewrite(ckpt, tmp_path / "bad.safetensors", metadata=edit)
    with pytest.raises(CheckpointError, match="^checkpoint model_config: unknown model config field.*warp_drive"):
        load_checkpoint(bad)


def test_bad_config_value(ckpt, tmp_path):
    def edit(m):
        cfg = json.loads(m["model_config"])
        cfg["d_model"] = 47
        m["model_config"] = json.dumps(cfg)
    bad = _rewrite(ckpt, tmp_path / "bad.safetensors", metadata=edit)
    with pytest.raises(CheckpointError, match="^checkpoint model_config: .*d_model"):
        load_checkpoint(bad)


@pytest.mark.parametrize("edit, message", [
    (lambda m: m.update(format_version="2"), "format_version='2' is not supported"),
    (lambda m: m.update(format="something-else"), "not a hydra-nav checkpoint"),
    (lambda m: m.pop("model_config"), "no model_config"),
    (lambda m: m.update(vae_config=json.dumps({**json.loads(m["vae_config"]), "latent_channels": 8})),
     "disagrees with model_config.vae"),
])
def test_bad_metadata(ckpt, tmp_path, edit, message):
    bad = _rewrite(ckpt, tmp_path / "bad.safetensors", metadata=edit)
    with pytest.raises(CheckpointError, match=message):
        load_checkpoint(bad)


def test_missing_vae_folder(model, tmp_path):
    model.vae.autoencoder.save_pretrained(tmp_path / "vae")
    path = save_checkpoint(model, tmp_path / "model.safetensors", vae_folder=tmp_path / "vae")
    (tmp_path / "vae" / "config.json").unlink()
    with pytest.raises(CheckpointError, match="vae_source: .*no config.json"):
        load_checkpoint(path)


# --- hydra-convert --------------------------------------------------------------------------
@pytest.mark.parametrize("wrap", [
    lambda sd: sd,
    lambda sd: {"state_dict": sd, "epoch": 3},
    lambda sd: {"model": {f"module.{k}": v for k, v in sd.items()}},
])
def test_convert_round_trip(model, tmp_path, tiny_batch, capsys, wrap):
    torch.save(wrap(model.state_dict()), tmp_path / "model.pt")
    out = tmp_path / "model.safetensors"
    assert convert_main([str(tmp_path / "model.pt"), "--preset", "tiny", "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    assert read_checkpoint_metadata(out)["converted_from"] == "model.pt"
    _assert_same_model(model, load_checkpoint(out), tiny_batch)


def test_convert_with_config_file_and_vae_folder(model, tmp_path, tiny_batch):
    (tmp_path / "config.json").write_text(model.config.to_json())
    model.vae.autoencoder.save_pretrained(tmp_path / "vae")
    torch.save({k: v for k, v in model.state_dict().items() if not k.startswith("vae.")}, tmp_path / "model.pth")
    out = tmp_path / "model.safetensors"
    assert convert_main([str(tmp_path / "model.pth"), "--config", str(tmp_path / "config.json"), "--out", str(out),
                         "--vae-folder", str(tmp_path / "vae")]) == 0
    assert read_checkpoint_metadata(out)["vae_source"] == "vae"
    _assert_same_model(model, load_checkpoint(out), tiny_batch)


def test_convert_refuses_a_missing_key(model, tmp_path, capsys):
    state = model.state_dict()
    del state["action_det_head.bias"]
    torch.save(state, tmp_path / "model.pt")
    out = tmp_path / "model.safetensors"
    assert convert_main([str(tmp_path / "model.pt"), "--preset", "tiny", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("hydra-convert: error:") and "action_det_head.bias" in err
    assert not out.exists()


def test_convert_hints_at_vae_folder(model, tmp_path, capsys):
    torch.save({k: v for k, v in model.state_dict().items() if not k.startswith("vae.")}, tmp_path / "model.pt")
    assert convert_main([str(tmp_path / "model.pt"), "--preset", "tiny", "--out", str(tmp_path / "o.safetensors")]) == 2
    assert "--vae-folder" in capsys.readouterr().err


class _Payload:
    pass


def test_convert_refuses_to_unpickle_objects(model, tmp_path, capsys):
    torch.save({"state_dict": model.state_dict(), "extra": _Payload()}, tmp_path / "model.pt")
    assert convert_main([str(tmp_path / "model.pt"), "--preset", "tiny", "--out", str(tmp_path / "o.safetensors")]) == 2
    assert "refuses to unpickle" in capsys.readouterr().err


def test_convert_refuses_a_damaged_file(model, tmp_path, capsys):
    torch.save(model.state_dict(), tmp_path / "model.pt")
    data = (tmp_path / "model.pt").read_bytes()
    for name, content in (("short.pt", data[: len(data) // 2]), ("junk.pt", b"not a state dict"), ("empty.pt", b"")):
        (tmp_path / name).write_bytes(content)
        assert convert_main([str(tmp_path / name), "--preset", "tiny", "--out", str(tmp_path / "o.safetensors")]) == 2
        assert "truncated or corrupt" in capsys.readouterr().err, name


def test_convert_shape_mismatch_against_preset(model, tmp_path, capsys):
    torch.save(model.state_dict(), tmp_path / "model.pt")
    out = str(tmp_path / "o.safetensors")
    assert convert_main([str(tmp_path / "model.pt"), "--preset", "small", "--out", out]) == 2
    assert "does not fit the model" in capsys.readouterr().err
    assert get_preset("small").d_model != model.config.d_model


def test_half_precision_checkpoint_round_trip(tmp_path):
    import torch

    from hydra_server.model import HydraModel, get_preset, load_checkpoint, save_checkpoint

    torch.manual_seed(0)
    model = HydraModel(get_preset("tiny")).eval()
    full, half = tmp_path / "full.safetensors", tmp_path / "half.safetensors"
    save_checkpoint(model, full)
    save_checkpoint(model, half, dtype=torch.float16)
    assert half.stat().st_size < 0.6 * full.stat().st_size
    back = load_checkpoint(half)
    for (k, a), b in zip(model.state_dict().items(), back.state_dict().values()):
        assert b.dtype == a.dtype, k  # cast back to the model's dtype
        if a.is_floating_point():
            torch.testing.assert_close(b, a.half().float(), msg=k)
