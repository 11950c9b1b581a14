"""Cross-modal pairing on simulated truth: projected target centres (plus detection noise) in a thermal and a
visible camera, rough poses a few degrees / decimetres off the truth."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from lasercal.geometry.pose import T_from_xyz_rpy, invert, perturb, transform_points
from lasercal.image.pairing import pair_detections, sampson, fundamental_from_poses
from lasercal.model import load_camera_info

ROBOTS = Path(__file__).resolve().parents[1] / "robots"


@dataclass(frozen=True)
class Det:
    uv: np.ndarray
    cov: np.ndarray
    kind: str
    radius_px: float


def _scene(rng, n=12):
    th = load_camera_info(ROBOTS / "roaz2_thermal.yaml")
    vi = load_camera_info(ROBOTS / "roaz2_visible.yaml")
    T_th = T_from_xyz_rpy([1.36, 0.0, 1.71], [-np.pi / 2, 0, -np.pi / 2])
    T_vi = T_from_xyz_rpy([1.65, 0.3, 1.18], [-np.pi / 2, 0, -np.pi / 2])
    kinds = ["sphere", "circle", "checkerboard"]
    sizes = {"sphere": 0.145, "circle": 0.1, "checkerboard": 0.2}
    pts, ks = [], []
    for k in range(n):  # inside the thermal field of view, 5-10 m
        uv = rng.uniform([20, 20], [300, 220])
        d = rng.uniform(5, 10)
        pts.append(transform_points(T_th, th.unproject(uv[None])[0] * d))
        ks.append(kinds[k % 3])
    return th, vi, T_th, T_vi, np.array(pts), ks, sizes


def _dets(cam, T_body_cam, pts, kinds, sizes, rng, sigma=0.1):
    p_cam = transform_points(invert(T_body_cam), pts)
    uv = cam.project(p_cam) + rng.normal(0, sigma, (len(pts), 2))
    return [Det(u, np.eye(2) * sigma ** 2, k, cam.fx * sizes[k] / 2 / p[2]) for u, k, p in zip(uv, kinds, p_cam)]


def test_sampson_zero_on_true_geometry():
    rng = np.random.default_rng(1)
    th, vi, T_th, T_vi, pts, kinds, sizes = _scene(rng)
    F = fundamental_from_poses(th, vi, T_th, T_vi)
    xa = th.unproject(th.project(transform_points(invert(T_th), pts))) @ th.K.T
    xb = vi.unproject(vi.project(transform_points(invert(T_vi), pts))) @ vi.K.T
    S = sampson(F, xa, xb)
    assert np.max(np.diag(S)) < 1e-6


def _run_pairing():
    n_right = n_wrong = n_amb = 0
    for seed in range(8):
        rng = np.random.default_rng(seed)
        th, vi, T_th, T_vi, pts, kinds, sizes = _scene(rng)
        da = _dets(th, T_th, pts, kinds, sizes, rng)
        perm = rng.permutation(len(pts))
        db = [_dets(vi, T_vi, pts, kinds, sizes, rng)[i] for i in perm]
        # rough poses: 2 deg, 5 cm per axis off the truth
        T_th_rough = perturb(T_th, np.concatenate([rng.normal(0, 0.05, 3), rng.normal(0, np.radians(2), 3)]))
        T_vi_rough = perturb(T_vi, np.concatenate([rng.normal(0, 0.05, 3), rng.normal(0, np.radians(2), 3)]))
        res = pair_detections(da, db, th, vi, T_th_rough, T_vi_rough, rotation_sigma_rad=np.radians(2),
                              translation_sigma_m=0.05)
        truth_b_of_a = {int(a): int(b) for b, a in enumerate(perm)}
        for p in res.pairs:
            if truth_b_of_a[p.index_a] == p.index_b:
                n_right += 1
            else:
                n_wrong += 1
        n_amb += len(res.ambiguous)
    print(f"pairing: {n_right} right, {n_wrong} wrong, {n_amb} flagged ambiguous of {8 * 12}")
    return n_right, n_wrong, n_amb


@pytest.mark.slow
def test_pairing_makes_no_wrong_pair():
    _, n_wrong, _ = _run_pairing()
    assert n_wrong == 0




@pytest.mark.slow
def test_pairing_recall():
    n_right, _, _ = _run_pairing()
    assert n_right >= 92   # 94 of 96 measured; 2 stay flagged ambiguous (never wrong)
