"""SIGKILL a writer of versions at random moments and check what is published (shared by the suite's small run,
tests/test_kill_publish.py, and the long one, tools/kill_publish.py).

A child process adds version after version the way ``calibrate`` does (``add_version`` with a calibration.yaml,
its calibration_details.json and a log, published together; each pair carries the run number) and is killed with
SIGKILL after a random delay. After every kill: the published calibration.yaml and calibration_details.json carry
the same run number (one consistent pair), every kept version is whole, and the next writer works.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

WRITER = textwrap.dedent("""
    import json, sys
    import lasercal.model.history as h
    out, start = sys.argv[1], int(sys.argv[2])
    pad = "x" * 200_000                      # a details file of a realistic size: the write takes a while
    open(out + "/../writer-ready", "w").close()   # imports done: the parent's random delay starts now
    for k in range(start, start + 10_000):
        h.add_version(out, "calibrate",
                      {"calibration.yaml": f"run: {k}\\n".encode(),
                       "calibration_details.json": json.dumps({"run": k, "pad": pad}).encode(),
                       "calibrate.log": f"log of run {k}\\n".encode()},
                      {"command": "kill test"},
                      publish=["calibration.yaml", "calibration_details.json", "calibrate.log"])
""")


def published_pair(out: Path) -> tuple[int, int] | None:
    """(run of calibration.yaml, run of calibration_details.json) as a reader sees them, or None before any."""
    cal, det = out / "calibration.yaml", out / "calibration_details.json"
    if not cal.exists() and not det.exists():
        return None
    cal_run = int(cal.read_text().split(":")[1])
    det_run = int(json.loads(det.read_text())["run"])
    return cal_run, det_run


def kill_cycles(out: Path, n: int, seed: int, max_delay_s: float = 1.0) -> dict:
    """``n`` kill cycles on ``out``; returns counts. Raises AssertionError at the first inconsistency."""
    from lasercal.model.history import versions

    rng = np.random.default_rng(seed)
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    start, kills, published = 0, 0, 0
    for cycle in range(n):
        child = subprocess.Popen([sys.executable, "-c", WRITER, str(out), str(start)], env=env,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        ready = out.parent / "writer-ready"
        while not ready.exists() and child.poll() is None:
            time.sleep(0.01)
        ready.unlink(missing_ok=True)
        time.sleep(float(rng.uniform(0.0, max_delay_s)))   # after the imports: somewhere in add_version
        if child.poll() is None:
            os.kill(child.pid, signal.SIGKILL)
            kills += 1
        _, err = child.communicate()
        assert child.returncode in (-signal.SIGKILL, 0), err.decode()[-2000:]
        pair = published_pair(out)
        if pair is not None:
            published += 1
            assert pair[0] == pair[1], f"cycle {cycle}: calibration of run {pair[0]} beside details of run {pair[1]}"
        for v in versions(out):
            assert "unreadable" not in v.meta, f"cycle {cycle}: version {v.path} is damaged: {v.meta}"
            if (v.path / "calibration.yaml").exists():
                k = int((v.path / "calibration.yaml").read_text().split(":")[1])
                assert json.loads((v.path / "calibration_details.json").read_text())["run"] == k
        assert not [p for p in out.glob(".*.tmp")], "temporary files left at the top of OUT"
        start += 10_000
    return {"cycles": n, "kills": kills, "published": published, "versions": len(versions(out))}
