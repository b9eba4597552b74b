"""benchmarks/bench_train_step.py on the tiny preset: every component gets a time, the direct
optimizer_step is timed, the compare table's baseline has ratio 1, bad overrides are refused with
one line naming the field, and the mirrored step computes exactly what compute_losses does."""

from __future__ import annotations

import copy
import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parent.parent
TINY = ["--preset", "tiny", "--warmup", "1", "--steps", "1", "--batch-size", "2", "--vae-batch-size", "2",
        "--profile-steps", "1", "--cache-frames", "1000", "--threads", "1"]


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_train_step", ROOT / "benchmarks" / "bench_train_step.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("bench_train_step", mod)
    spec.loader.exec_module(mod)
    return mod


def _positive(value) -> bool:
    return value is not None and math.isfinite(value) and value > 0


def test_tiny_run_times_every_component(bench, tmp_path, capsys):
    out = tmp_path / "report.json"
    assert bench.main([*TINY, "--compare", "visual_flow_depth=2", "--rounds", "1", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    text = capsys.readouterr().out
    assert "| component | forward ms | backward ms | total ms | share |" in text

    model = rep["model"]
    rows = {r["component"]: r for r in model["rows"]}
    assert list(rows) == [bench.FETCH, *bench.MODEL_FORWARD, bench.ACCUMULATE, bench.ENGINE, bench.CLIP,
                          bench.ADAMW, bench.BETWEEN]
    assert all(_positive(r["total_ms"]) for r in rows.values()), rows
    for name in bench.MODEL_FORWARD:
        assert _positive(rows[name]["forward_ms"]), name
        if name != "inputs (masks, targets)":  # the targets need no gradient
            assert _positive(rows[name]["backward_ms"]), name
    assert _positive(model["optimizer_step_ms"]) and _positive(model["samples_per_s"])
    assert model["sum_ms"] == pytest.approx(sum(r["total_ms"] for r in rows.values()))

    vae = rep["vae"]
    assert [r["component"] for r in vae["rows"]] == [*bench.VAE_FORWARD, bench.ACCUMULATE, bench.ENGINE, bench.CLIP,
                                                     bench.ADAMW, bench.BETWEEN]
    assert all(_positive(r["total_ms"]) for r in vae["rows"])
    assert all(_positive(r["backward_ms"]) for r in vae["rows"][1:4])
    assert _positive(vae["fit_vae_ms_per_step"])

    base, variant = rep["compare"]
    assert (base["config"], variant["config"]) == ("tiny (baseline)", "visual_flow_depth=2")
    assert base["ratio"] == 1.0 and _positive(variant["ratio"]) and _positive(base["step_ms"])
    assert variant["trainable_params"] > base["trainable_params"]
    assert "| tiny (baseline) |" in text


@pytest.mark.parametrize("args, field", [
    (["--override", "no_such_field=1"], "no_such_field"),
    (["--override", "patch_size=two"], "patch_size"),
    (["--override", "patch_size=3"], "patch_size"),  # parses, but HydraConfig refuses it
    (["--override", "name=x"], "name"),  # comes with the preset
    (["--override", "patch_size"], "--override"),  # no '='
    (["--compare", "context_length=0"], "context_length"),
    (["--cache-frames", "5"], "--cache-frames"),  # shorter than one window
])
def test_bad_override_or_option_exits_2_with_one_line(bench, capsys, args, field):
    assert bench.main(["--preset", "tiny", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and field in err[0], err


def test_overrides_use_the_shared_parser(bench):
    # hydra_server.model.config.parse_overrides (tests/test_config.py); hydra-train --set uses it too.
    from hydra_server.model.config import parse_overrides

    assert bench.parse_overrides is parse_overrides


def test_mirrored_step_computes_what_compute_losses_does(bench):
    from hydra_server.training.objective import compute_losses

    cfg = bench.get_preset("tiny")
    rig = bench.build_rig(cfg, bench.synthetic_trajectories(1000, cfg.dt), 3, "fp32")
    batch = rig.fetch()
    twin = copy.deepcopy(rig.model)
    rig.model.train()
    twin.train()
    torch.manual_seed(5)  # dead-code restarts draw from the global generator
    want = compute_losses(rig.model, batch, generator=torch.Generator().manual_seed(7))
    torch.manual_seed(5)
    got = bench.mirrored_losses(twin, batch, torch.Generator().manual_seed(7), bench.Parts())
    assert set(got) <= set(want) and "loss" in got
    for key in got:
        torch.testing.assert_close(got[key], want[key], rtol=0, atol=0, msg=key)
    for (name, a), (_, b) in zip(rig.model.named_buffers(), twin.named_buffers()):  # EMA codebook updates
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)
    want["loss"].backward()
    got["loss"].backward()
    for (name, a), (_, b) in zip(rig.model.named_parameters(), twin.named_parameters()):
        if a.grad is not None or b.grad is not None:
            torch.testing.assert_close(a.grad, b.grad, msg=name)
