"""lasercal: calibrate a robot's thermal and visible cameras against a terrestrial laser scan.

Each subcommand lives in ``lasercal/commands/<name>.py`` with a ``register(subparsers)`` function that only adds its
arguments; heavy libraries (numpy, OpenCV, open3d) are imported inside the command's ``run`` so that
``lasercal --help`` and ``lasercal --version`` answer at once.

Known errors (:class:`lasercal.errors.LasercalError`) become one ``error: ...`` line on stderr and exit status 2;
anything else is a bug and shows its traceback. The command line stamped into every file a command writes is built
here once, from the arguments parsed, as ``args.command_line`` (:func:`lasercal.provenance.command_line`).
"""

from __future__ import annotations

import argparse
import importlib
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


def main(argv: list[str] | None = None) -> int:
    """Run one command; ``argv`` the arguments after the program name (default ``sys.argv[1:]``). Returns the exit
    status."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from .errors import LasercalError
    from .provenance import command_line

    args.command_line = command_line(argv)

    try:
        rc = args.func(args)
    except LasercalError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `lasercal ... | head`: the reader went away; not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
