"""ACT temporal ensembling (hydra_client.blending) on synthetic chunks; no server, no torch use."""
import math

import numpy as np
import pytest

from hydra_client import Chunk, ChunkBlender, ensemble
from hydra_client.blending import DEFAULT_M
from hydra_client.messages import Plan

DT = 0.25
H = 12


def chunk(stamp, actions=None, h=H, dt=DT, valid_until=None, value=None):
    if actions is None:
        # Distinct per step and per chunk: step k of a chunk stamped s is (s + k, -(s + k)).
        k = np.arange(h, dtype=np.float64)
        base = stamp if value is None else value
        actions = np.stack([base + k, -(base + k)], axis=1)
    return Chunk(actions=actions, stamp=stamp, dt=dt, valid_until=stamp + h * dt if valid_until is None else valid_until)


def test_single_chunk_returns_its_own_action_at_every_step():
    c = chunk(10.0)
    for k in range(H):
        for frac in (0.0, 0.3, 0.999):
            tau = 10.0 + (k + frac) * DT
            np.testing.assert_allclose(ensemble([c], tau, m=0.7), c.actions[k])
    # exact step boundaries despite float rounding, e.g. (0.35 - 0.1) / 0.25 = 0.999...
    c2 = chunk(0.1)
    np.testing.assert_allclose(ensemble([c2], 0.35), c2.actions[1])


def test_before_stamp_and_at_or_after_valid_until_nothing_contributes():
    c = chunk(10.0)
    assert ensemble([c], 9.99) is None
    assert ensemble([c], 10.0 + H * DT) is None  # valid_until itself is already expired
    assert ensemble([c], 10.0 + H * DT - 1e-6) is not None
    assert ensemble([], 10.0) is None


@pytest.mark.parametrize("m", [0.01, 0.5, 0.0, -0.5, -2.0])
def test_two_overlapping_chunks_give_act_weighted_mean_oldest_first(m):
    old, new = chunk(0.0, value=1.0), chunk(0.5, value=5.0)
    tau = 0.5 + 1.2 * DT  # = 0.8 s: old (stamp 0) at step 3, new (stamp 0.5) at step 1
    a_old, a_new = old.actions[3], new.actions[1]
    w0, w1 = math.exp(-m * 0), math.exp(-m * 1)  # i = 0 is the OLDEST chunk
    expected = (w0 * a_old + w1 * a_new) / (w0 + w1)
    np.testing.assert_allclose(ensemble([old, new], tau, m), expected)
    np.testing.assert_allclose(ensemble([new, old], tau, m), expected)  # order given does not matter


def test_sign_of_m_favours_older_or_newer():
    old = Chunk(np.full((H, 2), 0.0), 0.0, DT, 0.0 + H * DT)
    new = Chunk(np.full((H, 2), 1.0), 0.25, DT, 0.25 + H * DT)
    assert ensemble([old, new], 0.3, m=1.0)[0] < 0.5   # m > 0: older chunk dominates (smooth)
    assert ensemble([old, new], 0.3, m=-1.0)[0] > 0.5  # m < 0: newer chunk dominates (reactive)
    assert ensemble([old, new], 0.3, m=0.0)[0] == pytest.approx(0.5)
    assert DEFAULT_M < 0  # the default favours newer plans (module docstring explains why)


def test_weights_follow_oldest_first_index_for_many_chunks():
    m = 0.3
    chunks = [Chunk(np.full((H, 2), float(j)), 0.25 * j, DT, 0.25 * j + H * DT) for j in range(5)]
    tau = 1.1
    w = np.exp(-m * np.arange(5))
    expected = (w * np.arange(5)).sum() / w.sum()
    out = ensemble(chunks[::-1], tau, m)
    assert out[0] == pytest.approx(expected) and out[1] == pytest.approx(expected)


def test_expired_chunks_never_contribute():
    expired = Chunk(np.full((H, 2), 100.0), 0.0, DT, 0.0 + H * DT)
    fresh = Chunk(np.full((H, 2), 1.0), 2.0, DT, 2.0 + H * DT)
    for tau in (3.0, 3.5, 4.9):
        np.testing.assert_allclose(ensemble([expired, fresh], tau, m=5.0), [1.0, 1.0])
    # A server-shortened valid_until counts too, even when steps remain in the chunk.
    short = Chunk(np.full((H, 2), 100.0), 2.0, DT, 2.5)
    np.testing.assert_allclose(ensemble([short, fresh], 2.6, m=-1.0), [1.0, 1.0])
    # valid_until beyond stamp + h*dt is clamped: no step past the chunk's end.
    long = Chunk(np.full((H, 2), 100.0), 0.0, DT, 99.0)
    assert long.valid_until == pytest.approx(H * DT)
    assert ensemble([long], H * DT + 0.01) is None


def test_alignment_uses_robot_clock_stamps_only():
    # The same chunks on a robot clock shifted by a large offset blend identically: only stamp
    # differences relative to tau matter, never a server or wall clock.
    a = [chunk(0.0, value=1.0), chunk(0.75, value=3.0), chunk(1.0, value=7.0)]
    offset = 1.7e9
    b = [Chunk(c.actions, c.stamp + offset, c.dt, c.valid_until + offset) for c in a]
    for tau in (1.0, 1.3, 2.0, 2.9):
        np.testing.assert_allclose(ensemble(a, tau, 0.4), ensemble(b, tau + offset, 0.4), atol=1e-6)


def test_plans_are_accepted_and_mapped_by_observation_stamp():
    actions = np.arange(2 * H, dtype=np.float32).reshape(H, 2)
    p = Plan(actions=actions, poses=np.zeros((H, 3), np.float32), dt=DT, observation_stamp=5.0,
             valid_until=5.0 + H * DT)
    np.testing.assert_allclose(ensemble([p], 5.0 + 3.5 * DT), actions[3])
    np.testing.assert_allclose(p.action_at(5.0 + 3.5 * DT), actions[3])
    assert p.action_at(5.0 + H * DT) is None


def test_blender_evicts_oldest_beyond_bound():
    b = ChunkBlender(m=0.0, max_chunks=3)
    for j in range(6):
        b.add(Chunk(np.full((H, 2), float(j)), 0.1 * j, DT, 0.1 * j + H * DT))
    assert len(b) == 3
    assert [c.stamp for c in b.chunks] == pytest.approx([0.3, 0.4, 0.5])
    np.testing.assert_allclose(b.command(0.55), [4.0, 4.0])  # mean of 3, 4, 5 only
    # Adding an older chunk than all kept ones evicts that one (oldest by stamp), not a newer one.
    b.add(Chunk(np.full((H, 2), -50.0), 0.0, DT, H * DT))
    assert [c.stamp for c in b.chunks] == pytest.approx([0.3, 0.4, 0.5])


def test_blender_same_stamp_replaces_and_prunes_expired():
    b = ChunkBlender(m=0.0, max_chunks=8)
    b.add(Chunk(np.full((H, 2), 1.0), 1.0, DT, 1.0 + H * DT))
    b.add(Chunk(np.full((H, 2), 3.0), 1.0, DT, 1.0 + H * DT))  # replan from the same observation
    assert len(b) == 1
    np.testing.assert_allclose(b.command(1.1), [3.0, 3.0])
    assert b.command(1.0 + H * DT) is None
    assert len(b) == 0  # pruned


def test_bad_chunks_are_rejected_naming_the_argument():
    with pytest.raises(ValueError, match="actions"):
        Chunk(np.zeros((H, 3)), 0.0, DT, 1.0)
    with pytest.raises(ValueError, match="dt"):
        Chunk(np.zeros((H, 2)), 0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="max_chunks"):
        ChunkBlender(max_chunks=0)
    with pytest.raises(ValueError, match="m"):
        ensemble([], 0.0, m=float("nan"))
