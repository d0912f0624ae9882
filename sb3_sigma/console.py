"""What every command-line program of the package shares: one error policy and the argparse
helpers.

A :class:`~sb3_sigma.errors.UserError` (or an ``OSError``: a missing file, a full disk) raised in
a program is reported as ONE line ``<prog>: error: <message>`` on stderr with exit status 2, never
a traceback; anything else is a bug and keeps its traceback::

    from sb3_sigma.console import run_cli

    def main(argv=None) -> int: ...

    if __name__ == "__main__":
        raise SystemExit(run_cli(main, prog="train.py"))
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any

from .errors import UsageError, UserError

#: What the programs report as one line instead of a traceback.
USER_ERRORS: tuple[type[BaseException], ...] = (UserError, OSError)


@contextmanager
def user_errors(prog: str) -> Iterator[None]:
    """Turn a user error raised in the block into one stderr line and ``SystemExit(2)``.

    A closed output pipe (``sb3-sigma solve ... | head``) exits with status 1 and no message.

    :param prog: the program name that starts the line.
    """
    try:
        yield
    except BrokenPipeError:
        # The reader went away (e.g. "| head"): not an error worth a line; silence the final flush.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        raise SystemExit(1) from None
    except USER_ERRORS as error:
        message = " ".join(str(error).split()) or type(error).__name__
        print(f"{prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2) from None


def run_cli(
    main_fn: Callable[[Sequence[str] | None], int | None],
    argv: Sequence[str] | None = None,
    prog: str = "sb3-sigma",
) -> int:
    """Run a command-line entry point under :func:`user_errors`.

    :param main_fn: parses ``argv`` and does the work; returns an exit status (``None`` = 0).
    :param argv: the arguments (``None``: ``sys.argv[1:]``).
    :param prog: the program name for error lines.
    :raises SystemExit: status 2 on a user error (``--help`` exits 0 as usual).
    :return: the exit status of ``main_fn``.
    """
    with user_errors(prog):
        return main_fn(argv) or 0


def run_program(main_fn: Callable[..., int | None], prog: str) -> int:
    """Run ``main_fn(argv, prog=prog)`` on ``sys.argv`` under :func:`user_errors`: the program
    name appears in its usage, its error lines and what it records of its command line."""
    return run_cli(lambda argv: main_fn(argv, prog=prog), prog=prog)


@contextmanager
def signal_handlers(handlers: Mapping[int, Any]) -> Iterator[None]:
    """Install ``handlers`` (signal number -> handler, or ``signal.SIG_IGN``) while the block runs,
    and put the previous ones back after it. Python installs handlers only in the main thread;
    elsewhere the block runs with the handlers as they are.

    :param handlers: e.g. ``{signal.SIGTERM: handler}``.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {signum: signal.signal(signum, handler) for signum, handler in handlers.items()}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


@contextmanager
def signals_held(signums: Sequence[int] = (signal.SIGINT, signal.SIGTERM)) -> Iterator[None]:
    """Hold ``signums`` while the block runs and deliver them after it, to the handlers that were
    installed: Ctrl-C never lands inside a write that cannot be interrupted cleanly (``torch.save``
    turns a ``KeyboardInterrupt`` in the middle of its zip into a ``RuntimeError``). Outside the
    main thread the block runs as it is.

    :param signums: the signals to hold.
    """
    held: list[int] = []
    with signal_handlers({signum: lambda signum, frame: held.append(signum) for signum in signums}):
        yield
    for signum in dict.fromkeys(held):
        signal.raise_signal(signum)


class ArgumentParser(argparse.ArgumentParser):
    """An ``argparse`` parser whose errors raise :class:`~sb3_sigma.errors.UsageError`."""

    def error(self, message: str):
        raise UsageError(f"{message} (see '{self.prog} --help')")


def positive_int(text: str) -> int:
    """An argparse type: an integer of at least 1."""
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def positive_float(text: str) -> float:
    """An argparse type: a finite number above 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be above 0, got {text}")
    return value


def non_negative_int(text: str) -> int:
    """An argparse type: an integer of at least 0."""
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be at least 0, got {value}")
    return value


def discount_factor(text: str) -> float:
    """An argparse type: a discount factor in (0, 1]."""
    value = _float(text)
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {text}")
    return value


def unit_fraction(text: str) -> float:
    """An argparse type: a fraction in [0, 1]."""
    value = _float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text}")
    return value


def duration_text(seconds: float) -> str:
    """A duration as progress lines show it: ``2h15m``, ``7m05s``, ``42s``."""
    seconds = int(round(seconds))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    if hours:
        return f"{hours}h{minutes:02d}m"
    return f"{minutes}m{secs:02d}s" if minutes else f"{secs}s"


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
