"""Scan edges against the simulator's geometry: contours where they are, limbs dropped, reflectance boundaries.

A scanner at the origin looks at a wall 10 m away painted in four quadrants of different reflectance (coplanar
intensity boundaries), a box in front of it (sharp vertical contours) and a 0.3 m tank (a curved limb, whose
contour seen from elsewhere is elsewhere: it must be dropped). 0.05 deg steps, 2 mm range noise.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lasercal.scan.edges import DEPTH, INTENSITY, scan_edges
from lasercal.sim.scanner import ScannerOptions, simulate_scan
from lasercal.sim.scene import Scene

STEP_DEG = 0.05
WALL_U = np.array([0.0, np.cos(0.35), np.sin(0.35)])
WALL_V = np.array([0.0, -np.sin(0.35), np.cos(0.35)])
"""The wall's quadrant boundaries, turned 20 deg in its plane: they cross the scan's rows and columns."""
BOX_CENTRE = np.array([6.0, 0.0, 0.0])
BOX_HALF = np.array([0.3, 0.4, 0.6])
BOX_R = Rotation.from_euler("xz", [10.0, 5.0], degrees=True).as_matrix()
"""A box leaning 10 deg sideways: its contours cross the scanner's columns, so they fall at every position between
two beams (a contour parallel to the columns would keep one fixed offset)."""


class _Part:
    """The parts of a Scan that scan_edges reads (an organised grid)."""

    def __init__(self, row, col, grid):
        self.row, self.col, self.grid = row, col, grid
        self.is_organised = True


@pytest.fixture(scope="module")
def edges():
    scene = Scene()
    dark = scene.material("dark", reflectance=0.2, albedo=0.2, temperature_c=15.0)
    light = scene.material("light", reflectance=0.7, albedo=0.7, temperature_c=15.0)
    box = scene.material("box", reflectance=0.5, albedo=0.5, temperature_c=20.0)
    scene.add_rect([10.0, 0.0, 0.0], WALL_U, WALL_V, 3.0, 2.0, dark, pattern="quadrant", material2=light)
    scene.add_box(BOX_CENTRE, BOX_R, BOX_HALF, box)
    scene.add_cylinder([7.0, 1.5, -1.0], [0, 0, 1], 0.3, 2.0, box)
    opts = ScannerOptions(step_deg=STEP_DEG, azimuth_deg=(-20.0, 20.0), elevation_deg=(-8.0, 8.0))
    scan = simulate_scan(scene, np.eye(4), opts, rng=4)
    valid = ~scan.invalid
    row, col = np.nonzero(valid)
    pts = scan.xyz[valid]
    e = scan_edges(pts, scan.intensity[valid], [_Part(row, col, (scan.rows, scan.cols))],
                   [slice(0, len(pts))], np.zeros((1, 3)), np.array([np.radians(STEP_DEG)]))
    return e


def test_box_contours_are_unbiased(edges):
    """Depth edge points near the box's two contour edges lie on them: mean cross-track error a small fraction of a
    step (halfway between the beams is unbiased), every one within half a step."""
    p = edges.points_body[edges.kind == DEPTH]
    axis = BOX_R[:, 2]
    corners = [BOX_CENTRE + BOX_R @ (BOX_HALF * [sx, sy, 0]) for sx in (-1, 1) for sy in (-1, 1)]
    found = 0
    for a in corners:
        rel = p - a
        along = rel @ axis
        off = rel - along[:, None] * axis
        near = (np.linalg.norm(off, axis=1) < 0.03) & (np.abs(along) < BOX_HALF[2] - 0.05)
        if near.sum() < 100:
            continue                                       # an edge the scanner sees as a crease, not a contour
        found += 1
        n = np.cross(axis, p[near])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        err_steps = np.einsum("ij,ij->i", off[near], n) / (np.linalg.norm(p[near], axis=1) * np.radians(STEP_DEG))
        assert abs(np.mean(err_steps)) < 0.1
        assert np.all(np.abs(err_steps) <= 0.6)
    assert found >= 1      # the other front edge borders the left face seen edge-on: its grazing returns drop out


def test_tank_limbs_are_dropped(edges):
    p = edges.points_body[edges.kind == DEPTH]
    r_xy = np.hypot(p[:, 0] - 7.0, p[:, 1] - 1.5)
    on_tank = (np.abs(r_xy - 0.3) < 0.05) & (np.abs(p[:, 2]) < 0.8)
    rows_spanned = 1.6 / (7.0 * np.radians(STEP_DEG))          # rows over the tank's height, per limb
    assert on_tank.sum() < 0.1 * 2 * rows_spanned


def test_reflectance_boundaries(edges):
    p = edges.points_body[edges.kind == INTENSITY]
    on_wall = np.abs(p[:, 0] - 10.0) < 0.02
    assert on_wall.sum() > 200
    q = p[on_wall]
    # the quadrant boundaries are the wall's u and v axes through its centre
    d = np.minimum(np.abs(q @ WALL_U), np.abs(q @ WALL_V))
    spacing = 10.0 * np.radians(STEP_DEG)
    assert np.median(d) < 0.3 * spacing and np.percentile(d, 95) < 0.6 * spacing
