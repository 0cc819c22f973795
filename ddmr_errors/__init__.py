"""The one error contract of ddmr-hil: ``UserError`` marks what the user can fix.

This package is not a block of the diagram: it imports nothing of the
project (the standard library only), so every block -- ``plant_fmu``,
``controller``, ``hil`` and ``logs`` -- may import it without adding an edge
between blocks. Each block keeps its own error types (``ScenarioError``,
``SettingsError``, ``PlantParameterError``, ``LogError``, ...) and derives
them from :class:`UserError`; the command line checks this class and nothing
else (as python-can's ``CanError`` family and click's ``UsageError`` do).

A ``UserError`` carries what to print (one line, naming the file, the key
and the value the user gave) and the exit status: :data:`EXIT_BAD_INPUT` for
input to fix, :data:`EXIT_RUN_FAILED` for a run that started and failed (its
log closed and its report written before the error reaches the command line).
"""
from __future__ import annotations

from typing import Any

EXIT_RUN_FAILED, EXIT_BAD_INPUT = 1, 2

_UNSET: Any = object()

__all__ = ["EXIT_BAD_INPUT", "EXIT_RUN_FAILED", "FileKeyError", "RunFailedError", "UserError", "one_line"]


def one_line(text: str) -> str:
    """``text`` with its line breaks and runs of blanks folded into single spaces."""
    return " ".join(str(text).split())


class UserError(Exception):
    """An error the user can act on: a bad file, key or value, or a run that failed.

    ``file``, ``key`` and ``value`` name what the user gave (any may be None
    when it does not apply); ``str()`` is one line. Subclasses set
    ``exit_status`` (class attribute) when they are not bad input.
    """

    exit_status: int = EXIT_BAD_INPUT

    def __init__(self, message: str = "", *, file: Any = None, key: str | None = None, value: Any = _UNSET,
                 exit_status: int | None = None):
        super().__init__(message)
        self.file = None if file is None else str(file)
        self.key = key
        self.value = None if value is _UNSET else value
        self.has_value = value is not _UNSET
        if exit_status is not None:
            self.exit_status = exit_status

    def __str__(self) -> str:
        return one_line(super().__str__())


class RunFailedError(UserError):
    """A run that started and failed for a reason outside the code (its log and report are written)."""

    exit_status = EXIT_RUN_FAILED


class FileKeyError(UserError, ValueError):
    """A key of an input file with a bad value: ``FILE: KEY = VALUE: REASON``, bad input.

    The shared shape of the scenario, sweep and tuning files' errors; a subclass names
    the file kind it stands in for when no path is known (``unnamed``).
    """

    unnamed = "<input>"

    def __init__(self, file: Any, key: str, value: Any, reason: str):
        file = str(file) if file else self.unnamed
        self.reason = reason
        super().__init__(f"{file}: {key} = {value!r}: {reason}", file=file, key=key, value=value)
