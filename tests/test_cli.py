"""The CLI frame: instant --help/--version (no heavy imports), error lines and exit codes."""

import subprocess
import sys

import pytest

from lasercal import __version__
from lasercal.cli import COMMANDS, main

HEAVY = ("numpy", "scipy", "cv2", "open3d", "pye57", "pycolmap", "cvxpy", "matplotlib", "yaml")


def test_help_imports_nothing_heavy():
    """Building the parser of every subcommand must not import the numeric stack (so --help answers at once)."""
    code = ("import sys; from lasercal.cli import build_parser; build_parser(); "
            f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "", f"heavy modules imported while building the parser: {out}"


def test_version_and_help(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and __version__ in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0
    import importlib.util

    for name in COMMANDS:
        if importlib.util.find_spec(f"lasercal.commands.{name}"):
            assert name.replace("_", "-") in out


def test_console_script_runs():
    r = subprocess.run([sys.executable, "-m", "lasercal", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == f"lasercal {__version__}"


def test_known_error_is_one_line_exit_2(tmp_path, capsys):
    rc = main(["validate", str(tmp_path / "nowhere")])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith("error: ") and "nowhere" in err


def test_unknown_error_shows_traceback(monkeypatch):
    """A bug is not dressed up as a user error: it propagates (Python prints the traceback, exit 1)."""
    import lasercal.commands.validate as v

    def boom(args):
        raise RuntimeError("a bug")

    monkeypatch.setattr(v, "run", boom)
    with pytest.raises(RuntimeError, match="a bug"):
        main(["validate", "x"])
