"""The error types every stage raises; the CLI maps them to exit codes."""

from __future__ import annotations

from pathlib import Path


class RcmactError(Exception):
    """Base class of errors the user can act on. The message is one line."""

    exit_code = 2


class InputError(RcmactError):
    """Bad input: a file, field or option that cannot be used (exit 2)."""

    def __init__(self, reason: str, path: str | Path | None = None, field: str | None = None):
        self.reason = reason
        self.path = None if path is None else str(path)
        self.field = field
        parts = [p for p in (self.path, field) if p]
        super().__init__(": ".join(parts + [reason]))


class ConfigError(InputError):
    """A stage configuration value is out of range (exit 2)."""

    def __init__(self, name: str, value, reason: str):
        super().__init__(f"{reason} (got {value!r})", field=f"--{name.replace('_', '-')}")


class GeometryError(ValueError):
    """Degenerate geometry (collinear or coincident points); stages wrap it in an InputError."""
