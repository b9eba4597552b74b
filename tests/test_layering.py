"""Imports point down only (docs/DESIGN.md, Layout), inside functions too: model -> planning ->
training / serving -> benchmarking. The simulator (hydra_sim) runs the model, so only
benchmarking may import it."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "hydra_server"
LAYERS = ("model", "planning", "training", "serving", "benchmarking")
# What each layer may import besides itself.
ALLOWED = {"model": set(), "planning": {"model"}, "training": {"model", "planning"},
           "serving": {"model", "planning"}, "benchmarking": {*LAYERS, "hydra_sim"}}


def imported_layers(path: Path, package: str, root: Path = ROOT) -> dict[str, int]:
    """Layer (or hydra_sim) -> first line importing it, over every import in ``path``, nested ones
    included; ``path`` a module of hydra_server.<package> under ``root``."""
    parts = ["hydra_server", package, *path.relative_to(root / package).with_suffix("").parts]
    if parts[-1] == "__init__":
        parts = parts[:-1]
    out: dict[str, int] = {}
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level:
            base = ".".join(parts[:len(parts) - node.level + (path.name == "__init__.py")])
            names = [f"{base}.{node.module}"] if node.module else [f"{base}.{a.name}" for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        else:
            continue
        for bits in (n.split(".") for n in names):
            if bits[0] == "hydra_sim":
                out.setdefault("hydra_sim", node.lineno)
            elif bits[0] == "hydra_server" and len(bits) > 1 and bits[1] in LAYERS:
                out.setdefault(bits[1], node.lineno)
    return out


@pytest.mark.parametrize("package", LAYERS)
def test_imports_point_down_only(package):
    bad = [f"{path.relative_to(ROOT.parent)}:{line} imports {layer}"
           for path in sorted((ROOT / package).rglob("*.py"))
           for layer, line in imported_layers(path, package).items()
           if layer != package and layer not in ALLOWED[package]]
    assert not bad, "\n".join(bad)


def test_the_check_sees_lazy_and_relative_imports(tmp_path):
    (tmp_path / "model").mkdir()
    (tmp_path / "model" / "x.py").write_text(
        "from .config import C\n\ndef f():\n    from ..training.gnm import GNMDataset\n"
        "    from hydra_server import serving\n    import hydra_sim.probes\n")
    (tmp_path / "model" / "__init__.py").write_text("from ..planning import History\n")
    assert imported_layers(tmp_path / "model" / "x.py", "model", tmp_path) == {
        "model": 1, "training": 4, "serving": 5, "hydra_sim": 6}
    assert imported_layers(tmp_path / "model" / "__init__.py", "model", tmp_path) == {"planning": 1}
