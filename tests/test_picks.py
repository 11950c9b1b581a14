"""Picked image points (issue 15): the strict reader and atomic writers, the session's ``picks``, ``validate``'s
checks, and calibrate / check / repeatability from picks alone or beside detections.

Acceptance: a picks-only session made from the demo's truth (scan picks with 3 mm of noise per axis, image picks with
0.7 px, every picked image replaced by a featureless one, so the detector has nothing to find) calibrates, and every
pose error is within 4 of its Cramer-Rao sigma per axis. The bound is derived, not guessed: the CRB is the joint
problem's own (J^T W J)^-1 evaluated at the TRUE state, with W from the picking sigmas (0.7 px per image point, 3 mm
per scan point, the registration's covariance from the 3 mm fiducial picks added), i.e. the smallest covariance any
unbiased estimator can reach with that picking noise; per axis a Gaussian error beyond 4 sigma has probability
6e-5.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from lasercal.cli import main
from lasercal.errors import InputError, ValidationError
from lasercal.model import load_session
from lasercal.model.picks import (ImagePick, image_picks_from_text, read_image_picks, scan_picks_text,
                                  write_image_picks, write_scan_picks)
from lasercal.scan.picks import read_picks
from lasercal.sim.picks import PickNoise, picked_session

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scans" / "roaz2_demo"
sys.path.insert(0, str(ROOT / "tools"))
NOISE = PickNoise(scan_sigma_m=0.003, image_sigma_px=0.7, seed=3)
Z_BOUND = 4.0


# --- reader and writers ---------------------------------------------------------------------------------------------

def test_image_picks_round_trip(tmp_path):
    picks = [ImagePick("S03", (412.25, 190.5), (0.8, 0.6)), ImagePick("P7", (-0.5, 33.125))]
    path = write_image_picks(tmp_path / "p.csv", picks)
    back = read_image_picks(path)
    assert back.ids == ["S03", "P7"]
    assert back.picks[0].uv == (412.25, 190.5) and back.picks[0].sigma_px == (0.8, 0.6)
    assert back.picks[1].sigma_px is None and back.picks[1].line == 3
    assert np.allclose(back.picks[1].cov(1.5), np.diag([2.25, 2.25]))
    # the plain form of FORMATS.md
    plain = image_picks_from_text("id,u,v\n# a comment\n\nS01,1,2\n", "x.csv")
    assert plain.ids == ["S01"] and plain.picks[0].line == 4


@pytest.mark.parametrize("text, words", [
    ("", "empty"),
    ("x,y,z\nS01,1,2,3\n", "header"),
    ("id,u,v\nS01,1\n", "line 2: 2 value(s)"),
    ("id,u,v\nS01,1,abc\n", "line 2: v = 'abc' is not a number"),
    ("id,u,v\nS01,1,nan\n", "line 2: v = 'nan' is not finite"),
    ("id,u,v\nS01,1,2\nS02,3,4\nS01,5,6\n", "line 4: duplicate id 'S01' (also on line 2)"),
    ("id,u,v,su,sv\nS01,1,2,0.5,\n", "line 2: gives one of su, sv"),
    ("id,u,v,su,sv\nS01,1,2,0,1\n", "line 2: su, sv = 0, 1 px must be positive"),
    ("id,u,v\n,1,2\n", "line 2: the id is empty"),
])
def test_image_picks_reader_names_file_and_line(tmp_path, text, words):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(InputError) as e:
        read_image_picks(p)
    assert str(p) in str(e.value) and words in str(e.value), str(e.value)


def test_scan_picks_are_cloudcompare_and_read_back(tmp_path):
    """``label,x,y,z`` with %.12f: georeferenced coordinates (500 km eastings) keep far below a micrometre."""
    pts = [("F1", np.array([531857.918395554181, 4571630.265388850123, 14.028609745219])),
           ("Point #2", np.array([1.0, -2.0, 3.5]))]
    path = write_scan_picks(tmp_path / "scan_picks.txt", pts)
    lines = path.read_text().splitlines()
    assert lines[0] == "F1,531857.918395554181,4571630.265388850123,14.028609745219"
    back = read_picks(path)
    assert [i for i, _ in back] == ["F1", "Point #2"]
    assert np.abs(back[0][1] - pts[0][1]).max() < 1e-9
    with pytest.raises(ValueError):
        scan_picks_text([("a,b", np.zeros(3))])


def test_writer_never_leaves_a_partial_file(tmp_path):
    path = write_image_picks(tmp_path / "p.csv", [ImagePick("S01", (1.0, 2.0))])
    before = path.read_bytes()
    with pytest.raises(ValueError):
        write_image_picks(path, [ImagePick("S01", (1.0, float("nan")))])
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["p.csv"]


# --- the session ----------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def picks_dir(tmp_path_factory):
    """The demo as a picks-only session (featureless images, picked scan)."""
    return picked_session(DEMO, tmp_path_factory.mktemp("picks") / "session", NOISE)


def edited_session(tmp_path, src: Path, edit) -> Path:
    """A copy of session ``src`` (robot path made absolute) with ``edit(data)`` applied to its session.yaml."""
    import shutil

    dst = tmp_path / "s"
    shutil.copytree(src, dst)
    data = yaml.safe_load((dst / "session.yaml").read_text())
    data["robot"] = str((src / data["robot"]).resolve())
    edit(data)
    (dst / "session.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return dst


def test_session_reads_picks(picks_dir):
    s = load_session(picks_dir)
    assert s.pick_sigma_px == pytest.approx(0.7)
    c = s.capture("c001")
    assert set(c.picks) == {"visible", "thermal"} and c.picks["thermal"] == picks_dir / "picks" / "c001_thermal.csv"


def test_session_picks_need_the_image(tmp_path, picks_dir):
    def edit(d):
        d["captures"][1]["picks"]["visible"] = "picks/c001_visible.csv"   # c002 has no visible image
    s = edited_session(tmp_path, picks_dir, edit)
    with pytest.raises(ValidationError, match=r"captures\[1\].picks.visible.*no image"):
        load_session(s)


def test_session_pick_sigma_is_checked(tmp_path, picks_dir):
    s = edited_session(tmp_path, picks_dir, lambda d: d.update(pick_sigma_px=500))
    with pytest.raises(ValidationError, match="pick_sigma_px"):
        load_session(s)


def test_validate_passes_clean_picks(picks_dir, capsys):
    assert main(["validate", str(picks_dir)]) == 0
    assert "picks: 11 file(s), 0 problem(s)" in capsys.readouterr().out


def test_validate_reports_each_problem_with_file_and_line(tmp_path, picks_dir, capsys):
    """Unknown id, a point outside the image, a duplicate id (the file is unreadable: reported alone), fewer points
    than a pose needs: one ``error:`` line each, with file and line, exit 2."""
    s = edited_session(tmp_path, picks_dir, lambda d: None)
    f1 = s / "picks" / "c001_thermal.csv"
    lines = f1.read_text().splitlines()
    lines[1] = "S99," + lines[1].split(",", 1)[1]                      # line 2: unknown id
    lines[2] = lines[2].split(",")[0] + ",400.0,120.0,,"               # line 3: u beyond the 320 px image
    f1.write_text("\n".join(lines) + "\n")
    f2 = s / "picks" / "c002_thermal.csv"
    lines = f2.read_text().splitlines()
    f2.write_text("\n".join(lines + [lines[1]]) + "\n")              # duplicate of line 2 at the end
    f3 = s / "picks" / "c003_thermal.csv"
    f3.write_text("\n".join(f3.read_text().splitlines()[:4]) + "\n")  # header + 3 points
    assert main(["validate", str(s), "--no-scan"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert all(e.startswith("error: ") for e in err) and len(err) == 4, err
    assert any(f"{f1}: line 2: id 'S99' is not a scan target" in e for e in err), err
    assert any(f"{f1}: line 3:" in e and "outside the 320x240 image" in e for e in err), err
    n2 = len(lines) + 1
    assert any(f"{f2}: line {n2}: duplicate id" in e and "also on line 2" in e for e in err), err
    assert any(f"{f3}: 3 usable picked point(s)" in e and "needs at least 4" in e for e in err), err


def test_validate_names_a_fiducial_picked_in_an_image(tmp_path, picks_dir, capsys):
    s = edited_session(tmp_path, picks_dir, lambda d: None)
    f1 = s / "picks" / "c004_thermal.csv"
    lines = f1.read_text().splitlines()
    lines[1] = "F3," + lines[1].split(",", 1)[1]
    f1.write_text("\n".join(lines) + "\n")
    assert main(["validate", str(s), "--no-scan"]) == 2
    err = capsys.readouterr().err
    assert f"{f1}: line 2: id 'F3' is a fiducial" in err


# --- calibrate from picks -------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def picked_run(picks_dir):
    import bench_accuracy as bench   # tools/bench_accuracy.py: calibrate, compare with truth, CRB at the truth

    return bench.end_to_end(picks_dir)


def _z_table(kind, e, bound):
    z = np.abs(e) / bound
    print(f"\n{kind}: {len(e)} poses; bound sigma (RMS over poses) "
          f"{np.round(np.sqrt((bound[:, :3] ** 2).mean(0)) * 1e3, 2)} mm "
          f"{np.round(np.sqrt((bound[:, 3:] ** 2).mean(0)) * 1e3, 2)} mrad; worst error "
          f"{np.round(np.abs(e[:, :3]).max(0) * 1e3, 2)} mm {np.round(np.abs(e[:, 3:]).max(0) * 1e3, 2)} mrad; "
          f"worst |error| / bound {z.max():.2f}")
    return z


def test_picks_only_calibration_within_the_picking_bound(picked_run):
    """Every pose within Z_BOUND of its bound per axis (module docstring): the fixed visible camera, the pan-tilt
    chain at angles never captured and each thermal capture's pose in the joint fit against the CRB at the truth;
    each capture's OWN estimate (its picks alone, targets held at their refined positions: not an efficient
    estimator, so the joint CRB is not its bound) against its own propagated covariance, which is the same
    J^T W J law with the picking sigmas."""
    import bench_accuracy as bench
    from lasercal.geometry.pose import T_from_pose_dict, deviation
    from lasercal.solve.covariance import sigma6
    from lasercal.solve.joint import crb

    run = picked_run["run"]
    assert not run.details.diagnostics.skipped and run.details.joint.n_observations >= 100
    assert all(e.status == "ok" and all(d.kind == "picked" for d in e.detections)
               for c in run.details.captures.values() for e in c.cameras.values())
    for kind in ("visible", "chain_unseen"):
        rows = picked_run[kind]
        e = np.array([r["error"] for r in rows])
        bound = np.array([r["crb_sigma"] for r in rows])
        assert _z_table(kind, e, bound).max() < Z_BOUND, kind
        # the reported sigma is the bound evaluated at the estimate instead of the truth
        assert np.allclose(np.array([r["sigma"] for r in rows]), bound, rtol=0.05), kind
    res, problem, truth = run.result, run.problem, picked_run["truth"]
    reg = run.side.registration
    cb = crb(problem, picked_run["state"], inliers=res.inliers)
    e, bound = [], []
    for cid, cams in res.captures.items():
        for cam, cp in cams.items():
            if problem.mounts[cam] == "body":
                continue
            T_true = T_from_pose_dict(truth["captures"][cid]["cameras"][cam]["T_body_cam"])
            e.append(deviation(cp.joint.T_body_cam, T_true))
            T, C = cb.capture_pose_cov(cam, cid)
            bound.append(sigma6(bench.with_registration(T, C, reg.cov_at_fiducials, reg.centroid_body)))
    assert len(e) == 8
    assert _z_table("thermal capture, joint", np.array(e), np.array(bound)).max() < Z_BOUND
    rows = picked_run["thermal_capture"]
    own = _z_table("thermal capture, own", np.array([r["error"] for r in rows]), np.array([r["sigma"] for r in rows]))
    assert own.max() < Z_BOUND
    reg_row = picked_run["T_body_scan"][0]
    z_reg = np.abs(np.array(reg_row["error"]) / np.array(reg_row["sigma"]))
    print(f"T_body_scan at the fiducials: error {np.round(np.array(reg_row['error'][:3]) * 1e3, 2)} mm, "
          f"|error|/sigma {z_reg.max():.2f}; chi2/dof {picked_run['info']['chi2_reduced']:.2f}")
    assert z_reg.max() < Z_BOUND


def test_picks_only_session_cannot_be_detected(tmp_path, picks_dir, capsys):
    """Without its picks the same session has nothing to detect: exit 2 (the picks are what calibrated it)."""
    def edit(d):
        for c in d["captures"]:
            c.pop("picks", None)
    s = edited_session(tmp_path, picks_dir, edit)
    assert main(["calibrate", str(s), "--out", str(tmp_path / "out"), "--quiet", "--no-report"]) == 2
    assert "error:" in capsys.readouterr().err
    assert not (tmp_path / "out" / "calibration.yaml").exists()


def test_a_wrong_pick_is_left_out_and_too_few_skip_the_capture(tmp_path, picks_dir):
    """An id that is no scan target costs that pick only (the warning names file and line); an image with 3
    picks is skipped with the reason, and the rest calibrates."""
    from lasercal.pipeline.calibrate import calibrate

    s = edited_session(tmp_path, picks_dir, lambda d: None)
    f = s / "picks" / "c002_thermal.csv"
    lines = f.read_text().splitlines()
    lines[3] = "NOPE," + lines[3].split(",", 1)[1]
    f.write_text("\n".join(lines) + "\n")
    f3 = s / "picks" / "c003_thermal.csv"
    f3.write_text("\n".join(f3.read_text().splitlines()[:4]) + "\n")
    run = calibrate(load_session(s))
    assert any(f"{f}: line 4: id 'NOPE' is not a scan target" in w for w in run.warnings), run.warnings
    assert run.details.captures["c002"].cameras["thermal"].status == "ok"
    skipped = {(d.capture, d.camera): d.reason for d in run.details.diagnostics.skipped}
    assert "a pose needs 4" in skipped[("c003", "thermal")]
    assert "c003" not in run.calibration.captures


def test_check_and_repeatability_from_picks(tmp_path, picks_dir, picked_run, capsys):
    """check: the picks session itself as the power-up captures (undrifted): its observations can only be the
    picks (the images are featureless); it passes, with offsets within 3 sigma of zero. repeatability groups the
    calibration run's own estimates from picks (the fixed visible camera: 3 captures)."""
    from lasercal.model import write_calibration
    from lasercal.model.calibration import load_calibration
    from lasercal.model.details import details_path, write_details
    from lasercal.pipeline.repeatability import repeatability

    out = tmp_path / "cal"
    out.mkdir()
    run = picked_run["run"]
    cal_path = write_calibration(out / "calibration.yaml", run.calibration)
    write_details(details_path(out), run.details)
    rc = main(["check", str(picks_dir), "--calibration", str(cal_path), "--json", "--quiet",
               "--tolerance-m", "0.05", "--tolerance-rad", "0.02"])
    res = json.loads(capsys.readouterr().out)
    assert rc == 0 and res["status"] == "pass", res
    assert all("picked targets" in v for c in res["captures"].values() for v in c.values()), res["captures"]
    pt = res["pan_tilts"]["ptu"]
    for k in ("pan_offset_rad", "tilt_offset_rad"):
        assert abs(pt[k]) < 3 * pt["sigma"][k] + 1e-4, pt
    assert res["cameras"]["thermal"]["n_points"] >= 40
    rep = repeatability(load_session(picks_dir), load_calibration(cal_path), "visible", run=run)
    assert [g.n for g in rep.groups] == [3]    # the fixed camera: one group, its 3 picked captures


@pytest.mark.slow
def test_picks_beside_detections(tmp_path):
    """Mixed: captures c001-c003 from picks (featureless images), the rest detected in their real images; the
    scan is picked. The result agrees with the truth within 4 of its reported sigmas."""
    from lasercal.geometry.pose import T_from_pose_dict, deviation, deviation_from_dict
    from lasercal.pipeline.calibrate import calibrate

    s = picked_session(DEMO, tmp_path / "mixed", NOISE, picked_captures={"c001", "c002", "c003"})
    run = calibrate(load_session(s))
    truth = yaml.safe_load((s / "truth.yaml").read_text())
    kinds = {cid: {cam: {d.kind for d in e.detections} for cam, e in c.cameras.items()}
             for cid, c in run.details.captures.items()}
    assert kinds["c001"]["thermal"] == {"picked"} and "picked" not in kinds["c004"]["thermal"]
    assert {"c001", "c004", "c007"} <= set(run.calibration.captures)
    worst = 0.0
    for cid, cams in run.calibration.captures.items():
        for cam, est in cams.items():
            dev = deviation(est.T_body_cam, T_from_pose_dict(truth["captures"][cid]["cameras"][cam]["T_body_cam"]))
            worst = max(worst, float(np.abs(dev / deviation_from_dict(est.sigma)).max()))
    print(f"\nmixed picks + detections: worst |error|/sigma {worst:.2f} over "
          f"{sum(len(c) for c in run.calibration.captures.values())} capture poses")
    assert worst < 4
