"""Error types the CLI maps to exit codes (docs/design.md section 7).

`UsageError` (bad usage or bad input, exit 2) and `WorkError` (a failure while working, exit 1)
carry a one-line message that names the problem; the CLI prints it without a traceback.
"""

from __future__ import annotations

__all__ = ["LatentbenchError", "UsageError", "DatasetError", "WorkError"]


class LatentbenchError(Exception):
    """Base class: an error with a one-line, user-facing message."""

    exit_code: int = 1


class UsageError(LatentbenchError):
    """Bad usage or bad input: an unknown option value, an impossible setting (exit status 2)."""

    exit_code = 2


class DatasetError(UsageError):
    """A dataset file that is missing, corrupt or not in latentbench's format (exit status 2)."""


class WorkError(LatentbenchError):
    """A failure during work, e.g. training diverged (exit status 1)."""

    exit_code = 1
