"""One table of planners and follow modes (hydra_client.planners): it covers the proto enums, every
entry builds through the registry and the server, and every list of names is derived from it."""

import ast
from pathlib import Path

import pytest

from hydra_client import planners as table
from hydra_client import requests as rq
from hydra_client._proto import hydra_pb2 as pb

ROOT = Path(__file__).resolve().parents[1]
ENUMS = {table.GOAL: pb.PlannerKind, table.FOLLOW: pb.FollowMode}


@pytest.mark.parametrize("kind", table.KINDS)
def test_every_enum_value_has_exactly_one_entry(kind):
    for value in ENUMS[kind].values():
        matching = [e.name for e in table.TABLE if e.kind == kind and e.enum == value]
        assert len(matching) == (0 if value == 0 else 1), (ENUMS[kind].Name(value), matching)
    names = [e.name for e in table.TABLE]
    assert len(set(names)) == len(names)


def test_unspecified_means_the_proto_defaults():
    assert table.from_enum(table.GOAL, 0).enum == pb.PLANNER_DLP
    assert table.from_enum(table.FOLLOW, 0).enum == pb.FOLLOW_MODE_SAMPLING
    assert table.from_enum(table.GOAL, pb.PLANNER_CEM).name == "cem"
    with pytest.raises(ValueError, match="unknown"):
        table.from_enum(table.FOLLOW, 99)
    with pytest.raises(ValueError, match="planner='nope' is unknown"):
        table.entry("nope")


def test_bad_entries_name_the_field():
    with pytest.raises(ValueError, match=r"x\.options"):
        table.PlannerEntry("x", pb.PLANNER_DLP, table.GOAL, ("horizon", "iterations"))
    with pytest.raises(ValueError, match=r"x\.enum"):
        table.PlannerEntry("x", 0, table.GOAL, ())
    with pytest.raises(ValueError, match=r"x\.kind"):
        table.PlannerEntry("x", 1, "plan", ())


def test_client_lists_are_the_table():
    assert rq.PLANNERS == {e.name: e.enum for e in table.TABLE if e.kind == table.GOAL}
    assert rq.FOLLOW_MODES == {e.name: e.enum for e in table.TABLE if e.kind == table.FOLLOW}
    assert table.PLANNERS + table.FOLLOW_MODES == tuple(e.name for e in table.TABLE)


def test_simulator_lists_are_the_table():
    pytest.importorskip("pybullet")
    from hydra_sim import evaluate

    assert evaluate.FOLLOW_MODES == (*table.FOLLOW_MODES, "dlp")


def test_server_lists_are_the_table():
    pytest.importorskip("torch")
    from hydra_server.planning import registry
    from hydra_server.serving import planners as serving

    assert registry.PLANNERS == serving.PLANNERS == table.PLANNERS
    assert registry.FOLLOWERS == serving.FOLLOW_MODES == table.FOLLOW_MODES
    assert list(registry._IMPLEMENTATIONS) == [e.name for e in table.TABLE]


@pytest.mark.parametrize("name", [e.name for e in table.TABLE])
def test_every_entry_builds_with_its_options(tiny_model, name):
    pytest.importorskip("torch")
    from hydra_server.planning.costs import KPCWeights
    from hydra_server.planning.registry import build_planner
    from hydra_server.serving.planners import PlannerFactory

    e = table.entry(name)
    values = {"iterations": 2, "candidates": 6, "horizon": 3, "weights": KPCWeights(vq=0.5), "omega": 2.0}
    planner = build_planner(name, tiny_model, **{k: values[k] for k in e.options})
    assert planner.horizon == 3
    config = vars(planner.config)
    assert config.get("candidates", config.get("num_candidates")) == 6
    for k in set(e.options) - {"candidates", "horizon"}:
        assert config[k] == values[k], k

    factory = PlannerFactory(tiny_model)
    options = pb.PlanOptions(iterations=2, candidates=6, horizon=3)
    if e.kind == table.GOAL:
        options.planner = e.enum
        choice = factory.for_plan(options)
    else:
        choice = factory.for_follow(e.enum, 2.0, options)
    assert (choice.name, type(choice.planner)) == (name, type(planner))
    assert tuple(choice.overrides) == e.options


def _name_lists(path: Path, names: set, root: Path = ROOT) -> list[str]:
    """Literal tuples, lists, sets and dict keys in ``path`` holding two or more of ``names``."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Dict):
            elts = node.keys
        elif isinstance(node, (ast.Tuple, ast.List, ast.Set)):
            elts = node.elts
        else:
            continue
        found = {e.value for e in elts if isinstance(e, ast.Constant) and e.value in names}
        if len(found) >= 2:
            out.append(f"{path.relative_to(root)}:{node.lineno} lists {sorted(found)}")
    return out


def test_no_module_lists_the_names_itself():
    # The table itself, and the registry's implementations keyed by it (checked above).
    allowed = {ROOT / "hydra_client" / "planners.py", ROOT / "hydra_server" / "planning" / "registry.py"}
    names = {e.name for e in table.TABLE}
    found = [hit for package in ("hydra_client", "hydra_server", "hydra_sim", "benchmarks")
             for path in sorted((ROOT / package).rglob("*.py")) if path not in allowed
             for hit in _name_lists(path, names)]
    assert not found, "derive these from hydra_client.planners:\n" + "\n".join(found)


def test_the_scan_sees_tuples_and_dict_keys(tmp_path):
    f = tmp_path / "m.py"
    f.write_text('A = ("cfg", "sampling")\nB = {"dlp": 1, "cem": 2}\nC = ["dlp"]\nD = {"x": "cfg", "y": "dlp"}\n')
    hits = _name_lists(f, {"dlp", "cem", "cfg", "sampling"}, tmp_path)
    assert [h.split(":")[1].split()[0] for h in hits] == ["1", "2"]
