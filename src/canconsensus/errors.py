"""The project's exception tree: one base, each class also a built-in.

Every error that a user can cause by bad input is one of these, and the CLI
prints its message as one line (no traceback without ``--debug``).
"""

from __future__ import annotations

__all__ = [
    "CanConsensusError",
    "DbcError",
    "GraphError",
    "KeyFileError",
    "LogFormatError",
    "NodeTimeoutError",
    "ParameterError",
    "ScenarioError",
    "first_line",
]


class CanConsensusError(Exception):
    """Base of every canconsensus error."""


class ParameterError(CanConsensusError, ValueError):
    """A bad numeric parameter; the message starts with the parameter's name."""


class GraphError(CanConsensusError, ValueError):
    """A communication graph that cannot carry leader-following consensus."""


class ScenarioError(CanConsensusError, ValueError):
    """A scenario file that is malformed; the message names the file and the key."""


class DbcError(CanConsensusError, ValueError):
    """A DBC that does not match the scenario (missing message, narrow signal, ...)."""


class LogFormatError(CanConsensusError, ValueError):
    """A traffic log that cannot be read (unknown suffix, damaged beyond use)."""


class NodeTimeoutError(CanConsensusError, TimeoutError):
    """A node waited longer than its deadline for the frames of a step."""


class KeyFileError(CanConsensusError, ValueError):
    """A SecOC key file that is missing or malformed, or that lacks a node's key; the
    message names the file (and the key and line where it can), never the key itself."""


def first_line(exc: BaseException, default: str | None = None) -> str:
    """An error's first line, for a one-line message: its text up to the first newline,
    or, for an error without text, ``default`` (the error's type name if None)."""
    text = str(exc)
    if text:
        return text.splitlines()[0]
    return type(exc).__name__ if default is None else default
