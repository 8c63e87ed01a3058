"""The one error path of every ``python -m n2m_drake.<tool>``: a user's mistake is one line,
a bug is a traceback.

A tool's ``main(argv)`` raises :class:`UserError` (or a subclass: ``ScenarioError``, the two
``CheckpointError`` classes, ``DemoFormatError``, ``RolloutFormatError``, :class:`StopSignalError`)
for what the user can fix, and its ``__main__`` block is ``raise SystemExit(run_main(main))``.
:func:`run_main` prints a user error as ``<tool>: error: <message>`` on one line and returns 2
(an interruption: 128 + the signal); anything else propagates with its traceback. The argparse
types below reject non-positive counts and steps at parse time, and the output checks run
before any work starts, so no result is computed only to be lost at the end.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path


class UserError(Exception):
    """A mistake the user can fix (a bad argument, file or path); the message says which
    and how. ``exit_code`` is what :func:`run_main` returns."""

    exit_code = 2


class StopSignalError(UserError):
    """The run was stopped by SIGTERM or SIGINT (exit code 128 + the signal number)."""

    def __init__(self, signum: int, message: str | None = None):
        self.signum = int(signum)
        self.exit_code = 128 + self.signum
        super().__init__(message or f"stopped by {signal.Signals(self.signum).name}")


def _raise_interrupted(signum, frame) -> None:
    raise StopSignalError(signum)


def tool_name(main: Callable) -> str:
    """``python -m n2m_drake.<tool>`` for a tool's ``main`` (also when run as ``__main__``)."""
    module = main.__module__
    if module == "__main__":
        spec = getattr(sys.modules["__main__"], "__spec__", None)
        module = spec.name if spec is not None else Path(sys.argv[0]).stem
    return f"python -m {module}"


def one_line(message: str) -> str:
    """The message's non-empty lines joined by '; ' (a wrapped library message stays one line)."""
    return "; ".join(line.strip() for line in str(message).splitlines() if line.strip())


def run_main(main: Callable, argv: Sequence[str] | None = None) -> int:
    """Runs ``main(argv)`` and returns the process exit status.

    A :class:`UserError` is printed on stderr as one line and gives its ``exit_code``;
    Ctrl-C (KeyboardInterrupt) gives 130, and SIGTERM raises :class:`StopSignalError` so that
    ``finally`` blocks and context managers run before the exit. Any other exception is a
    bug and propagates with its traceback. A ``main`` that returns an int returns that
    status, anything else (None, a run directory) is success.
    """
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _raise_interrupted)
    try:
        result = main(argv)
    except UserError as e:
        print(f"{tool_name(main)}: error: {one_line(e)}", file=sys.stderr, flush=True)
        return e.exit_code
    except KeyboardInterrupt:
        print(f"{tool_name(main)}: error: interrupted (Ctrl-C)", file=sys.stderr, flush=True)
        return 128 + signal.SIGINT
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return result if isinstance(result, int) and not isinstance(result, bool) else 0


# -- argparse types: rejected at parse time, with argparse's usage line ---------------------


def _number(text: str, kind: type, lowest: float, *, above: bool = False):
    """``text`` as a finite ``kind`` that is >= ``lowest`` (> with ``above``)."""
    what = f"{'a whole number' if kind is int else 'a number'} {'>' if above else '>='} {lowest}"
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if not math.isfinite(value) or value < lowest or (above and value == lowest):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text}")
    return value


def positive_int(text: str) -> int:
    """A count that must be at least 1 (trials, episodes, successes, steps)."""
    return _number(text, int, 1)


def nonneg_int(text: str) -> int:
    """A whole number >= 0 (worker counts where 0 means in-process)."""
    return _number(text, int, 0)


def add_workers_argument(parser: argparse.ArgumentParser, default: int = 2) -> None:
    """``--workers``: trial worker processes (`pool.run_pool`; 0 runs the trials in this
    process, for a debugger)."""
    parser.add_argument(
        "--workers",
        type=nonneg_int,
        default=default,
        help="worker processes, each replaced by a fresh one every few trials "
        "(0: run in this process, for a debugger; it grows ~28 MB a rollout)",
    )


def positive_float(text: str) -> float:
    """A finite number > 0 (steps, sizes, rates)."""
    return _number(text, float, 0.0, above=True)


def nonneg_float(text: str) -> float:
    """A finite number >= 0 (durations, half-widths)."""
    return _number(text, float, 0.0)


class DefaultsHelpFormatter(
    argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter
):
    """Keeps the description's layout and shows each option's default once: not when it is
    None (the help then says what happens instead) nor when the help already names it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default is None or "default" in text:
            return text
        return super()._get_help_string(action)


# -- inputs and outputs checked before any work ---------------------------------------------


def check_output_dir(path: str | Path, what: str = "--output_dir") -> Path:
    """``path`` if it is, or can be made, a writable folder; else a UserError naming the
    part of it that is in the way (a file, a folder without write permission)."""
    path = Path(path)
    for part in (path, *path.parents):
        if not part.exists():
            continue
        if not part.is_dir():
            needed = "" if part == path else f" (it would hold {path})"
            raise UserError(f"{what}: {part} is a file, not a folder{needed}")
        if not os.access(part, os.W_OK | os.X_OK):
            raise UserError(f"{what}: {part} is not writable")
        break
    return path


def check_output_file(path: str | Path, what: str = "--output") -> Path:
    """``path`` if a file can be written there (it may exist: it is replaced); else a
    UserError (the path is a folder, or its folder cannot be made)."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{what}: {path} is a folder; give the path of a file to write")
    check_output_dir(path.parent, what)
    return path


def check_input_file(path: str | Path, what: str) -> Path:
    """``path`` if it is an existing file; else a UserError."""
    path = Path(path)
    if not path.is_file():
        found = "is a folder" if path.is_dir() else "does not exist"
        raise UserError(f"{what}: {path} {found}; give an existing file")
    return path


def parse_json_object(text: str, what: str, fix: str) -> dict:
    """The JSON object ``text`` holds; else a UserError naming ``what`` (an option, a file)
    and saying how to ``fix`` it."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise UserError(
            f"{what}: not valid JSON ({e.msg} at line {e.lineno}, column {e.colno}); {fix}"
        ) from None
    if not isinstance(value, dict):
        raise UserError(f"{what}: holds a JSON {type(value).__name__}, not an object; {fix}")
    return value
