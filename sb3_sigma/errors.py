"""The errors a user can cause, all derived from :class:`UserError`.

The command-line programs (``sb3-sigma``, ``train.py``, ``evaluate.py``) print a :class:`UserError`
as one line, ``<prog>: error: <message>``, with exit status 2 and no traceback; any other
exception is a bug and keeps its traceback. Every message names the problem and the fix.

This module imports nothing from the package, so every layer can raise these.
"""

from __future__ import annotations


class UserError(Exception):
    """Something the user can fix: a bad flag, file, folder or setting."""


class UsageError(UserError):
    """A bad command line: unknown flag, missing argument, or a flag value of the wrong type."""


class ConfigError(UserError, ValueError):
    """An impossible or malformed combination of run settings."""


class ProblemError(UserError, ValueError):
    """A Dec-POMDP model is invalid (bad shapes, or rows that are not distributions), or there
    is no problem of that name."""


class EnumerationTooLarge(UserError, ValueError):
    """The exact solver would have to enumerate more policies than allowed."""


class TooLargeError(UserError, MemoryError):
    """A run, an evaluation or a solve would need more memory than is available."""


class RunError(UserError, RuntimeError):
    """A run folder that is missing, incomplete or does not match its config."""


class DivergedError(RunError):
    """Training produced a non-finite loss or Q-value."""


class SweepError(UserError, ValueError):
    """A sweep folder that is missing, in use, or was made with other settings."""


class ReportError(UserError, ValueError):
    """A sweep folder that cannot be reported on."""
