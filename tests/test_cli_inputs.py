"""Every console script, run as a user runs it (a subprocess of its pyproject entry point), given
bad input: a missing file, a directory where a file is expected, a numeric flag that is inf, nan
or negative. Each must exit 2 with one error line on stderr naming the flag or the file, and no
traceback; and every numeric flag of every command refuses inf, nan and negative values."""

import argparse
import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")
pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]

# Parsers of the commands whose flags are checked here (hydra-replay's numeric flags are
# validated by its own options checks, after parsing).
PARSERS = {
    "hydra-server": ("hydra_server.serving.cli", "_parser"),
    "hydra-train": ("hydra_server.training.cli", "build_parser"),
    "hydra-data": ("hydra_server.training.data_cli", "build_parser"),
    "hydra-bench": ("hydra_server.benchmarking.cli", "build_parser"),
    "hydra-bench --capacity": ("hydra_server.benchmarking.capacity", "build_parser"),
    "hydra-sim": ("hydra_sim.cli", "_parser"),
    "hydra-demo": ("hydra_sim.demo", "build_parser"),
    "hydra-model-info": ("hydra_server.diagnostics.cli", "build_parser"),
    "hydra-export-onnx": ("hydra_server.model.onnx_runtime", "build_parser"),
    "hydra-convert": None,  # no numeric flags
}
# Checked after parsing, with the flags it switches on (hydra_sim.cli._perturbation).
CHECKED_LATER = {("hydra-sim", "--perturb-rate")}


def _typed_options(parser: argparse.ArgumentParser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _typed_options(sub)
        elif action.type not in (None, str) and action.option_strings:
            yield action.option_strings[0], action.type


def test_every_console_script_runs_inside_run_command():
    assert set(SCRIPTS) == {name for name in PARSERS if " " not in name} | {"hydra-replay"}
    for name, target in SCRIPTS.items():
        module, _, function = target.partition(":")
        assert function == "cli", f"{name} = {target}: expected the run_command wrapper, cli"
        assert callable(getattr(importlib.import_module(module), function))


@pytest.mark.parametrize("command", [c for c, p in PARSERS.items() if p])
def test_every_numeric_flag_is_finite_and_in_range(command):
    module, function = PARSERS[command]
    options = list(_typed_options(getattr(importlib.import_module(module), function)()))
    assert options, command
    for flag, parse in options:
        if (command, flag) in CHECKED_LATER:
            continue
        for text in ("inf", "-inf", "nan", "-1", "1e999"):
            with pytest.raises((argparse.ArgumentTypeError, ValueError, TypeError)):
                parse(text)
                pytest.fail(f"{command} {flag} {text} was accepted")


def _run(script: str, *argv: str) -> subprocess.CompletedProcess:
    module, _, function = SCRIPTS[script].partition(":")
    code = f"import sys; from {module} import {function}; sys.argv[0] = {script!r}; sys.exit({function}())"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "HYDRA_TRACEBACK": ""}
    return subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, env=env, check=False,
                          timeout=120, cwd=ROOT)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("inputs")
    (d / "dir").mkdir()
    (d / "text.txt").write_text("not what any command reads\n")
    return {"missing": str(d / "missing.safetensors"), "dir": str(d / "dir"), "file": str(d / "text.txt"),
            "out": str(d / "out"), "missing_mcap": str(d / "missing.mcap")}


# (script, argv with {placeholders} from ``files``, what the error line must name)
CASES = [
    ("hydra-server", ["--checkpoint", "{missing}", "--port", "0", "--metrics-port", "0"], "{missing}"),
    ("hydra-server", ["--checkpoint", "preset:tiny", "--grace", "inf"], "--grace"),
    ("hydra-server", ["--checkpoint", "preset:tiny", "--port", "0", "--metrics-port", "0", "--tokens", "{dir}"],
     "--tokens"),
    ("hydra-train", ["--data", "{missing}", "--out", "{out}.safetensors", "--steps", "1"], "{missing}"),
    ("hydra-train", ["--data", "{dir}", "--out", "{out}.safetensors", "--minutes", "nan"], "--minutes"),
    ("hydra-train", ["--data", "{dir}", "--out", "{dir}", "--steps", "1"], "{dir}"),
    ("hydra-bench", ["--repeats", "-1"], "--repeats"),
    ("hydra-bench", ["--capacity", "--preset", "tiny", "--measured", "{file}"], "--measured"),
    ("hydra-sim", ["record", "--out", "{out}", "--episodes", "nan"], "--episodes"),
    ("hydra-sim", ["eval", "--planner", "expert", "--max-time", "inf"], "--max-time"),
    ("hydra-sim", ["record", "--out", "{file}", "--episodes", "1", "--quiet"], "{file}"),
    ("hydra-demo", ["--max-time", "nan"], "--max-time"),
    ("hydra-demo", ["--out", "{dir}"], "--out"),
    ("hydra-model-info", ["--windows", "inf"], "--windows"),
    ("hydra-model-info", ["--health", "{missing}", "--data", "{dir}", "--sim-scenes", "0"], "{missing}"),
    ("hydra-export-onnx", ["--checkpoint", "{missing}", "--out", "{out}"], "{missing}"),
    ("hydra-export-onnx", ["--checkpoint", "preset:tiny", "--out", "{file}"], "--out"),
    ("hydra-convert", ["{missing}", "--preset", "tiny", "--out", "{out}.safetensors"], "{missing}"),
    ("hydra-convert", ["{dir}", "--preset", "tiny", "--out", "{out}.safetensors"], "{dir}"),
    ("hydra-data", ["convert-bag", "{missing}", "--out", "{out}"], "{missing}"),
    ("hydra-data", ["convert-bag", "{dir}", "--out", "{out}", "--rate", "inf"], "--rate"),
    ("hydra-replay", ["{missing_mcap}", "--checkpoint", "demo"], "{missing_mcap}"),
    ("hydra-replay", ["{dir}", "--checkpoint", "demo"], "{dir}"),
]


@pytest.mark.parametrize("script, argv, needle", CASES, ids=[f"{c[0]}-{i}" for i, c in enumerate(CASES)])
def test_bad_input_is_one_line_and_exit_2(files, script, argv, needle):
    p = _run(script, *(a.format(**files) for a in argv))
    needle = needle.format(**files)
    errors = [line for line in p.stderr.splitlines() if "error" in line.lower()]
    assert p.returncode == 2 and "Traceback" not in p.stderr, (p.returncode, p.stderr)
    assert len(errors) == 1 and needle in errors[0], p.stderr
