"""The long SIGKILL run of publishing (issue 14's acceptance: 100 kills at random points): a child adds versions
the way calibrate does and is killed at random moments; after each kill the published calibration and details
must be one pair, no version damaged, and the next writer must work.

    PYTHONPATH=. python tools/kill_publish.py --cycles 100 --seed 1
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=100)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    from kill_publish import kill_cycles

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        out.mkdir()
        counts = kill_cycles(out, args.cycles, args.seed)
    print(f"{counts['cycles']} cycles, {counts['kills']} SIGKILLs, {counts['published']} consistent publications, "
          f"{counts['versions']} versions kept, {time.perf_counter() - t0:.1f} s: no mixed pair, no damaged version")
    return 0


if __name__ == "__main__":
    sys.exit(main())
