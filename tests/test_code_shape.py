"""The shape of the code a newcomer reads (docs/DESIGN.md): short functions, constructors that take
a configuration object rather than a pile of parameters, and docstrings that say why rather than
carry measurements (those live in benchmarks/results/, referenced by file name)."""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hydra_server", "hydra_client")
MAX_FUNCTION_LINES = 150
MAX_CONSTRUCTOR_PARAMETERS = 15
# A measured time: milliseconds or finer, or a before -> after change in any time unit. Spec values
# in seconds (dt = 0.25 s, a 3 s horizon) are the design, not measurements, and stay.
MEASURED = re.compile(r"(?<![\w.])\d+(?:[.,]\d+)?\s?(?:ms|µs|us|ns)\b"
                      r"|\d\s?(?:ms|s|min)?\s?->\s?\d+(?:[.,]\d+)?\s?(?:ms|s|min)\b"
                      r"|\d\s?(?:samples|plans|steps)/s\b|GFLOP/s")


def _name(p: Path) -> str:
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else p.name


def modules():
    return [p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py")) if "_proto" not in p.parts]


def functions(tree):
    return [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]


def long_functions(paths, limit=MAX_FUNCTION_LINES):
    return [f"{_name(p)}:{f.lineno} {f.name} ({f.end_lineno - f.lineno + 1} lines)"
            for p in paths for f in functions(ast.parse(p.read_text())) if f.end_lineno - f.lineno + 1 > limit]


def wide_constructors(paths, limit=MAX_CONSTRUCTOR_PARAMETERS):
    out = []
    for p in paths:
        for f in functions(ast.parse(p.read_text())):
            a = f.args
            n = len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs) - 1  # less self
            if f.name == "__init__" and n > limit:
                out.append(f"{_name(p)}:{f.lineno} ({n} parameters)")
    return out


def measured_docstrings(paths):
    out = []
    for p in paths:
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
                doc = ast.get_docstring(node) or ""
                hits = [m.group(0) for m in MEASURED.finditer(doc)]
                if hits:
                    out.append(f"{_name(p)}:{getattr(node, 'lineno', 1)} {hits}")
    return out


def test_no_function_is_over_150_lines():
    bad = long_functions(modules())
    assert not bad, "split these into named steps:\n" + "\n".join(bad)


def test_no_constructor_takes_over_15_parameters():
    bad = wide_constructors(modules())
    assert not bad, "group these parameters into a validated dataclass:\n" + "\n".join(bad)


def test_no_docstring_carries_a_measured_time():
    bad = measured_docstrings(modules())
    assert not bad, "move the numbers to benchmarks/results/ and name the file:\n" + "\n".join(bad)


@pytest.mark.parametrize("doc, flagged", [
    ("a plan took 625 ms beside a second team", True),
    ("fp32 379 -> 362 ms", True),
    ("1.2 s -> 0.8 s after the change", True),
    ("runs at 74 samples/s", True),
    ("the model's dt = 0.25 s; a chunk is 3 s long", False),
    ("at most 4096 candidates, 64 frames", False),
])
def test_the_checks_see_what_they_look_for(tmp_path, doc, flagged):
    src = tmp_path / "m.py"
    body = "\n".join(f"    x = {i}" for i in range(151))
    src.write_text(f'"""{doc}"""\n\n\nclass C:\n    def __init__(self, {", ".join(f"a{i}" for i in range(16))}):\n'
                   f'        pass\n\n\ndef f():\n{body}\n')
    assert bool(measured_docstrings([src])) is flagged
    assert len(long_functions([src])) == 1 and len(wide_constructors([src])) == 1
