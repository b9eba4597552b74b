"""hydra-bench's harness: the quick run end to end, and the analytic FLOP count against
FlopCounterMode (with the CPU attention formulas) on the model's own calls."""

from __future__ import annotations

import json
import math

import pytest

torch = pytest.importorskip("torch")

from hydra_server.benchmarking import flops as F  # noqa: E402
from hydra_server.benchmarking.call_timing import ModelProbe, dlp_stages  # noqa: E402
from hydra_server.benchmarking.decoder_ceiling import decoder_ceiling  # noqa: E402
from hydra_server.planning.frame_latents import batch_invariant  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    # One intra-op thread: on 2 shared cores more threads only contend (tens of times slower).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _model(preset):
    from hydra_server.model import HydraModel, get_preset

    torch.manual_seed(0)
    return HydraModel(get_preset(preset)).eval()


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory, one_thread):
    from hydra_server.benchmarking.cli import main

    out = tmp_path_factory.mktemp("bench") / "bench.json"
    assert main(["--preset", "tiny", "--quick", "--threads", "1", "--no-tune-malloc", "--json", str(out)]) == 0
    return json.loads(out.read_text())


def test_quick_run_reports_every_section(quick_report):
    rep = quick_report
    assert rep["precision"] == "fp32" and not rep["autocast"]  # the reference unless asked
    for key in ("dlp_cem_ratio", "dlp_mppi_ratio", "roofline_ratio", "grpc_overhead_ms_p50", "plan_time_ms_p50",
                "stages", "sweep", "roofline", "grpc", "concurrency", "client"):
        assert key in rep, key
    assert set(rep["plan_time_ms_p50"]) == {"dlp", "cem", "mppi"}
    assert all(v > 0 for v in rep["plan_time_ms_p50"].values())
    for key in ("dlp_cem_ratio", "dlp_mppi_ratio", "roofline_ratio"):
        assert math.isfinite(rep[key]) and rep[key] > 0, key
    assert math.isfinite(rep["grpc_overhead_ms_p50"])
    assert rep["grpc"]["in_process_ms_p50"] > 0 and rep["grpc"]["grpc_ms_p50"] > 0
    assert rep["grpc"]["iterations_done"] == [[3, 3]]  # both paths ran the whole search
    g = rep["grpc"]
    # Per call: the round trip minus work the in-process path also does, so less than the trip.
    assert all(0 < o < r for o, r in zip(g["overhead_per_call_ms"], g["grpc_ms"]))
    assert rep["grpc_overhead_ms_p50"] == g["overhead_per_call_ms_p50"]
    assert 0 < g["empty_rpc_ms_p50"] and 0 < g["empty_rpc_after_idle_ms_p50"]
    assert {k: 0 < v["after_idle_ms_p50"] for k, v in g["floors"].items()} == {"bare_grpc": True, "tcp": True}
    assert 0 < rep["roofline"]["decoder_ceiling"]["pass_ceiling_of_matmul"]


def test_quick_run_stages_cover_the_plan(quick_report):
    st = quick_report["stages"]
    for name in ("vae_encode", "history_encode", "prior_decode", "search"):
        assert st[name]["ms"] > 0, name
    assert st["flow_decode"]["ms"] == 0  # the winner is executed as scored: no flow decode
    assert len(st["search"]["iterations"]) == 3
    assert st["search"]["decoder_ms"] > 0 and st["search"]["scoring_ms"] > 0
    parts = sum(st[n]["ms"] for n in ("setup", "vae_encode", "history_encode", "prior_decode", "search",
                                      "flow_decode", "finish"))
    assert parts == pytest.approx(st["total"]["ms"], rel=1e-6)  # the stages tile the plan
    # Paired per plan: each plan's shares tile it too, and the matmul rate around each plan is kept.
    paired = st["paired"]
    assert len(paired["matmul_gflops"]) == st["repeats"] and all(g > 0 for g in paired["matmul_gflops"])
    stages = ("setup", "vae_encode", "history_encode", "prior_decode", "search", "flow_decode", "finish")
    for i in range(st["repeats"]):
        assert sum(paired["ms"][n][i] for n in stages) == pytest.approx(paired["ms"]["total"][i], rel=1e-6)
    assert set(paired["share"]) == {*stages, "search.decoder_ms", "search.scoring_ms"}
    assert all(0 <= v["min"] <= v["median"] <= v["max"] <= 1 for v in paired["share"].values())
    for name in ("vae_encode", "history_encode", "prior_decode", "search"):
        assert st[name]["pct_of_matmul_paired"]["median"] > 0, name
    assert st["search"]["decoder_pct_of_matmul_paired"]["median"] > 0
    # A window sliding one frame at a time with a frame cache: one frame encoded per plan.
    sv = st["vae_encode_steady"]
    assert sv["frames_encoded"] == [1] * st["repeats"] and sv["ms"] > 0 and sv["of_cold"] > 0


def test_quick_run_roofline_and_flop_crosscheck(quick_report):
    rf = quick_report["roofline"]
    for key in ("flops", "matmul_gflops", "roofline_ms"):
        assert rf[key] > 0, key
    # The analytic count against FlopCounterMode over the same plan's model calls.
    assert rf["flops"] == pytest.approx(rf["flops_counted"], rel=0.25)
    assert rf["flops_model"] == pytest.approx(rf["flops_counted_model"], rel=0.25)
    for name, c in rf["components"].items():
        assert c["analytic"] == pytest.approx(c["counted"], rel=0.25), name
    assert rf["roofline_ratio"] == pytest.approx(rf["plan_time_ms_p50"] / rf["roofline_ms"])
    # Paired: each plan against the matmul rate around it; the report's ratio is their median.
    pr = rf["paired"]
    r = pr["ratio"]
    assert r["n"] == quick_report["repeats"] == len(pr["ratios"]) and r["min"] <= r["q25"] <= r["median"]
    assert r["median"] <= r["q75"] <= r["max"] and quick_report["roofline_ratio"] == r["median"]
    for ratio, ms, g in zip(pr["ratios"], pr["plans_ms"], pr["matmuls_gflops"]):
        assert ratio == pytest.approx(ms / (rf["flops"] / (g * 1e9) * 1e3)) and g > 0
    # The search's decoder passes: two per iteration from 1 (Site 1's query, the rollouts' pass for the
    # image terms), one at iteration 0 (it reuses the prior's decode, then decodes its rollouts).
    se = quick_report["stages"]["search"]
    per_iter, first = rf["analytic"]["search_decoder_per_iteration"], rf["analytic"]["search_decoder_iteration0"]
    from hydra_server.model import get_preset

    c = get_preset(quick_report["preset"])
    B, h = quick_report["candidates"], quick_report["horizon"]
    # Site 1's pass is read for its pose logits only: it skips the visual codebook.
    assert first == F.decoder_pass_flops(c, B, h)["total"]
    assert per_iter == first + F.decoder_pass_flops(c, B, h, image=False)["total"] < 2 * first
    assert se["decoder_flops"] == per_iter * (len(se["iterations"]) - 1) + first


def test_quick_run_sweep_concurrency_client(quick_report):
    rep = quick_report
    rows = rep["sweep"]["rows"]
    assert {r["axis"] for r in rows} == {"candidates", "iterations", "horizon"}
    assert all(r["p50_ms"] > 0 for r in rows)
    assert all(r["horizon"] <= 4 for r in rows)  # capped at tiny's H
    conc = rep["concurrency"]
    assert [r["robots"] for r in conc] == [1, 2]
    for r in conc:
        assert r["plans_per_s"] > 0 and r["latency_ms_p50"] > 0 and r["latency_ms_p95"] >= r["latency_ms_p50"]
    assert rep["client"] and all(r["observation_build_us"] > 0 and r["request_bytes"] > 0 for r in rep["client"])
    # No batching asked for: one setting, and no batch sizes unless the server reports them.
    assert all(r["batch_max_robots"] == 1 for r in conc)


def test_concurrency_rows_once_per_batch_setting(tmp_path, one_thread, capsys):
    from hydra_server.benchmarking.cli import main

    out = tmp_path / "fleet.json"
    assert main(["--preset", "tiny", "--quick", "--threads", "1", "--no-tune-malloc", "--sections", "concurrency",
                 "--planners", "dlp", "--robots", "1,2", "--batch-max-robots", "2,R", "--batch-window-ms", "1",
                 "--json", str(out)]) == 0
    conc = json.loads(out.read_text())["concurrency"]
    # 2: one server with up to 2 plans per pass; R: a server per R with batch_max_robots = R.
    assert [(r["robots"], r["batch_max_robots"]) for r in conc] == [(1, 2), (2, 2), (1, 1), (2, 2)]
    assert all(r["batch_window_ms"] == 1 and r["plans_per_s"] > 0 for r in conc)
    for r in conc:  # the server's hydra_batch_robots where it has one, else None
        mb = r["mean_batch_robots"]
        assert mb is None or 1 <= mb <= r["batch_max_robots"]
    assert "mean batch" in capsys.readouterr().out
    for bad in ("0", "2,x", ""):
        with pytest.raises(SystemExit):
            main(["--batch-max-robots", bad])
    with pytest.raises(SystemExit):
        main(["--batch-max-robots", "2", "--batch-window-ms", "-1"])


def test_batch_robots_reads_the_servers_histogram_when_it_has_one():
    from types import SimpleNamespace

    from prometheus_client import CollectorRegistry, Histogram

    from hydra_server.benchmarking.serving import BATCH_METRIC, batch_robots

    reg = CollectorRegistry()
    srv = SimpleNamespace(server=SimpleNamespace(metrics=SimpleNamespace(registry=reg)))
    assert batch_robots(srv) is None  # no batching worker: no batch size to report
    h = Histogram(BATCH_METRIC, "robots per model pass", ("rpc",), registry=reg)
    for rpc, n in (("Plan", 4), ("Plan", 2), ("Drive", 3)):
        h.labels(rpc).observe(n)
    assert batch_robots(srv) == (9.0, 3.0)  # summed over label sets


@pytest.mark.parametrize("preset,batch,h", [("tiny", 5, 3), ("small", 3, 2)])
def test_analytic_decoder_pass_equals_flop_counter(preset, batch, h):
    m = _model(preset)
    c = m.config
    with torch.inference_mode():
        lat = torch.randn(1, c.context_length, c.latent_channels, c.latent_size, c.latent_size)
        ctx = m.encode_history(lat, torch.zeros(1, c.context_length, 3), torch.zeros(1, c.context_length, 2))
        kv = m.memory_kv(ctx)
        q = m.intent_queries(poses=torch.randn(batch, h, 3))
        counted, _ = F.count_flops(m.decode_intents, kv, q)
        stock = torch.utils.flop_counter.FlopCounterMode(display=False)
        with stock:
            m.decode_intents(kv, q)
        enc, _ = F.count_flops(m.encode_history, lat, torch.zeros(1, c.context_length, 3),
                               torch.zeros(1, c.context_length, 2))
        kv_flops, _ = F.count_flops(m.memory_kv, ctx)
        flow, _ = F.count_flops(m.flow_decode_pose, torch.randn(1, h, c.code_dim))
        pose_only, _ = F.count_flops(lambda: m.decode_intents(kv, q, image=False))
    assert F.decoder_pass_flops(c, batch, h)["total"] == counted
    assert F.decoder_pass_flops(c, batch, h, image=False)["total"] == pose_only < counted
    assert stock.get_total_flops() <= counted  # the stock counter sees no CPU attention, never more
    # What the stock counter misses is exactly the attention products the ceiling times alone.
    assert counted - stock.get_total_flops() == F.attention_flops(c, batch, h)["total"]
    assert F.encoder_flops(c)["total"] == enc
    assert F.memory_kv_flops(c) == kv_flops
    assert F.pointwise_flow_flops(c, h, 3, c.pose_flow_depth, c.nfe_pose) == flow


def test_probe_restores_the_model_and_rejects_a_changed_call_pattern():
    from hydra_server.benchmarking.workloads import random_history
    from hydra_server.planning.dlp import DiscreteLatentPlanner, DLPConfig
    from hydra_server.planning.types import Goal

    m = _model("tiny")
    planner = DiscreteLatentPlanner(m, DLPConfig(iterations=2, candidates=4))
    history = random_history(m.config, "cpu", torch.Generator().manual_seed(0), images=True)
    with torch.inference_mode():
        assert batch_invariant(m, "cpu")  # checked once per VAE (hydra-server: at start-up)
    with ModelProbe(m) as probe:
        planner.plan(history, Goal(position=[3.0, 0.0]))
    assert not any(name in vars(m) for name in probe.methods)
    names = [c.name for c in probe.calls]
    # The prior's query, one per perturbed iteration (iteration 0 reuses the prior's decode), and one
    # per iteration for the image terms of the candidates' own rollouts.
    assert names.count("intent_queries") == 4 and names.count("decode_intents") == 4
    assert names.count("encode_images") == 1  # the history's frames in one batch (planning.frame_latents)
    with pytest.raises(RuntimeError, match="call pattern"):
        dlp_stages(probe.calls, probe.calls[0].t0, probe.calls[-1].t1, iterations=5)


def test_compile_flag_warms_the_dlp_shapes_before_timing(tmp_path, one_thread, capsys):
    from hydra_server.benchmarking.cli import main

    out = tmp_path / "bench.json"
    assert main(["--preset", "tiny", "--quick", "--threads", "1", "--no-tune-malloc", "--sections", "planners", "--planners", "dlp",
                 "--compile", "--json", str(out)]) == 0
    cp = json.loads(out.read_text())["compile"]
    if cp["failed"]:
        pytest.skip(f"no working torch.compile here: {cp['failed']}")
    assert cp["graphs"] == 2 and cp["warm_s"] > 0  # the prior pass and the candidates', compiled up front
    assert "intent decoder compiled" in capsys.readouterr().out


def test_precision_flag_runs_sections_and_roofline_in_bf16(tmp_path, one_thread):
    from hydra_server.benchmarking.cli import main

    out = tmp_path / "bench.json"
    assert main(["--preset", "tiny", "--quick", "--threads", "1", "--no-tune-malloc", "--sections",
                 "planners,roofline,grpc", "--planners", "dlp", "--precision", "bf16", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["precision"] == "bf16" and rep["autocast"] and rep["roofline"]["matmul"]["dtype"] == "bfloat16"
    assert rep["plan_time_ms_p50"]["dlp"] > 0 and math.isfinite(rep["grpc_overhead_ms_p50"])


def test_plans_are_paired_with_the_probes_around_them():
    from types import SimpleNamespace

    from hydra_server.benchmarking.paired import interleaved, spread

    rates = iter([100.0, 200.0, 50.0, 150.0])  # before plan 1, then after each plan
    probe = SimpleNamespace(device=torch.device("cpu"), gflops=lambda: next(rates))
    plans = []
    pairs = interleaved(lambda: plans.append(len(plans)) or len(plans), probe, repeats=3, warmup=2)
    assert len(plans) == 5 and [p.value for p in pairs] == [3, 4, 5]  # two untimed plans first
    assert [p.gflops for p in pairs] == [150.0, 125.0, 100.0]  # the mean of the probes on either side
    assert all(p.ms >= 0 and p.t1 >= p.t0 for p in pairs)
    assert spread([4.0, 1.0, 3.0, 2.0]) == {"median": 2.5, "q25": 1.75, "q75": 3.25, "min": 1.0, "max": 4.0, "n": 4}


def test_decoder_ceiling_is_the_pass_at_the_measured_attention_rate(one_thread):
    from hydra_server.model import get_preset

    c = get_preset("tiny")
    probe = F.MatmulProbe(n=128, repeats=1)
    dc = decoder_ceiling(c, 5, 3, probe, repeats=2, warmup=1)
    r, share = dc["attention_of_matmul"]["median"], dc["attention_share_of_pass_flops"]
    assert dc["attention_of_matmul"]["n"] == 2 and dc["head_dim"] == c.d_model // c.n_heads and r > 0
    assert share == F.attention_flops(c, 5, 3)["total"] / F.decoder_pass_flops(c, 5, 3)["total"] and 0 < share < 1
    # F / (F_a / r + F - F_a), in units of the matmul rate: 1 only if attention ran at the matmul rate.
    assert dc["pass_ceiling_of_matmul"] == pytest.approx(1 / (share / r + 1 - share))
    assert (dc["pass_ceiling_of_matmul"] < 1) == (r < 1)


def test_host_floors_time_a_bare_grpc_call_and_a_tcp_echo():
    from hydra_server.benchmarking.rpc_floor import bare_grpc_floor, tcp_floor

    for floor in (bare_grpc_floor(0.01, back_to_back=5, after_idle=2), tcp_floor(0.01, back_to_back=5, after_idle=2)):
        assert floor["gap_s"] == 0.01 and floor["after_idle_n"] == 2
        assert 0 < floor["back_to_back_ms_p50"] < 10_000 and 0 < floor["after_idle_ms_p50"] < 10_000
