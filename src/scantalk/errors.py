"""The one exception family of scantalk.

Every error a user can cause (bad file, bad audio, incompatible checkpoint, bad config)
is raised as a subclass of :class:`ScanTalkError` with a message that names the input
and, where possible, the fix.
"""

from __future__ import annotations


class ScanTalkError(Exception):
    """Base class of every error raised on purpose by scantalk."""


class MeshError(ScanTalkError, ValueError):
    """A mesh file or array that cannot be read, written or used (names the file)."""


class OperatorError(ScanTalkError, RuntimeError):
    """Surface operators that cannot be computed (e.g. an eigen-solve that does not converge)."""


class AudioError(ScanTalkError, ValueError):
    """Audio that cannot be decoded or used (silent, too short, NaN, unsupported)."""


class CheckpointError(ScanTalkError, ValueError):
    """A checkpoint that is missing, truncated or does not match its config."""


class ConfigError(ScanTalkError, ValueError):
    """A configuration whose values are invalid or inconsistent."""


class DataError(ScanTalkError, ValueError):
    """A dataset file or layout that is missing or inconsistent (names the file)."""


class ExportError(ScanTalkError, RuntimeError):
    """An animation that cannot be written in the requested format or location."""
