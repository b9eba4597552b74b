"""ServerConfig: one frozen set of server options, validated once, naming the bad field."""

import dataclasses

import pytest

pytest.importorskip("grpc")
pytest.importorskip("prometheus_client")

from hydra_server.serving.config import ServerConfig  # noqa: E402
from hydra_server.serving.limits import ServingLimits  # noqa: E402


@pytest.mark.parametrize("field, value, message", [
    ("max_queue", 0, "max_queue=0 is invalid: expected an integer >= 1"),
    ("max_queue", 1.5, "max_queue=1.5 is invalid"),
    ("max_message_mb", 0, "max_message_mb=0 is invalid: expected > 0"),
    ("latency_budget_ms", -1.0, "latency_budget_ms=-1.0 is invalid: expected > 0"),
    ("latency_budget_ms", float("nan"), "latency_budget_ms=nan is invalid"),
    ("port", 70000, "port=70000 is invalid: expected a port in 0..65535"),
    ("metrics_port", -1, "metrics_port=-1 is invalid"),
    ("robot_ids", ("other",), "robot_ids: \\['other'\\] invalid"),
    ("limits", "many", "limits='many' is invalid: expected a ServingLimits"),
])
def test_bad_options_name_the_field_and_value(field, value, message):
    with pytest.raises(ValueError, match=message):
        ServerConfig(**{field: value})


def test_defaults_and_derived_values():
    c = ServerConfig(host="0.0.0.0", max_message_mb=2, robot_ids=["a", "b", "a"], limits=None)
    assert c.max_message_bytes == 2 * 1024 * 1024
    assert c.metrics_listen_host == "0.0.0.0"
    assert ServerConfig(metrics_host="127.0.0.1").metrics_listen_host == "127.0.0.1"
    assert c.robot_ids == ("a", "b")
    assert c.limits == ServingLimits()
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.port = 1  # type: ignore[misc]


def test_the_server_reads_its_config(tiny_model):
    pytest.importorskip("torch")
    from hydra_server.serving.server import HydraServer

    limits = ServingLimits(max_streams=3)
    s = HydraServer(tiny_model, ServerConfig(max_queue=3, limits=limits, trained=False, checkpoint_metadata={"k": "v"}))
    try:
        assert s.worker.max_queue == 3
        assert s.service.limits is limits
        assert s.service.model_info.trained is False
        assert dict(s.service.model_info.checkpoint_metadata) == {"k": "v"}
    finally:
        import asyncio

        asyncio.run(s.worker.stop(timeout=1.0, drain=False))
        s.service.close()
