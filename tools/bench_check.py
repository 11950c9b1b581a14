"""Time `lasercal check` (the power-up check) against the full calibration of the same three captures.

Simulates (once, into out/bench_check/, thermal-only ROAZ II at 0.1 deg) a calibration session, calibrates it,
and a 3-capture power-up session with a 4 mrad pan shift; then, in one process, times the check (targets from the
calibration's record, detection with tight gates, the small solve; best of --repeat runs) and the baseline
`calibrate()` on the same power-up session, and prints both, their ratio, and the pan offset error. Goal: check
< 2 s for three captures. Read the ratio: the machine may be shared.

    .venv/bin/python tools/bench_check.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(ROOT / "out" / "bench_check"))
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    t_import = time.perf_counter()
    from lasercal.cli import main as cli
    from lasercal.model import load_calibration, load_session
    from lasercal.pipeline.calibrate import calibrate
    from lasercal.pipeline.check import load_check_details, power_up_check
    from tests.test_check import simulate, thermal_robot

    t_import = time.perf_counter() - t_import
    out = Path(args.out)
    robot = thermal_robot(out / "robot")
    if not (out / "calout" / "calibration.yaml").is_file():
        if not (out / "cal").is_dir():
            simulate(robot, out / "cal", "calibration", 8)
        cli(["calibrate", str(out / "cal"), "--out", str(out / "calout"), "--no-report", "--quiet"])
    if not (out / "pu4").is_dir():
        simulate(robot, out / "pu4", "powerup", 3, offset=(0.004, 0.0))
    cal_path = out / "calout" / "calibration.yaml"
    times = []
    for _ in range(args.repeat):
        t = time.perf_counter()
        session = load_session(out / "pu4")
        check = power_up_check(session, load_calibration(cal_path), load_check_details(cal_path))
        times.append(time.perf_counter() - t)
    t_check = min(times)
    t = time.perf_counter()
    calibrate(load_session(out / "pu4"), force=True)   # a timing baseline: a chain it leaves undetermined is fine
    t_full = time.perf_counter() - t
    err = (check.result.offsets["ptu"][0] - 0.004) * 1e3
    print(f"imports (first lasercal + numpy/scipy/cv2): {t_import:.2f} s")
    print(f"check, 3 captures: {t_check:.3f} s (best of {len(times)}; stages of the last: "
          + ", ".join(f"{k} {v:.3f} s" for k, v in check.time_s.items()) + ")")
    print(f"baseline full calibrate() of the same captures: {t_full:.2f} s; ratio {t_full / t_check:.1f}x")
    print(f"pan offset error {err:+.3f} mrad (status {check.status}); goal check < 2 s: "
          f"{'met' if t_check < 2.0 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
