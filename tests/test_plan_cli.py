"""`lasercal plan` and `lasercal design` from the command line, on the bundled demo session and the robot files;
the plan file record; the simulator's explicit positions."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from simhelpers import ROOT

DEMO = ROOT / "scans" / "roaz2_demo"
AXES = ["x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad"]


def lasercal(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "lasercal", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})


def planning_session(tmp_path: Path) -> Path:
    """The demo session's robot and scan, with no captures yet (a session planned before the field day)."""
    data = yaml.safe_load((DEMO / "session.yaml").read_text())
    data["robot"] = str((DEMO / data["robot"]).resolve())
    data["scan"]["file"] = str(DEMO / "scan.e57")
    data["captures"] = []
    out = tmp_path / "planning"
    out.mkdir()
    (out / "session.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return out


@pytest.mark.slow
def test_plan_json_out_and_figure(tmp_path):
    session = planning_session(tmp_path)
    r = lasercal("plan", session, "--json", "--captures", 5, "--pan-range=-0.45..0.45", "--tilt-range=-0.2..0.1",
                 "--step-rad", 0.1, "--out", tmp_path / "plan.json", "--figure", tmp_path / "plan.png", "--quiet")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert len(doc["captures"]) == 5
    for c in doc["captures"]:
        a = c["pan_tilt"]["ptu"]
        assert -0.45 - 1e-9 <= a["pan_rad"] <= 0.45 + 1e-9 and -0.2 - 1e-9 <= a["tilt_rad"] <= 0.1 + 1e-9
        assert c["targets_seen"]["thermal"] >= 5
    assert len({(c["pan_tilt"]["ptu"]["pan_rad"], c["pan_tilt"]["ptu"]["tilt_rad"]) for c in doc["captures"]}) == 5
    for cam in ("visible", "thermal"):
        sig = doc["predicted_sigma"][cam]
        assert list(sig) == AXES
        # the registration alone is ~0.4 mm and 0.25-0.6 mrad here; a calibration is a millimetre or so
        assert all(2e-4 < sig[k] < 5e-3 for k in AXES), sig
        assert all(sig[k] >= doc["predicted_sigma_without_registration"][cam][k] for k in AXES)
    d = doc["design"]["ptu"]
    assert d["bound"] <= d["objective"] * (1 + 1e-4) and d["objective"] <= d["rounded"] * (1 + 1e-12)
    assert json.loads((tmp_path / "plan.json").read_text())["captures"] == doc["captures"]
    assert (tmp_path / "plan.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from lasercal.model.plan import read_plan_positions

    back = read_plan_positions(tmp_path / "plan.json")
    assert [b["ptu"] for b in back] == [(c["pan_tilt"]["ptu"]["pan_rad"], c["pan_tilt"]["ptu"]["tilt_rad"])
                                        for c in doc["captures"]]
    # never overwritten
    r = lasercal("plan", session, "--out", tmp_path / "plan.json", "--quiet")
    assert r.returncode == 2 and r.stderr.startswith("error:") and "exists" in r.stderr


def test_plan_evaluate_the_demo_session():
    r = lasercal("plan", DEMO, "--evaluate", "--json", "--quiet")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    session = yaml.safe_load((DEMO / "session.yaml").read_text())
    assert [c["id"] for c in doc["captures"]] == [c["id"] for c in session["captures"]]
    assert [c["pan_tilt"]["ptu"]["pan_rad"] for c in doc["captures"]] == \
        [c["pan_tilt"]["ptu"]["pan_rad"] for c in session["captures"]]
    # the fixed camera is predicted from the captures that image it, the pan-tilt camera at pan = tilt = 0
    assert [("visible" in c["cameras"]) for c in doc["captures"]] == \
        [("visible" in c["images"]) for c in session["captures"]]
    assert set(doc["predicted_sigma"]) == {"visible", "thermal"}
    assert doc["mode"] == "evaluate" and not doc["design"]


def test_plan_bad_input(tmp_path):
    r = lasercal("plan", tmp_path / "nowhere", "--json")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and r.stderr.startswith("error:")
    r = lasercal("plan", DEMO, "--captures", 0)
    assert r.returncode == 2 and "--captures" in r.stderr
    r = lasercal("plan", planning_session(tmp_path), "--evaluate")
    assert r.returncode == 2 and "no captures" in r.stderr


def test_design_json_sizes_heating_and_fiducials():
    r = lasercal("design", "--robot", ROOT / "robots" / "roaz2.yaml", "--distance", "5..10", "--json",
                 "--no-check-plan", "--quiet")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    from lasercal.model import load_robot

    robot = load_robot(ROOT / "robots" / "roaz2.yaml")
    for name, spec in robot.cameras.items():
        f = min(spec.intrinsics.fx, spec.intrinsics.fy)
        assert doc["cameras"][name]["min_target_size_m"] == pytest.approx(10 * 10.0 / f)
    size = doc["target_size_m"]["sphere"]
    assert size == pytest.approx(max(c["min_target_size_m"] for c in doc["cameras"].values()))
    assert doc["cameras"]["thermal"]["pixels_across"]["far"] == pytest.approx(10.0)
    h = doc["cameras"]["thermal"]["heating"]
    assert h["detectable_contrast_k"] == pytest.approx(20 * 0.05)
    assert h["recommended_contrast_k"] >= h["detectable_contrast_k"]
    assert doc["fiducials"]["status"] == "ok" and doc["fiducials"]["layouts_checked"] == 7
    assert len(doc["layout"]["targets"]) >= 12
    d = np.array([np.linalg.norm(np.array(t["xyz_m"]) - [1.3, 0.0, 1.6]) for t in doc["layout"]["targets"]])
    assert d.min() > 4.5 and d.max() < 11.5          # 5..10 m from the cameras (the visible camera's rays differ)
    # more NETD needs more heating
    r2 = lasercal("design", "--robot", ROOT / "robots" / "roaz2.yaml", "--netd-k", 0.1, "--json", "--no-check-plan",
                  "--quiet")
    h2 = json.loads(r2.stdout)["cameras"]["thermal"]["heating"]
    assert h2["recommended_contrast_k"] == pytest.approx(2 * h["recommended_contrast_k"])


def test_design_finds_a_symmetric_fiducial_layout(tmp_path):
    data = yaml.safe_load((ROOT / "robots" / "roaz2.yaml").read_text())
    # a rectangle: the registration cannot tell it from its half-turn
    data["fiducials"]["points"] = [{"id": f"F{k + 1}", "xyz_m": xyz} for k, xyz in
                                   enumerate([[1.8, 1.0, 0.4], [-1.8, 1.0, 0.4], [-1.8, -1.0, 0.4], [1.8, -1.0, 0.4]])]
    for name in ("roaz2_thermal.yaml", "roaz2_visible.yaml"):
        (tmp_path / name).write_text((ROOT / "robots" / name).read_text())
    (tmp_path / "sym.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    r = lasercal("design", "--robot", tmp_path / "sym.yaml", "--json", "--no-check-plan", "--quiet")
    assert r.returncode == 0, r.stderr
    f = json.loads(r.stdout)["fiducials"]
    assert f["status"] == "ambiguous"
    assert any(p["hidden"] is None and "symmetric" in p["message"] and "move fiducial" in p["suggested_move"]
               for p in f["problems"])


def test_simulator_positions_plan(tmp_path):
    from lasercal.model.plan import read_plan_positions
    from lasercal.sim.plans import make_plan

    (tmp_path / "p.csv").write_text("pan_rad,tilt_rad\n0.1,-0.05\n-0.2,0.0\n0.1,-0.05\n")
    pos = [a["ptu"] for a in read_plan_positions(tmp_path / "p.csv")]
    plan = make_plan("positions", 0, np.random.default_rng(0), None, positions=pos)
    assert [p.commanded for p in plan] == [(0.1, -0.05), (-0.2, 0.0), (0.1, -0.05)]
    assert [p.group for p in plan] == ["p00", "p01", "p00"]
    (tmp_path / "bad.csv").write_text("pan,tilt\n0.1,0\n")
    r = lasercal("simulate", "--robot", ROOT / "robots" / "roaz2.yaml", "--out", tmp_path / "s",
                 "--positions", tmp_path / "bad.csv")
    assert r.returncode == 2 and "pan_rad,tilt_rad" in r.stderr and not (tmp_path / "s").exists()


@pytest.mark.slow
def test_plan_from_a_picked_targets_list(tmp_path):
    """A session whose scan targets are a picked-points list (no scan read, no image needed)."""
    truth = yaml.safe_load((DEMO / "truth.yaml").read_text())
    (tmp_path / "picks.csv").write_text("id,x,y,z\n" + "".join(
        f"{t['id']},{t['center_scan'][0]:.4f},{t['center_scan'][1]:.4f},{t['center_scan'][2]:.4f}\n"
        for t in truth["targets"]))
    session = {"schema_version": 1, "robot": str(ROOT / "robots" / "roaz2.yaml"),
               "scan": {"file": str(DEMO / "scan.e57"), "targets": {"kind": "picked", "file": "picks.csv"}},
               "captures": []}
    (tmp_path / "session.yaml").write_text(yaml.safe_dump(session))
    r = lasercal("plan", tmp_path, "--json", "--captures", 4, "--pan-range=-0.45..0.45", "--tilt-range=-0.2..0.1",
                 "--step-rad", 0.1, "--quiet")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert len(doc["captures"]) == 4 and all(c["targets_seen"]["thermal"] >= 5 for c in doc["captures"])
    # hand-picked points (3 mm in the scan, half a pixel in the images) give millimetres, not tenths
    assert doc["predicted_sigma"]["thermal"]["x_m"] > 2e-3


def test_design_turns_the_degeneracy_warnings_of_a_narrow_range_into_advice():
    """A pan-tilt working range of 0.04 rad on each axis: the check plan cannot span the 0.1 rad the solver asks
    for, so design must say so for pan and for tilt, each with the site advice for that warning; the default working
    range (coarse grid) gives no such advice."""
    from lasercal.model import load_robot
    from lasercal.pipeline.design import DesignJob, design_site
    from lasercal.solve.design import ADVICE
    from lasercal.solve.diagnostics import MIN_SPAN_RAD

    robot = load_robot(ROOT / "robots" / "roaz2.yaml")
    narrow = design_site(robot, DesignJob(pan_range=(0.0, 0.04), tilt_range=(0.0, 0.04), step_rad=0.02,
                                          n_captures=3))
    assert len(narrow.advice) == len(narrow.warnings) >= 2
    for axis in ("pan", "tilt"):
        line = next(a for a in narrow.advice if f"over a {axis} span of 0.040 rad" in a)
        assert line.startswith("ptu: ") and line.endswith(" -> " + ADVICE["small_span"])
        assert f"{axis} >= {MIN_SPAN_RAD:.3f} rad" in line
    wide = design_site(robot, DesignJob(step_rad=0.15, n_captures=4))
    assert not any("span" in a for a in wide.advice), wide.advice
    assert all(s is not None for s in wide.plan["predicted_sigma"].values())


@pytest.mark.slow
def test_design_with_one_tilt_says_the_chain_is_not_determined():
    """A tilt range narrower than the 0.05 rad grid step, so one tilt row of candidates: the chain's tilt axis
    cannot be fitted. design still writes its document (the sigma of the undetermined camera null, not inf: it was
    an internal error) and advises more pan-tilt positions."""
    from lasercal.solve.design import ADVICE

    args = ("design", "--robot", ROOT / "robots" / "roaz2.yaml", "--pan-range=0..0.1", "--tilt-range=0..0.04",
            "--captures", 3, "--quiet", "--json")
    r = lasercal(*args)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["check_plan"]["predicted_sigma"]["thermal"] is None
    assert doc["check_plan"]["predicted_sigma"]["visible"]["x_m"] > 0
    assert any("one tilt" in a and a.endswith(ADVICE["few_angles"]) for a in doc["layout"]["advice"])
    from lasercal.commands.design import summary_lines

    assert "  thermal   not determined by these captures" in summary_lines(doc)
