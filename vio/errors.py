"""Exceptions of the vio package.

Every error a user can cause (bad files, bad config, failed initialisation) is a
``VioError``; the CLI catches it once, prints its one-line message and exits 2.
Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

from pathlib import Path


class VioError(Exception):
    """Base class of all user-facing errors; ``str(err)`` is a single line."""


class DatasetError(VioError):
    """A problem with an input file: ``path[:row]: reason``.

    ``row`` is the 1-based line number in the file where it applies.
    """

    def __init__(self, path: str | Path, reason: str, row: int | None = None) -> None:
        self.path = str(path)
        self.row = row
        self.reason = reason
        where = self.path if row is None else f"{self.path}:{row}"
        super().__init__(f"{where}: {reason}")


class ConfigError(VioError):
    """Invalid configuration (unknown key, wrong type, value out of range)."""


class InitError(VioError):
    """The estimator could not initialise (e.g. no standstill, no parallax)."""


class EstimatorError(VioError):
    """The estimator diverged or could not recover from a solver failure."""


class EvalError(VioError):
    """Evaluation impossible (no overlap, too few matched poses, ...)."""
