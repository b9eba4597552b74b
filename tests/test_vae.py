import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from hydra_server.model.config import get_preset
from hydra_server.model.vae import VAEAdapter


@pytest.fixture
def config():
    return get_preset("tiny")


@pytest.fixture
def vae(config):
    torch.manual_seed(0)
    return VAEAdapter(config.vae, config.image_size)


@pytest.fixture
def images(config):
    return torch.rand(2, 3, config.image_size, config.image_size, generator=torch.Generator().manual_seed(1))


def test_encode_decode_shapes(config, vae, images):
    latents = vae.encode(images)
    assert latents.shape == (2, config.latent_channels, config.latent_size, config.latent_size)
    assert vae.latent_shape == tuple(latents.shape[1:])
    decoded = vae.decode(latents)
    assert decoded.shape == images.shape
    assert decoded.min() >= 0.0 and decoded.max() <= 1.0
    assert not latents.requires_grad and not decoded.requires_grad


def test_encode_is_the_scaled_posterior_mean(vae, images):
    expected = vae.autoencoder.encode(images * 2 - 1).latent_dist.mean * vae.scaling_factor
    torch.testing.assert_close(vae.encode(images), expected)
    assert torch.equal(vae.encode(images), vae.encode(images))  # the mode, never a sample
    assert vae.scaling_factor == pytest.approx(0.18215)


def test_frozen(vae):
    assert all(not p.requires_grad for p in vae.parameters())
    vae.train()
    assert not vae.autoencoder.training
    parent = torch.nn.Sequential(vae)
    parent.train()
    assert not any(m.training for m in vae.autoencoder.modules())


def test_bad_inputs_name_the_argument(config, vae, images):
    with pytest.raises(ValueError, match=r"images: expected shape \(N, 3, 16, 16\)"):
        vae.encode(images[:, :, :8])
    with pytest.raises(ValueError, match="images: expected a floating-point tensor"):
        vae.encode((images * 255).to(torch.uint8))
    with pytest.raises(ValueError, match=r"images: expected values in \[0, 1\]"):
        vae.encode(images * 255)
    with pytest.raises(ValueError, match=r"latents: expected shape \(N, 4, 8, 8\)"):
        vae.decode(torch.zeros(1, 3, config.latent_size, config.latent_size))


def test_images_from_uint8():
    frames = np.random.default_rng(0).integers(0, 256, size=(2, 5, 7, 3), dtype=np.uint8)
    out = VAEAdapter.images_from_uint8(frames)
    assert out.shape == (2, 3, 5, 7) and out.dtype == torch.float32
    assert out[1, 2, 3, 4].item() == pytest.approx(frames[1, 3, 4, 2] / 255.0)
    assert torch.equal(VAEAdapter.images_from_uint8(torch.from_numpy(frames)), out)
    with pytest.raises(ValueError, match="array: expected uint8"):
        VAEAdapter.images_from_uint8(frames.astype(np.float32))
    with pytest.raises(ValueError, match="array: expected uint8"):
        VAEAdapter.images_from_uint8(frames[0])


def test_from_folder_round_trip(config, vae, images, tmp_path):
    vae.autoencoder.save_pretrained(tmp_path / "vae")
    loaded = VAEAdapter.from_folder(tmp_path / "vae")
    assert loaded.vae_config == config.vae
    assert loaded.image_size == config.image_size  # from the folder's sample_size
    assert all(not p.requires_grad for p in loaded.parameters()) and not loaded.autoencoder.training
    assert torch.equal(loaded.encode(images), vae.encode(images))


def test_from_folder_missing_or_incomplete(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        VAEAdapter.from_folder(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no config.json"):
        VAEAdapter.from_folder(tmp_path / "empty")


def test_from_folder_fallback_fills_fields_the_config_leaves_out(config, vae, images, tmp_path):
    folder = tmp_path / "vae"
    vae.autoencoder.save_pretrained(folder)
    raw = json.loads((folder / "config.json").read_text())
    del raw["norm_num_groups"]  # diffusers' default (32) does not divide the tiny widths
    (folder / "config.json").write_text(json.dumps(raw))
    with pytest.raises(ValueError, match="cannot load the VAE"):
        VAEAdapter.from_folder(folder)
    loaded = VAEAdapter.from_folder(folder, config_fallback=config.vae, image_size=config.image_size)
    assert loaded.vae_config == config.vae
    assert torch.equal(loaded.encode(images), vae.encode(images))


def test_from_folder_refuses_what_vae_config_cannot_describe(vae, tmp_path):
    folder = tmp_path / "vae"
    vae.autoencoder.save_pretrained(folder)
    raw = json.loads((folder / "config.json").read_text())
    raw["shift_factor"] = 0.1
    (folder / "config.json").write_text(json.dumps(raw))
    with pytest.raises(ValueError, match="shift_factor=0.1 is not supported"):
        VAEAdapter.from_folder(folder)


def test_from_folder_refuses_incomplete_weights(vae, tmp_path):
    folder = tmp_path / "vae"
    vae.autoencoder.save_pretrained(folder)
    weights = folder / "diffusion_pytorch_model.safetensors"
    state = load_file(str(weights))
    del state["decoder.conv_norm_out.weight"]  # diffusers alone would re-initialise it randomly
    save_file(state, str(weights))
    with pytest.raises(ValueError, match="1 missing keys: decoder.conv_norm_out.weight"):
        VAEAdapter.from_folder(folder)


def test_fit_in_bf16_keeps_fp32_weights_and_differs_from_fp32(config):
    # bf16 autocast (2.5x a VAE step on an AMX CPU): the forward runs in bf16, the weights stay fp32.
    import numpy as np

    from hydra_server.training.vae_fit import fit_vae

    S = config.image_size
    frames = np.random.default_rng(0).integers(0, 256, (16, S, S, 3), dtype=np.uint8)
    reports = {}
    for precision in ("fp32", "bf16"):
        vae, reports[precision] = fit_vae(frames, config.vae, S, steps=3, batch_size=4, seed=0, precision=precision)
        assert all(p.dtype == torch.float32 for p in vae.parameters())
        assert np.isfinite(reports[precision].train_psnr_db)
    assert reports["fp32"].final_loss != reports["bf16"].final_loss
    with pytest.raises(ValueError, match="precision='fp16'"):
        fit_vae(frames, config.vae, S, steps=1, precision="fp16")
