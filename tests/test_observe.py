"""The one observation step (lasercal.pipeline.observe) on the bundled demo session against its ground truth.

From the true camera pose moved by ~2 deg / 4 cm (what the drawings give), a thermal image's points are associated
with the right target ids and lie within 0.1 px of the truth's projected centres (the detector is tested to a few
hundredths of a pixel in test_image_detect.py); the PnP match agrees with the association; a wrong image size is an
error naming the file; the one validity test rejects what it must.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from lasercal.errors import InputError
from lasercal.geometry.pose import T_from_pose_dict, perturb
from lasercal.model import load_session
from lasercal.pipeline.observe import (BodyTargets, ObserveOptions, detector_targets, observe_capture,
                                       valid_detection)

DEMO = Path(__file__).resolve().parents[1] / "scans" / "roaz2_demo"
NOMINAL_ERROR = (0.04, np.radians(2.0))
"""How far off the prediction is: about what the drawings give (m, rad per axis)."""


@pytest.fixture(scope="module")
def demo():
    session = load_session(DEMO)
    truth = yaml.safe_load((DEMO / "truth.yaml").read_text())
    scene = [t for t in truth["targets"] if not t["fiducial"]]
    targets = BodyTargets(tuple(t["id"] for t in scene), tuple(t["kind"] for t in scene),
                          np.array([t["center_body"] for t in scene], float),
                          np.array([np.eye(3) * 1e-6 for _ in scene]), "truth")
    return session, truth, targets


def _observe(demo, cid, camera, options, seed=0):
    session, truth, targets = demo
    rng = np.random.default_rng(seed)
    T_true = T_from_pose_dict(truth["captures"][cid]["cameras"][camera]["T_body_cam"])
    T_pred = perturb(T_true, np.concatenate([rng.normal(0, NOMINAL_ERROR[0], 3), rng.normal(0, NOMINAL_ERROR[1], 3)]))
    cap = session.capture(cid)
    obs = observe_capture(cid, session.robot.cameras[camera], cap.images[camera], T_pred, targets,
                          detector_targets(session), options)
    return obs, truth["captures"][cid]["cameras"][camera]["targets_px"]


def test_points_associated_with_the_right_targets(demo):
    _, _, targets = demo
    obs, truth_px = _observe(demo, "c001", "thermal", ObserveOptions(search_rad=np.radians(7.0), min_matches=5))
    pairs = obs.predicted_pairs()
    assert len(pairs) >= 5 and obs.n_predicted >= len(pairs)
    for p, t in pairs:
        tid = targets.ids[t]
        assert np.hypot(*(obs.points[p].uv - truth_px[tid])) < 0.1, tid
        assert obs.points[p].source == "detected" and obs.points[p].kind == targets.kinds[t]
    assert obs.verified and sorted(obs.pairs()) == sorted(pairs)  # the PnP match agrees with the association
    assert obs.match.pnp.rms_px < 0.5


def test_prediction_only_has_no_match(demo):
    obs, _ = _observe(demo, "c002", "thermal", ObserveOptions(search_rad=np.radians(7.0)), seed=1)
    assert obs.match is None and not obs.verified and obs.pairs() == obs.predicted_pairs() and obs.points
    assert obs.capture == "c002" and obs.camera == "thermal" and obs.T_body_cam.shape == (4, 4)


def test_wrong_image_size_names_the_file(demo, tmp_path):
    session, _, targets = demo
    img = cv2.imread(str(session.capture("c001").images["thermal"]), cv2.IMREAD_UNCHANGED)
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), img[:100, :100])
    with pytest.raises(InputError) as e:
        observe_capture("c001", session.robot.cameras["thermal"], small, np.eye(4), targets,
                        detector_targets(session), ObserveOptions(search_rad=0.1))
    assert str(small) in str(e.value) and "intrinsics say" in str(e.value)


def test_valid_detection():
    good = np.array([[0.01, 0.002], [0.002, 0.02]])
    assert valid_detection([10.0, 20.0], good)
    assert not valid_detection([np.nan, 20.0], good)
    assert not valid_detection([10.0, 20.0], good * np.nan)
    assert not valid_detection([10.0, 20.0], np.array([[0.01, 0.002], [0.0, 0.02]]))   # not symmetric
    assert not valid_detection([10.0, 20.0], np.array([[0.01, 0.02], [0.02, 0.01]]))   # indefinite
    assert not valid_detection([10.0, 20.0], np.zeros((2, 2)))


def test_detector_targets_from_the_session(demo):
    session, _, _ = demo
    d = detector_targets(session)
    assert d.kinds == tuple(d.sizes_m) and all(v > 0 for v in d.sizes_m.values())


def test_detection_problem_names_why_a_detection_is_dropped():
    from lasercal.geometry.camera import CameraModel
    from lasercal.image.detect import Detection
    from lasercal.pipeline.observe import detection_problem

    cam = CameraModel(320, 240, np.array([[500.0, 0, 160], [0, 500, 120], [0, 0, 1]]), np.zeros(5))
    good = Detection(np.array([100.0, 80.0]), np.eye(2) * 0.02 ** 2, "circle", 6.0, 10.0, target_id="T1")
    assert detection_problem(good, cam, 6.5) == ""
    cases = {
        "rejected by the detector (saturated)": dict(flags=("saturated",)),
        "degenerate fit": dict(cov=np.array([[1e-4, 2e-4], [2e-4, 1e-4]])),
        "outside the 320x240 image": dict(uv=np.array([330.0, 80.0])),
        "over-confident": dict(cov=np.eye(2) * 1e-10),
        "centre not located": dict(cov=np.eye(2) * 16.0),
        "not that target": dict(radius_px=20.0),
    }
    from dataclasses import replace
    for why, change in cases.items():
        assert why in detection_problem(replace(good, **change), cam, 6.5), why
    assert detection_problem(replace(good, radius_px=20.0), cam, None) == ""     # no prediction: no size check
