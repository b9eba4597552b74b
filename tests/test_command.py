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


# --- flag types ----------------------------------------------------------------------------------


@pytest.mark.parametrize("text", ["inf", "-inf", "nan", "NaN", "1e999", "-1", "x", ""])
def test_finite_float_refuses_what_is_not_a_finite_number_in_range(text):
    import argparse

    from hydra_client.command import finite_float, non_negative_float

    for parse in (non_negative_float, finite_float(0, 10)):
        with pytest.raises(argparse.ArgumentTypeError, match=r"expected a finite number .*got"):
            parse(text)


def test_finite_float_bounds():
    import argparse

    from hydra_client.command import finite_float, fraction, positive_float

    assert finite_float(0, 10)("10") == 10.0 and finite_float(0, 10)("0") == 0.0
    assert positive_float("1e-9") == 1e-9 and fraction("0") == 0.0
    for parse, text in ((positive_float, "0"), (fraction, "1"), (finite_float(0, 10), "10.5"),
                        (finite_float(0, 10, hi_open=True), "10")):
        with pytest.raises(argparse.ArgumentTypeError):
            parse(text)


@pytest.mark.parametrize("text", ["-1", "1.5", "inf", "nan", "65536", "x", ""])
def test_int_types_refuse_bad_values(text):
    import argparse

    from hydra_client.command import port

    with pytest.raises(argparse.ArgumentTypeError, match=r"expected an integer in 0..65535, got"):
        port(text)


def test_int_type_bounds():
    import argparse

    from hydra_client.command import int_in, non_negative_int, positive_int, seed

    assert positive_int("1") == 1 and non_negative_int("0") == 0 and int_in(1, 64)("64") == 64
    assert seed(str(2 ** 63 - 1)) == 2 ** 63 - 1
    for parse, text in ((positive_int, "0"), (non_negative_int, "-1"), (int_in(1, 64), "65"), (seed, "-1"),
                        (seed, str(2 ** 63))):
        with pytest.raises(argparse.ArgumentTypeError):
            parse(text)


def test_a_bad_flag_is_one_line_naming_it(capsys):
    from hydra_client.command import CommandParser, finite_float

    ap = CommandParser(prog="tool")
    ap.add_argument("--grace", type=finite_float(0, 3600), default=5.0)
    assert run_command(ap.parse_args, ["--grace", "inf"], prog="tool") == EXIT_USAGE
    err = capsys.readouterr().err
    assert err == "tool: error: argument --grace: expected a finite number >= 0 and <= 3600, got 'inf'\n"


def test_messages_are_one_line_and_name_the_command_once(capsys):
    assert run_command(_raising(ValueError("bad\n  thing")), [], prog="tool") == EXIT_USAGE
    assert run_command(_raising(SystemExit("tool record: --episodes must be >= 1")), [], prog="tool") == EXIT_USAGE
    assert capsys.readouterr().err == "tool: error: bad thing\ntool record: --episodes must be >= 1\n"
