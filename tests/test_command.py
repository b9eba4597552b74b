"""hydra_client.command: every failure of a command is one line and exit 2, never a traceback."""
import errno

import pytest

from hydra_client.command import EXIT_USAGE, run_command


def _raising(exc):
    def main(argv):
        raise exc
    return main


@pytest.mark.parametrize("exc, expected", [
    (ValueError("--grace: expected finite seconds >= 0, got inf"), "tool: error: --grace: expected finite"),
    (OSError(errno.ENOSPC, "writing out.mcap"), "No space left on device"),
    (RecursionError("maximum recursion depth exceeded"), "nested too deeply"),
    (KeyError("x"), "internal error (KeyError"),
])
def test_failures_are_one_line_and_exit_2(capsys, exc, expected):
    assert run_command(_raising(exc), [], prog="tool") == EXIT_USAGE
    err = capsys.readouterr().err
    assert expected in err and "Traceback" not in err and err.count("\n") == 1


def test_a_bug_names_the_version_and_shows_the_trace_on_request(capsys, monkeypatch):
    monkeypatch.setenv("HYDRA_TRACEBACK", "1")
    assert run_command(_raising(ZeroDivisionError("x")), [], prog="tool") == EXIT_USAGE
    err = capsys.readouterr().err
    assert "Traceback" in err and "in hydra-nav " in err


def test_exit_codes_pass_through(capsys):
    assert run_command(lambda argv: None, [], prog="tool") == 0
    assert run_command(lambda argv: 3, [], prog="tool") == 3
    assert run_command(_raising(SystemExit(2)), [], prog="tool") == 2
    assert run_command(_raising(KeyboardInterrupt()), [], prog="tool") == 130
    assert run_command(_raising(SystemExit("bad thing")), [], prog="tool") == EXIT_USAGE
    assert "tool: error: bad thing" in capsys.readouterr().err
