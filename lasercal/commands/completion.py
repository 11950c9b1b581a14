"""lasercal completion: print the shell completion script for lasercal (bash or zsh), generated from its parsers.

    lasercal completion bash > ~/.local/share/bash-completion/completions/lasercal     # bash (then a new shell)
    lasercal completion zsh > ~/.zfunc/_lasercal    # zsh, with fpath+=(~/.zfunc); autoload -U compinit; compinit
    eval "$(lasercal completion bash)"              # this shell only

Subcommands, options and their choices complete; file arguments complete as paths. The script is static (made by
shtab from the same parsers as --help), so completing costs no Python start-up; re-run it after an upgrade.
"""

from __future__ import annotations

import argparse

SHELLS = ("bash", "zsh")


def register(sub) -> None:
    p = sub.add_parser("completion", help="print the shell completion script (bash, zsh)", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("shell", choices=SHELLS, help="the shell to complete for")
    p.set_defaults(func=run)


def run(args) -> int:
    import sys

    from ..cli import build_parser
    from ..errors import InputError

    try:
        import shtab
    except ImportError:
        raise InputError("shell completion needs the shtab package, which is not installed",
                         fix="pip install shtab (it is one of lasercal's dependencies: pip install -e .)") from None
    parser = build_parser()
    _complete_paths(parser, shtab.FILE)
    sys.stdout.write(shtab.complete(parser, shell=args.shell))
    return 0


def _complete_paths(parser: argparse.ArgumentParser, how) -> None:
    """Arguments that take a free text value (no choices, not a number) complete as file paths: most are files or
    folders (SESSION, --out, --robot, --calibration...), and a path offered for a camera name does no harm."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _complete_paths(sub, how)
        elif action.nargs != 0 and not action.choices and action.type not in (int, float) \
                and not hasattr(action, "complete"):
            action.complete = how
