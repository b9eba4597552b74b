import pytest
import torch

from hydra_server.model.hydra import HydraModel
from hydra_server.model.tokenizer import patchify, unpatchify


def _ctx(model, batch, n=1):
    return model.encode_history(batch["hist_latents"][:n], batch["hist_poses"][:n], batch["hist_actions"][:n])


@torch.no_grad()
def test_public_shapes(tiny_model, tiny_batch):
    c = tiny_model.config
    B, H, P, d, D = 2, c.horizon, c.tokens_per_frame, c.d_model, c.code_dim
    ctx = _ctx(tiny_model, tiny_batch, B)
    assert ctx.shape == (B, H * P, d)
    q = tiny_model.intent_queries(tiny_batch["fut_poses"], tiny_batch["fut_actions"])
    assert q.shape == (B, H, d)
    it = tiny_model.decode_intents(ctx, q)
    assert it.tokens.shape == (B, H, P, d)
    assert it.image.z.shape == (B, H, P, D) and it.image.logits.shape == (B, H, P, c.image_codebook_size)
    assert it.image.codes.shape == it.image.error.shape == (B, H, P)
    assert it.pose.logits.shape == (B, H, c.pose_codebook_size) and it.pose.codes.shape == (B, H)
    assert it.action.logits.shape == (B, H, c.action_codebook_size) and it.action.quantized.shape == (B, H, D)
    det = tiny_model.decode_deterministic(it.pose.quantized, it.action.quantized, it.image.quantized)
    assert det.pose_deltas.shape == (B, H, 3) and det.actions.shape == (B, H, 2)
    lat_shape = (B, H, c.latent_channels, c.latent_size, c.latent_size)
    assert det.latents.shape == lat_shape
    assert tiny_model.flow_decode_pose(it.pose.quantized).shape == (B, H, 3)
    assert tiny_model.flow_decode_action(it.action.quantized, nfe=2).shape == (B, H, 2)
    assert tiny_model.flow_decode_image(it.image.quantized, nfe=2).shape == lat_shape
    # Shorter horizon for the decoder only.
    q3 = tiny_model.intent_queries(batch_size=5, horizon=3)
    assert tiny_model.decode_intents(ctx[:1], q3).tokens.shape == (5, 3, P, d)
    # VAE round trip shapes.
    imgs = torch.rand(1, 2, 3, c.image_size, c.image_size)
    lat = tiny_model.encode_images(imgs)
    assert lat.shape == (1, 2, c.latent_channels, c.latent_size, c.latent_size)
    out = tiny_model.decode_latents(lat)
    assert out.shape == imgs.shape and float(out.min()) >= 0 and float(out.max()) <= 1


def test_patchify_round_trip():
    x = torch.randn(2, 3, 4, 8, 8)
    p = patchify(x, 2)
    assert p.shape == (2, 3, 16, 16)
    torch.testing.assert_close(unpatchify(p, 2, 4), x)
    # Patch 0 is the top-left 2x2 block of every channel.
    torch.testing.assert_close(p[0, 0, 0], x[0, 0, :, :2, :2].reshape(-1))


def test_bad_shapes_name_the_argument(tiny_model, tiny_batch):
    with pytest.raises(ValueError, match=r"poses: expected shape \(1, 3, 3\)"):
        tiny_model.encode_history(tiny_batch["hist_latents"][:1], torch.zeros(1, 2, 3),
                                  tiny_batch["hist_actions"][:1])
    with pytest.raises(ValueError, match="latents"):
        tiny_model.encode_history(torch.zeros(1, 3, 4, 5, 5), tiny_batch["hist_poses"][:1],
                                  tiny_batch["hist_actions"][:1])
    with pytest.raises(ValueError, match="horizon=9"):
        tiny_model.intent_queries(batch_size=1, horizon=9)
    with pytest.raises(ValueError, match="images"):
        tiny_model.encode_images(torch.zeros(1, 1, 3, 7, 7))


@torch.no_grad()
def test_masking_changes_the_output(tiny_model, tiny_batch):
    ctx = _ctx(tiny_model, tiny_batch)
    fp, fa = tiny_batch["fut_poses"][:1], tiny_batch["fut_actions"][:1]
    conditioned = tiny_model.decode_intents(ctx, tiny_model.intent_queries(fp, fa)).tokens
    unconditioned = tiny_model.decode_intents(ctx, tiny_model.intent_queries(batch_size=1, horizon=4)).tokens
    assert (conditioned - unconditioned).abs().max() > 1e-3
    # A validity mask of all-False equals passing no poses at all.
    none = torch.zeros(1, 4, dtype=torch.bool)
    masked = tiny_model.decode_intents(ctx, tiny_model.intent_queries(fp, fa, pose_valid=none, action_valid=none))
    torch.testing.assert_close(masked.tokens, unconditioned)
    # Missing history telemetry changes the context.
    K = tiny_model.config.context_length
    ctx_missing = tiny_model.encode_history(tiny_batch["hist_latents"][:1], tiny_batch["hist_poses"][:1],
                                            tiny_batch["hist_actions"][:1],
                                            pose_valid=torch.zeros(1, K, dtype=torch.bool))
    assert (ctx - ctx_missing).abs().max() > 1e-4


@torch.no_grad()
def test_shared_memory_decoder_equals_naive(tiny_model, tiny_batch):
    ctx = _ctx(tiny_model, tiny_batch)  # (1, H*P, d)
    g = torch.Generator().manual_seed(3)
    q = tiny_model.intent_queries(batch_size=6, horizon=4) + 0.5 * torch.randn(6, 4, tiny_model.config.d_model,
                                                                                generator=g)
    shared = tiny_model.decode_intents(ctx, q)
    naive = [tiny_model.decode_intents(ctx, q[b:b + 1]) for b in range(6)]
    torch.testing.assert_close(shared.tokens, torch.cat([n.tokens for n in naive]), atol=1e-5, rtol=1e-5)
    assert torch.equal(shared.pose.codes, torch.cat([n.pose.codes for n in naive]))
    # Against a memory explicitly repeated B times as well.
    rep = tiny_model.decode_intents(ctx.expand(6, -1, -1).contiguous(), q)
    torch.testing.assert_close(shared.tokens, rep.tokens, atol=1e-5, rtol=1e-5)


def test_in_place_decoder_equals_the_autograd_one(tiny_model, tiny_batch):
    """Without autograd the decoder adds residuals and applies GELU in place; the arithmetic, and
    so every bit of the tokens and codes, is the autograd path's."""
    with torch.no_grad():
        kv = tiny_model.memory_kv(_ctx(tiny_model, tiny_batch))
    q = tiny_model.intent_queries(tiny_batch["fut_poses"][:1].expand(5, -1, -1).contiguous() + 0.1)
    graph = tiny_model.decode_intents(kv, q)
    assert graph.tokens.requires_grad
    with torch.inference_mode():
        planning = tiny_model.decode_intents(kv, q)
    assert torch.equal(planning.tokens, graph.tokens.detach())
    assert torch.equal(planning.image.codes, graph.image.codes)
    assert torch.equal(planning.pose.logits, graph.pose.logits.detach())


@torch.no_grad()
def test_memory_keys_values_computed_once(tiny_model, tiny_batch):
    ctx = _ctx(tiny_model, tiny_batch)
    seen = []
    hooks = [layer.cross_attn.kv_proj.register_forward_hook(lambda m, i, o: seen.append(i[0].shape[0]))
             for layer in tiny_model.decoder.layers]
    try:
        tiny_model.decode_intents(ctx, tiny_model.intent_queries(batch_size=18, horizon=4))
    finally:
        for h in hooks:
            h.remove()
    assert seen == [1] * len(tiny_model.decoder.layers)


@torch.no_grad()
def test_forbidden_codes_are_never_chosen(tiny_model, tiny_batch):
    ctx = _ctx(tiny_model, tiny_batch)
    q = tiny_model.intent_queries(batch_size=8, horizon=4) + torch.randn(8, 4, tiny_model.config.d_model)
    free = tiny_model.decode_intents(ctx, q)
    forbidden = torch.zeros(tiny_model.config.pose_codebook_size, dtype=torch.bool)
    forbidden[free.pose.codes.unique()] = True
    masked = tiny_model.decode_intents(ctx, q, forbidden_pose=forbidden)
    assert not forbidden[masked.pose.codes].any()


def test_vae_is_frozen_and_excluded(tiny_model):
    assert all(not p.requires_grad for p in tiny_model.vae.parameters())
    tiny_model.train()
    assert not tiny_model.vae.autoencoder.training
    n_vae = sum(p.numel() for p in tiny_model.vae.parameters())
    n_all = sum(p.numel() for p in tiny_model.parameters())
    assert tiny_model.trainable_parameters() == n_all - n_vae


def test_paper_preset_builds_on_meta():
    from hydra_server.model.config import get_preset

    with torch.device("meta"):
        m = HydraModel(get_preset("paper")).eval()
        ctx = m.encode_history(torch.zeros(1, 8, 4, 28, 28), torch.zeros(1, 8, 3), torch.zeros(1, 8, 2))
        it = m.decode_intents(ctx, m.intent_queries(batch_size=18, horizon=12))
    assert ctx.shape == (1, 12 * 196, 768)
    assert it.image.logits.shape == (18, 12, 196, 2048)
