"""Errors in what a user gave us (a flag, a path, a checkpoint, a dataset), and how CLIs report them.

``UserError`` marks an error whose message alone tells the user what to fix: the command-line
entry points print it as one line (``error: ...``) and exit with status 2. Any other exception is
a bug or an unexpected condition and keeps its full traceback. Each concrete error also derives
from the builtin its callers already expect (``ValueError``, ``KeyError``, ``FileNotFoundError``).
"""
from __future__ import annotations

import functools
import os
import sys
from typing import Callable


class UserError(Exception):
    """Base of the errors a CLI reports in one line."""


class ConfigError(UserError, ValueError):
    """A configuration value that cannot work; the message names the key."""


class UnknownNameError(UserError, KeyError):
    """An unknown task, preset, dataset or expert name; the message lists the valid ones."""

    def __str__(self) -> str:  # KeyError would print the message in quotes
        return str(self.args[0]) if self.args else ""


class MissingPathError(UserError, FileNotFoundError):
    """A file or directory the user named does not exist or holds nothing usable."""


# Environment variable that makes the CLIs re-raise user errors with their tracebacks.
TRACEBACK_ENV = "MLA_JAX_TRACEBACK"


def one_line(error: BaseException) -> str:
    """``error: <message>`` on one line (newlines in the message become ' | ')."""
    text = " | ".join(line.strip() for line in str(error).splitlines() if line.strip())
    return f"error: {text or type(error).__name__}"


def report_user_errors(main: Callable[..., int]) -> Callable[..., int]:
    """Wraps a CLI ``main``: a :class:`UserError` prints one line to stderr and returns 2;
    other exceptions propagate (with their traceback). ``MLA_JAX_TRACEBACK=1`` re-raises all."""

    @functools.wraps(main)
    def wrapped(*args, **kwargs):
        try:
            return main(*args, **kwargs)
        except UserError as error:
            if os.environ.get(TRACEBACK_ENV, "") not in ("", "0"):
                raise
            print(one_line(error), file=sys.stderr)
            return 2

    return wrapped
