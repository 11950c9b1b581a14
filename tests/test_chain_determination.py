"""The determination test of a pan-tilt chain (lasercal.solve.diagnostics.check_chains) and calibrate's refusal of
a chain the data do not determine (exit 2, nothing written; --force writes it marked "undetermined", exit 3).

Unit tests on JointProblems built like tests/test_joint.py; the command on a copy of the bundled demo whose thermal
images are kept at one pan only.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from lasercal.errors import UndeterminedError
from lasercal.geometry.pose import deviation
from lasercal.solve import diagnostics
from lasercal.solve.joint import solve_joint
from test_joint import HUBER, Scene, make_problem

DEMO = Path(__file__).resolve().parents[1] / "scans" / "roaz2_demo"
COMMANDED = {"ptu": [(-0.32, -0.10), (0.32, 0.06)]}
"""The commanded range the chain is judged over (the corners of tests/test_joint.py's capture grid)."""
UNSEEN = [(-0.30, -0.10), (0.30, 0.06), (0.10, 0.0)]


def _solved(seed: int, angles):
    problem, truth, _ = make_problem(seed, scene=Scene(capture_angles=angles))
    return problem, truth, solve_joint(problem, options=replace(HUBER, own_estimates=False))


def _normalised_errors(result, truth, at=UNSEEN) -> np.ndarray:
    """(len(at), 6) error / reported sigma of the chain's camera pose at ``at`` (pan, tilt)."""
    out = []
    for pan, tilt in at:
        T, C = result.pose_cov("thermal", pan, tilt)
        out.append(deviation(T, truth.chains["ptu"].T_body_cam(pan, tilt)) / np.sqrt(np.diag(C)))
    return np.array(out)


def test_a_chain_captured_over_pan_and_tilt_is_determined():
    problem, truth, result = _solved(31, [(p, t) for t in (-0.10, 0.06) for p in (-0.32, -0.16, 0.0, 0.16, 0.32)])
    (c,) = diagnostics.check_chains(problem, result, COMMANDED)
    assert c.determined, c.reasons
    assert len(c.positions) == 10 and len(c.pan_values) == 5 and len(c.tilt_values) == 2
    assert c.weak_directions == 0
    assert c.edge_sigma_m < diagnostics.EDGE_SIGMA_MAX_M and c.edge_sigma_rad < diagnostics.EDGE_SIGMA_MAX_RAD
    assert np.abs(_normalised_errors(result, truth)).max() < 4.0


def test_one_pan_is_refused_and_its_sigma_was_too_small():
    """All captures at pan 0.225 (three tilts): the pan axis is free; the covariance's pseudo-inverse drops the
    free directions, so the reported sigma away from pan 0.225 is below the error: the rule must refuse it."""
    problem, truth, result = _solved(31, [(0.225, t) for t in (-0.1, 0.0, 0.06)])
    (c,) = diagnostics.check_chains(problem, result, COMMANDED)
    assert not c.determined
    assert len(c.pan_values) == 1 and c.pan_span_rad == 0.0 and abs(c.tilt_span_rad - 0.16) < 0.01
    assert any("one pan angle" in r for r in c.reasons)
    assert c.weak_directions >= 1
    # what the refusal protects against: at unseen pans the error is many reported sigmas
    assert np.abs(_normalised_errors(result, truth)).max() > 5.0
    msg = c.message()
    assert "pan-tilt 'ptu' not determined" in msg and "c001 (0.225, -0.100)" in msg and "pan span 0.000 rad" in msg
    assert "pan >= 0.325 or <= 0.125 rad" in c.what_to_add()


def test_a_small_pan_span_is_refused():
    problem, _, result = _solved(32, [(p, t) for p in (0.0, 0.03) for t in (-0.1, 0.06)])
    (c,) = diagnostics.check_chains(problem, result, COMMANDED)
    assert not c.determined
    assert any(f"pan span 0.030 rad < {diagnostics.MIN_DETERMINED_SPAN_RAD}" in r for r in c.reasons)


def test_a_weak_chain_has_an_honest_sigma_and_is_kept_with_a_warning():
    """Pan span 0.06 rad (above the span rule), judged over +-0.32 rad: truly determined, so the linear sigma at
    unseen angles is honest (errors within a few sigma over seeds); that sigma at the corners of the commanded
    range is above the warning limit, so it is kept, marked imprecise."""
    z = []
    for seed in (41, 42, 43, 44):
        problem, truth, result = _solved(seed, [(p, t) for p in (0.0, 0.06) for t in (-0.1, 0.06)])
        (c,) = diagnostics.check_chains(problem, result, COMMANDED)
        assert c.weak_directions == 0 and c.pan_span_rad >= diagnostics.MIN_DETERMINED_SPAN_RAD
        assert c.determined and c.imprecise, c.reasons
        assert c.edge_sigma_m > diagnostics.EDGE_SIGMA_MAX_M
        z.append(_normalised_errors(result, truth))
    z = np.concatenate(z)
    # 4 seeds x 3 angles x 6 axes: RMS of error/sigma near 1 when the sigma is honest (too small would give >> 1)
    assert 0.3 < np.sqrt(np.mean(z ** 2)) < 1.6 and np.abs(z).max() < 4.0


# --- the command -------------------------------------------------------------------------------------------------

def one_pan_session(tmp_path) -> Path:
    """A copy of the demo whose thermal images are kept only at pan 0.225 rad (the visible ones all kept)."""
    s = tmp_path / "session"
    shutil.copytree(DEMO, s)
    data = yaml.safe_load((s / "session.yaml").read_text())
    data["robot"] = str((DEMO / data["robot"]).resolve())
    caps = []
    for cap in data["captures"]:
        if abs(cap["pan_tilt"]["ptu"]["pan_rad"] - 0.225) > 1e-9:
            cap["images"].pop("thermal", None)
        if cap["images"]:
            caps.append(cap)
    data["captures"] = caps
    (s / "session.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return s


@pytest.mark.slow
def test_calibrate_refuses_a_chain_at_one_pan_and_force_writes_it_marked(tmp_path, capsys):
    from lasercal.cli import main
    from lasercal.model import load_calibration

    s = one_pan_session(tmp_path)
    out = tmp_path / "out"
    assert main(["calibrate", str(s), "--out", str(out), "--quiet", "--no-report"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    line = err[0]
    assert "pan-tilt 'ptu' not determined" in line and "one pan angle" in line and "pan span 0.000 rad" in line
    assert "(0.225, 0.000)" in line and "add captures where 'thermal'" in line and "--force" in line
    assert "message cut" not in line
    assert not (out / "calibration.yaml").exists() and not (out / "current").exists()

    assert main(["calibrate", str(s), "--out", str(out), "--quiet", "--no-report", "--force"]) == 3
    text = capsys.readouterr()
    assert text.out.startswith("PARTIAL RESULT: ") and "undetermined" in text.out.splitlines()[0]
    cal = load_calibration(out / "calibration.yaml")
    assert cal.cameras["visible"].T_body_cam is not None and "ptu" in cal.pan_tilts
    details = json.loads((out / "calibration_details.json").read_text())
    marks = [d for d in details["diagnostics"]["degeneracy"] if d["code"] == "undetermined"]
    assert [d["subject"] for d in marks] == ["ptu"]
    assert any(w.startswith("UNDETERMINED") for w in details["diagnostics"]["warnings"])
    capsys.readouterr()
    assert main(["pose", str(out / "calibration.yaml"), "--camera", "thermal", "--pan-rad", "-0.2",
                 "--tilt-rad", "0.0"]) == 0
    assert "written undetermined" in capsys.readouterr().err


def test_the_error_is_one_exit_2_line():
    e = UndeterminedError("pan-tilt 'ptu' not determined", path="s/session.yaml", key="captures",
                          fix="add captures", subjects=("ptu",))
    assert e.exit_code == 2 and e.subjects == ("ptu",) and "\n" not in str(e)
