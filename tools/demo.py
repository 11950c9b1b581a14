"""The README's demo: calibrate the bundled ROAZ II session and compare the result with its ground truth.

Run through `make demo` (which sets up .venv first). It runs the real command line, `lasercal calibrate
scans/roaz2_demo --out out/demo-TIME`, which prints the summary table and writes calibration.yaml, the details,
the log and report.html; then, because the demo session is simulated, it prints the error of each camera against
the truth beside the reported sigma.
"""

from __future__ import annotations

import datetime as dt
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def lasercal(args: list[str]) -> int:
    print("$ lasercal " + " ".join(args), flush=True)
    return subprocess.call([sys.executable, "-m", "lasercal", *args], cwd=ROOT)


def compare_with_truth(out: Path, session: Path) -> None:
    import numpy as np
    import yaml

    from lasercal.geometry.pantilt import PanTiltChain
    from lasercal.geometry.pose import T_from_pose_dict, deviation, deviation_from_dict
    from lasercal.model import load_calibration

    truth = yaml.safe_load((session / "truth.yaml").read_text())
    cal = load_calibration(out / "calibration.yaml")
    rows = []
    for name, cam in cal.cameras.items():
        if cam.T_body_cam is not None:
            dev = deviation(cam.T_body_cam, T_from_pose_dict(truth["cameras"][name]["T_body_cam"]))
            rows.append((name, dev, deviation_from_dict(cam.sigma)))
    pt = truth["pan_tilts"].get("ptu")
    if pt and "ptu" in cal.pan_tilts:
        chain = PanTiltChain(*(T_from_pose_dict(pt[k]) for k in ("T_body_pan", "T_pan_tilt", "T_tilt_cam")))
        for pan, tilt in [(0.25, -0.12), (-0.35, 0.08)]:
            dev = deviation(cal.T_body_cam("thermal", pan, tilt), chain.T_body_cam(pan, tilt))
            rows.append((f"thermal @ pan {pan:+.2f}, tilt {tilt:+.2f} (never captured)", dev, None))
    for cid, cams in list(cal.captures.items())[:3]:
        if "thermal" in cams:
            dev = deviation(cams["thermal"].T_body_cam,
                            T_from_pose_dict(truth["captures"][cid]["cameras"]["thermal"]["T_body_cam"]))
            rows.append((f"thermal capture {cid}", dev, deviation_from_dict(cams["thermal"].sigma)))
    print("\nerror against the simulator's truth (x y z mm, roll pitch yaw mrad; sigma in brackets):")
    for name, dev, sig in rows:
        vals = " ".join(f"{v * 1e3:7.2f}" for v in dev)
        s = "" if sig is None else "  (" + " ".join(f"{v * 1e3:.2f}" for v in sig) + ")"
        print(f"  {name:<52} {vals}{s}")
    seed_tables = np.array([0.00366, 0.04077, 0.02456, 0.00003, 0.00580, 0.00967])
    print("the ROAZ II paper's Table I (repeatability std, same units): "
          + " ".join(f"{v * 1e3:.2f}" for v in seed_tables))


def main() -> int:
    session = ROOT / "scans" / "roaz2_demo"
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = Path("out") / f"demo-{stamp}"
    rc = lasercal(["calibrate", str(session.relative_to(ROOT)), "--out", str(out)])
    if rc:
        return rc
    compare_with_truth(ROOT / out, session)
    print(f"\ndemo: calibrated the bundled session {session.relative_to(ROOT)} into {out}; open {out}/report.html "
          f"for the report, or try:\n  .venv/bin/lasercal pose {out}/calibration.yaml --camera thermal "
          f"--pan-rad 0.1 --tilt-rad -0.05 --json\n  .venv/bin/lasercal export {out}/calibration.yaml --format urdf")
    return 0


if __name__ == "__main__":
    sys.exit(main())
