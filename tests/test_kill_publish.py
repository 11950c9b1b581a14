"""SIGKILL during publishing, a few times at seeded random moments: the published calibration and details are
always one pair, no version is damaged, and the next run works (the long run: tools/kill_publish.py)."""

import pytest
from kill_publish import kill_cycles, published_pair

from lasercal.model.history import add_version


@pytest.mark.slow   # five child processes, each importing lasercal: ~35 s on a loaded 2-core machine
def test_killed_writers_leave_one_consistent_pair(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    counts = kill_cycles(out, n=5, seed=14)
    assert counts["kills"] >= 1 and counts["published"] >= 1, counts
    add_version(out, "calibrate", {"calibration.yaml": b"run: -1\n",
                                        "calibration_details.json": b'{"run": -1}'},
                {"command": "after"}, publish=["calibration.yaml", "calibration_details.json"])
    assert published_pair(out) == (-1, -1)
