"""Subcommands of the ``lasercal`` CLI: argument parsing and printing only.

Each module defines ``register(subparsers)``, which adds its parser and sets ``func`` to a ``run(args) -> int``
function. Module top levels import only argparse and the standard library; ``run`` imports the layers it calls.
"""
