"""hydra-server refuses a bad flag, an unusable --record directory, a port in use or a bad TLS or
tokens file at start, before it loads the model and says it is ready, with an error naming the
flag; a full recording disk says so."""

import asyncio
import logging
import socket
import time

import numpy as np
import pytest

pytest.importorskip("grpc")
pytest.importorskip("foxglove")

from hydra_server.serving import cli


@pytest.fixture
def no_model(monkeypatch):
    """Loading the model fails the test: every check here comes first."""
    def load_model(*args, **kwargs):
        raise AssertionError("the model was loaded before the bad option was found")
    monkeypatch.setattr(cli, "load_model", load_model)


def _refused(caplog, *argv) -> str:
    """What hydra-server logged refusing to start with ``argv``."""
    caplog.clear()
    with caplog.at_level(logging.ERROR):
        assert cli.main(["--checkpoint", "preset:tiny", "--port", "0", "--metrics-port", "0", *argv]) == 2
    return caplog.text


@pytest.mark.parametrize("value", ["inf", "nan", "-1", "1e400", "1e12"])
def test_grace_is_finite_and_in_range(value, capsys, no_model):
    with pytest.raises(SystemExit) as e:
        cli.main(["--checkpoint", "preset:tiny", "--grace", value])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "argument --grace: expected a finite number" in err and err.count("\n") == 1


def test_stop_refuses_a_grace_that_is_not_finite(tiny_model):
    from hydra_server.serving.server import HydraServer

    server = HydraServer(tiny_model)
    for grace in (float("inf"), float("nan"), -1.0):
        with pytest.raises(ValueError, match="grace"):
            asyncio.run(server.stop(grace=grace))


def test_record_dir_is_checked_before_the_model_loads(tmp_path, caplog, no_model):
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    for bad in (a_file, a_file / "below-a-file"):
        text = _refused(caplog, "--record", str(bad))
        assert f"--record {bad}" in text, text
    made = tmp_path / "new" / "recordings"
    with pytest.raises(AssertionError, match="the model was loaded"):  # it passed every check
        cli.main(["--checkpoint", "preset:tiny", "--port", "0", "--metrics-port", "0", "--record", str(made)])
    assert made.is_dir() and list(made.iterdir()) == []  # created, and the write probe is gone


@pytest.mark.parametrize("flag", ["--port", "--metrics-port", "--foxglove-port"])
def test_a_port_in_use_is_named_before_the_model_loads(flag, caplog, no_model):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = taken.getsockname()[1]
        text = _refused(caplog, flag, str(busy))
    assert f"{flag} {busy}" in text and "in use" in text, text


def test_two_listeners_on_one_port_are_refused(caplog, no_model):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    text = _refused(caplog, "--port", str(free), "--foxglove-port", str(free))
    assert f"--foxglove-port {free}: the same port as --port" in text


def test_a_metrics_port_in_use_names_the_port(tiny_model):
    from hydra_server.serving.server import create_server

    async def start(port):
        server, _ = await create_server(tiny_model, port=0, metrics_port=port, warm_up=False)
        await server.stop(grace=0)

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = taken.getsockname()[1]
        with pytest.raises(OSError, match=f"metrics port {busy} on 127.0.0.1: .*in use"):
            asyncio.run(start(busy))


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    pytest.importorskip("cryptography.x509")
    from pki import make_pki

    return make_pki(tmp_path_factory.mktemp("pki"))


def test_tls_files_are_checked_at_start_naming_the_flag(pki, tmp_path, caplog, no_model):
    cert, key = str(pki["server_cert"]), str(pki["server_key"])
    junk = tmp_path / "junk.pem"
    junk.write_text("-----BEGIN CERTIFICATE-----\nbm90IGEgY2VydGlmaWNhdGU=\n-----END CERTIFICATE-----\n")
    text = _refused(caplog, "--tls-cert", cert, "--tls-key", str(pki["robot_key"]))
    assert "--tls-key" in text and "does not match --tls-cert" in text
    assert "--tls-cert" in _refused(caplog, "--tls-cert", str(junk), "--tls-key", key)
    assert "--tls-key" in _refused(caplog, "--tls-cert", cert, "--tls-key", cert)
    assert "--tls-client-ca" in _refused(caplog, "--tls-cert", cert, "--tls-key", key, "--tls-client-ca", str(junk))
    assert "--tls-cert" in _refused(caplog, "--tls-cert", str(tmp_path), "--tls-key", key)  # a directory


def test_tokens_file_errors_name_the_flag(tmp_path, caplog, no_model):
    bad = tmp_path / "tokens.txt"
    bad.write_text("alpha\n")
    text = _refused(caplog, "--tokens", str(bad))
    assert "--tokens" in text and "line 1" in text
    assert "--tokens" in _refused(caplog, "--tokens", str(tmp_path / "missing.txt"))
    assert "--tokens" in _refused(caplog, "--tokens", str(tmp_path))  # a directory


def test_a_checkpoint_that_cannot_be_loaded_exits_2(tmp_path, caplog):
    text = _refused(caplog, "--checkpoint", str(tmp_path / "missing.safetensors"))
    assert "missing.safetensors" in text and "not found" in text


def test_a_full_recording_disk_says_no_space_left(tmp_path, monkeypatch, caplog):
    from hydra_server.serving.recording import recorder as recorder_mod
    from hydra_server.serving.recording.recorder import PlanRecord, Recorder
    from test_recorder import FullDisk

    monkeypatch.setattr(recorder_mod, "_create", lambda path: FullDisk(3000))
    rec = Recorder(tmp_path)
    rng = np.random.default_rng(0)
    with caplog.at_level(logging.ERROR):
        for i in range(8):
            rec.submit(PlanRecord(log_time_ns=time.time_ns(), rpc="Plan", request_id=str(i), robot_id="", planner="dlp",
                                  image=rng.integers(0, 255, (3, 64, 64), dtype=np.uint8),
                                  history_poses=np.zeros((1, 3)), newest_pose=np.zeros(3), goal_points=np.ones((1, 2)),
                                  poses=np.zeros((4, 3)), actions=np.zeros((4, 2)), candidate_poses=np.zeros((2, 4, 3)),
                                  candidate_costs=np.array([1.0, 2.0])))
            time.sleep(0.02)
        rec.close()
    assert rec.failed is not None and "No space left on device" in rec.failed, rec.failed
    assert "No space left on device" in caplog.text
