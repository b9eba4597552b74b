"""Security and serving limits against a real server (tiny model): bearer tokens, TLS and mutual
TLS, the listen policy, per-client stream and observation-rate limits, request ids on errors,
and device out-of-memory as a per-request failure."""

import logging
import threading
import time

import grpc
import numpy as np
import pytest
import torch
from grpc_health.v1 import health_pb2, health_pb2_grpc

from hydra_client import HydraClient, HydraError, observation, tls_credentials
from hydra_client._proto import hydra_pb2 as pb
from hydra_server.serving import cli
from hydra_server.serving.auth import AuthError, check_listen_policy, load_tokens, server_credentials
from hydra_server.serving.limits import RateLimiter, ServingLimits
from test_server import FAST, TIMEOUT, ServerThread, goal, history, obs, patched, tiny_model

pytest.importorskip("cryptography.x509")
from pki import make_pki

TOKEN_A = "tok-alpha-0123456789abcdef"
TOKEN_B = "tok-bravo-fedcba9876543210"


def _plan(**kw):
    return pb.PlanRequest(history=history(), goal=goal(), options=FAST, **kw)


@pytest.fixture(scope="module")
def model():
    return tiny_model(3)


@pytest.fixture(scope="module")
def tokens_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("auth") / "tokens.txt"
    p.write_text(f"# fleet\nalpha {TOKEN_A}\n\nbravo {TOKEN_B}\n")
    p.chmod(0o600)
    return p


@pytest.fixture(scope="module")
def authed(model, tokens_file):
    s = ServerThread(model, tokens=load_tokens(tokens_file), robot_ids=("alpha", "bravo"))
    yield s
    s.close()


def md(token):
    return (("authorization", f"Bearer {token}"),)


# --- bearer tokens -------------------------------------------------------------------------------------
def test_calls_need_a_known_token_and_health_stays_open(authed, caplog):
    with caplog.at_level(logging.DEBUG):
        for metadata in (None, md("not-a-token-of-this-server"), (("authorization", "Basic abc"),)):
            with pytest.raises(grpc.RpcError) as e:
                authed.stub.Plan(_plan(), timeout=TIMEOUT, metadata=metadata)
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
            assert "authorization" in e.value.details()
        with pytest.raises(grpc.RpcError) as e:  # streams too
            list(authed.stub.Imagine(pb.ImagineRequest(history=history(), actions=[pb.Velocity(v=0.5)]),
                                     timeout=TIMEOUT))
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
        r = authed.stub.Plan(_plan(), timeout=TIMEOUT, metadata=md(TOKEN_A))
        assert r.actions.shape
    assert authed.health() == health_pb2.HealthCheckResponse.SERVING  # no token needed
    logged = "\n".join(rec.getMessage() for rec in caplog.records)
    assert TOKEN_A not in logged and "not-a-token-of-this-server" not in logged
    text = authed.server.metrics.registry.get_sample_value("hydra_auth_denied_total", {"rpc": "Plan"})
    assert text >= 3


def test_a_token_speaks_only_for_its_robot(authed):
    authed.stub.Plan(_plan(robot_id="alpha"), timeout=TIMEOUT, metadata=md(TOKEN_A))
    with pytest.raises(grpc.RpcError) as e:
        authed.stub.Plan(_plan(robot_id="bravo"), timeout=TIMEOUT, metadata=md(TOKEN_A))
    assert e.value.code() == grpc.StatusCode.PERMISSION_DENIED and "robot_id" in e.value.details()
    # An empty robot_id is the token's robot: the metrics count it as alpha.
    reg = authed.server.metrics.registry
    before = reg.get_sample_value("hydra_plan_duration_seconds_count",
                                  {"rpc": "Plan", "planner": "dlp", "robot": "alpha"}) or 0
    authed.stub.Plan(_plan(), timeout=TIMEOUT, metadata=md(TOKEN_A))
    assert reg.get_sample_value("hydra_plan_duration_seconds_count",
                                {"rpc": "Plan", "planner": "dlp", "robot": "alpha"}) == before + 1


def test_client_token_reaches_unary_and_drive_calls(authed):
    port = authed.port
    with HydraClient(f"127.0.0.1:{port}", timeout=TIMEOUT, token=TOKEN_B, robot_id="bravo") as c:
        assert c.model_info().context_length == 3
        hist = [observation(10.0 + 0.25 * i, np.zeros((16, 16, 3), np.uint8), pose=(0.1 * i, 0.0, 0.0))
                for i in range(3)]
        assert c.plan(hist, goal_xy=(2.0, 0.0), iterations=1, candidates=2).actions.shape[1] == 2
        session = c.drive(goal_xy=(2.0, 0.0), iterations=1, candidates=2)
        try:
            t_end = time.monotonic() + 20
            while session.stats().plans_accepted == 0 and time.monotonic() < t_end:
                session.send_observation(observation(time.monotonic(), np.zeros((16, 16, 3), np.uint8),
                                                     pose=(0.0, 0.0, 0.0)))
                time.sleep(0.1)
            assert session.stats().plans_accepted >= 1
        finally:
            session.close()
    with HydraClient(f"127.0.0.1:{port}", timeout=TIMEOUT, token="wrong-token-0123456789") as c:
        with pytest.raises(HydraError) as e:
            c.model_info()
        assert e.value.code == grpc.StatusCode.UNAUTHENTICATED
    from hydra_client.auth import BearerTokenInterceptor
    assert TOKEN_B not in repr(BearerTokenInterceptor(TOKEN_B))


@pytest.mark.parametrize("text,needle", [
    ("alpha\n", "line 1: expected 'ROBOT_ID TOKEN'"),
    ("alpha short\n", "at least 16"),
    (f"alpha {TOKEN_A}\nalpha {TOKEN_B}\n", "line 2: robot id 'alpha' appears twice"),
    (f"alpha {TOKEN_A}\nbravo {TOKEN_A}\n", "line 2 (robot 'bravo'): token already given"),
    ("# nothing\n", "has no 'ROBOT_ID TOKEN' lines"),
])
def test_tokens_file_errors_name_the_line_never_the_token(tmp_path, text, needle):
    p = tmp_path / "t.txt"
    p.write_text(text)
    with pytest.raises(AuthError) as e:
        load_tokens(p)
    assert needle in str(e.value)
    assert TOKEN_A not in str(e.value) and TOKEN_B not in str(e.value)


def test_token_table_never_shows_its_tokens(tokens_file):
    table = load_tokens(tokens_file)
    assert repr(table) == "TokenTable(2 robots)"
    assert table.robot_for(TOKEN_B.encode()) == "bravo" and table.robot_for(b"tok-alpha") is None


# --- TLS and mutual TLS --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return make_pki(tmp_path_factory.mktemp("pki"))


def _info(target, creds, timeout=5.0):
    with HydraClient(target, timeout=timeout, credentials=creds) as c:
        return c.model_info()


def test_tls_and_mutual_tls(model, pki):
    tls = ServerThread(model, credentials=server_credentials(pki["server_cert"], pki["server_key"]))
    mtls = ServerThread(model, credentials=server_credentials(pki["server_cert"], pki["server_key"],
                                                              client_ca=pki["ca"]))
    try:
        t1, t2 = f"localhost:{tls.port}", f"localhost:{mtls.port}"
        assert _info(t1, tls_credentials(pki["ca"])).context_length == 3
        # A plaintext client, or one that does not trust the server's CA, gets no service.
        for creds in (None, tls_credentials(pki["rogue_ca"])):
            with pytest.raises(HydraError) as e:
                _info(t1, creds, timeout=2.0)
            assert e.value.code == grpc.StatusCode.UNAVAILABLE
        # Mutual TLS: only a certificate signed by the client CA gets through.
        assert _info(t2, tls_credentials(pki["ca"], cert=pki["robot_cert"], key=pki["robot_key"])).horizon == 4
        for creds in (tls_credentials(pki["ca"]), tls_credentials(pki["ca"], cert=pki["rogue_cert"],
                                                                  key=pki["rogue_key"])):
            with pytest.raises(HydraError) as e:
                _info(t2, creds, timeout=2.0)
            assert e.value.code == grpc.StatusCode.UNAVAILABLE
    finally:
        tls.close()
        mtls.close()


def test_pem_errors_name_the_flag(tmp_path):
    bad = tmp_path / "x.pem"
    bad.write_text("not a certificate")
    with pytest.raises(AuthError, match="--tls-cert"):
        server_credentials(bad, bad)
    with pytest.raises(AuthError, match="--tls-key"):
        server_credentials(_pem(tmp_path), tmp_path / "missing.key")
    with pytest.raises(ValueError, match="cert and key"):
        tls_credentials(cert=bad)


def _pem(tmp_path):
    p = tmp_path / "ok.pem"
    p.write_text("-----BEGIN CERTIFICATE-----\n-----END CERTIFICATE-----\n")
    return p


# --- listen policy -------------------------------------------------------------------------------------
def test_non_loopback_needs_tls_tokens_or_insecure(caplog):
    for host in ("127.0.0.1", "::1", "localhost", "127.0.0.2"):
        check_listen_policy(host, tls=False, tokens=False, insecure=False)
    for host in ("0.0.0.0", "::", "192.168.1.10", "gpu-box"):
        with pytest.raises(AuthError, match="refusing to listen"):
            check_listen_policy(host, tls=False, tokens=False, insecure=False)
    check_listen_policy("0.0.0.0", tls=True, tokens=False, insecure=False)
    with caplog.at_level(logging.WARNING):
        check_listen_policy("0.0.0.0", tls=False, tokens=True, insecure=False)
        check_listen_policy("0.0.0.0", tls=False, tokens=False, insecure=True)
    text = caplog.text
    assert "clear text" in text and "--insecure" in text


def test_cli_refuses_before_loading_the_model(caplog, capsys, tmp_path):
    with caplog.at_level(logging.ERROR):
        assert cli.main(["--checkpoint", str(tmp_path / "never-read.safetensors"), "--host", "0.0.0.0"]) == 2
    assert "refusing to listen on '0.0.0.0'" in caplog.text and "never-read" not in caplog.text
    caplog.clear()
    with caplog.at_level(logging.ERROR):
        assert cli.main(["--checkpoint", "preset:tiny", "--tls-cert", "a.pem"]) == 2
    assert "--tls-cert and --tls-key go together" in caplog.text
    with pytest.raises(SystemExit) as e:
        cli.main(["--checkpoint", "preset:tiny", "--max-observation-hz", "0"])
    assert e.value.code == 2
    assert "argument --max-observation-hz: expected a finite number > 0, got '0'" in capsys.readouterr().err


def test_tls_key_and_certificate_must_belong_together(pki, tmp_path):
    with pytest.raises(AuthError, match="--tls-key .* does not match --tls-cert"):
        server_credentials(pki["server_cert"], pki["robot_key"])
    assert server_credentials(pki["server_cert"], pki["server_key"], client_ca=pki["ca"]) is not None


# --- limits ---------------------------------------------------------------------------------------------
def _drive_requests(n_obs, hold: threading.Event, t0=50.0):
    yield pb.DriveRequest(config=pb.DriveConfig(options=FAST))
    yield pb.DriveRequest(goal=goal())
    for i in range(n_obs):
        yield pb.DriveRequest(observation=obs(t0 + 0.25 * i, x=0.1 * i, seed=i))
    hold.wait(30)


def test_streams_per_client_are_bounded(model):
    s = ServerThread(model, limits=ServingLimits(max_streams_per_client=2))
    hold = threading.Event()
    try:
        calls = [s.stub.Drive(_drive_requests(1, hold), timeout=TIMEOUT) for _ in range(2)]
        for c in calls:
            next(c)  # both sessions open and planning
        with pytest.raises(grpc.RpcError) as e:
            next(s.stub.Drive(_drive_requests(1, hold), timeout=TIMEOUT))
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "streams" in e.value.details() and "limit is 2" in e.value.details()
        hold.set()
        for c in calls:
            list(c)
        # Closed streams give their slots back.
        hold2 = threading.Event()
        hold2.set()
        assert list(s.stub.Drive(_drive_requests(1, hold2), timeout=TIMEOUT))
    finally:
        hold.set()
        s.close()


def test_drive_observation_rate_is_bounded(model):
    s = ServerThread(model, limits=ServingLimits(max_observation_hz=4.0, observation_burst=5))
    hold = threading.Event()
    hold.set()
    try:
        with pytest.raises(grpc.RpcError) as e:
            list(s.stub.Drive(_drive_requests(40, hold), timeout=TIMEOUT))  # 40 at once: > burst 5
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert e.value.details().startswith("observation: more than 4 observations/s")
        s.stub.Plan(_plan(), timeout=TIMEOUT)  # still serving
    finally:
        s.close()


def test_rate_limiter_refills_at_its_rate():
    now = [0.0]
    r = RateLimiter(4.0, 2, clock=lambda: now[0])
    assert [r.allow() for _ in range(3)] == [True, True, False]
    now[0] += 0.25  # one token back
    assert [r.allow(), r.allow()] == [True, False]
    now[0] += 10.0  # refills only up to the burst
    assert [r.allow() for _ in range(3)] == [True, True, False]


def test_candidate_evaluations_are_bounded_and_errors_carry_a_request_id(model):
    s = ServerThread(model)
    try:
        call = s.stub.Plan.with_call
        with pytest.raises(grpc.RpcError) as e:
            call(pb.PlanRequest(history=history(), goal=goal(), options=pb.PlanOptions(iterations=64, candidates=512)),
                 timeout=TIMEOUT)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert e.value.details().startswith("options.candidates: iterations x candidates = 64 x 512")
        rid = dict(e.value.trailing_metadata())["hydra-request-id"]
        assert len(rid) == 12
        resp, c = call(_plan(), timeout=TIMEOUT)
        assert dict(c.trailing_metadata())["hydra-request-id"] == resp.request_id
    finally:
        s.close()


# --- server faults ----------------------------------------------------------------------------------
def test_device_out_of_memory_fails_that_call_only(model):
    s = ServerThread(model)

    def oom(fn):
        def failing(*a, **kw):
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")
        return failing

    try:
        with patched(model, "decode_intents", oom):
            with pytest.raises(grpc.RpcError) as e:
                s.stub.Plan(_plan(), timeout=TIMEOUT)
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "out of memory" in e.value.details() and "request id" in e.value.details()
        assert "2.00 GiB" not in e.value.details()  # internal details stay in the log
        assert s.stub.Plan(_plan(), timeout=TIMEOUT).actions.shape
        health = health_pb2_grpc.HealthStub(s.channel)
        assert health.Check(health_pb2.HealthCheckRequest(), timeout=5).status == health_pb2.HealthCheckResponse.SERVING
    finally:
        s.close()


def test_out_of_range_and_undecodable_requests_name_the_field(model):
    s = ServerThread(model)
    try:
        hist = history()
        hist[0].last_action.v = 1e25  # finite, but overflows the model's float32 inputs
        cases = [
            (pb.PlanRequest(history=hist, goal=goal(), options=FAST), "history[0].last_action.v: 1e+25 is beyond"),
            (pb.PlanRequest(history=history(), goal=goal(), options=pb.PlanOptions(weights=pb.CostWeights(img=1e39))),
             "options.weights: weights.img=1e+39 is invalid"),
        ]
        far = history()
        far[0].pose.x = 5000.0
        cases.append((pb.PlanRequest(history=far, goal=goal(), options=FAST), "history[0].pose: is 5000 m from"))
        for req, prefix in cases:
            with pytest.raises(grpc.RpcError) as e:
                s.stub.Plan(req, timeout=TIMEOUT)
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and e.value.details().startswith(prefix), \
                e.value.details()
        raw = s.channel.unary_unary("/hydra.v1.HydraPlanner/Plan")  # identity (de)serializers: raw bytes
        with pytest.raises(grpc.RpcError) as e:
            raw(b"\x00", timeout=TIMEOUT)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert e.value.details() == "request: not a valid hydra.v1.PlanRequest message (corrupt or truncated protobuf bytes)"
        assert s.stub.Plan(_plan(), timeout=TIMEOUT).actions.shape
    finally:
        s.close()
