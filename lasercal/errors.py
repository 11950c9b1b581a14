"""One exception base class for every error a user can fix, the exit statuses, and how values are quoted.

The CLI (:func:`lasercal.cli.main`) turns a :class:`LasercalError` into one line ``error: ...`` on stderr and its
``exit_code``; any other exception is a bug: one line ``error: internal error ... (please report)``, exit status 2,
and the traceback in a log file whose path the line names (:mod:`lasercal.cli`).

Exit statuses of every command (``lasercal COMMAND --help`` adds a command's own meaning of 1):

====  =========================================================================================================
0     success
1     the command's own "not within tolerance" (check: drift, verify: misaligned, validate: images skipped)
2     bad input, an output place that cannot be written, or an internal error: one ``error:`` line
3     a partial result (:data:`EXIT_PARTIAL`): written, but something asked for is missing (a camera left out
      of a calibration, a history version that cannot be read); the first line printed says what
130   interrupted (Ctrl-C or SIGTERM): one line, nothing partial left behind
====  =========================================================================================================

Messages never carry a whole value read from a file: :func:`excerpt` quotes at most :data:`EXCERPT_CHARS`
characters of a string and only the type and size of a container (a YAML alias bomb must not be expanded into an
error line, a file named by mistake must not be printed), and every message is capped at :data:`MESSAGE_CHARS`.
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_INPUT = 2
EXIT_PARTIAL = 3
"""A result was written but is incomplete (a camera left out, a version unreadable); the first line says what."""
EXIT_INTERRUPTED = 130

EXCERPT_CHARS = 40
"""Longest excerpt of a value quoted in a message: enough to recognise a typo, too short to leak a file."""
MESSAGE_CHARS = 600
"""Longest message of an error (a path, a key, what is wrong and the fix fit in far less)."""


def excerpt(value, limit: int = EXCERPT_CHARS) -> str:
    """A short, quoted, single-line excerpt of ``value`` for a message.

    Strings are quoted (repr) and cut to ``limit`` characters with ``...`` and the full length; numbers and
    booleans are shown as they are; containers by their type and size only (never their items: a YAML alias bomb
    expands to gigabytes); anything else by its type name.
    """
    if value is None or isinstance(value, bool):
        return str(value)
    if isinstance(value, (int, float)):
        text = repr(value)
        return text if len(text) <= limit else text[:limit] + "..."
    if isinstance(value, (bytes, bytearray)):
        if len(value) <= limit:
            return repr(bytes(value))
        return repr(bytes(value[:limit])) + f"... ({len(value)} bytes)"
    if isinstance(value, str):
        if len(value) <= limit:
            return repr(value)
        return repr(value[:limit]) + f"... ({len(value)} characters)"
    if isinstance(value, dict) or hasattr(value, "keys"):
        try:
            return f"a mapping of {len(value)} keys"
        except TypeError:
            return "a mapping"
    if isinstance(value, (list, tuple, set, frozenset)):
        return f"a list of {len(value)} items"
    shape = getattr(value, "shape", None)
    if shape is not None:
        return f"an array of shape {tuple(shape)}"
    return f"a {type(value).__name__}"


def _cap(text: str) -> str:
    text = " ".join(str(text).split()) if ("\n" in text or "\r" in text) else text
    if len(text) > MESSAGE_CHARS:
        text = text[:MESSAGE_CHARS] + f"... (message cut at {MESSAGE_CHARS} characters)"
    return text


class LasercalError(Exception):
    """Bad input the user can fix. The message names the file, the field or value, and the fix.

    The text is one line of at most :data:`MESSAGE_CHARS` characters (longer text is cut, line breaks joined):
    quote values with :func:`excerpt`.
    """

    exit_code = EXIT_INPUT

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
        super().__init__(_cap(text))
        self.path = path
        self.key = key
        self.fix = fix


class InputError(LasercalError):
    """A file is missing, unreadable, or its content is invalid."""


class ValidationError(InputError):
    """A YAML/JSON document does not follow the schema of FORMATS.md."""


class DegenerateError(LasercalError):
    """The data cannot determine the quantity asked for (too few points, collinear, symmetric)."""


class UndeterminedError(DegenerateError):
    """A result was computed but the data do not determine part of it (a pan-tilt chain seen at one pan): refused
    rather than written with a sigma that reads too small. ``subjects`` names what is undetermined."""

    def __init__(self, message: str, *, subjects: tuple = (), **kw):
        super().__init__(message, **kw)
        self.subjects = tuple(subjects)


class OutputError(LasercalError):
    """An output place cannot be written (a file where a folder is needed, read-only, full); nothing was written."""


class Interrupted(BaseException):
    """Ctrl-C or SIGTERM: raised in the main thread by lasercal's signal handler (a BaseException, like
    KeyboardInterrupt, so that ``except Exception`` does not swallow it and writers remove their temporary files)."""

    def __init__(self, signal_name: str = "SIGINT"):
        super().__init__(signal_name)
        self.signal_name = signal_name
