"""lasercal: calibrate a robot's thermal and visible cameras against a terrestrial laser scan.

Each subcommand lives in ``lasercal/commands/<name>.py`` with a ``register(subparsers)`` function that only adds its
arguments; heavy libraries (numpy, OpenCV, open3d) are imported inside the command's ``run`` so that
``lasercal --help`` and ``lasercal --version`` answer at once.

Known errors (:class:`lasercal.errors.LasercalError`) become one ``error: ...`` line on stderr and exit status 2
(3 for a partial result, :mod:`lasercal.errors`); anything else is a bug: one line ``error: internal error ...
(please report ...)``, exit status 2, and the traceback in a log file the line names (:func:`internal_error_log`;
``LASERCAL_DEBUG=1`` lets it propagate instead). Every number option is checked finite and in range here
(:func:`check_numbers`); Ctrl-C and SIGTERM stop a command with one line (:mod:`lasercal.interrupts`).

The command line stamped into every file a command writes is built here once, from the arguments parsed, as
``args.command_line`` (:func:`lasercal.provenance.command_line`).
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys

from . import __version__

# Subcommand modules under lasercal/commands, in the order --help lists them.
COMMANDS = ["simulate", "validate", "scan_info", "scan_targets", "register", "sync", "intrinsics", "stereo",
            "design", "plan", "calibrate", "pose", "export", "report", "repeatability", "check", "history", "pick",
            "colorize", "verify", "doctor", "completion"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lasercal",
        description="Calibrate a robot's thermal and visible cameras against a terrestrial laser scan.",
        epilog="Run 'lasercal COMMAND --help' for the options of one command.")
    parser.add_argument("--version", action="version", version=f"lasercal {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"lasercal.commands.{name}")
        except ModuleNotFoundError as exc:  # a command under construction must not break the others
            if exc.name != f"lasercal.commands.{name}":
                raise
            continue
        module.register(sub)
    return parser


ANGLE_MAX_RAD = 4 * math.pi
"""Largest angle option accepted (two turns either way): beyond it a number in radians is a unit mistake (degrees,
microradians) or garbage, and trigonometry of 1e308 returns nonsense."""
NUMBER_ABS_MAX = 1e12
"""Largest magnitude of any other number option: no quantity lasercal takes in SI units comes near it (UTM
northings are below 1e7 m), while 1e308 overflows every product it enters."""
DEBUG_ENV = "LASERCAL_DEBUG"
"""Set to 1 to let an internal error propagate with its traceback instead of the one-line report (developers)."""
LOG_DIR_ENV = "LASERCAL_LOG_DIR"
"""Folder for the tracebacks of internal errors (default ``$XDG_STATE_HOME/lasercal``, ``~/.local/state/lasercal``,
else the system's temporary folder)."""


def _subparser(parser: argparse.ArgumentParser, command: str) -> argparse.ArgumentParser | None:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices.get(command)
    return None


def check_numbers(parser: argparse.ArgumentParser, args) -> None:
    """Every number option finite and in range (:data:`ANGLE_MAX_RAD` for ``*-rad`` options, :data:`NUMBER_ABS_MAX`
    for any other), checked once here for every command; raises InputError naming the option."""
    from .errors import InputError, excerpt

    sub = _subparser(parser, args.command)
    options = {a.dest: (a.option_strings[-1] if a.option_strings else a.dest) for a in (sub._actions if sub else ())}
    for dest, value in vars(args).items():
        values = value if isinstance(value, (list, tuple)) else [value]
        for v in values:
            if not isinstance(v, float):
                continue
            name = options.get(dest, dest)
            if not math.isfinite(v):
                raise InputError(f"{name} {excerpt(v)} is not a finite number", key=name,
                                 fix="give a plain number (nan and inf are not values)")
            limit = ANGLE_MAX_RAD if dest.endswith("_rad") else NUMBER_ABS_MAX
            if abs(v) > limit:
                unit = " rad" if dest.endswith("_rad") else ""
                raise InputError(f"{name} {v:g} is outside -{limit:g}..{limit:g}{unit}", key=name,
                                 fix="give the value in SI units (angles in radians)" if unit else
                                     "give the value in SI units")


def internal_error_log(command: str, exc: BaseException) -> str | None:
    """Write the traceback of an internal error to a new log file; return its path (None if none could be
    written)."""
    import datetime as dt
    import os
    import tempfile
    import traceback
    from pathlib import Path

    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    text = (f"lasercal {__version__} internal error in '{command}' at {stamp}\n"
            f"python {sys.version.split()[0]} on {sys.platform}\n\n"
            + "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)))
    folders = []
    if os.environ.get(LOG_DIR_ENV):
        folders.append(Path(os.environ[LOG_DIR_ENV]))
    state = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    folders += [Path(state) / "lasercal", Path(tempfile.gettempdir())]
    for folder in folders:
        try:
            folder.mkdir(parents=True, exist_ok=True)
            path = folder / f"lasercal-internal-error-{stamp}-{os.getpid()}.log"
            with open(path, "x", encoding="utf-8") as f:
                f.write(text)
            return str(path)
        except OSError:
            continue
    return None


def _report_internal(command: str, exc: BaseException) -> int:
    from .errors import EXIT_INPUT, excerpt

    log = internal_error_log(command, exc)
    where = f"the traceback is in {log}" if log else "no log could be written"
    what = "out of memory" if isinstance(exc, MemoryError) else f"{type(exc).__name__}: {excerpt(str(exc), 80)}"
    hint = (" (an input may be far larger than it should be)" if isinstance(exc, (MemoryError, RecursionError))
            else "")
    print(f"error: internal error in 'lasercal {command}' ({what}){hint}; {where} (please report it with that "
          f"file: this is a bug of lasercal, not of your input)", file=sys.stderr)
    return EXIT_INPUT


def main(argv: list[str] | None = None) -> int:
    """Run one command; ``argv`` the arguments after the program name (default ``sys.argv[1:]``). Returns the exit
    status (:mod:`lasercal.errors` lists them)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    import os

    from . import interrupts
    from .errors import EXIT_INTERRUPTED, Interrupted, LasercalError
    from .provenance import command_line

    interrupts.install()
    args.command_line = command_line(argv)
    try:
        check_numbers(parser, args)
        rc = args.func(args)
    except LasercalError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except (KeyboardInterrupt, Interrupted) as exc:
        how = getattr(exc, "signal_name", "Ctrl-C")
        print(f"error: interrupted ({how}); nothing partial was kept (earlier results are untouched)",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # `lasercal ... | head`: the reader went away; not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as exc:  # a bug: one line, the traceback in a log file
        if os.environ.get(DEBUG_ENV):
            raise
        return _report_internal(args.command, exc)
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
