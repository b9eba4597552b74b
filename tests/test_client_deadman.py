"""Deadman (hydra_client.deadman): bounded-deceleration stop on plan expiry or link loss."""
import math

import numpy as np
import pytest

from hydra_client import ChunkBlender, Chunk, Deadman

DT = 0.25
H = 12


def drive_ticks(dm, t0, rate_hz, seconds, command_fn, link_fn=lambda t: True):
    out = []
    n = int(round(seconds * rate_hz))
    for i in range(n + 1):
        t = t0 + i / rate_hz
        out.append((t, dm.step(t, command_fn(t), link_fn(t))))
    return out


@pytest.mark.parametrize("rate_hz", [10.0, 50.0, 200.0, 7.3])
@pytest.mark.parametrize("v0,w0", [(1.5, 0.0), (0.8, -1.2), (-0.6, 0.3), (0.2, 3.0)])
def test_ramps_to_zero_within_bound_with_bounded_deceleration(rate_hz, v0, w0):
    dm = Deadman(max_decel_v=1.0, max_decel_w=2.0, link_timeout=0.5)
    # Moving on a valid command until t = 1, then the plan disappears (None).
    trace = drive_ticks(dm, 0.0, rate_hz, 6.0, lambda t: (v0, w0) if t < 1.0 else None)
    last_valid_t = max(t for t, _ in trace if t < 1.0)
    bound = max(abs(v0) / 1.0, abs(w0) / 2.0)
    assert dm.stop_time_bound(v0, w0) == pytest.approx(bound)
    prev_t, (pv, pw) = trace[0]
    for t, (v, w) in trace[1:]:
        h = t - prev_t
        assert abs(v - pv) <= 1.0 * h + 1e-9, "linear deceleration bound exceeded"
        assert abs(w - pw) <= 2.0 * h + 1e-9, "angular deceleration bound exceeded"
        if t >= 1.0:
            assert abs(v) <= abs(pv) + 1e-12 and abs(w) <= abs(pw) + 1e-12  # never speeds up
            assert v * v0 >= 0 and w * w0 >= 0  # never reverses
        if t >= last_valid_t + bound - 1e-9:
            assert (v, w) == (0.0, 0.0), f"still moving {(v, w)} at {t - last_valid_t:.3f} s after the last plan"
        prev_t, pv, pw = t, v, w
    # The documented linear-speed bound: zero within |v|/max_decel_v (when w is the binding one it
    # is max of both).
    assert dm.stops == 1
    assert dm.stopping


def test_stop_keeps_curvature():
    dm = Deadman(1.0, 2.0)
    dm.step(0.0, (1.0, 0.5))
    for t in np.arange(0.05, 1.0, 0.05):
        v, w = dm.step(float(t), None)
        if v != 0.0:
            assert w / v == pytest.approx(0.5)  # stops along the arc it was driving


def test_never_returns_the_expired_plans_command():
    # A blender-fed loop: the chunk commands 1.0 m/s; once it expires, the deadman's output must be
    # strictly below the last sent command at every later tick (a pure ramp), never 1.0 again.
    blender = ChunkBlender(m=0.0)
    blender.add(Chunk(np.full((H, 2), [1.0, 0.0]), 0.0, DT, H * DT))
    dm = Deadman(max_decel_v=1.0)
    rate = 20.0
    sent = []
    for i in range(int(5 * rate)):
        t = i / rate
        sent.append((t, dm.step(t, blender.command(t))))
    expiry = H * DT
    after = [(t, v) for t, (v, _) in sent if t >= expiry]
    assert after and all(v < 1.0 for _, v in after)
    assert all(v == 0.0 for t, v in after if t >= expiry + 1.0 + 1e-9)
    # The first tick after expiry already decelerated (the ramp starts at the last valid tick).
    assert after[0][1] == pytest.approx(1.0 - (after[0][0] - (expiry - 1 / rate)))


def test_link_timeout_triggers_the_ramp_even_with_a_valid_plan():
    dm = Deadman(max_decel_v=1.0, link_timeout=0.5)
    last_msg = 0.0
    rate = 50.0
    stop_seen = None
    for i in range(int(3 * rate)):
        t = i / rate
        if t < 1.0:
            last_msg = t  # server messages flowing until t = 1
        v, _ = dm.step(t, (0.8, 0.0), dm.link_alive(t, last_msg))
        if t <= 1.45:
            assert v == pytest.approx(0.8)  # within link_timeout of the last message
        elif stop_seen is None and v < 0.8:
            stop_seen = t
        if t > 1.5 + 0.8 / 1.0 + 0.03:
            assert v == 0.0
    assert stop_seen is not None and stop_seen <= 1.5 + 2 / rate
    assert not dm.link_alive(0.0, None)


def test_recovery_when_a_fresh_plan_arrives():
    dm = Deadman(max_decel_v=1.0)
    dm.step(0.0, (1.0, 0.2))
    v, _ = dm.step(0.3, None)
    assert 0 < v < 1.0 and dm.stopping
    assert dm.step(0.4, (0.6, -0.1)) == (0.6, -0.1)  # a fresh valid command passes through
    assert not dm.stopping
    # and a second loss ramps again from the new last command
    v2, w2 = dm.step(0.5, None)
    assert v2 == pytest.approx(0.6 * (1 - 0.1 / 0.6)) and w2 == pytest.approx(-0.1 * (1 - 0.1 / 0.6))
    assert dm.stops == 2


def test_nothing_valid_from_the_start_is_zero_and_nonfinite_counts_as_missing():
    dm = Deadman()
    assert dm.step(0.0, None) == (0.0, 0.0)
    assert dm.step(0.1, (1.0, 0.0), link_ok=False) == (0.0, 0.0)
    assert dm.stops == 0
    dm.step(0.2, (1.0, 0.0))
    v, _ = dm.step(0.3, (float("nan"), 0.0))
    assert math.isfinite(v) and v < 1.0


def test_parameters_are_validated():
    for kw in ({"max_decel_v": 0}, {"max_decel_w": -1.0}, {"link_timeout": float("inf")}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            Deadman(**kw)
