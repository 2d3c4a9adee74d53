"""Project-wide error and warning types: every bad input ends in one of these, one line long."""

from __future__ import annotations


class PiHError(Exception):
    """Base of every error the CLI turns into a one-line message and exit code 2."""


class SceneError(PiHError, ValueError):
    """A Scene (or one of its parts) is inconsistent: wrong shapes, NaNs, dangling references."""


class DataFormatError(PiHError):
    """A file on disk is missing, unreadable or not in the expected format.

    The message always starts with the offending path so that a user knows which file to fix.
    """

    def __init__(self, path: object, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")

    def __reduce__(self):
        # Rebuilt from (path, reason), not from the message: a worker process's error crosses
        # to the parent intact (the default pickle would call __init__ with the message alone).
        return (type(self), (self.path, self.reason))


class CheckpointError(PiHError):
    """A checkpoint file is missing, corrupt, or of the wrong kind."""


class DataRepairWarning(UserWarning):
    """Data was still usable after a documented repair (e.g. dangling successor ids dropped)."""
