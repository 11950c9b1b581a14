"""Ctrl-C and SIGTERM stop a command cleanly: one line, exit 130, no partial output.

SIGINT raises ``KeyboardInterrupt`` (Python's own handler) and SIGTERM raises :class:`lasercal.errors.Interrupted`
in the main thread, so every atomic writer's ``except BaseException`` removes its temporary file and a history
version being assembled is dropped (:mod:`lasercal.model.history`); :func:`lasercal.cli.main` prints the line.

pycolmap installs glog's failure handler when it is imported, which on SIGTERM prints a 35-line native stack dump
and kills the process in the middle of whatever it was writing. :func:`install` therefore also puts an import hook
in place that installs lasercal's handler again right after pycolmap (or any module named in
:data:`SIGNAL_GRABBERS`) has been imported.
"""

from __future__ import annotations

import importlib.abc
import signal
import sys

SIGNAL_GRABBERS = ("pycolmap",)
"""Top-level modules that install native signal handlers of their own when imported."""


def _on_sigterm(signum, frame):
    from .errors import Interrupted

    raise Interrupted("SIGTERM")


def set_handlers() -> None:
    """Put lasercal's handlers in place: SIGTERM raises Interrupted, SIGINT raises KeyboardInterrupt."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return  # signal handlers can only be set from the main thread
    signal.signal(signal.SIGTERM, _on_sigterm)
    signal.signal(signal.SIGINT, signal.default_int_handler)


class _Loader(importlib.abc.Loader):
    """Wraps a module's loader: runs it, then sets lasercal's handlers again."""

    def __init__(self, loader):
        self._loader = loader

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module):
        try:
            self._loader.exec_module(module)
        finally:
            set_handlers()


class _Finder(importlib.abc.MetaPathFinder):
    """Finds the grabbers through the other finders and wraps their loaders in :class:`_Loader`."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname not in SIGNAL_GRABBERS:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(fullname, path, target)
            if spec is not None:
                if spec.loader is not None and hasattr(spec.loader, "exec_module"):
                    spec.loader = _Loader(spec.loader)
                return spec
        return None


def install() -> None:
    """Set the handlers now, and again after any of :data:`SIGNAL_GRABBERS` is imported later."""
    set_handlers()
    if not any(isinstance(f, _Finder) for f in sys.meta_path):
        sys.meta_path.insert(0, _Finder())
