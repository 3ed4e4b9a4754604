"""Error types with messages that name the file, line and problem."""

from __future__ import annotations

from pathlib import Path


class CrowdGPError(Exception):
    """Base class of every error crowdgp raises on purpose."""


class DataError(CrowdGPError, ValueError):
    """Malformed or unusable input data.

    The message always names the file and, where it applies, the 1-based line number.
    """

    def __init__(self, path: str | Path | None, problem: str, line: int | None = None):
        self.path = None if path is None else Path(path)
        self.line = line
        self.problem = problem
        where = "" if path is None else f"{path}"
        if line is not None:
            where += f", line {line}"
        super().__init__(f"{where}: {problem}" if where else problem)


class DataNotFoundError(CrowdGPError, FileNotFoundError):
    """No scene folder could be found; the message says how to get one."""


class ModelFileError(CrowdGPError, ValueError):
    """A model or result file that is truncated, tampered with, or from an incompatible version."""


class ConfigError(CrowdGPError, ValueError):
    """An invalid configuration value."""


class CrowdGPWarning(UserWarning):
    """A result that is computed but rests on little data or on a fit pinned at its bounds."""
