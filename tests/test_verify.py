"""`lasercal verify` on simulated scenes without targets (a small seeded version of tools/bench_verify.py).

A natural yard (lasercal.sim.natural) seen by the ROAZ II thermal camera on its pan-tilt (0.1 deg scan, 3
captures, so the test renders in seconds); the right calibration from truth.yaml must pass; the camera rotated by
5 mrad across its optical axis (about 4 px) must be flagged with a correction that undoes it; a yard without
edges (plain walls, no objects) must give exit 2 with the reason. The tolerance is 2 mrad here: a 0.1 deg scan
samples edges 1.3 thermal pixels apart (tools/bench_verify.py measures the 1 mrad default on 0.045 deg scans).
Also the unit pieces: the decision rule and the random-effects combination.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lasercal.cli import main
from simhelpers import thermal_robot

TOL = "0.002"


def _session(root: Path, name: str, **natural):
    from lasercal.model import load_robot, load_session, write_calibration
    from lasercal.sim.natural import NaturalOptions
    from lasercal.sim.session import SimOptions, simulate_session
    from lasercal.sim.truth import calibration_from_truth

    robot = load_robot(thermal_robot(root / "robot"))
    sess = root / name
    simulate_session(robot, sess, SimOptions(seed=3, n_captures=3, scan_step_deg=0.1, write_ply=False,
                                             scene="natural", natural=NaturalOptions(**natural)))
    cal = calibration_from_truth(sess, load_session(sess).robot, with_captures=False)
    return sess, cal, write_calibration(root / f"{name}_cal" / "calibration.yaml", cal, command="truth")


@pytest.fixture(scope="module")
def yard(tmp_path_factory):
    root = tmp_path_factory.mktemp("verify")
    sess, cal, path = _session(root, "yard")
    from lasercal.geometry.pantilt import PanTiltChain
    from lasercal.model import write_calibration

    ch = cal.pan_tilts["ptu"]
    w_cam = np.array([0.004, -0.003, 0.0])              # 5 mrad across the optical axis
    T = ch.T_tilt_cam.copy()
    T[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(w_cam).as_matrix()
    off = replace(cal, pan_tilts={"ptu": PanTiltChain(ch.T_body_pan, ch.T_pan_tilt, T)})
    off_path = write_calibration(root / "off" / "calibration.yaml", off, command="perturbed")
    return {"root": root, "session": sess, "cal": path, "off": off_path, "w_cam": w_cam, "T_tilt_cam": T}


pytestmark = pytest.mark.slow   # simulated sessions: about 20 s of CPU each


def _run(capsys, *args):
    rc = main(["verify", *map(str, args), "--json", "--quiet", "--registration", "calibration",
               "--tolerance-rad", TOL])
    cap = capsys.readouterr()
    return rc, (json.loads(cap.out) if cap.out.strip() else None), cap.err


def test_right_calibration_passes(yard, capsys):
    rc, data, _ = _run(capsys, yard["session"], "--calibration", yard["cal"])
    assert rc == 0 and data["status"] == "pass"
    caps = data["cameras"]["thermal"]["captures"]
    assert len(caps) == 3
    for c in caps.values():                                  # FORMATS.md keys
        assert set(c) >= {"edge_rms_px", "correction", "sigma"}
        assert set(c["correction"]) == set(c["sigma"]) == {"roll_rad", "pitch_rad", "yaw_rad"}
        assert c["edge_rms_px"] < 1.0


def test_rotated_camera_is_flagged(yard, capsys):
    rc, data, _ = _run(capsys, yard["session"], "--calibration", yard["off"])
    assert rc == 1 and data["status"] == "misaligned"
    cam = data["cameras"]["thermal"]
    assert cam["status"] == "misaligned"
    # the combined correction (body axes at pan = tilt = 0) undoes the rotation within 3 sigma + 0.3 mrad
    from lasercal.model import load_calibration

    R_ref = load_calibration(yard["off"]).T_body_cam("thermal", 0.0, 0.0)[:3, :3]
    want = R_ref @ -yard["w_cam"]
    got = np.array([cam["correction"][k] for k in ("roll_rad", "pitch_rad", "yaw_rad")])
    sig = np.array([cam["sigma"][k] for k in ("roll_rad", "pitch_rad", "yaw_rad")])
    assert np.all(np.abs(got - want)[1:] < 3 * sig[1:] + 3e-4), (got, want, sig)


def test_refine_writes_a_new_version(yard, capsys, tmp_path):
    """--refine on a calibration without a history folder writes calibration.refined.yaml beside it, which then
    passes; the original is untouched."""
    import shutil

    src = tmp_path / "cal" / "calibration.yaml"
    src.parent.mkdir()
    shutil.copy(yard["off"], src)
    before = src.read_bytes()
    rc, data, _ = _run(capsys, yard["session"], "--calibration", src, "--refine")
    assert rc == 1 and data["refine"]["changed"]
    assert src.read_bytes() == before
    refined = Path(data["refine"]["path"])
    rc2, data2, _ = _run(capsys, yard["session"], "--calibration", refined)
    assert rc2 == 0, data2


def test_scene_without_edges_cannot_verify(tmp_path, capsys):
    sess, _, path = _session(tmp_path, "bare", n_crates=0, n_posts=0, n_people=0, machine=False,
                             wall_features=False)
    rc, data, err = _run(capsys, sess, "--calibration", path)
    assert rc == 2 and data is None
    assert err.count("error:") == 1 and "could not verify" in err and "edge" in err


def test_decision_rule():
    from lasercal.pipeline.verify import decide

    s = np.array([0.1e-3, 0.1e-3, 0.1e-3])
    assert decide([0.0, 0.0, 0.0], s, 1e-3)[0] == "pass"
    assert decide([0.0, 1.0e-3, 0.0], s, 1e-3)[0] == "misaligned"          # at the tolerance: flagged
    assert decide([0.0, 0.7e-3, 0.0], s, 1e-3)[0] == "pass"                # significant but well within it
    assert decide([0.0, 0.8e-3, -0.6e-3], s, 1e-3)[0] == "misaligned"      # 1 mrad split between two axes
    assert decide([0.0, 0.0, 0.0], [0.6e-3, 0.1e-3, 0.1e-3], 1e-3)[0] == "unverified"
    assert decide([np.nan] * 3, s, 1e-3)[0] == "unverified"


def test_combination_widens_with_scatter():
    """Captures at several pan-tilt poses that disagree beyond their own sigmas (per-move repeatability) give a
    combined sigma that covers the scatter, not the single-image sigma over sqrt(n)."""
    from lasercal.pipeline.verify import ImageCheck, combine

    rng = np.random.default_rng(0)
    ims = []
    for k in range(12):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec([0, 0, 0.05 * k]).as_matrix()
        c = np.array([0.0, 3e-4, -2e-4]) + rng.normal(scale=3e-4, size=3)      # tau = 0.3 mrad
        ims.append(ImageCheck("c", "thermal", "thermal", None, T[:3, :3] @ c, np.eye(3) * (2e-5) ** 2, "pass", "",
                              "", T, 0, 0))
    mean, cov, tau = combine(ims, np.eye(4))
    assert np.all(np.sqrt(np.diag(cov)) > 0.5 * 3e-4 / np.sqrt(12))
    assert np.all(tau > 1e-4)
