"""`lasercal colorize` end to end on a simulated session, against the simulator's truth.

The session: ROAZ II (thermal on the pan-tilt, 16-bit centikelvin with the robot file's radiometry; a visible
camera reduced to 320 x 240 so the test renders in seconds), heated targets, 0.1 deg scan, 3 captures; the right
calibration from truth.yaml. Checked:

- every scan point is in the model, at exactly its own position (the scan mapped by T_body_scan, float64);
- temperatures on the targets' surfaces the thermal camera sees (3 px or more from any edge of the true image:
  beyond the lens blur and the bilinear sample, a pixel holds one surface) are the rendered truth within the camera's
  noise: 0.05 K NETD per view and the
  0.1 K radial fixed pattern (the rendered truth has neither);
- points hidden from a thermal view behind a nearer surface (by more than the occlusion tolerance, away from
  contours) get nothing from it, and points no thermal view sees have NaN;
- the PLY is what FORMATS.md says (open3d reads its fields), and bad input is one error line, exit 2.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from lasercal.cli import main

pytestmark = pytest.mark.slow   # a simulated session: about 30 s of CPU

ROOT = Path(__file__).resolve().parents[1]
NETD_K = 0.05
VIGNETTING_K = 0.1


def _robot(folder: Path) -> Path:
    """robots/roaz2.yaml with its visible camera scaled down to 320 x 240 (same field of view)."""
    folder.mkdir(parents=True, exist_ok=True)
    data = yaml.safe_load((ROOT / "robots" / "roaz2.yaml").read_text())
    vis = yaml.safe_load((ROOT / "robots" / "roaz2_visible.yaml").read_text())
    s = 320 / vis["image_width"]
    K = np.array(vis["camera_matrix"]["data"], float).reshape(3, 3)
    K[:2] *= s
    vis.update(image_width=320, image_height=int(round(vis["image_height"] * s)))
    vis["camera_matrix"]["data"] = [float(v) for v in K.ravel()]
    P = np.hstack([K, np.zeros((3, 1))])
    vis["projection_matrix"]["data"] = [float(v) for v in P.ravel()]
    (folder / "vis_small.yaml").write_text(yaml.safe_dump(vis, sort_keys=False))
    (folder / "roaz2_thermal.yaml").write_text((ROOT / "robots" / "roaz2_thermal.yaml").read_text())
    data["cameras"]["visible"]["intrinsics"] = "vis_small.yaml"
    (folder / "robot.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return folder / "robot.yaml"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from lasercal.model import load_robot, load_session, write_calibration
    from lasercal.sim.session import SimOptions, simulate_session
    from lasercal.sim.truth import calibration_from_truth

    root = tmp_path_factory.mktemp("colorize")
    robot = load_robot(_robot(root / "robot"))
    sess = root / "session"
    simulate_session(robot, sess, SimOptions(seed=5, n_captures=3, scan_step_deg=0.1, write_ply=False))
    session = load_session(sess)
    cal_path = write_calibration(root / "cal" / "calibration.yaml", calibration_from_truth(sess, session.robot),
                                 command="truth")
    model_path = root / "model.ply"
    assert main(["colorize", str(sess), "--calibration", str(cal_path), "--out", str(model_path),
                 "--registration", "calibration", "--quiet"]) == 0
    from lasercal.model.thermal_model import read_thermal_model

    return {"session": session, "cal": cal_path, "model": read_thermal_model(model_path), "path": model_path,
            "dir": sess, "root": root}


def test_positions_are_the_scans_own(run):
    from lasercal.geometry.pose import T_from_pose_dict
    from lasercal.scan.read import read_scan

    scan = read_scan(run["session"].scan_file)
    truth = yaml.safe_load((run["dir"] / "truth.yaml").read_text())
    T = T_from_pose_dict(truth["T_body_scan"])
    m = run["model"]
    assert m.n_points == scan.n_points
    assert np.abs(m.points_body - (scan.points @ T[:3, :3].T + T[:3, 3])).max() < 1e-9
    assert m.unit == "kelvin" and m.body_frame == "base_link"
    seen = np.isfinite(m.temperature_k) | m.rgb.any(axis=1)
    assert np.array_equal(seen, m.n_views > 0)


def _thermal_views(run):
    from lasercal.geometry.pose import T_from_pose_dict

    truth = yaml.safe_load((run["dir"] / "truth.yaml").read_text())
    return [(cid, T_from_pose_dict(c["cameras"]["thermal"]["T_body_cam"])) for cid, c in truth["captures"].items()
            if "thermal" in c["cameras"]]


def test_target_temperatures_within_noise(run):
    from lasercal.geometry.projection import project_many, transform_to_camera
    from lasercal.sim.render import apparent_temperature_c, render_thermal_clean
    from lasercal.sim.truth import scene_from_truth

    scene = scene_from_truth(run["dir"])
    m = run["model"]
    cam = run["session"].robot.cameras["thermal"].intrinsics
    truth = yaml.safe_load((run["dir"] / "truth.yaml").read_text())
    origin = np.array(truth["scans"][0]["T_body_scanner"]["xyz_m"])
    idx = np.flatnonzero(np.isfinite(m.temperature_k))
    hits = scene.raycast(origin, m.points_body[idx] - origin)         # the surface each scan point lies on
    on_target = np.isin(scene.owners(hits.prim), [t["id"] for t in truth["targets"] if not t["fiducial"]])
    interior = np.ones(len(idx), bool)
    for _, T in _thermal_views(run):
        _, rt = render_thermal_clean(scene, cam, T, return_truth=True)
        key = (rt.prim.astype(np.int64) + 1) * 1000 + rt.material
        k7 = np.ones((7, 7), np.uint8)     # 3 px: the lens blur (0.6 px sigma, 5 sigma) and the bilinear sample
        uniform = cv2.dilate(key.astype(np.float64), k7) == cv2.erode(key.astype(np.float64), k7)
        uv, ok = project_many(cam, transform_to_camera(np.linalg.inv(T), m.points_body[idx], np.float64), np.float64)
        ok &= cam.in_image(uv)
        c = np.clip(np.rint(uv[ok, 0]), 0, cam.width - 1).astype(int)
        r = np.clip(np.rint(uv[ok, 1]), 0, cam.height - 1).astype(int)
        own = (hits.prim[ok].astype(np.int64) + 1) * 1000 + hits.material[ok]
        sub = interior[ok]
        sub &= uniform[r, c] & (key[r, c] == own)
        interior[ok] = sub
    apparent_k = np.append(apparent_temperature_c(scene), np.nan) + 273.15
    err = m.temperature_k[idx] - apparent_k[hits.material]
    sel = on_target & interior
    assert sel.sum() > 50, f"only {sel.sum()} target points seen clearly"   # targets are 10-20 px wide
    assert np.median(np.abs(err[sel])) < NETD_K
    assert np.percentile(np.abs(err[sel]), 99) < 3 * NETD_K + VIGNETTING_K
    assert np.abs(err[interior]).max() < 4 * NETD_K + VIGNETTING_K          # every clean point of the scene


def test_hidden_points_get_nothing(run):
    """Per thermal view (the pipeline's own visibility of the calibrated pose, the true one here): points behind
    a nearer surface by more than the tolerance, not at a contour, are not given to it."""
    from lasercal.model import load_calibration
    from lasercal.pipeline.scene import load_body_scan
    from lasercal.scan.visibility import depth_slope, occlusion_tolerance_m, view_of_scan
    from lasercal.sim.truth import scene_from_truth

    scene = scene_from_truth(run["dir"])
    body = load_body_scan(run["session"], load_calibration(run["cal"]), run["cal"], "calibration")
    cam = run["session"].robot.cameras["thermal"].intrinsics
    hidden_all = np.ones(body.n_points, bool)
    n_hidden = 0
    for _, T in _thermal_views(run):
        v = view_of_scan(cam, T, body.points_body, body.blocks, body.sampling, body.stations)
        p = body.points_body[v.index]
        eye = T[:3, 3]
        behind = np.linalg.norm(p - eye, axis=1) - scene.raycast(eye, p - eye).t
        uv = np.rint(v.uv).astype(int)
        slope = depth_slope(v.depth_buffer)[uv[:, 1], uv[:, 0]]
        hidden = behind > occlusion_tolerance_m(v.depth_m, v.splat_px, 1 / cam.fx, slope) + 0.01
        # a contour in the true image within 2 px: the pixel holds both surfaces
        from lasercal.sim.render import render_thermal_clean

        _, rt = render_thermal_clean(scene, cam, T, return_truth=True)
        R = np.where(np.isfinite(rt.range_m), rt.range_m, 1e3).astype(np.float32)
        k3 = np.ones((3, 3), np.uint8)
        edge = ((cv2.dilate(R, k3) - cv2.erode(R, k3)) > 0.05 * cv2.erode(R, k3) + 0.05).astype(np.uint8)
        near = cv2.distanceTransform(1 - edge, cv2.DIST_L2, 3)[uv[:, 1], uv[:, 0]] <= 2.0
        n_hidden += int(hidden.sum())
        leaked = v.visible & hidden & ~near
        assert leaked.sum() <= 0.002 * max(hidden.sum(), 1), f"{leaked.sum()} of {hidden.sum()} hidden points seen"
        mask = np.ones(body.n_points, bool)
        mask[v.index[v.visible]] = False
        hidden_all &= mask
    assert n_hidden > 100
    assert np.all(np.isnan(run["model"].temperature_k[hidden_all]))


def test_open3d_reads_the_model(run):
    o3d = pytest.importorskip("open3d")
    pc = o3d.t.io.read_point_cloud(str(run["path"]))
    assert set(pc.point) >= {"positions", "temperature_k", "colors", "n_views"}
    assert len(pc.point.positions) == run["model"].n_points


def test_bad_camera_is_one_error_line(run, capsys):
    rc = main(["colorize", str(run["dir"]), "--calibration", str(run["cal"]), "--out",
               str(run["root"] / "x.ply"), "--camera", "infrared", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("error:") == 1 and "infrared" in err
    assert not (run["root"] / "x.ply").exists()


def test_e57_output_has_the_plys_fields(run, capsys):
    """--out MODEL.e57 writes the same model (every field equal to the PLY's); an unknown suffix is one error line
    and nothing written."""
    from lasercal.model.thermal_model_e57 import read_thermal_model_e57

    path = run["root"] / "model.e57"
    assert main(["colorize", str(run["dir"]), "--calibration", str(run["cal"]), "--out", str(path),
                 "--registration", "calibration", "--quiet", "--no-history"]) == 0
    e, p = read_thermal_model_e57(path), run["model"]
    assert np.array_equal(e.points_body, p.points_body)
    assert np.array_equal(e.temperature_k, p.temperature_k, equal_nan=True)
    assert np.array_equal(e.temperature_std_k, p.temperature_std_k, equal_nan=True)
    assert np.array_equal(e.rgb, p.rgb) and np.array_equal(e.n_views, p.n_views) and e.unit == p.unit
    capsys.readouterr()
    rc = main(["colorize", str(run["dir"]), "--calibration", str(run["cal"]), "--out", str(run["root"] / "m.las"),
               "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("error:") == 1 and "--out" in err and ".e57" in err
    assert not (run["root"] / "m.las").exists()
