"""Is the registration's sigma the spread of its error? T_body_scan (and the visible camera it carries) over many
seeds of the registration alone, with and without the fiducials' survey error in the simulated world.

Per seed: a random UTM-scale T_scan_body; the true fiducials = the robot file's coordinates plus N(0, sigma_m^2)
per axis (``lasercal.sim.layout.survey_fiducials``, as ``lasercal simulate`` draws them) or exactly the file's
(``--no-survey``, the simulator before the survey error); sphere centres in the scan with line-of-sight noise of
the size the sphere fit reports on simulated 0.036 deg FARO scans (0.12 mm along the ray, 0.07 mm across:
measured RMS 0.087 mm per axis on seeds 1-3 of tools/bench_accuracy.py); 15 scene targets; then
``lasercal.scan.register.register_scan`` with the robot file's fiducials (their ``sigma_m`` weights the fit).

The visible camera: the registration error moved to its nominal pose (``lasercal.solve.plan.registration_jacobian``)
plus an independent pixel part, N(0, PIXEL_SIGMA), the 100-seed statistical "clean" sigma of
/work/baseline/bench_accuracy.md (the calibration with exact targets); sigma = sqrt(pixel^2 + A C_reg A^T).

Per axis: RMS error, RMS reported sigma, sigma/emp = 1 / RMS(e / sigma) (1: honest). Prints markdown.

  .venv/bin/python tools/bench_registration.py [--seeds 500] [--robot robots/roaz2.yaml]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's lasercal, not the one the venv's editable install points at
LABELS = ("x (mm)", "y (mm)", "z (mm)", "roll (mrad)", "pitch (mrad)", "yaw (mrad)")
SIGMA_ALONG_RAY_M = 0.00012
SIGMA_ACROSS_RAY_M = 0.00007
"""Sphere-centre noise of the simulated FARO scan (about the sphere fit's reported covariance, see above)."""
PIXEL_SIGMA = np.array([0.156e-3, 0.278e-3, 0.261e-3, 0.022e-3, 0.038e-3, 0.036e-3])
"""(6,) visible camera's sigma with exact targets (m, rad): the statistical clean tier of bench_accuracy."""
N_SCENE = 15


def scan_cov(points_scan: np.ndarray, scanner_scan: np.ndarray) -> np.ndarray:
    """(N, 3, 3) line-of-sight sphere-centre covariances (m^2)."""
    d = points_scan - scanner_scan
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return SIGMA_ACROSS_RAY_M ** 2 * np.eye(3) + (SIGMA_ALONG_RAY_M ** 2 - SIGMA_ACROSS_RAY_M ** 2) * \
        d[:, :, None] * d[:, None, :]


def one_seed(robot, seed: int, survey: bool, T_body_visible: np.ndarray):
    """(errors (2, 6), sigmas (2, 6)) of T_body_scan at the fiducials and of the visible camera, m and rad."""
    from scipy.spatial.transform import Rotation

    from lasercal.geometry.pose import T_from_R_t, invert, transform_points
    from lasercal.scan.register import register_scan
    from lasercal.sim.layout import survey_fiducials
    from lasercal.solve.plan import registration_jacobian

    rng = np.random.default_rng(seed)
    true = survey_fiducials(robot, rng) if survey else {f.id: np.asarray(f.xyz_m, float) for f in robot.fiducials}
    T_scan_body = T_from_R_t(Rotation.random(random_state=rng).as_matrix(),
                             np.array([5e5, 4.6e6, 10.0]) + rng.normal(0, 100, 3))
    scene = rng.uniform([3, -8, -1], [12, 8, 3], (N_SCENE, 3))
    body = np.vstack([np.array(list(true.values())), scene])
    pts = transform_points(T_scan_body, body)
    cov = scan_cov(pts, transform_points(T_scan_body, np.array([[6.0, -4.0, 1.5]]))[0])
    pts = pts + np.einsum("kij,kj->ki", np.linalg.cholesky(cov), rng.standard_normal(pts.shape))
    reg = register_scan(pts, cov, robot.fiducials)
    T_true = invert(T_scan_body)
    c = reg.centroid_body
    e_t = transform_points(reg.T_body_scan, transform_points(T_scan_body, c[None]))[0] - c
    e_r = Rotation.from_matrix(reg.T_body_scan[:3, :3] @ T_true[:3, :3].T).as_rotvec()
    e_reg = np.concatenate([e_t, e_r])
    A = registration_jacobian(T_body_visible, c)
    e_cam = A @ e_reg + rng.normal(0.0, PIXEL_SIGMA)
    s_cam = np.sqrt(PIXEL_SIGMA ** 2 + np.diag(A @ reg.cov_at_fiducials @ A.T))
    return np.array([e_reg, e_cam]), np.array([reg.sigma_at_fiducials, s_cam])


def table(robot, seeds: int, survey: bool, T_body_visible) -> list[str]:
    errs, sigs = zip(*(one_seed(robot, s, survey, T_body_visible) for s in range(seeds)))
    errs, sigs = np.array(errs), np.array(sigs)
    rows = []
    for k, pose in enumerate(("T_body_scan", "visible")):
        for a, label in enumerate(LABELS):
            e, s = errs[:, k, a], sigs[:, k, a]
            rows.append(f"| {pose if a == 0 else ''} | {label} | {1e3 * np.sqrt(np.mean(e ** 2)):.4f} | "
                        f"{1e3 * np.sqrt(np.mean(s ** 2)):.4f} | {1 / np.sqrt(np.mean((e / s) ** 2)):.3f} |")
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=500)
    p.add_argument("--robot", default=str(ROOT / "robots" / "roaz2.yaml"))
    a = p.parse_args(argv)
    from lasercal.model import load_robot

    robot = load_robot(a.robot)
    T_vis = robot.nominal_T_body_cam(next(n for n, c in robot.cameras.items() if c.modality == "visible"))
    slack = 2.5 / np.sqrt(2 * a.seeds)
    for survey in (False, True):
        print(f"\n## {a.seeds} seeds, {'with' if survey else 'WITHOUT'} the fiducials' survey error in the world "
              f"(sigma_m {sorted(set(robot.fiducials_sigma_m.tolist()))} m; slack {slack:.3f})\n")
        print("| pose | axis | RMS err | RMS sigma | sigma/emp |\n|---|---|---|---|---|")
        print("\n".join(table(robot, a.seeds, survey, T_vis)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
