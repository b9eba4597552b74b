"""The boundary every hydra-nav command runs its ``main`` inside: a user sees one line naming what
was wrong and the command exits 2, never a Python traceback. Bad input (a file, a flag, a field)
is a ValueError or an OSError with a message that names it; anything else is a bug, reported as
one with the package version (``HYDRA_TRACEBACK=1`` shows the traceback for the report).
"""
from __future__ import annotations

import os
import sys
import traceback
from collections.abc import Callable, Sequence

__all__ = ["EXIT_USAGE", "run_command", "package_version"]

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


def run_command(main: Callable[[Sequence[str] | None], int | None], argv: Sequence[str] | None = None, *,
                prog: str) -> int:
    """``main(argv)``'s exit code; a failure becomes one line on stderr and :data:`EXIT_USAGE`."""
    try:
        code = main(argv)
    except SystemExit as e:  # argparse and explicit exits keep their code
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else EXIT_USAGE)
        if not isinstance(e.code, (int, type(None))):
            print(f"{prog}: error: {e.code}", file=sys.stderr)
        return code
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return _INTERRUPTED
    except (ValueError, OSError) as e:
        message = _os_message(e) if isinstance(e, OSError) else str(e)
        print(f"{prog}: error: {message}", file=sys.stderr)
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
        print(f"{prog}: internal error ({type(e).__name__}: {e}) in hydra-nav {package_version()}; please "
              f"report it with the command line (HYDRA_TRACEBACK=1 shows the traceback)", file=sys.stderr)
        return EXIT_USAGE
    return 0 if code is None else int(code)
