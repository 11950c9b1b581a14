"""8-bit thermal frames (AGC video: most analog and many USB thermal cameras) work wherever 16-bit counts do.

The bundled demo session's thermal images are 16-bit centikelvin counts; here they are turned into what an AGC
video output gives -- the frame's 0.5..99.5 percentiles stretched to 0..255 and rounded, the heated targets clipped
at 255 -- and the camera side must see the same targets about as well: the same recall, centres within a few
hundredths of a pixel (the 8-bit step is ~0.1 K here, against 50 mK noise). End to end, ``lasercal calibrate`` on
the session with 8-bit thermal frames gives the thermal camera within 4 of its reported sigmas of the truth.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from lasercal.geometry.pose import T_from_pose_dict, deviation, deviation_from_dict
from lasercal.image.detect import detect_targets
from lasercal.model import load_camera_info

cv2 = pytest.importorskip("cv2")

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scans" / "roaz2_demo"


def agc_8bit(counts: np.ndarray, percentiles=(0.5, 99.5)) -> np.ndarray:
    """What an AGC video output makes of a frame: its percentiles stretched to 0..255, rounded, clipped."""
    lo, hi = np.percentile(counts, percentiles)
    return np.clip(np.round((counts.astype(np.float64) - lo) * (255.0 / (hi - lo))), 0, 255).astype(np.uint8)


PLANTED = "over-confident"
"""The reason :func:`lasercal.pipeline.observe.detection_problem` gives a planted detection (see below)."""


def plant_overconfident(monkeypatch):
    """Make the detector also return, beside each image's first target, a copy 2 px away claiming a 1e-5 px sigma
    (a fit no real target gives): calibrate and check must drop it with its reason and be unchanged otherwise."""
    from dataclasses import replace

    import lasercal.image.detect as detect

    real = detect.detect_targets

    def planted(*args, **kwargs):
        found = real(*args, **kwargs)
        first = next((d for d in found if d.usable and d.target_id is not None), None)
        if first is not None:
            found = found + [replace(first, uv=first.uv + [2.0, 0.0], cov=np.eye(2) * 1e-10, score=-1.0)]
        return found

    monkeypatch.setattr(detect, "detect_targets", planted)


def _detections(depth: int):
    from tests.test_image_detect import _expected

    truth = yaml.safe_load((DEMO / "truth.yaml").read_text())
    targets = [t for t in truth["targets"] if not t["fiducial"]]
    cam = load_camera_info(ROOT / "robots" / "roaz2_thermal.yaml")
    found, need, errors = 0, 0, []
    for cid, cap in truth["captures"].items():
        ct = cap["cameras"].get("thermal")
        path = DEMO / "images" / "thermal" / f"{cid}.png"
        if ct is None or not path.exists():
            continue
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        assert img.dtype == np.uint16
        if depth == 8:
            img = agc_8bit(img)
        rng = np.random.default_rng([int(cid[1:]), 7])
        dets = detect_targets(img, cam, "thermal", expected=_expected(cam, T_from_pose_dict(ct["T_body_cam"]),
                                                                       targets, rng))
        for tid, uv in ct["targets_px"].items():
            need += 1
            hit = [d for d in dets if d.target_id == tid and np.hypot(*(d.uv - uv)) < 1.0]
            if hit:
                found += 1
                errors.append(np.hypot(*(hit[0].uv - np.asarray(uv))))
    return found, need, np.array(errors)


def test_8bit_agc_thermal_targets_detected_like_16bit():
    f16, n16, e16 = _detections(16)
    f8, n8, e8 = _detections(8)
    print(f"16-bit: {f16} of {n16}, median {np.median(e16):.3f} px; 8-bit AGC: {f8} of {n8}, median "
          f"{np.median(e8):.3f} px, max {e8.max():.3f} px")
    assert f8 >= f16 - 2
    assert np.median(e8) < 0.03 and e8.max() < 0.1


@pytest.mark.slow
def test_calibrate_with_8bit_thermal_frames(tmp_path, monkeypatch):
    """``lasercal calibrate`` on the demo with its thermal frames as 8-bit AGC video: each thermal capture's pose
    within 4 of its sigmas of the truth, as with the 16-bit frames (tests/test_calibrate.py); an implausible
    detection planted in every image is dropped with its reason (in calibration.log), never used."""
    from lasercal.cli import main
    from lasercal.model import load_calibration

    session = tmp_path / "session"
    shutil.copytree(DEMO, session)
    data = yaml.safe_load((session / "session.yaml").read_text())
    data["robot"] = str((DEMO / data["robot"]).resolve())
    (session / "session.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    for p in sorted((session / "images" / "thermal").glob("*.png")):
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        assert cv2.imwrite(str(p), agc_8bit(img))
    plant_overconfident(monkeypatch)
    assert main(["calibrate", str(session), "--out", str(tmp_path / "out"), "--quiet", "--no-report"]) == 0
    log = (tmp_path / "out" / "calibration.log").read_text()
    dropped = [line for line in log.splitlines() if "dropped:" in line]
    planted = [line for line in dropped if PLANTED in line]
    print("\n".join(dropped[:3] + planted[:2]))
    assert {line.split("/")[1].split(":")[0] for line in planted} == {"thermal", "visible"}
    cal = load_calibration(tmp_path / "out" / "calibration.yaml")
    truth = yaml.safe_load((DEMO / "truth.yaml").read_text())
    worst, n = 0.0, 0
    for cid, cams in cal.captures.items():
        if "thermal" not in cams:
            continue
        n += 1
        est = cams["thermal"]
        dev = deviation(est.T_body_cam, T_from_pose_dict(truth["captures"][cid]["cameras"]["thermal"]["T_body_cam"]))
        worst = max(worst, np.abs(dev / deviation_from_dict(est.sigma)).max())
        print(cid, np.round(dev[:3] * 1e3, 2), "mm", np.round(dev[3:] * 1e3, 3), "mrad")
        assert np.abs(dev[:3]).max() < 0.01 and np.abs(dev[3:]).max() < 0.003
    assert n >= 4 and worst < 4
