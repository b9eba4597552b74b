"""FLOPs of one Discrete Latent Planning request, counted two ways, and the hardware's matmul rate.

:func:`dlp_plan_flops` counts matrix-multiply FLOPs analytically from the model's shapes (2*m*n*k
per product, ``torch.utils.flop_counter``'s convention); :func:`count_flops` cross-checks it with
``FlopCounterMode``, to which :data:`ATTENTION_FORMULAS` adds the CPU attention kernels torch's
registry does not know (the stock counter reports zero attention FLOPs on CPU) and
:data:`CONV_FORMULAS` the oneDNN convolutions the VAE encoder calls directly. :func:`matmul_gflops`
measures the device's matmul rate, so ``flops / rate`` is the plan's roofline time, a lower bound
that says how far the plan is from it. What each term counts: docs/benchmarking.md §3.
"""

from __future__ import annotations

import inspect
import time

import torch
from torch.utils.flop_counter import FlopCounterMode, conv_flop_count, sdpa_flop_count

from ..timing import sync

__all__ = ["ATTENTION_FORMULAS", "CONV_FORMULAS", "counting", "count_flops", "encoder_flops", "memory_kv_flops",
           "query_flops", "attention_flops", "decoder_pass_flops", "deterministic_flops", "pointwise_flow_flops",
           "dlp_plan_flops", "MatmulProbe", "matmul_gflops"]

aten = torch.ops.aten


def _sdpa_formula(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    return sdpa_flop_count(query_shape, key_shape, value_shape)


# OpOverloadPacket -> formula over shapes: the CPU attention entry points torch does not count.
ATTENTION_FORMULAS = {aten.scaled_dot_product_attention: _sdpa_formula}
if hasattr(aten, "_scaled_dot_product_flash_attention_for_cpu"):
    ATTENTION_FORMULAS[aten._scaled_dot_product_flash_attention_for_cpu] = _sdpa_formula


def _mkldnn_conv_formula(x_shape, w_shape, *args, out_shape=None, **kwargs) -> int:
    return conv_flop_count(x_shape, w_shape, out_shape, transposed=False)


# The VAE encoder calls oneDNN's convolution directly (model/vae.py), below the aten.convolution
# the stock counter knows.
CONV_FORMULAS = {aten.mkldnn_convolution: _mkldnn_conv_formula}


def counting() -> FlopCounterMode:
    """A silent ``FlopCounterMode`` that also counts CPU attention and the VAE encoder's direct
    oneDNN convolutions (see the module docstring)."""
    return FlopCounterMode(display=False, custom_mapping={**ATTENTION_FORMULAS, **CONV_FORMULAS})


def count_flops(fn, *args, **kwargs) -> tuple[int, object]:
    """(FLOPs counted while ``fn(*args, **kwargs)`` ran, its result)."""
    with counting() as fc:
        out = fn(*args, **kwargs)
    return int(fc.get_total_flops()), out


# --- analytic counts ---------------------------------------------------------------------------

def _lin(rows: int, fan_in: int, fan_out: int) -> int:
    return 2 * rows * fan_in * fan_out


def _fourier_dim(c, n: int) -> int:
    return n * (1 + 2 * c.fourier_bands)  # FourierFeatures.out_dim


def encoder_flops(c) -> dict[str, int]:
    """``encode_history`` of one history: tokenizer embeddings and the encoder layers."""
    K, H, P, d, ff = c.context_length, c.horizon, c.tokens_per_frame, c.d_model, c.ff_dim
    L = (K + H) * P
    tok = _lin(K * P, c.patch_dim, d) + _lin(K, _fourier_dim(c, 3), d) + _lin(K, _fourier_dim(c, 2), d)
    layer = _lin(L, d, 3 * d) + 4 * L * L * d + _lin(L, d, d) + _lin(L, d, ff) + _lin(L, ff, d)
    return {"tokenizer": tok, "layers": c.encoder_layers * layer, "total": tok + c.encoder_layers * layer}


def memory_kv_flops(c) -> int:
    """The decoder's per-layer cross-attention keys/values of the H*P context tokens."""
    return c.decoder_layers * _lin(c.horizon * c.tokens_per_frame, c.d_model, 2 * c.d_model)


def query_flops(c, batch: int, h: int, poses: bool = True) -> int:
    """``intent_queries``: the Fourier pose embedding of B*h intended poses (0 for the masked prior)."""
    return _lin(batch * h, _fourier_dim(c, 3), c.d_model) if poses else 0


def attention_flops(c, batch: int, h: int) -> dict[str, int]:
    """The attention products (QK^T and PV over all heads) of one decoder pass: self-attention
    over each candidate's h*P query tokens, cross-attention of them to the H*P memory tokens."""
    P, d = c.tokens_per_frame, c.d_model
    Lq, Lm = h * P, c.horizon * P
    self_attn, cross_attn = 4 * batch * Lq * Lq * d, 4 * batch * Lq * Lm * d
    return {"self": c.decoder_layers * self_attn, "cross": c.decoder_layers * cross_attn,
            "total": c.decoder_layers * (self_attn + cross_attn)}


def decoder_pass_flops(c, batch: int, h: int, image: bool = True) -> dict[str, int]:
    """One ``decode_intents`` of B queries of h steps against the shared H*P-token memory
    (keys/values precomputed): decoder layers, code projections and cosine logits (the visual
    codebook's only with ``image``)."""
    P, d, ff, D = c.tokens_per_frame, c.d_model, c.ff_dim, c.code_dim
    n = batch * h * P  # all query tokens
    att = attention_flops(c, batch, h)
    self_attn = _lin(n, d, 3 * d) + att["self"] // c.decoder_layers + _lin(n, d, d)
    cross_attn = _lin(n, d, d) + att["cross"] // c.decoder_layers + _lin(n, d, d)
    feed_forward = _lin(n, d, ff) + _lin(n, ff, d)
    layers = c.decoder_layers * (self_attn + cross_attn + feed_forward)
    steps = batch * h
    vq = ((_lin(n, d, D) + _lin(n, D, c.image_codebook_size) if image else 0)  # image: per slot
          + _lin(steps, d, D) + _lin(steps, D, c.pose_codebook_size)  # pose: per step
          + _lin(steps, d, D) + _lin(steps, D, c.action_codebook_size))  # action: per step
    return {"layers": layers, "self_attention": c.decoder_layers * self_attn,
            "cross_attention": c.decoder_layers * cross_attn, "feed_forward": c.decoder_layers * feed_forward,
            "vq": vq, "total": layers + vq}


def deterministic_flops(c, batch: int, h: int, image: bool = False) -> int:
    """``decode_deterministic``: pose/action heads per step, the image head per slot if asked."""
    D = c.code_dim
    out = _lin(batch * h, D, 3) + _lin(batch * h, D, 2)
    return out + (_lin(batch * h * c.tokens_per_frame, D, c.patch_dim) if image else 0)


def _timestep_freq_dim() -> int:
    from ..model.flow import TimestepEmbedder

    return int(inspect.signature(TimestepEmbedder.__init__).parameters["freq_dim"].default)


def pointwise_flow_flops(c, rows: int, data_dim: int, depth: int, nfe: int) -> int:
    """``PointwiseFlowHead.sample`` over ``rows`` codes: every Euler step re-runs the whole head
    (code projection and timestep MLP included)."""
    D, hid = c.code_dim, c.flow_hidden
    inner = int(hid * c.flow_mlp_ratio)
    step = (_lin(rows, D, hid) + _lin(rows, _timestep_freq_dim(), hid) + _lin(rows, hid, hid)  # condition
            + _lin(rows, data_dim, hid)  # input projection
            + depth * (_lin(rows, hid, 3 * hid) + _lin(rows, hid, inner) + _lin(rows, inner, hid))  # AdaLN blocks
            + _lin(rows, hid, 2 * hid) + _lin(rows, hid, data_dim))  # final layer
    return nfe * step


def dlp_plan_flops(c, *, iterations: int, candidates: int, horizon: int, image_goal: bool = False,
                   vae_flops: int = 0, flow_decode: bool = False, executed_pass: bool = True) -> dict[str, int]:
    """Matmul FLOPs of one DLP plan, per component, in the order the planner runs them.

    Iteration 0 reuses the prior's decoder output (Alg. 1's unperturbed first pass) and only
    rolls its candidates out; each later iteration adds a query and a decoder pass (Site 1).
    ``executed_pass`` (DLPConfig.safety_from="executed"): every iteration, 0 included, decodes its
    candidates' rollouts once more (a query and a decoder pass) for the image terms, and Site 1's
    pass skips the visual codebook (only its pose logits are read).
    ``image_goal``: the goal view is visible and weighted, so every iteration also decodes the
    candidates' image codes with the deterministic image head. ``vae_flops``: the VAE encode of
    the history frames (see :func:`vae_encode_flops`), added as its own component.
    ``flow_decode``: the winner is flow-decoded (``DLPConfig.execute="flow"``).
    """
    N, B, h = iterations, candidates, horizon
    enc = encoder_flops(c)["total"]
    prior = decoder_pass_flops(c, 1, h)["total"] + deterministic_flops(c, 1, h)
    rollout = deterministic_flops(c, B, h) + (deterministic_flops(c, B, h, image=True) if image_goal else 0)
    site1_decoder = decoder_pass_flops(c, B, h, image=not executed_pass)["total"]
    executed_decoder = decoder_pass_flops(c, B, h)["total"] if executed_pass else 0
    executed = query_flops(c, B, h) + executed_decoder if executed_pass else 0
    first = rollout + executed
    per_iter = query_flops(c, B, h) + site1_decoder + executed + rollout
    flow = (pointwise_flow_flops(c, h, 3, c.pose_flow_depth, c.nfe_pose) if flow_decode else 0)
    parts = {"vae_encode": int(vae_flops), "history_encode": enc + memory_kv_flops(c), "prior_decode": prior,
             "search": first + max(N - 1, 0) * per_iter, "search_per_iteration": per_iter,
             "search_decoder_per_iteration": site1_decoder + executed_decoder,
             "search_decoder_iteration0": executed_decoder, "flow_decode": flow}
    parts["model_total"] = parts["history_encode"] + prior + parts["search"] + flow
    parts["total"] = parts["model_total"] + parts["vae_encode"]
    return parts


# --- hardware --------------------------------------------------------------------------------

class MatmulProbe:
    """The device's n x n x n ``torch.mm`` rate in ``dtype`` (float32, or bfloat16 for plans under
    bf16 autocast; default n: 1024 on CPU, 4096 on CUDA), measured as often as asked: between the
    plans it is paired with (.paired), so each plan is set against the rate of its own moment.
    Each :meth:`gflops` is the best of ``repeats`` products, with the current torch thread count."""

    def __init__(self, device: str | torch.device = "cpu", n: int | None = None, dtype: torch.dtype = torch.float32,
                 repeats: int = 3):
        self.device = dev = torch.device(device)
        self.n = n or (4096 if dev.type == "cuda" else 1024)
        self.dtype, self.repeats = dtype, max(1, repeats)
        g = torch.Generator().manual_seed(0)
        self._a = torch.randn(self.n, self.n, generator=g).to(dev, dtype)
        self._b = torch.randn(self.n, self.n, generator=g).to(dev, dtype)
        self._out = torch.empty(self.n, self.n, device=dev, dtype=dtype)
        for _ in range(2):
            torch.mm(self._a, self._b, out=self._out)
        sync(dev)

    def best_seconds(self) -> float:
        best = float("inf")
        for _ in range(self.repeats):
            sync(self.device)
            t0 = time.perf_counter()
            torch.mm(self._a, self._b, out=self._out)
            sync(self.device)
            best = min(best, time.perf_counter() - t0)
        return best

    def gflops(self) -> float:
        return 2 * self.n ** 3 / self.best_seconds() / 1e9

    def report(self) -> dict:
        """One measurement: ``{"gflops", "n", "best_ms", "repeats", "dtype", "threads"[, "tf32"]}``."""
        best = self.best_seconds()
        rep = {"gflops": 2 * self.n ** 3 / best / 1e9, "n": self.n, "best_ms": best * 1e3, "repeats": self.repeats,
               "dtype": str(self.dtype).removeprefix("torch."), "threads": torch.get_num_threads()}
        if self.device.type == "cuda":
            rep["tf32"] = bool(torch.backends.cuda.matmul.allow_tf32)
        return rep


def matmul_gflops(device: str | torch.device = "cpu", n: int | None = None, repeats: int = 5,
                  dtype: torch.dtype = torch.float32) -> dict:
    """One :class:`MatmulProbe` measurement, best of ``repeats``: ``{"gflops", "n", "best_ms", ...}``."""
    return MatmulProbe(device, n, dtype, repeats).report()
