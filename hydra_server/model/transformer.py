"""Unified spatio-temporal Transformer encoder and intent decoder.

Pre-norm blocks (LayerNorm before each sub-layer, a final LayerNorm per stack): the paper does
not name the placement; pre-norm trains stably without warm-up at this depth.

Shared memory: during planning B candidate queries attend to one context. The decoder computes
the memory's keys/values once per layer (:meth:`IntentDecoder.memory_kv`) and, when the memory
batch is 1, folds the B candidates into the query-length axis so one attention call serves all
of them. Softmax is per query row, so this equals B separate calls exactly; no K/V is copied B
times. Without autograd (planning) the decoder adds its residuals and applies GELU in place: the
same arithmetic, bit for bit, without a fresh activation buffer per sub-layer.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["SelfAttention", "CrossAttention", "EncoderLayer", "DecoderLayer", "HistoryEncoder", "IntentDecoder"]


class SelfAttention(nn.Module):
    def __init__(self, d: int, heads: int, dropout: float):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.qkv_proj = nn.Linear(d, 3 * d)
        self.out_proj = nn.Linear(d, d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, L, d = x.shape
        qkv = self.qkv_proj(x).reshape(B, L, 3, self.heads, d // self.heads)  # (B, L, 3, h, hd)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each (B, h, L, hd)
        p = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=p)  # (B, h, L, hd)
        return self.out_proj(y.transpose(1, 2).reshape(B, L, d))


class CrossAttention(nn.Module):
    def __init__(self, d: int, heads: int, dropout: float):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.q_proj = nn.Linear(d, d)
        self.kv_proj = nn.Linear(d, 2 * d)
        self.out_proj = nn.Linear(d, d)

    def memory_kv(self, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """memory (Bm, L, d) -> keys, values (Bm, h, L, hd), computed once per context."""
        Bm, L, d = memory.shape
        kv = self.kv_proj(memory).reshape(Bm, L, 2, self.heads, d // self.heads)  # (Bm, L, 2, h, hd)
        k, v = kv.permute(2, 0, 3, 1, 4).unbind(0)
        return k, v

    def forward(self, x: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        B, L, d = x.shape
        k, v = kv
        Bm = k.shape[0]
        hd = d // self.heads
        q = self.q_proj(x).reshape(B, L, self.heads, hd).transpose(1, 2)  # (B, h, L, hd)
        if Bm < 1 or B % Bm:
            raise ValueError(f"memory batch {Bm} must divide the query batch {B}")
        n = B // Bm  # queries per memory: rows m*n..(m+1)*n read memory m (one robot's candidates)
        if n > 1:
            # Fold each memory's n queries into its query axis: (Bm, h, n*L, hd) against its memory.
            q = q.reshape(Bm, n, self.heads, L, hd).transpose(1, 2).reshape(Bm, self.heads, n * L, hd)
        p = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=p)
        if n > 1:
            y = y.reshape(Bm, self.heads, n, L, hd).transpose(1, 2).reshape(B, self.heads, L, hd)  # (B, h, L, hd)
        return self.out_proj(y.transpose(1, 2).reshape(B, L, d))


class FeedForward(nn.Module):
    def __init__(self, d: int, ff: int, dropout: float):
        super().__init__()
        self.fc_in = nn.Linear(d, ff)
        self.fc_out = nn.Linear(ff, d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.fc_in(x)
        # fc_in's output is this call's own: without autograd GELU may overwrite it.
        h = F.gelu(h) if torch.is_grad_enabled() else torch.ops.aten.gelu_(h)
        return self.fc_out(self.drop(h))


class EncoderLayer(nn.Module):
    def __init__(self, d: int, heads: int, ff: int, dropout: float, attention_dropout: float = 0.0):
        super().__init__()
        self.norm_attn = nn.LayerNorm(d)
        self.self_attn = SelfAttention(d, heads, attention_dropout)
        self.norm_ff = nn.LayerNorm(d)
        self.ff = FeedForward(d, ff, dropout)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.drop(self.self_attn(self.norm_attn(x)))
        return x + self.drop(self.ff(self.norm_ff(x)))


class DecoderLayer(nn.Module):
    def __init__(self, d: int, heads: int, ff: int, dropout: float, attention_dropout: float = 0.0):
        super().__init__()
        self.norm_self = nn.LayerNorm(d)
        self.self_attn = SelfAttention(d, heads, attention_dropout)
        self.norm_cross = nn.LayerNorm(d)
        self.cross_attn = CrossAttention(d, heads, attention_dropout)
        self.norm_ff = nn.LayerNorm(d)
        self.ff = FeedForward(d, ff, dropout)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        x = x + self.drop(self.self_attn(self.norm_self(x)))  # a new tensor: the caller's x is left alone
        if torch.is_grad_enabled():  # autograd keeps each sub-layer's input
            x = x + self.drop(self.cross_attn(self.norm_cross(x), kv))
            return x + self.drop(self.ff(self.norm_ff(x)))
        x += self.drop(self.cross_attn(self.norm_cross(x), kv))
        x += self.drop(self.ff(self.norm_ff(x)))
        return x


class HistoryEncoder(nn.Module):
    """Encoder over K*P history tokens followed by H*P prediction tokens."""

    def __init__(self, d: int, heads: int, ff: int, layers: int, dropout: float, attention_dropout: float = 0.0):
        super().__init__()
        self.layers = nn.ModuleList(EncoderLayer(d, heads, ff, dropout, attention_dropout) for _ in range(layers))
        self.final_norm = nn.LayerNorm(d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers:
            x = layer(x)
        return self.final_norm(x)


class IntentDecoder(nn.Module):
    """Decoder: queries self-attend and cross-attend the context tokens -> intent tokens z_e."""

    def __init__(self, d: int, heads: int, ff: int, layers: int, dropout: float, attention_dropout: float = 0.0):
        super().__init__()
        self.layers = nn.ModuleList(DecoderLayer(d, heads, ff, dropout, attention_dropout) for _ in range(layers))
        self.final_norm = nn.LayerNorm(d)

    def memory_kv(self, memory: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per-layer cross-attention keys/values of the context (Bm, L, d); reuse across calls."""
        return [layer.cross_attn.memory_kv(memory) for layer in self.layers]

    def forward(self, queries: torch.Tensor, memory_kv: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        x = queries
        for layer, kv in zip(self.layers, memory_kv):
            x = layer(x, kv)
        return self.final_norm(x)
