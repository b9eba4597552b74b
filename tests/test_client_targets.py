"""HydraClient's targets and default service config, without a server: every gRPC target form it
takes (and the mistakes it refuses, naming ``target``), address lists, and the JSON it hands gRPC
(round_robin, health checking, retries of the idempotent calls on UNAVAILABLE only)."""
import json

import pytest

from hydra_client import HydraClient, ServiceConfig
from hydra_client.client import DEFAULT_CHANNEL_OPTIONS, _merge_options
from hydra_client.service_config import HEALTH_SERVICE, RETRIED_METHODS
from hydra_client.targets import grpc_target


@pytest.mark.parametrize("target", [
    "127.0.0.1:50051", "localhost:50051", "gpu-box.lan:50051", "[::1]:50051",
    "dns:///hydra-server.default.svc.cluster.local:50051", "dns://10.0.0.53:53/hydra.example:50051",
    "dns:hydra.example:50051", "ipv4:127.0.0.1:50051,10.0.0.2:50052", "ipv6:[::1]:50051,[fe80::1%25eth0]:50052",
    "unix:/run/hydra.sock", "unix:///run/hydra.sock", "unix:hydra.sock", "unix-abstract:hydra",
])
def test_every_grpc_target_form_is_taken_as_given(target):
    assert grpc_target(target) == target
    with HydraClient(target) as c:  # the channel connects lazily: nothing needs to listen
        assert c.target == target


@pytest.mark.parametrize("target, why", [
    ("", "empty"), (" 127.0.0.1:50051", "padded"), ("localhost", "no port"), ("dns:///hydra", "no port"),
    ("localhost:0", "not in 1..65535"), ("localhost:70000", "not in 1..65535"), ("host:http", "'http' is not"),
    ("::1:50051", "needs brackets"), ("[::1]", "'[addr]:port'"), ("[nope]:1", "not an IPv6 address"),
    ("ho st:1", "not a host name"), ("dns://10.0.0.53", "must end with '/'"),
    ("ipv4:", "lists no address"), ("ipv4:gpu-box:50051", "names are not resolved"),
    ("ipv4:[::1]:50051", "IPv4 addresses"), ("ipv6:127.0.0.1:50051", "IPv6 addresses"),
    ("unix:", "socket path"), ("unix://run/hydra.sock", "socket path"),
    ("xds:///hydra", "unknown scheme 'xds'"), ("http://gpu-box:50051", "unknown scheme 'http'"),
    (50051, "not a string"),
])
def test_a_bad_target_names_target_and_the_accepted_forms(target, why):
    with pytest.raises(ValueError) as e:
        HydraClient(target)
    msg = str(e.value)
    assert msg.startswith("target") and why in msg and "'dns:///name:port'" in msg, msg


def test_an_address_list_becomes_one_ipv4_or_ipv6_target():
    assert grpc_target(["127.0.0.1:50051", "10.0.0.2:50052"]) == "ipv4:127.0.0.1:50051,10.0.0.2:50052"
    assert grpc_target(("[::1]:50051", "[fe80::2]:50052")) == "ipv6:[::1]:50051,[fe80::2]:50052"
    with HydraClient(["127.0.0.1:50051", "127.0.0.1:50052"]) as c:
        assert c.target == "ipv4:127.0.0.1:50051,127.0.0.1:50052"
    # Names cannot go in a list (ipv4:/ipv6: do not resolve), nor two families in one target.
    for bad, why in ((["gpu-a:50051", "gpu-b:50051"], "dns:///name:port"), ([], "at least one"),
                     (["127.0.0.1:50051", "[::1]:50051"], "mixes IPv4 and IPv6"), ([50051], "target[0]"),
                     (["127.0.0.1"], "no port")):
        with pytest.raises(ValueError, match="target") as e:
            grpc_target(bad)
        assert why in str(e.value), e.value


def test_default_service_config():
    config = json.loads(dict(DEFAULT_CHANNEL_OPTIONS)["grpc.service_config"])
    assert config["loadBalancingConfig"] == [{"round_robin": {}}]
    assert config["healthCheckConfig"] == {"serviceName": "hydra.v1.HydraPlanner"} == {"serviceName": HEALTH_SERVICE}
    (method,) = config["methodConfig"]
    assert {(n["service"], n["method"]) for n in method["name"]} == {("hydra.v1.HydraPlanner", m)
                                                                       for m in RETRIED_METHODS}
    assert set(RETRIED_METHODS) == {"Plan", "FollowPath", "GetModelInfo"}  # not the streams
    retry = method["retryPolicy"]
    assert retry["retryableStatusCodes"] == ["UNAVAILABLE"] and 2 <= retry["maxAttempts"] <= 5
    assert retry["initialBackoff"] == "0.050000000s" and retry["maxBackoff"] == "0.500000000s"
    opts = dict(DEFAULT_CHANNEL_OPTIONS)
    assert opts["grpc.enable_retries"] == 1
    assert opts["grpc.per_rpc_retry_buffer_size"] >= opts["grpc.max_send_message_length"]


def test_service_config_variants_and_the_caller_overrides_it():
    plain = ServiceConfig(policy="pick_first", health_check=False, max_attempts=1).to_dict()
    assert plain == {"loadBalancingConfig": [{"pick_first": {}}]}  # a retryPolicy needs maxAttempts >= 2
    mine = ServiceConfig(max_attempts=2, initial_backoff_s=0.2, max_backoff_s=0.2).json()
    merged = dict(_merge_options([("grpc.service_config", mine)]))
    assert merged["grpc.service_config"] == mine
    assert json.loads(mine)["methodConfig"][0]["retryPolicy"]["maxAttempts"] == 2


@pytest.mark.parametrize("field, value", [
    ("policy", "random"), ("health_check", "yes"), ("max_attempts", 0), ("max_attempts", 6),
    ("max_attempts", True), ("initial_backoff_s", 0.0), ("max_backoff_s", float("inf")),
])
def test_service_config_rejects_bad_fields_by_name(field, value):
    with pytest.raises(ValueError, match=f"^{field}={value!r} is invalid"):
        ServiceConfig(**{field: value})
    with pytest.raises(ValueError, match="max_backoff_s=0.01 is invalid: expected >= initial_backoff_s"):
        ServiceConfig(initial_backoff_s=0.05, max_backoff_s=0.01)
