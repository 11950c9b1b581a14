"""One exception base class for every error a user can fix.

The CLI turns a :class:`LasercalError` into one line ``error: ...`` on stderr and exit status 2; anything else is a
bug and shows its traceback.
"""

from __future__ import annotations


class LasercalError(Exception):
    """Bad input the user can fix. The message names the file, the field or value, and the fix."""

    exit_code = 2

    def __init__(self, message: str, *, path: str | None = None, key: str | None = None, fix: str | None = None):
        parts = []
        if path:
            parts.append(str(path))
        if key:
            parts.append(f"'{key}'")
        where = ": ".join(parts) if parts else ""
        text = f"{where}: {message}" if where else message
        if fix:
            text = f"{text}; {fix}"
        super().__init__(text)
        self.path = path
        self.key = key
        self.fix = fix


class InputError(LasercalError):
    """A file is missing, unreadable, or its content is invalid."""


class ValidationError(InputError):
    """A YAML/JSON document does not follow the schema of FORMATS.md."""


class DegenerateError(LasercalError):
    """The data cannot determine the quantity asked for (too few points, collinear, symmetric)."""
