"""Vector-quantised bottleneck with cosine matching and EMA codebooks (Sec. "The Discrete Bottleneck").

The codebooks are what make Hydra's futures discrete: planners sample codes from cosine logits
(Eq. gumbel), and the distance of an intent to its nearest code is the quantisation error that
Manifold Rejection scores (C_vq). Codes are EMA means of the intents (or, ``fit_on="targets"``, of
ground-truth future embeddings) assigned to them, with dead-code restarts; ``centre=True``
matches intents after subtracting their running mean, so a shared offset cannot collapse the
codebook onto one direction; ``learn_temperature`` calibrates the logits so C_ent reads a fitted
categorical. Why each of these exists: docs/model.md §3. In a data-parallel run the EMA statistics
are summed over the processes (``ema_sync``), so every process keeps the same codebook.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from . import ema_sync

__all__ = ["FIT_ON", "VQOutput", "VectorQuantizer", "cosine_logits", "quantisation_error", "spherical_kmeans"]


# What the EMA codebook is fitted on: the model's own intents (van den Oord et al.), or embeddings of
# the ground-truth futures (``fit_targets``).
FIT_ON = ("intents", "targets")


def cosine_logits(z_unit: torch.Tensor, codes_unit: torch.Tensor, temperature: float) -> torch.Tensor:
    """s_{.,c} = cos(z, e_c) / temperature: (..., D) x (V, D) -> (..., V)."""
    return (z_unit @ codes_unit.t()) / temperature


def quantisation_error(z_unit: torch.Tensor, codes_unit: torch.Tensor) -> torch.Tensor:
    """C_vq's per-intent term: cosine distance to the nearest code, 1 - max_c cos(z, e_c)."""
    return 1.0 - (z_unit @ codes_unit.t()).amax(dim=-1)


def spherical_kmeans(x_unit: torch.Tensor, k: int, *, iters: int = 20,
                     generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Spherical k-means (Dhillon & Modha 2001) on unit vectors (N, D) -> (codes (k, D), counts (k,)).

    Eq. skmeans: c_j = normalise(sum_{i: a_i = j} x_i) with a_i = argmax_j cos(x_i, c_j), the
    cosine analogue of Lloyd's iteration, so the codes are the centres the VQ's cosine matching
    and EMA update converge to. Seeded by k-means++ on the cosine distance; a centre left without
    members is reseeded on the point it matches worst. Needs N >= k.
    """
    n, _ = x_unit.shape
    if n < k:
        raise ValueError(f"spherical_kmeans: {n} points cannot seed {k} codes (need at least k)")
    x = x_unit.float()
    first = int(torch.randint(0, n, (1,), generator=generator))
    centres = [x[first]]
    best = x @ x[first]  # (N,) cosine to the nearest chosen centre
    for _ in range(1, k):  # k-means++: pick with probability proportional to the cosine distance
        weight = (1.0 - best).clamp_min(0.0) + 1e-12
        pick = int(torch.multinomial(weight, 1, generator=generator))
        centres.append(x[pick])
        best = torch.maximum(best, x @ x[pick])
    c = torch.stack(centres)  # (k, D)
    for _ in range(iters):
        sim = x @ c.t()  # (N, k)
        score, assign = sim.max(dim=-1)
        sums = torch.zeros_like(c).index_add_(0, assign, x)  # (k, D)
        counts = torch.bincount(assign, minlength=k)
        empty = (counts == 0).nonzero().flatten()
        if len(empty):
            worst = score.argsort()[:len(empty)]  # the worst-matched points seed the empty centres
            sums[empty] = x[worst]
        c = F.normalize(sums, dim=-1)
    counts = torch.bincount((x @ c.t()).argmax(dim=-1), minlength=k)
    return c, counts


@dataclass
class VQOutput:
    """One modality's quantisation. Shapes: leading dims ``...`` of the intents, V codes, D dims."""

    z: torch.Tensor  # (..., D) continuous intents, unit-normalised
    logits: torch.Tensor  # (..., V) cosine logits / temperature
    codes: torch.Tensor  # (...) nearest code indices (long)
    quantized: torch.Tensor  # (..., D) e_code with straight-through gradient to z
    error: torch.Tensor  # (...) cosine quantisation error
    commitment: torch.Tensor  # () beta * mean ||z - sg(e)||^2


class VectorQuantizer(nn.Module):
    def __init__(self, num_codes: int, dim: int, *, decay: float, commitment: float, temperature: float,
                 dead_threshold: float, centre: bool = False, fit_on: str = "intents",
                 learn_temperature: bool = False, eps: float = 1e-5):
        super().__init__()
        if fit_on not in FIT_ON:
            raise ValueError(f"fit_on={fit_on!r} is invalid: expected one of {', '.join(FIT_ON)}")
        self.centre, self.fit_on = centre, fit_on
        self.num_codes, self.dim = num_codes, dim
        self.decay, self.beta = decay, commitment
        self.dead_threshold, self.eps = dead_threshold, eps
        if learn_temperature:
            # log-parametrised so it stays positive; starts at the configured value.
            self.log_temperature = nn.Parameter(torch.tensor(float(temperature)).log())
        else:
            self.log_temperature = None
            self._temperature = float(temperature)
        # EMA state: buffers, not parameters (updated by running means, never by the optimiser).
        # Invariant: embedding = embedding_sum / usage wherever usage > 0. Usage starts at zero, so
        # the first training step restarts every unpicked code on the data.
        self.register_buffer("embedding", F.normalize(torch.randn(num_codes, dim), dim=-1))
        self.register_buffer("embedding_sum", torch.zeros(num_codes, dim))
        self.register_buffer("usage", torch.zeros(num_codes))
        if centre:
            # EMA of the raw intents' mean; ``centre_ready`` (0/1) marks it fitted: the first
            # training batch sets it outright instead of averaging it in from zero.
            self.register_buffer("intent_mean", torch.zeros(dim))
            self.register_buffer("centre_ready", torch.zeros(()))

    @property
    def temperature(self) -> torch.Tensor | float:
        """The logits' temperature: trained (a 0-dim tensor) or the configured constant."""
        return self._temperature if self.log_temperature is None else self.log_temperature.exp()

    def codebook(self) -> torch.Tensor:
        """Unit-normalised codes (V, D)."""
        return F.normalize(self.embedding, dim=-1)

    def lookup(self, codes: torch.Tensor) -> torch.Tensor:
        """Code indices (...) -> unit code vectors (..., D)."""
        return self.codebook()[codes]

    def unit(self, z: torch.Tensor) -> torch.Tensor:
        """Raw intents (..., D) -> the unit vectors that are matched (centred first if enabled)."""
        if self.centre:
            z = z - self.intent_mean.to(z.dtype)
        return F.normalize(z, dim=-1)

    def logits(self, z: torch.Tensor) -> torch.Tensor:
        return cosine_logits(self.unit(z), self.codebook(), self.temperature)

    def forward(self, z: torch.Tensor, forbidden: torch.Tensor | None = None) -> VQOutput:
        """Quantise intents z (..., D). ``forbidden`` (V,) bool marks codes never to choose
        (code masking, App. "Emergent Physical Grounding"); they get -inf logits."""
        if self.centre and self.training and torch.is_grad_enabled():
            ema_sync.update_mean(self.intent_mean, self.centre_ready, z.detach().reshape(-1, self.dim), self.decay)
        z_unit = self.unit(z)
        book = self.codebook()
        sim = z_unit @ book.t()  # (..., V)
        if forbidden is not None:
            sim = sim.masked_fill(forbidden, float("-inf"))
        best, codes = sim.max(dim=-1)
        e = book[codes]  # (..., D)
        commit = self.beta * (z_unit - e.detach()).pow(2).sum(-1).mean()
        # Straight-through estimator; without autograd there is no gradient to pass, so the code itself.
        quantized = z_unit + (e - z_unit).detach() if torch.is_grad_enabled() else e
        if self.fit_on == "intents" and self.training and torch.is_grad_enabled():
            self._ema_update(z_unit.detach().reshape(-1, self.dim), codes.reshape(-1))
        return VQOutput(z=z_unit, logits=sim / self.temperature, codes=codes, quantized=quantized,
                        error=1.0 - best, commitment=commit)

    @torch.no_grad()
    def fit_targets(self, targets_unit: torch.Tensor) -> torch.Tensor:
        """Ground-truth codes of unit target embeddings (..., D) -> (...) long: the nearest code
        of each, after (in training, ``fit_on="targets"``) the EMA update on them."""
        flat = targets_unit.detach().reshape(-1, self.dim).float()  # (N, D)
        codes = (flat @ self.codebook().t()).argmax(dim=-1)  # (N,)
        if self.fit_on == "targets" and self.training:
            self._ema_update(flat, codes)
            codes = (flat @ self.codebook().t()).argmax(dim=-1)  # against the updated (and restarted) codes
        return codes.reshape(targets_unit.shape[:-1])

    @torch.no_grad()
    def _ema_update(self, flat: torch.Tensor, codes: torch.Tensor) -> None:
        flat = flat.to(self.embedding.dtype)  # the EMA state stays fp32 under bf16 autocast
        onehot = F.one_hot(codes, self.num_codes).to(flat.dtype)  # (N, V)
        counts = onehot.sum(0)  # (V,)
        sums = onehot.t() @ flat  # (V, D)
        if ema_sync.active():
            ema_sync.sum_over_ranks(counts, sums)
        self.usage.mul_(self.decay).add_(counts, alpha=1 - self.decay)
        self.embedding_sum.mul_(self.decay).add_(sums, alpha=1 - self.decay)
        n = self.usage.sum()
        smoothed = (self.usage + self.eps) / (n + self.num_codes * self.eps) * n  # Laplace smoothing
        used = self.usage > 0
        self.embedding.copy_(torch.where(used[:, None], self.embedding_sum / smoothed[:, None].clamp_min(self.eps),
                                         self.embedding))
        self._restart_dead(flat)

    @torch.no_grad()
    def _restart_dead(self, flat: torch.Tensor) -> None:
        dead = self.usage < self.dead_threshold
        n_dead = int(dead.sum())
        if n_dead == 0:
            return
        fresh = ema_sync.pick_rows(flat, n_dead)  # (torch's global generator)
        if fresh is None:
            return
        self.embedding[dead] = fresh
        # Restarted codes start with one sample's worth of usage so they are not immediately
        # restarted again, and will be released if nothing picks them.
        self.embedding_sum[dead] = fresh
        self.usage[dead] = 1.0

    @torch.no_grad()
    def initialise(self, intents: torch.Tensor, *, usage_total: float, iters: int = 20,
                   generator: torch.Generator | None = None) -> None:
        """Set the codebook (and the centring mean) from raw intents (..., D) by spherical k-means:
        every code starts where the data is, not on random intents of one batch. ``usage_total``:
        the intents one training batch quantises, the sum the EMA usage settles at, split by the
        clusters' shares (never below the dead threshold, or the next step would restart it)."""
        flat = intents.detach().reshape(-1, self.dim).float()  # (N, D)
        if self.centre:
            self.intent_mean.copy_(flat.mean(0))
            self.centre_ready.fill_(1.0)
        codes, counts = spherical_kmeans(self.unit(flat), self.num_codes, iters=iters, generator=generator)
        usage = (counts.float() / counts.sum() * usage_total).clamp_min(2 * self.dead_threshold)
        self.embedding.copy_(codes.to(self.embedding))
        self.usage.copy_(usage.to(self.usage))
        self.embedding_sum.copy_(self.embedding * self.usage[:, None])

    def perplexity(self) -> torch.Tensor:
        """exp(entropy) of the EMA code usage: how many codes are effectively in use."""
        p = self.usage / self.usage.sum().clamp_min(self.eps)
        return torch.exp(-(p * torch.log(p.clamp_min(1e-12))).sum())
