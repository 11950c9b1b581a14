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


def test_command_line_is_built_once_from_the_parsed_arguments(monkeypatch):
    """main() stamps the arguments it parsed (shell-quoted), whatever the host process's own sys.argv is."""
    import lasercal.commands.validate as v
    from lasercal.provenance import command_line

    seen = []
    monkeypatch.setattr(v, "run", lambda args: seen.append(args.command_line) or 0)
    monkeypatch.setattr(sys, "argv", ["/usr/bin/pytest", "-q", "tests"])
    assert main(["validate", "my session"]) == 0
    assert seen == ["lasercal validate 'my session'"]
    monkeypatch.setattr(sys, "argv", ["/venv/bin/lasercal", "validate", "a b"])
    assert main() == 0 and seen[-1] == "lasercal validate 'a b'"
    # a library writer without a command names the process it runs in
    assert command_line() == "lasercal validate 'a b'"
    monkeypatch.setattr(sys, "argv", ["/site/lasercal/__main__.py", "export", "x"])
    assert command_line() == "lasercal export x"
    monkeypatch.setattr(sys, "argv", ["tools/bench_check.py", "--repeat", "3"])
    assert command_line().endswith("tools/bench_check.py --repeat 3") and not command_line().startswith("lasercal")


def test_no_command_rebuilds_its_command_line():
    """The provenance is built in lasercal.provenance only: no module reads sys.argv for it."""
    from pathlib import Path

    package = Path(__file__).resolve().parents[1] / "lasercal"
    readers = sorted(str(p.relative_to(package)) for p in package.rglob("*.py") if "sys.argv" in p.read_text())
    assert readers == ["cli.py", "provenance.py"], readers
