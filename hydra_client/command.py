"""The boundary every hydra-nav command runs its ``main`` inside: a user sees one line naming what
was wrong and the command exits 2, never a Python traceback. Bad input (a file, a flag, a field)
is a ValueError or an OSError with a message that names it; anything else is a bug, reported as
one with the package version (``HYDRA_TRACEBACK=1`` shows the traceback for the report).

The flag types here (:func:`finite_float`, :func:`int_in` and their short forms) make argparse
refuse a number that is not finite or out of range, naming the flag, before anything runs.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import traceback
from collections.abc import Callable, Sequence

__all__ = ["EXIT_USAGE", "CommandParser", "finite_float", "fraction", "int_in", "non_negative_float", "non_negative_int",
           "package_version", "port", "positive_float", "positive_int", "run_command", "seed"]

EXIT_USAGE = 2  # argparse's own code for bad usage; every command uses it for bad input too
_INTERRUPTED = 130  # 128 + SIGINT, as a shell reports it


def package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("hydra-nav")
    except PackageNotFoundError:  # a source checkout that was never installed
        return "unknown"


def _os_message(e: OSError) -> str:
    """An OSError as one line that keeps the system's reason ("No space left on device")."""
    text = str(e)
    reason = os.strerror(e.errno) if e.errno else ""
    if reason and reason not in text:
        text = f"{text} ({reason})"
    return text


def _one_line(text: str) -> str:
    return " ".join(text.split())


def run_command(main: Callable[[Sequence[str] | None], int | None], argv: Sequence[str] | None = None, *,
                prog: str) -> int:
    """``main(argv)``'s exit code; a failure becomes one line on stderr and :data:`EXIT_USAGE`."""
    try:
        code = main(argv)
    except SystemExit as e:  # argparse and explicit exits keep their code
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else EXIT_USAGE)
        if not isinstance(e.code, (int, type(None))):  # a message: kept as it is when it names the command
            text = _one_line(str(e.code))
            print(text if text.startswith(prog) else f"{prog}: error: {text}", file=sys.stderr)
        return code
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return _INTERRUPTED
    except (ValueError, OSError) as e:
        message = _os_message(e) if isinstance(e, OSError) else str(e)
        print(f"{prog}: error: {_one_line(message) or type(e).__name__}", file=sys.stderr)
        return EXIT_USAGE
    except RecursionError:
        print(f"{prog}: error: the input is nested too deeply to read", file=sys.stderr)
        return EXIT_USAGE
    except MemoryError:
        print(f"{prog}: error: out of memory reading the input", file=sys.stderr)
        return EXIT_USAGE
    except Exception as e:  # noqa: BLE001 -- a bug: reported as one, never as a bare trace
        if os.environ.get("HYDRA_TRACEBACK"):
            traceback.print_exc()
        print(f"{prog}: internal error ({type(e).__name__}: {_one_line(str(e))}) in hydra-nav {package_version()}; "
              f"please report it with the command line (HYDRA_TRACEBACK=1 shows the traceback)", file=sys.stderr)
        return EXIT_USAGE
    return 0 if code is None else int(code)


class CommandParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (``PROG: error: ...``), exit status 2."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {_one_line(message)}\n")


# --- flag types: argparse ``type=`` callables; a bad value is an error naming the flag ----------------

def _bounds(lo, hi, lo_open: bool, hi_open: bool) -> str:
    parts = [f"{'>' if lo_open else '>='} {lo:g}" if lo is not None else "",
             f"{'<' if hi_open else '<='} {hi:g}" if hi is not None else ""]
    return " and ".join(p for p in parts if p)


def finite_float(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
                 hi_open: bool = False) -> Callable[[str], float]:
    """A flag type: a finite number in [lo, hi] (``lo_open``/``hi_open`` exclude the end; None =
    unbounded). inf and nan are refused: a flag is a quantity, never "no limit"."""
    want = "a finite number" + (f" {_bounds(lo, hi, lo_open, hi_open)}" if lo is not None or hi is not None else "")

    def parse(text: str) -> float:
        try:
            value = float(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}") from None
        if not (math.isfinite(value) and (lo is None or (value > lo if lo_open else value >= lo))
                and (hi is None or (value < hi if hi_open else value <= hi))):
            raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}")
        return value

    parse.__name__ = "number"  # argparse's fallback message names the type
    return parse


def int_in(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """A flag type: an integer in [lo, hi] (None = unbounded on that side)."""
    if lo is not None and hi is not None:
        want = f"an integer in {lo}..{hi}"
    else:
        want = "an integer" + (f" >= {lo}" if lo is not None else "") + (f" <= {hi}" if hi is not None else "")

    def parse(text: str) -> int:
        try:
            value = int(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}") from None
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}")
        return value

    parse.__name__ = "integer"
    return parse


positive_int = int_in(1)
non_negative_int = int_in(0)
positive_float = finite_float(0, lo_open=True)
non_negative_float = finite_float(0)
fraction = finite_float(0, 1, hi_open=True)  # a share of something, 1 excluded (e.g. a held-out split)
port = int_in(0, 65535)  # 0 = any free port, where a command allows it
seed = int_in(0, 2 ** 63 - 1)  # what torch.manual_seed and numpy's generators both take
