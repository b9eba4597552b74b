"""benchmarks/gpu_check.py on the CPU: a reduced dry run writes a JSON with every section and a
markdown table; the global budget skips what does not fit, with a note. (The whole dry run,
``--device cpu --quick``, takes about a minute on 2 idle cores, more under load: marked slow.)"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parent.parent


def _gpu_check():
    spec = importlib.util.spec_from_file_location("gpu_check", ROOT / "benchmarks" / "gpu_check.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("gpu_check", mod)
    spec.loader.exec_module(mod)
    return mod


def _report(out: Path) -> dict:
    rep = json.loads((out / "gpu_check.json").read_text())
    assert tuple(rep) == _gpu_check().REPORT_KEYS
    assert (out / "gpu_check.md").read_text().startswith("# gpu_check: cpu")
    return rep


def test_module_imports_only_the_standard_library():
    src = (ROOT / "benchmarks" / "gpu_check.py").read_text()
    top = [line.split()[1].split(".")[0] for line in src.splitlines() if line.startswith(("import ", "from "))]
    assert set(top) <= {"__future__", "argparse", "json", "os", "platform", "re", "subprocess", "sys", "time",
                        "pathlib"}, top


def test_reduced_dry_run_reports_every_section(tmp_path):
    gc = _gpu_check()
    assert gc.main(["--device", "cpu", "--quick", "--out", str(tmp_path), "--steps", "bench,fleet",
                    "--precisions", "fp32", "--no-compile", "--robots", "1", "--threads", "1"]) == 0
    rep = _report(tmp_path)
    assert rep["meta"]["device"] == "cpu" and rep["meta"]["quick"] and rep["skipped"] == []
    [b] = rep["bench"]
    assert (b["preset"], b["precision"], b["compile"], b["rc"]) == ("tiny", "fp32", False, 0)
    assert b["dlp_ms_p50"] > 0 and b["matmul_tflops"] > 0 and b["stages_ms"]["total"] > 0
    fl = rep["fleet"]
    assert [r["rc"] for r in fl["runs"]] == [0, 0]
    assert [(r["robots"], r["batch_max_robots"]) for r in fl["rows"]] == [(1, 1), (1, 1)]
    assert all(r["plans_per_s"] > 0 for r in fl["rows"])
    assert "| tiny | fp32 | no |" in (tmp_path / "gpu_check.md").read_text()


def test_budget_skips_steps_with_a_note(tmp_path):
    gc = _gpu_check()
    assert gc.main(["--device", "cpu", "--quick", "--out", str(tmp_path), "--budget-s", "5"]) == 0
    rep = _report(tmp_path)
    assert rep["tests"] is None and rep["bench"] == [] and rep["fleet"] is None
    assert {s["step"] for s in rep["skipped"]} == {"tests", "bench tiny fp32", "bench tiny bf16",
                                                   "fleet batch_max_robots=1", "fleet batch_max_robots=R",
                                                   "bench tiny fp32 compile"}
    assert all("budget" in s["why"] for s in rep["skipped"])
    assert "skipped fleet batch_max_robots=R" in (tmp_path / "gpu_check.md").read_text()


def test_the_torchrun_training_run_needs_cuda(tmp_path):
    gc = _gpu_check()
    assert gc.main(["--device", "cpu", "--quick", "--out", str(tmp_path), "--steps", "train"]) == 0
    rep = _report(tmp_path)
    assert rep["train"] is None and rep["skipped"] == []
    assert any(n.startswith("train: the torchrun run needs CUDA") for n in rep["notes"])
    assert "## hydra-train under torchrun (1 GPU, tiny preset)\n\nnot run" in (tmp_path / "gpu_check.md").read_text()
    cmd = gc._train_cmd(tmp_path / "data", tmp_path / "x.safetensors", "cuda")
    run = cmd.index("torch.distributed.run")
    assert cmd[run + 1:run + 5] == ["--standalone", "--nproc-per-node", "1", "--no-python"]
    assert cmd[cmd.index("--preset") + 1] == "tiny" and cmd[cmd.index("--resume") + 1] == "auto"


@pytest.mark.slow
def test_full_cpu_dry_run(tmp_path):
    gc = _gpu_check()
    assert gc.main(["--device", "cpu", "--quick", "--out", str(tmp_path), "--threads", "1"]) == 0
    rep = _report(tmp_path)
    assert rep["tests"]["rc"] == 0 and rep["tests"]["counts"].get("skipped", 0) >= 1  # no CUDA: skipped
    assert len(rep["bench"]) == 3 and [r["rc"] for r in rep["fleet"]["runs"]] == [0, 0]
    assert [(r["robots"], r["batch_max_robots"]) for r in rep["fleet"]["rows"]] == [(1, 1), (2, 1), (1, 1), (2, 2)]
