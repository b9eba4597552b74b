import pytest
import torch
import torch.nn.functional as F

from hydra_server.model.vq import VectorQuantizer, cosine_logits, quantisation_error, spherical_kmeans


def _set_usage(vq, value):
    """Give every code the same EMA usage, keeping embedding = embedding_sum / usage."""
    vq.usage.fill_(value)
    vq.embedding_sum.copy_(vq.embedding * value)


def _vq(num=16, dim=8, **kw):
    args = dict(decay=0.9, commitment=0.25, temperature=0.1, dead_threshold=1e-2)
    args.update(kw)
    torch.manual_seed(0)
    return VectorQuantizer(num, dim, **args)


def test_exact_code_quantises_to_itself_with_zero_error():
    vq = _vq().eval()
    book = vq.codebook()
    out = vq(book[[3, 7, 11]] * 2.5)  # scale does not matter under cosine matching
    assert out.codes.tolist() == [3, 7, 11]
    torch.testing.assert_close(out.error, torch.zeros(3), atol=1e-6, rtol=0)
    torch.testing.assert_close(out.quantized, book[[3, 7, 11]], atol=1e-6, rtol=0)


def test_topk_logits_are_the_k_nearest_codes():
    vq = _vq(num=64, dim=12).eval()
    z = torch.randn(10, 12)
    logits = vq(z).logits
    dist = torch.cdist(F.normalize(z, dim=-1), vq.codebook())  # Euclidean on the sphere ~ cosine order
    for k in (1, 5, 17):
        top = logits.topk(k, dim=-1).indices.sort(dim=-1).values
        near = dist.topk(k, dim=-1, largest=False).indices.sort(dim=-1).values
        assert torch.equal(top, near)
    torch.testing.assert_close(logits, cosine_logits(F.normalize(z, dim=-1), vq.codebook(), 0.1))
    torch.testing.assert_close(vq(z).error, quantisation_error(F.normalize(z, dim=-1), vq.codebook()))


def test_ema_moves_codes_toward_assigned_vectors():
    vq = _vq()
    _set_usage(vq, 5.0)  # nothing is dead: isolate the EMA update
    target = F.normalize(vq.codebook()[2] + 0.3 * torch.randn(8), dim=-1)
    c = int((vq.codebook() @ target).argmax())  # the code this vector is assigned to
    before = float(vq.codebook()[c] @ target)
    z = target.expand(32, 8).clone().requires_grad_()
    assert vq(z).codes.eq(c).all()
    after = float(vq.codebook()[c] @ target)
    assert after > before
    for _ in range(50):
        vq(z)
    assert float(vq.codebook()[c] @ target) > 0.999
    # Codes nobody picked do not move.
    o = (c + 1) % 16
    other = vq.codebook()[o].clone()
    vq(z)
    torch.testing.assert_close(vq.codebook()[o], other)


def test_eval_mode_does_not_update():
    vq = _vq().eval()
    book = vq.embedding.clone()
    vq(torch.randn(20, 8))
    assert torch.equal(book, vq.embedding)


def test_dead_codes_are_restarted_on_batch_vectors():
    vq = _vq()
    _set_usage(vq, 5.0)
    vq.usage[9] = 0.0  # dead
    vq.embedding_sum[9] = 0.0
    # Batch vectors near other codes, so nothing picks code 9 and it stays dead until restarted.
    book = vq.codebook()
    z = F.normalize(book[torch.arange(40) % 8] + 0.05 * torch.randn(40, 8), dim=-1)
    z.requires_grad_()
    vq(z)
    restarted = vq.codebook()[9]
    assert torch.isclose(F.normalize(z.detach(), dim=-1) @ restarted, torch.tensor(1.0), atol=1e-5).any()
    assert float(vq.usage[9]) >= vq.dead_threshold


def test_first_training_step_initialises_from_data():
    vq = _vq(num=8)
    z = F.normalize(torch.randn(100, 8), dim=-1).requires_grad_()
    codes = vq(z).codes
    book = vq.codebook()
    for c in range(8):
        picked = z.detach()[codes == c]
        if len(picked):  # a picked code becomes the mean of what picked it
            torch.testing.assert_close(book[c], F.normalize(picked.mean(0), dim=-1), atol=1e-5, rtol=0)
        else:  # an unpicked one is restarted on a data vector
            assert float((z.detach() @ book[c]).max()) > 0.9999


def test_straight_through_and_commitment_gradients():
    vq = _vq().eval()
    z = torch.randn(5, 8, requires_grad=True)
    out = vq(z)
    (out.quantized * torch.arange(8.0)).sum().backward()
    g_st = z.grad.clone()
    z.grad = None
    (F.normalize(z, dim=-1) * torch.arange(8.0)).sum().backward()
    torch.testing.assert_close(g_st, z.grad)  # gradient passes straight through the snap
    z.grad = None
    vq(z).commitment.backward()
    assert z.grad.abs().sum() > 0


def test_forbidden_codes_and_perplexity():
    vq = _vq().eval()
    z = vq.codebook()[[1, 2]]
    forbidden = torch.zeros(16, dtype=torch.bool)
    forbidden[1] = True
    out = vq(z, forbidden=forbidden)
    assert out.codes[0] != 1 and out.codes[1] == 2
    vq.usage.zero_()
    vq.usage[:4] = 1.0
    assert abs(float(vq.perplexity()) - 4.0) < 1e-3


def _offset_intents(n=512, dim=16, offset=16.0, spread=1.0, seed=1):
    """Intents that share a large common component (as a trained model's image intents do)."""
    common = F.normalize(torch.randn(dim, generator=torch.Generator().manual_seed(0)), dim=0) * offset
    return common + spread * torch.randn(n, dim, generator=torch.Generator().manual_seed(seed))


def _mean_pairwise_cos(book):
    s = book @ book.t()
    return float((s.sum() - s.diagonal().sum()) / (s.numel() - s.shape[0]))


def test_centring_keeps_codes_apart_when_intents_share_an_offset():
    plain, centred = _vq(num=32, dim=16), _vq(num=32, dim=16, centre=True)
    for vq in (plain, centred):
        vq.train()
        for seed in range(20):
            vq(_offset_intents(seed=seed))
    # Uncentred cosine matching sees one direction: every code collapses onto the offset.
    assert _mean_pairwise_cos(plain.codebook()) > 0.95
    assert _mean_pairwise_cos(centred.codebook()) < 0.2
    torch.testing.assert_close(centred.intent_mean.norm(), torch.tensor(16.0), atol=1.0, rtol=0)
    # ... so the uncentred quantisation error (C_vq's term) is near zero for every intent: it
    # cannot tell an unusual intent from a usual one; the centred one keeps a usable range.
    z = _offset_intents(seed=99)
    centred.eval(), plain.eval()
    assert float(plain(z).error.mean()) < 0.05
    assert float(centred(z).error.mean()) > 0.2 and float(centred(z).error.std()) > 0.05


def test_centre_is_frozen_at_inference_and_the_first_batch_sets_it():
    vq = _vq(num=8, dim=4, centre=True).train()
    z = torch.randn(64, 4) + 5.0
    vq(z)
    torch.testing.assert_close(vq.intent_mean, z.mean(0))  # set outright, not averaged in from zero
    vq.eval()
    before = vq.intent_mean.clone()
    z2 = torch.randn(64, 4) - 7.0
    out = vq(z2)
    torch.testing.assert_close(vq.intent_mean, before)
    # The planner's logits and the forward pass match the same centred vectors.
    torch.testing.assert_close(out.z, F.normalize(z2 - before, dim=-1))
    torch.testing.assert_close(vq.logits(z2), out.logits)


def _clusters(k=6, per=50, dim=8, offset=0.0, spread=0.05, seed=0):
    g = torch.Generator().manual_seed(seed)
    centres = F.normalize(torch.randn(k, dim, generator=g), dim=-1)
    pts = centres.repeat_interleave(per, 0) + spread * torch.randn(k * per, dim, generator=g)
    return centres, pts + offset


def test_spherical_kmeans_finds_separated_clusters():
    centres, pts = _clusters()
    codes, counts = spherical_kmeans(F.normalize(pts, dim=-1), 6, generator=torch.Generator().manual_seed(1))
    # every true centre has a code within a few degrees, and every cluster is one code's
    assert float((centres @ codes.t()).amax(dim=-1).min()) > 0.99
    assert sorted(counts.tolist()) == [50] * 6
    torch.testing.assert_close(codes.norm(dim=-1), torch.ones(6))
    with pytest.raises(ValueError, match="cannot seed 7 codes"):
        spherical_kmeans(F.normalize(pts[:6], dim=-1), 7)


def test_initialise_centres_then_fits_the_spread_not_the_offset():
    # Intents = a large shared offset + a clustered spread (the collapsed demo's image intents).
    offset = 10.0 * F.normalize(torch.ones(8), dim=0)
    _, pts = _clusters(k=6, per=50, offset=offset)
    plain, centred = _vq(num=6), _vq(num=6, centre=True)
    for vq in (plain, centred):
        vq.initialise(pts, usage_total=300.0, generator=torch.Generator().manual_seed(0))
    book = centred.codebook()
    off_diag = (book @ book.t())[~torch.eye(6, dtype=torch.bool)]
    assert float(off_diag.mean()) < 0.2  # spread-out codes
    plain_book = plain.codebook()
    assert float((plain_book @ plain_book.t())[~torch.eye(6, dtype=torch.bool)].mean()) > 0.9  # collapsed
    assert float(centred.perplexity()) > 5.9 and float(centred.usage.sum()) == pytest.approx(300.0)
    torch.testing.assert_close(centred.embedding_sum / centred.usage[:, None], centred.embedding)
    # Quantising the same intents: six distinct codes, small error, and no code is restarted.
    centred.train()
    before = centred.embedding.clone()
    out = centred(pts)
    assert len(out.codes.unique()) == 6 and float(out.error.mean()) < 0.05
    assert float((F.normalize(centred.embedding, dim=-1) * F.normalize(before, dim=-1)).sum(-1).min()) > 0.99
