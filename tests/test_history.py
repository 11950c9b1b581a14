"""The history never loses a version: atomic versions, a writer killed mid-write, two writers at once."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from lasercal.model.history import add_version, latest, versions

CHILD = textwrap.dedent("""
    import sys, time
    import lasercal.model.history as h
    from pathlib import Path
    out, mode, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    if mode == "slow":
        real = h.write_yaml_atomic
        def slow(path, data, **kw):
            Path(out, "child-started").write_text("1")
            time.sleep(30)          # the parent kills us here, mid-version
            return real(path, data, **kw)
        h.write_yaml_atomic = slow
    for k in range(n):
        h.add_version(out, "calibrate", {"calibration.yaml": f"run {mode} {k}\\n".encode()}, {"command": mode},
                      current={"calibration.yaml": "calibration.yaml"})
""")


def run_child(out, mode, n=1):
    return subprocess.Popen([sys.executable, "-c", CHILD, str(out), mode, str(n)])


def test_versions_accumulate_and_publish(tmp_path):
    v1 = add_version(tmp_path, "calibrate", {"calibration.yaml": b"a\n", "log.txt": b"log"}, {"command": "x"},
                     current={"calibration.yaml": "calibration.yaml"})
    v2 = add_version(tmp_path, "check", {"check.json": b"{}"}, {"command": "y"})
    v3 = add_version(tmp_path, "calibrate", {"calibration.yaml": b"b\n"}, {"command": "z"},
                     current={"calibration.yaml": "calibration.yaml"})
    assert [v.number for v in versions(tmp_path)] == [1, 2, 3]
    assert [v.kind for v in versions(tmp_path)] == ["calibrate", "check", "calibrate"]
    assert (tmp_path / "calibration.yaml").read_bytes() == b"b\n"
    assert v1.file("calibration.yaml").read_bytes() == b"a\n"  # the old version is kept as it was
    assert latest(tmp_path, "check").number == 2 and latest(tmp_path).number == 3
    assert v3.meta["command"] == "z" and v3.meta["files"] == ["calibration.yaml"] and v2.meta["version"] == 2


@pytest.mark.slow
def test_writer_killed_mid_write_leaves_previous_version_intact(tmp_path):
    add_version(tmp_path, "calibrate", {"calibration.yaml": b"good\n"}, {"command": "first"},
                current={"calibration.yaml": "calibration.yaml"})
    before = sorted(p.name for p in (tmp_path / "history").iterdir())
    child = run_child(tmp_path, "slow")
    deadline = time.time() + 60
    while not (tmp_path / "child-started").exists():
        assert child.poll() is None and time.time() < deadline
        time.sleep(0.05)
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    # only the complete first version is visible; the top-level file is the old one
    assert [v.number for v in versions(tmp_path)] == [1]
    assert (tmp_path / "calibration.yaml").read_bytes() == b"good\n"
    assert versions(tmp_path)[0].file("calibration.yaml").read_bytes() == b"good\n"
    leftovers = sorted(p.name for p in (tmp_path / "history").iterdir())
    assert set(before) <= set(leftovers) and all(n.startswith(".tmp-") for n in set(leftovers) - set(before))
    # the lock died with the writer: the next run goes ahead and numbers the version 2
    v = add_version(tmp_path, "calibrate", {"calibration.yaml": b"next\n"}, {"command": "again"})
    assert v.number == 2


@pytest.mark.slow
def test_two_writers_at_once(tmp_path):
    a, b = run_child(tmp_path, "a", 6), run_child(tmp_path, "b", 6)
    assert a.wait(timeout=120) == 0 and b.wait(timeout=120) == 0
    vs = versions(tmp_path)
    assert [v.number for v in vs] == list(range(1, 13))
    contents = sorted(v.file("calibration.yaml").read_text() for v in vs)
    assert contents == sorted([f"run a {k}\n" for k in range(6)] + [f"run b {k}\n" for k in range(6)])
    assert (tmp_path / "calibration.yaml").read_text() in contents


def test_output_folder_of_a_published_calibration(tmp_path):
    """colorize and verify keep their results in the output folder of the calibration they are given: found through
    OUT/calibration.yaml (a link into the history, not followed), OUT/current/... and the version's own file."""
    from lasercal.model.history import output_folder

    out = tmp_path / "out"
    v = add_version(out, "calibrate", {"calibration.yaml": b"a\n"}, {"command": "x"},
                    publish=["calibration.yaml"])
    assert (out / "calibration.yaml").is_symlink()
    for path in (out / "calibration.yaml", out / "current" / "calibration.yaml", v.path / "calibration.yaml"):
        assert output_folder(path) == out, path
    plain = tmp_path / "elsewhere" / "calibration.yaml"
    plain.parent.mkdir()
    plain.write_bytes(b"a\n")
    assert output_folder(plain) is None
