"""The capacity model (hydra_server.benchmarking.capacity) on hand-computed cases: compute- vs
bandwidth-bound passes, batching raising throughput only where a pass is bandwidth- or
launch-bound, the open-loop queue (Kingman GI/D/1) and saturation reported as unbounded."""

from __future__ import annotations

import json
import math

import pytest

from hydra_server.benchmarking import capacity as C

# 10 TFLOP/s, 1000 GB/s, at 100 % and no launch cost: easy arithmetic.
DEV = C.Device("test", tflops=10.0, gbps=1000.0, compute_efficiency=1.0, bandwidth_efficiency=1.0, launch_us=0.0)
COMPUTE = C.Pass("compute", flops=1e12, weight_bytes=1e9, act_bytes=0.0)  # 0.1 s of FLOPs, 1 ms of bytes
MEMORY = C.Pass("memory", flops=1e9, weight_bytes=1e9, act_bytes=0.0)  # 0.1 ms of FLOPs, 1 ms of bytes


def test_pass_time_is_the_larger_of_compute_and_bandwidth():
    assert C.pass_time(COMPUTE, DEV) == pytest.approx(0.1)
    assert C.pass_time(MEMORY, DEV) == pytest.approx(1e-3)
    # Efficiencies divide the peaks: half the rate doubles a compute-bound pass.
    half = C.Device("half", 10.0, 1000.0, compute_efficiency=0.5, bandwidth_efficiency=1.0, launch_us=0.0)
    assert C.pass_time(COMPUTE, half) == pytest.approx(0.2)
    # Launches add k * tau; a calibrated kappa divides the roofline part only.
    launched = C.Device("l", 10.0, 1000.0, 1.0, 1.0, launch_us=10.0)
    assert C.pass_time(C.Pass("k", 1e9, 1e9, 0.0, kernels=100), launched) == pytest.approx(1e-3 + 1e-3)
    assert C.pass_time(C.Pass("c", 1e12, 0, 0, kappa=0.25), DEV) == pytest.approx(0.4)


def test_batch_reads_weights_once_and_multiplies_flops():
    # Bandwidth-bound: 4 robots' FLOPs (0.4 ms) still hide under the one weight read (1 ms).
    assert C.pass_time(MEMORY, DEV, 4) == pytest.approx(1e-3)
    # Past the crossover (b = 10) the pass turns compute-bound and grows with b.
    assert C.pass_time(MEMORY, DEV, 20) == pytest.approx(2e-3)
    # Activations per robot do grow with the batch.
    assert C.pass_time(C.Pass("a", 0, 1e9, 1e9), DEV, 3) == pytest.approx(4e-3)
    # E2: passes times their count plus the unbatched per-plan work b * f.
    assert C.batch_time([MEMORY, C.Pass("c", 1e12, 0, 0, count=2)], DEV, 2, fixed_s=0.01) == pytest.approx(
        1e-3 + 2 * 0.2 + 0.02)


def test_batching_raises_closed_loop_throughput_only_where_a_pass_is_not_compute_bound():
    off = C.closed_loop([MEMORY], DEV, 4, batch_max=1)
    on = C.closed_loop([MEMORY], DEV, 4, batch_max=4)
    # Four robots back to back form two cohorts of two: batches of 2, each robot waits two batches.
    assert off["plans_per_s"] == pytest.approx(1000.0) and on["plans_per_s"] == pytest.approx(2000.0)
    assert off["latency_s_p95"] == pytest.approx(4e-3) and on["latency_s_p95"] == pytest.approx(2e-3)
    # Compute-bound: a batch of 4 takes 4x as long; no gain (and every robot waits for the batch).
    assert C.closed_loop([COMPUTE], DEV, 4, 4)["plans_per_s"] == pytest.approx(
        C.closed_loop([COMPUTE], DEV, 4, 1)["plans_per_s"]) == pytest.approx(10.0)
    # Batches are half the robots (two cohorts), at most B_max.
    assert [C.closed_loop([MEMORY], DEV, R, 8)["batch"] for R in (1, 2, 3, 4, 8, 16, 32)] == [1, 1, 2, 2, 4, 8, 8]
    # One robot pays the time off the worker too: X = 1 / (T + o); two keep the worker busy.
    one = C.closed_loop([COMPUTE], DEV, 1, 1, overhead_s=0.05)
    assert one["plans_per_s"] == pytest.approx(1 / 0.15) and one["latency_s_p95"] == pytest.approx(0.15)
    assert C.closed_loop([COMPUTE], DEV, 2, 1, overhead_s=0.05)["plans_per_s"] == pytest.approx(10.0)


def test_kingman_wait():
    # ca^2 = 1 is M/D/1: E[Wq] = rho T / (2 (1 - rho)) = 0.5; p95 = E/rho * ln(rho / 0.05) = ln 10.
    assert C.kingman_p95_wait(0.5, 1.0, 1.0) == pytest.approx(math.log(10))
    assert C.kingman_p95_wait(0.5, 0.0, 1.0) == 0.0  # periodic arrivals, deterministic service: no wait
    assert C.kingman_p95_wait(0.04, 1.0, 1.0) == 0.0  # under 5 % of arrivals wait at all
    assert C.kingman_p95_wait(1.0, 1.0, 1.0) == math.inf


def test_open_loop_saturation_and_latency():
    # T = 0.1 s unbatched: capacity 10 plans/s; 4 Hz per robot.
    one = C.open_loop([COMPUTE], DEV, 1)
    assert one["utilisation"] == pytest.approx(0.4) and one["latency_s_p95"] == pytest.approx(0.1)  # never waits
    two = C.open_loop([COMPUTE], DEV, 2)
    # rho 0.8, ca^2 = 1/2: E[Wq] = 0.8/0.2 * 0.25 * 0.1 = 0.1; Wq95 = 0.1/0.8 * ln 16.
    assert two["utilisation"] == pytest.approx(0.8) and not two["saturated"]
    assert two["latency_s_p95"] == pytest.approx(0.1 + 0.125 * math.log(16))
    three = C.open_loop([COMPUTE], DEV, 3)  # 12 plans/s offered > 10: the queue grows without bound
    assert three["saturated"] and three["latency_s_p95"] == math.inf and three["plans_per_s"] == pytest.approx(10)
    # Latency grows with R below saturation, and the fleet size is the last R within the budget.
    lat = [C.open_loop([C.Pass("c", 1e11, 0, 0)], DEV, R)["latency_s_p95"] for R in range(1, 27)]
    assert all(a <= b for a, b in zip(lat, lat[1:])) and lat[-1] == math.inf
    assert C.max_robots([COMPUTE], DEV, p95_budget_s=0.25) == 1  # R = 2's p95 is 0.447 s
    assert C.max_robots([COMPUTE], DEV, p95_budget_s=1.0) == 2


def test_open_loop_batching_fixed_point_and_capacity():
    # Bandwidth-bound 1 ms pass, 8 robots at 4 Hz, no window: b = 1 + 4 * 7 * 1 ms.
    b = C.batch_fixed_point([MEMORY], DEV, 8, 8)
    assert b == pytest.approx(1 + 4 * 7 * 1e-3)
    assert C.batch_fixed_point([MEMORY], DEV, 8, 1) == 1.0
    # A window holds the batch open: b = 1 + 4 * 7 * (w + T).
    assert C.batch_fixed_point([MEMORY], DEV, 8, 8, window_s=0.01) == pytest.approx(1 + 28 * 0.011)
    # Capacity with batching: B_max / T(B_max) (8 robots in one 1 ms pass) against 1 / T unbatched.
    assert C.open_loop([MEMORY], DEV, 8, 8)["capacity_per_s"] == pytest.approx(8000.0)
    assert C.open_loop([MEMORY], DEV, 8, 1)["capacity_per_s"] == pytest.approx(1000.0)
    # A launch-bound model saturates unbatched where batching still serves the fleet.
    slow = C.Pass("launches", 0, 0, 0, kernels=10_000)  # 0.1 s of launches per pass at 10 us
    dev = C.Device("l", 10.0, 1000.0, 1.0, 1.0, launch_us=10.0)
    assert C.open_loop([slow], dev, 4, 1)["saturated"]
    on = C.open_loop([slow], dev, 4, 4)
    assert not on["saturated"] and math.isfinite(on["latency_s_p95"])


def test_plan_passes_use_the_roofline_flop_count_and_calibrate_to_measured_stages():
    from hydra_server.benchmarking.flops import dlp_plan_flops
    from hydra_server.model.config import get_preset

    c = get_preset("tiny")
    passes = C.plan_passes(c, iterations=3, candidates=6, horizon=c.horizon, precision="fp32")
    by = {p.name: p for p in passes}
    assert [p.name for p in passes] == ["vae_encode", "history_encode", "prior_decode", "search", "flow_decode"]
    an = dlp_plan_flops(c, iterations=3, candidates=6, horizon=c.horizon, image_goal=True,
                        vae_flops=by["vae_encode"].flops)
    # Every FLOP of hydra-bench's analytic plan count, in exactly one pass (flow decode apart).
    assert sum(p.count * p.flops for p in passes if p.name != "flow_decode") == pytest.approx(an["total"])
    assert by["search"].count == 2 and all(p.weight_bytes > 0 and p.act_bytes > 0 for p in passes)
    # Executed as scored (the default): no flow decode pass; execute="flow" adds it once.
    assert by["flow_decode"].count == 0 and by["flow_decode"].flops > 0
    assert C.plan_passes(c, candidates=6, precision="fp32", flow_decode=True)[-1].count == 1
    # Calibration: each pass's time at b = 1 is the measured stage, the rest of the plan is f.
    ms = {"vae_encode": 4.0, "history_encode": 2.0, "prior_decode": 1.0, "flow_decode": 0.0}
    stages = {k: {"ms": v} for k, v in ms.items()}
    stages["search"] = {"ms": 25.0, "decoder_ms": 20.0}
    stages["total"] = {"ms": 40.0}
    cal, fixed = C.calibrate(passes, DEV, stages)
    times = {p.name: p.count * C.pass_time(p, DEV) * 1e3 for p in cal}
    assert times == pytest.approx({**ms, "search": 20.0})
    assert fixed == pytest.approx((40.0 - 27.0) / 1e3)
    assert C.batch_time(cal, DEV, 1, fixed) == pytest.approx(0.040)


def test_cli_device_presets(tmp_path, capsys):
    out = tmp_path / "cap.json"
    from hydra_server.benchmarking.cli import main

    assert main(["--capacity", "--preset", "tiny", "--device-preset", "h100", "--robots", "1,4",
                 "--batch-max-robots", "1,4", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert [(r["robots"], r["batch_max_robots"]) for r in rep["rows"]] == [(1, 1), (4, 1), (1, 4), (4, 4)]
    assert rep["device"]["tflops"] == 989.0 and rep["max_robots"]["1"] >= 1
    assert "a prediction" in capsys.readouterr().out
    # Flags over a preset; an L4 serves fewer paper-preset robots than an H100.
    fleets = {}
    for dev in ("l4", "h100"):
        C.main(["--preset", "paper", "--device-preset", dev, "--batch-max-robots", "1", "--json", str(out)])
        fleets[dev] = json.loads(out.read_text())["max_robots"]["1"]
    assert fleets["l4"] < fleets["h100"]
    with pytest.raises(SystemExit):
        C.main(["--preset", "tiny"])  # no device


def test_cli_measures_this_machine_and_prints_the_measurement_beside(tmp_path, capsys):
    torch = pytest.importorskip("torch")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    fleet = tmp_path / "fleet.json"
    fleet.write_text(json.dumps({"concurrency": [
        {"robots": 1, "batch_max_robots": 1, "plans_per_s": 5.0, "latency_ms_p50": 200.0, "latency_ms_p95": 210.0,
         "mean_batch_robots": None},
        {"robots": 2, "batch_max_robots": 2, "plans_per_s": 6.0, "latency_ms_p50": 330.0, "latency_ms_p95": 350.0,
         "mean_batch_robots": 1.5}]}))
    out = tmp_path / "cap.json"
    try:
        assert C.main(["--preset", "tiny", "--precision", "fp32", "--measure", "--robots", "1,2",
                       "--batch-max-robots", "1,2", "--compare", str(fleet), "--json", str(out)]) == 0
    finally:
        torch.set_num_threads(threads)
    rep = json.loads(out.read_text())
    m = rep["measured"]
    assert m["matmul_gflops"] > 0 and m["bandwidth_gbps"] > 0 and m["stages_ms"]["total"] > 0
    # Calibrated: the predicted unbatched plan is the probed plan (passes + fixed work).
    assert rep["plan_ms"] == pytest.approx(m["stages_ms"]["total"], rel=0.02)
    assert all(p["kappa"] > 0 for p in rep["passes"]) and rep["compare"][1]["mean_batch_robots"] == 1.5
    text = capsys.readouterr().out
    assert "meas plans/s" in text and "1.50" in text
