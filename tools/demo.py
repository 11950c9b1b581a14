"""The README's demo: validate the bundled ROAZ II session, simulate a fresh one and validate it too.

Run through `make demo` (which sets up .venv first). Until `lasercal calibrate` exists this is the main job:
it shows the simulator and the data model working end to end from the command line.
"""

from __future__ import annotations

import datetime as dt
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LASERCAL = [sys.executable, "-m", "lasercal"]


def run(args: list[str]) -> int:
    print("$ lasercal " + " ".join(args), flush=True)
    return subprocess.call(LASERCAL + args, cwd=ROOT)


def main() -> int:
    bundled = ROOT / "scans" / "roaz2_demo"
    rc = run(["validate", str(bundled.relative_to(ROOT))])
    if rc not in (0, 1):
        return rc
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = Path("out") / f"demo-{stamp}"
    rc = run(["simulate", "--robot", "robots/roaz2.yaml", "--out", str(out), "--seed", "7", "--captures", "6",
              "--scan-step-deg", "0.1", "--no-ply"])
    if rc:
        return rc
    rc = run(["validate", str(out)])
    print(f"\ndemo: validated the bundled session {bundled.relative_to(ROOT)} and simulated a new one in {out} "
          f"(its ground truth is {out}/truth.yaml).")
    return rc


if __name__ == "__main__":
    sys.exit(main())
