"""Provenance stamped into the files lasercal writes: the exact command that made them, and when.

The command line is built here and nowhere else. :func:`lasercal.cli.main` builds it once from the arguments it
parses (``args.command_line``) and every command passes it down to the writers (``calibration.yaml``, the history
versions, exports, registrations, camera_info files), so a command run in-process (``main([...])`` from a test or a
script) is named by its own arguments, not by the host process's. A library writer called without a command (a
notebook, a script) names the process it runs in: :func:`command_line` with no arguments.
"""

from __future__ import annotations

import datetime as _dt
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

PROGRAM = "lasercal"


def command_line(argv: Sequence[str] | None = None) -> str:
    """The command that produced a file, shell-quoted (``shlex.join``) so that it can be pasted back into a shell.

    argv : the arguments after the program name, as :func:`lasercal.cli.main` parsed them: gives
        ``lasercal ARG ...``. None: this process's own command line (``sys.argv``): ``lasercal ARG ...`` when the
        process is the lasercal program (the ``lasercal`` script or ``python -m lasercal``), else the interpreter
        and its arguments (``python3 tools/bench_check.py --repeat 3``), which is what a library call from a script
        really ran.
    """
    if argv is not None:
        return shlex.join([PROGRAM, *map(str, argv)])
    argv0 = Path(sys.argv[0]) if sys.argv and sys.argv[0] else Path("")
    if argv0.name == PROGRAM or (argv0.name == "__main__.py" and argv0.parent.name == PROGRAM):
        return shlex.join([PROGRAM, *sys.argv[1:]])
    return shlex.join([Path(sys.executable).name or "python", *sys.argv])


def utc_timestamp() -> str:
    """Now, UTC, to the second, ISO 8601 with a ``Z``: ``2026-12-17T16:40:03Z`` (the ``time`` of file headers)."""
    return _dt.datetime.now(_dt.timezone.utc).replace(tzinfo=None).isoformat(timespec="seconds") + "Z"
