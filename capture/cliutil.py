"""What every station command line shares: the error policy.

- A bad input or environment is one line on stderr and exit status 2: our own error classes
  (any exception class defined in the station's packages: ``SessionError``, ``ProcessError``,
  ``AlignError``, ``DeviceError``, ``DiskFull``, …), an
  ``OSError`` that names the file it concerns, and a ``ValueError``/``KeyError``/``OSError`` that
  our code raises on purpose (a ``raise`` statement in the station's own packages: the many checks of
  command-line values written before the error classes existed).
- Anything else is a bug: the traceback is kept, a line says it is a bug to report, exit 1. A
  ``ValueError`` from a library (``json`` refusing NaN, ``numpy`` refusing a file) is a bug too:
  it means we let an input through unchecked.
"""
from __future__ import annotations

import argparse
import linecache
import sys
import traceback
from pathlib import Path
from typing import Callable

__all__ = ["run", "is_expected", "BUG_LINE"]

_PACKAGES = {"align", "calibrate", "capture", "geometry", "gui", "process", "sim"}
_ROOT = Path(__file__).resolve().parent.parent
BUG_LINE = "this is a bug in the station, not in your input: please report it with the traceback above"


def _raised_by_us(e: BaseException) -> bool:
    """Whether the innermost frame of ``e``'s traceback is a ``raise`` statement in one of our
    packages (a deliberate input check), not a library call or a failed lookup."""
    tb = e.__traceback__
    if tb is None:
        return False
    while tb.tb_next is not None:
        tb = tb.tb_next
    path = Path(tb.tb_frame.f_code.co_filename).resolve()
    try:
        package = path.relative_to(_ROOT).parts[0]
    except (ValueError, IndexError):
        return False
    return package in _PACKAGES and linecache.getline(str(path), tb.tb_lineno).strip().startswith("raise")


def is_expected(e: BaseException) -> bool:
    """Whether ``e`` is a user-facing error (one line, exit 2) rather than a bug."""
    if any(c.__module__.split(".")[0] in _PACKAGES for c in type(e).__mro__):
        return True
    if isinstance(e, OSError) and e.filename is not None:
        return True
    if isinstance(e, (ValueError, KeyError, OSError)):
        return _raised_by_us(e)
    return False


def _message(e: BaseException) -> str:
    if isinstance(e, KeyError) and e.args:
        return str(e.args[0])
    if isinstance(e, OSError) and e.filename is not None and e.strerror:
        return f"{e.filename}: {e.strerror}"
    return str(e)


def run(parser: argparse.ArgumentParser, argv: list[str] | None = None,
        handlers: dict[str, Callable[[argparse.Namespace], int | None]] | None = None) -> int:
    """Parse ``argv``, call the handler of the chosen sub-command, apply the error policy."""
    args = parser.parse_args(argv)
    command = getattr(args, "command", None)
    if command is None or handlers is None or command not in handlers:
        parser.print_help()
        return 2 if command is None and handlers else 0
    try:
        return int(handlers[command](args) or 0)
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        if is_expected(e):
            print(f"{parser.prog}: error: {_message(e)}", file=sys.stderr)
            return 2
        traceback.print_exc()
        print(f"{parser.prog}: {BUG_LINE}", file=sys.stderr)
        return 1
