"""Every script in tools/ measures the lasercal of its own checkout.

The development venv has an editable install of one checkout (/work/main); a benchmark run from another worktree
without ``PYTHONPATH`` imported *that* lasercal, not its own: issue 10's "same figures before and after" check of
tools/bench_accuracy.py compared a later main with the base, and the difference looked like a regression of the
restructuring. Each test runs a script's module-level code (``runpy``, not its ``main``) in a fresh interpreter whose
path first finds a decoy ``lasercal`` (as the editable install of another tree would), then imports lasercal: it
must be this tree's.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
IMPORTS_LASERCAL = re.compile(r"^\s*(from|import) lasercal\b", re.MULTILINE)
TOOL_SCRIPTS = sorted(p for p in (ROOT / "tools").glob("*.py") if IMPORTS_LASERCAL.search(p.read_text()))


@pytest.fixture(scope="module")
def decoy(tmp_path_factory) -> Path:
    """A folder holding a package named lasercal that is not this tree's."""
    d = tmp_path_factory.mktemp("decoy")
    (d / "lasercal").mkdir()
    (d / "lasercal" / "__init__.py").write_text('__version__ = "decoy"\n')
    return d


def test_the_tools_are_found():
    assert ROOT / "tools" / "bench_accuracy.py" in TOOL_SCRIPTS


@pytest.mark.parametrize("script", TOOL_SCRIPTS, ids=lambda p: p.name)
def test_tool_imports_its_own_tree(script, decoy, tmp_path):
    code = ("import runpy, sys; runpy.run_path(sys.argv[1], run_name='tool_under_test'); "
            "import lasercal; print(lasercal.__file__)")
    env = {**os.environ, "PYTHONPATH": str(decoy)}
    out = subprocess.run([sys.executable, "-c", code, str(script)], capture_output=True, text=True, cwd=tmp_path,
                         env=env, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    found = Path(out.stdout.strip().splitlines()[-1]).resolve()
    assert found == (ROOT / "lasercal" / "__init__.py").resolve(), \
        f"{script.name} imports lasercal from {found.parent}, not from this checkout ({ROOT})"
