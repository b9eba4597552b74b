"""How close to the matmul rate a decoder pass can get on this machine, given its attention.

A decoder pass is linear layers and two attention calls per layer. The attention's score
matrices cost a softmax (an exp per score) beside 4 * head_dim FLOPs per score, so at a small
head dimension the attention kernel runs well below the matmul rate whatever surrounds it.
:func:`decoder_ceiling` times ``scaled_dot_product_attention`` alone at the pass's own shapes
(self-attention per candidate, cross-attention with the candidates folded into the query axis),
each between matmul probes (.paired), and returns the pass's best possible rate: every other
FLOP at the matmul rate and no other op taking any time.

    ceiling = F_pass / (F_attn / r_attn + (F_pass - F_attn) / r_mm)     (as a fraction of r_mm)
"""

from __future__ import annotations

import time

import torch
import torch.nn.functional as F

from ..timing import sync
from .flops import MatmulProbe, attention_flops, decoder_pass_flops
from .paired import spread

__all__ = ["decoder_ceiling"]


def decoder_ceiling(c, batch: int, h: int, probe: MatmulProbe, repeats: int = 5, warmup: int = 2) -> dict:
    """The attention's rate at the pass's shapes, paired with ``probe`` (its device and dtype),
    and the pass's ceiling (module docstring); rates as MatmulProbe reports them, and fractions of its rate."""
    P, d, heads = c.tokens_per_frame, c.d_model, c.n_heads
    hd, Lq, Lm = d // heads, h * P, c.horizon * P
    g = torch.Generator().manual_seed(0)

    def rand(*shape):
        return torch.randn(*shape, generator=g).to(probe.device, probe.dtype)

    self_qkv = [rand(batch, heads, Lq, hd) for _ in range(3)]  # (B, heads, h*P, hd)
    cross_q, cross_kv = rand(1, heads, batch * Lq, hd), [rand(1, heads, Lm, hd) for _ in range(2)]
    attn = attention_flops(c, batch, h)["total"]
    per_layer = attn // c.decoder_layers

    def layer_attention() -> float:
        sync(probe.device)
        t0 = time.perf_counter()
        with torch.inference_mode():
            F.scaled_dot_product_attention(*self_qkv)
            F.scaled_dot_product_attention(cross_q, *cross_kv)
        sync(probe.device)
        return time.perf_counter() - t0

    for _ in range(warmup):
        layer_attention()
    rates, ratios = [], []
    for _ in range(repeats):
        before = probe.gflops()
        seconds = min(layer_attention() for _ in range(3))
        mm = (before + probe.gflops()) / 2
        rates.append(per_layer / seconds / 1e9)
        ratios.append(rates[-1] / mm)
    pass_flops = decoder_pass_flops(c, batch, h)["total"]
    of_matmul = spread(ratios)
    r = of_matmul["median"]
    return {"attention_gflops": spread(rates), "attention_of_matmul": of_matmul,
            "attention_share_of_pass_flops": attn / pass_flops,
            "pass_ceiling_of_matmul": pass_flops / (attn / r + (pass_flops - attn)), "head_dim": hd,
            "batch": batch, "horizon": h}
