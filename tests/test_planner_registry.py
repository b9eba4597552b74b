"""One planner factory: hydra-bench and the server build the same planner configuration from the
same name and budget, and every side names the same planners."""

import pytest

pytest.importorskip("torch")

from hydra_client import requests as rq  # noqa: E402
from hydra_client._proto import hydra_pb2 as pb  # noqa: E402
from hydra_server.benchmarking.workloads import build_planners  # noqa: E402
from hydra_server.planning.registry import FOLLOWERS, PLANNERS, build_planner, planner_config  # noqa: E402
from hydra_server.serving.planners import PlannerFactory  # noqa: E402


@pytest.mark.parametrize("name", ["dlp", "cem", "mppi"])
@pytest.mark.parametrize("candidates", [6, 8, 18])
def test_bench_and_server_build_the_same_planner(tiny_model, name, candidates):
    H = tiny_model.config.horizon
    bench = build_planners(tiny_model, [name], 3, candidates, H)[name]
    # The bench runs MPPI at one iteration (VertiFormer); the server gets the same by leaving it unset.
    iterations = None if name == "mppi" else 3
    options = rq.options_proto(name, iterations=iterations, candidates=candidates, horizon=H)
    served = PlannerFactory(tiny_model).for_plan(options).planner
    assert type(served) is type(bench)
    assert served.config == bench.config


def test_cem_elites_follow_the_server_rule():
    # At most half the candidates, at most the default 4, at least 1.
    assert [planner_config("cem", candidates=b).elites for b in (1, 2, 6, 8, 18)] == [1, 1, 3, 4, 4]
    assert planner_config("cem").elites == 4


def test_follower_overrides_and_unknown_names(tiny_model):
    cfg = planner_config("cfg", candidates=7, omega=2.0)
    assert (cfg.num_candidates, cfg.omega) == (7, 2.0)
    assert type(build_planner("sampling", tiny_model)).__name__ == "SamplingPathFollower"
    with pytest.raises(ValueError, match="planner='nope' is unknown"):
        planner_config("nope")
    with pytest.raises(ValueError, match="horizon"):
        planner_config("dlp", horizon=-1)


def test_every_side_names_the_same_planners():
    from hydra_server.serving import planners as serving_planners

    assert PLANNERS == tuple(rq.PLANNERS)
    assert set(FOLLOWERS) == set(rq.FOLLOW_MODES)
    assert serving_planners.FOLLOW_MODES == FOLLOWERS
    assert set(PLANNERS) == {n.removeprefix("PLANNER_").lower() for n in pb.PlannerKind.keys()} - {"unspecified"}


def test_config_fields_by_their_own_names():
    # A benchmark's knob (CEM's visual NFE, a fixed elite count) goes through the same factory.
    cem = planner_config("cem", candidates=6, elites=2, visual_nfe=7)
    assert (cem.candidates, cem.elites, cem.visual_nfe) == (6, 2, 7)
    assert planner_config("cem", candidates=6).elites == 3  # the server's rule when elites is not given
    with pytest.raises(ValueError, match=r"cem\.nope is invalid"):
        planner_config("cem", nope=1)
    with pytest.raises(ValueError, match=r"cfg\.num_candidates is invalid"):
        planner_config("cfg", candidates=5, num_candidates=3)  # set twice


def test_options_that_do_not_apply_are_ignored():
    from hydra_server.planning.costs import KPCWeights

    assert planner_config("cem", weights=KPCWeights(vq=0.0), omega=3.0) == planner_config("cem")
    assert planner_config("sampling", iterations=9, weights=KPCWeights(vq=0.0)) == planner_config("sampling")
