"""Planning costs as pure functions, each named after the paper's equation.

Shapes: B candidates, T planned steps (t = 1..T), P visual slots per step, V codes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["GOAL_COSTS", "NORMALISE_FLOORS", "TURN_RADIUS", "KPCWeights", "chamfer_path_cost", "corridor_excess", "discount",
           "geometric_goal_cost", "goal_reach_cost", "kpc_cost", "kpc_reference", "path_cost",
           "prior_deviation", "prior_nll", "spread", "subgoal_tracking_cost", "visual_entropy",
           "visual_goal_cost", "visual_quantisation_error"]


# Largest accepted KPC weight: six orders of magnitude above the defaults, far below float32's range.
MAX_WEIGHT = 1e6


# Per-iteration normalisation (KPCWeights.normalize): a term whose spread across the candidates is
# below its floor varies by noise, not by information; it is divided by the floor instead, so it
# cannot be blown up to C_geo's scale. Floors are in each term's discounted sum over the horizon
# (sum of gamma^t ~ 5.7 for 12 steps at gamma 0.9): metres for geo, latent MSE for img, nats for
# prior and ent, cosine error for vq.
NORMALISE_FLOORS = {"geo": 0.05, "img": 0.05, "prior": 1.0, "ent": 0.05, "vq": 0.005}


@dataclass(frozen=True)
class KPCWeights:
    """Weights of Eq. kpc. The paper gives no values and asks for the safety terms to be "heavily
    weighted"; raw, their scales differ by orders of magnitude (C_ent ~ ln V nats, C_vq ~ 0.01
    cosine, C_prior tens of nats, C_geo metres), so one fixed lambda cannot be right for every
    model. With ``normalize`` (the default) each non-geometric term is normalised per iteration:

        C~_k = s_geo (C_k - min_b C_k) / max(std_b C_k, floor_k),   s_geo = max(std_b C_geo, floor_geo)

    over the iteration's B candidates, C_k the term's discounted sum. Then lambda_k = 1 means a
    candidate one spread worse in term k pays as much as one spread more goal distance, whatever
    the term's units; a term with no spread adds nothing (the image terms of an uninformed
    codebook, or iteration 0's shared prior). ``normalize=False`` is Eq. kpc in raw units."""

    # Visual goal (only when the goal view is visible).
    img: float = 0.5
    # Kinodynamic prior: a third of C_geo's say, so the goal-blind prior shapes the motion but
    # cannot forbid the turn the goal needs.
    prior: float = 0.3
    # Predictive entropy of the visual codes: as much say as C_geo ("heavily weighted").
    ent: float = 1.0
    # Manifold rejection: cosine quantisation error of the visual intents; as much say as C_geo.
    vq: float = 1.0
    # Temporal discount gamma in (0, 1): early infractions weigh most.
    gamma: float = 0.9
    # Normalise each term per iteration (above); False = raw units.
    normalize: bool = True

    def __post_init__(self) -> None:
        for f in ("img", "prior", "ent", "vq"):
            v = getattr(self, f)
            # Bounded, not just finite: the costs are float32, where 1e39 is already inf.
            if not (v >= 0 and v <= MAX_WEIGHT):
                raise ValueError(f"weights.{f}={v!r} is invalid: expected a number in [0, {MAX_WEIGHT:g}]")
        if not 0 < self.gamma < 1:
            raise ValueError(f"weights.gamma={self.gamma!r} is invalid: expected a number in (0, 1)")


def discount(gamma: float, steps: int, device=None) -> torch.Tensor:
    """gamma^t for t = 1..T: (T,)."""
    return gamma ** torch.arange(1, steps + 1, dtype=torch.float32, device=device)


GOAL_COSTS = ("final", "closest", "reach")
# "reach": turning radius (m) of the heading term, ~ v / w at the demonstrations' cruise speed
# and turn rate (0.6 m/s / 1.2 rad/s).
TURN_RADIUS = 0.5


def geometric_goal_cost(poses: torch.Tensor, goal_xy: torch.Tensor | None, reduce: str = "final") -> torch.Tensor:
    """C_geo of Eq. kpc: L2 distance of the predicted trajectory to the goal. poses (B, T, 3) -> (B,).

    ``reduce="final"`` is the paper's: ||p_T - g||. ``"closest"``: min_t ||p_t - g||, the
    distance at the trajectory's closest approach. When the goal lies within one horizon's reach
    the paper's form rewards only plans that *end* on it, which the model's codes (trained on
    demonstrations that slow down over the last metre) approximate poorly: its plans passed
    0.5-0.6 m beside the goal and drove on into the wall behind (demo checkpoint, scene seed 301).
    The closest-approach form rewards passing through the goal, and is identical to the paper's
    while the goal is beyond reach (the closest point is then the last); it is an option
    (DLPConfig.goal_cost), not the default: its gain on the tuning scenes did not carry over to
    held-out ones (benchmarks/results/demo_closed_loop.md, "Later experiments"). Zero without a
    goal position (image-only goal)."""
    if reduce not in GOAL_COSTS:
        raise ValueError(f"reduce={reduce!r} is invalid: expected one of {', '.join(GOAL_COSTS)}")
    if goal_xy is None:
        return poses.new_zeros(poses.shape[0])
    if reduce == "reach":
        return goal_reach_cost(poses, goal_xy)
    if reduce == "final":
        return torch.linalg.vector_norm(poses[:, -1, :2] - goal_xy.to(poses), dim=-1)
    return torch.linalg.vector_norm(poses[:, :, :2] - goal_xy.to(poses), dim=-1).amin(dim=1)


def goal_reach_cost(poses: torch.Tensor, goal_xy: torch.Tensor, turn_radius: float = TURN_RADIUS) -> torch.Tensor:
    """C_geo, heading-aware (``reduce="reach"``): min_t [d_t + min(d_t, R) |alpha_t|], d_t the
    distance from pose t to the goal and alpha_t the angle between its heading and the goal's
    bearing -- roughly the arc a unicycle turning at radius R still drives to the goal from pose t.

    The paper's ||p_T - g|| barely sees heading while the goal is far: 0.3 m of lateral offset
    5.6 m short of the goal adds 8 mm, so a plan that drifts off the goal's bearing costs
    nothing until the robot is too close to turn. The heading term charges it now (0.3 rad ~ 15 cm);
    min(d, R) fades it out at the goal, where the bearing is undefined, and the minimum over t
    rewards passing through the goal (success is reaching it, not ending a plan on it).
    poses (B, T, 3), goal (2,) -> (B,)."""
    delta = goal_xy.to(poses) - poses[..., :2]  # (B, T, 2)
    d = torch.linalg.vector_norm(delta, dim=-1)  # (B, T)
    bearing = torch.atan2(delta[..., 1], delta[..., 0])
    alpha = torch.remainder(bearing - poses[..., 2] + torch.pi, 2 * torch.pi) - torch.pi
    return (d + d.clamp_max(turn_radius) * alpha.abs()).amin(dim=1)


def visual_goal_cost(pred_latents: torch.Tensor, goal_latent: torch.Tensor | None, visible: bool) -> torch.Tensor:
    """C_img^(t): MSE of each step's predicted latent to the goal latent, only if the goal is
    visible (Table goal_visibility_ablation). pred (B, T, C, h, w), goal (C, h, w) -> (B, T)."""
    B, T = pred_latents.shape[:2]
    if goal_latent is None or not visible:
        return pred_latents.new_zeros(B, T)
    return (pred_latents - goal_latent.to(pred_latents)).pow(2).flatten(2).mean(-1)


def prior_nll(prior_logits: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
    """C_prior^(t): -log p_prior(c_t), the chosen code's NLL under the unconditional prior's
    logits. prior_logits (1 or B, T, V), codes (B, T) -> (B, T)."""
    logp = torch.log_softmax(prior_logits.float(), dim=-1).expand(codes.shape[0], -1, -1)
    return -logp.gather(-1, codes[..., None]).squeeze(-1)


# Floats per block of visual_entropy: a block and its two temporaries stay in a core's cache,
# where the whole (B, T, P, V) tensor (several MiB) would make three round trips through memory
# (hydra-bench's stages table shows the scoring share). At least two rows a block: torch splits
# a lone row's sum across threads, and the bits would then depend on the blocking.
_ENTROPY_BLOCK = 1 << 16


def visual_entropy(image_logits: torch.Tensor) -> torch.Tensor:
    """C_ent^(t): Shannon entropy (nats) of the visual code distribution, mean over the P slots.
    image_logits (B, T, P, V) -> (B, T). Every candidate, step and slot at once, in blocks of rows:
    each row's arithmetic is the same whatever block it is in, so the result is too."""
    flat = image_logits.float().reshape(-1, image_logits.shape[-1])  # (B*T*P, V)
    rows = _ENTROPY_BLOCK // flat.shape[1]
    rows = rows if rows >= 2 else flat.shape[0]  # huge V: one block
    neg = torch.empty(flat.shape[0], device=flat.device)  # sum_c p log p per row
    for i in range(0, flat.shape[0], rows):
        logp = torch.log_softmax(flat[i:i + rows], dim=-1)
        torch.sum(logp.exp().mul_(logp), dim=-1, out=neg[i:i + rows])
    return -neg.reshape(image_logits.shape[:-1]).mean(-1)


def visual_quantisation_error(image_error: torch.Tensor) -> torch.Tensor:
    """C_vq^(t): cosine quantisation error of the visual intents, mean over slots.
    (B, T, P) -> (B, T)."""
    return image_error.float().mean(-1)


def spread(term: torch.Tensor, floor: float) -> torch.Tensor:
    """max(std_b C, floor) of one candidate set's term (B,) (population std; the floor for B = 1)."""
    return term.std(correction=0).clamp_min(floor) if term.numel() > 1 else term.new_tensor(floor)


def _discounted_terms(c_img, c_prior, c_ent, c_vq, gamma: float) -> dict[str, torch.Tensor]:
    """sum_t gamma^t C_k^(t) of each non-geometric term: (B, T) -> (B,)."""
    g = discount(gamma, c_img.shape[1], c_img.device)
    return {"img": (g * c_img).sum(-1).float(), "prior": (g * c_prior).sum(-1).float(),
            "ent": (g * c_ent).sum(-1).float(), "vq": (g * c_vq).sum(-1).float()}


def kpc_reference(*, c_geo: torch.Tensor, c_img: torch.Tensor, c_prior: torch.Tensor, c_ent: torch.Tensor,
                  c_vq: torch.Tensor, weights: KPCWeights) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """The normalisation of :func:`kpc_cost` taken from one candidate set (shapes as there):
    per term (offset min_b C_k, spread max(std_b C_k, floor_k)); "geo" gives s_geo.

    Scoring several candidate sets against one reference puts them on one scale: with each set
    normalised by its own min and spread, a set whose safety terms do not vary (DLP's iteration
    0, every candidate the prior's decode) pays no safety cost at all, and so beat every
    perturbed candidate that steered around an obstacle."""
    raw = _discounted_terms(c_img, c_prior, c_ent, c_vq, weights.gamma)
    ref = {"geo": (c_geo.float().min(), spread(c_geo.float(), NORMALISE_FLOORS["geo"]))}
    ref.update({k: (v.min(), spread(v, NORMALISE_FLOORS[k])) for k, v in raw.items()})
    return ref


def kpc_cost(*, c_geo: torch.Tensor, c_img: torch.Tensor, c_prior: torch.Tensor, c_ent: torch.Tensor,
             c_vq: torch.Tensor, weights: KPCWeights,
             reference: dict[str, tuple[torch.Tensor, torch.Tensor]] | None = None) -> dict[str, torch.Tensor]:
    """Eq. kpc: J = C_geo + sum_t gamma^t (l_img C_img + l_prior C_prior + l_ent C_ent + l_vq C_vq),
    each discounted sum normalised when ``weights.normalize`` (see :class:`KPCWeights`): by the
    B candidates' own min and spread, or by a fixed ``reference`` (:func:`kpc_reference`),
    C~_k = s_geo (C_k - offset_k) / spread_k.

    c_geo (B,); the others (B, T). Returns each weighted, discounted term per candidate (B,) and
    ``total``; the terms add up to the total.
    """
    raw = _discounted_terms(c_img, c_prior, c_ent, c_vq, weights.gamma)
    if weights.normalize:
        if reference is None:
            reference = kpc_reference(c_geo=c_geo, c_img=c_img, c_prior=c_prior, c_ent=c_ent, c_vq=c_vq,
                                      weights=weights)
        s_geo = reference["geo"][1]
        raw = {k: s_geo * (v - reference[k][0]) / reference[k][1] for k, v in raw.items()}
    terms = {"geo": c_geo.float(), **{k: getattr(weights, k) * v for k, v in raw.items()}}
    terms["total"] = terms["geo"] + terms["img"] + terms["prior"] + terms["ent"] + terms["vq"]
    return terms


def subgoal_tracking_cost(poses: torch.Tensor, subgoal: torch.Tensor) -> torch.Tensor:
    """Eq. subgoal: J_track = ||tau_T - g|| + 1/(2T) sum_t ||tau_t - g||. poses (B, T, 3) -> (B,)."""
    d = torch.linalg.vector_norm(poses[..., :2] - subgoal.to(poses), dim=-1)  # (B, T)
    return d[:, -1] + d.sum(-1) / (2 * d.shape[1])


def chamfer_path_cost(poses: torch.Tensor, path: torch.Tensor, progress_weight: float) -> torch.Tensor:
    """Eq. chamfer: truncated Chamfer distance to the reference path minus a progress reward.

    d_path = 1/|K| sum_{t in K} min_s ||tau_t - r_s|| - w_prog * argmin_s ||tau_T - r_s|| / (S - 1),
    K = {t : l_t <= L_R} the prefix whose arc length l_t stays within the path's length L_R
    (the first step is always kept). Nearest-point matching makes the cost blind to speed along
    the path. poses (B, T, 3), path (S, 2) -> (B,).
    """
    xy = poses[..., :2]
    ref = path.to(xy)
    S = ref.shape[0]
    steps = torch.linalg.vector_norm(torch.diff(xy, dim=1, prepend=torch.zeros_like(xy[:, :1])), dim=-1)
    arc = torch.cumsum(steps, dim=1)  # (B, T) l_t, from the origin
    L_ref = torch.linalg.vector_norm(torch.diff(ref, dim=0), dim=-1).sum() if S > 1 else ref.new_zeros(())
    keep = arc <= L_ref
    keep[:, 0] = True
    dist = torch.cdist(xy, ref[None].expand(xy.shape[0], -1, -1))  # (B, T, S)
    nearest = dist.min(-1).values  # (B, T)
    mean_near = (nearest * keep).sum(-1) / keep.sum(-1)
    reached = dist[:, -1].argmin(-1).float()  # (B,) index of the path point nearest tau_T
    progress = reached / max(S - 1, 1)
    return mean_near - progress_weight * progress


def corridor_excess(poses: torch.Tensor, path: torch.Tensor, half_width: float, steps: int) -> torch.Tensor:
    """Eq. corridor: how far a candidate's first ``steps`` poses leave the corridor of half-width
    w around the reference path,

        e = max_{t <= T_c} max(min_s ||tau_t - r_s|| - w, 0),

    r the path resampled densely from the robot on (:func:`~.subgoal.densify`: a robot off the
    path has the corridor of its way back onto it), T_c = ``steps``. poses (B, T, 3), path (S, 2)
    -> (B,) metres, 0 inside."""
    xy = poses[:, :steps, :2]  # (B, T_c, 2)
    nearest = torch.cdist(xy, path.to(xy)[None].expand(xy.shape[0], -1, -1)).amin(-1)  # (B, T_c)
    return (nearest - half_width).clamp_min(0).amax(-1)


def prior_deviation(poses: torch.Tensor, prior_poses: torch.Tensor) -> torch.Tensor:
    """1/T sum_t ||p_t - p_t^prior||: distance to the unconditional expert trajectory. (B, T, 3) -> (B,)."""
    return torch.linalg.vector_norm(poses[..., :2] - prior_poses[..., :2].to(poses), dim=-1).mean(-1)


def path_cost(d_path: torch.Tensor, deviation: torch.Tensor, omega: float) -> torch.Tensor:
    """Eq. pathcost: J_track = omega d_path + max(1 - omega, 0) * prior deviation.
    omega = 1 follows the path strictly, < 1 trusts the prior more, > 1 amplifies the path with
    the clamped prior term vanishing."""
    return omega * d_path + max(1.0 - omega, 0.0) * deviation
