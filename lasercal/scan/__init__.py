"""Laser scans: reading them, finding targets in them, and registering them to the robot.

Where to start:

- :func:`read_scan` (:mod:`lasercal.scan.read`): any E57 / PLY / PCD / LAS / LAZ / XYZ file into one :class:`Scan`
  of :class:`ScanPart` s (points in the file frame, float64; intensity; the organised grid and its index, range
  and intensity images, :class:`GridImages`, built while the file is read).
- :func:`detect_targets` (:mod:`lasercal.scan.targets`): spheres, two-by-two quadrant targets and disks, each a
  :class:`ScanTarget` with its 3x3 covariance; :class:`DetectOptions` holds the noise model and the thresholds,
  :class:`DetectReport` what was rejected and why, and what the sampling cannot show. The work is split by job:
  :mod:`~lasercal.scan.context` (a part's local frame, grid and regions), :mod:`~lasercal.scan.find_spheres` and
  :mod:`~lasercal.scan.find_flat` (candidates and tests), :mod:`~lasercal.scan.sphere` and
  :mod:`~lasercal.scan.planar` (the fits), :mod:`~lasercal.scan.noise` (the scanner's measurement model: per-point
  sigma, variance factor, per-target floor), :mod:`~lasercal.scan.station` (where an unorganised cloud was taken
  from, and its angular sampling).
- :func:`read_picks` (:mod:`lasercal.scan.picks`): CloudCompare picked points and ``id,x,y,z`` CSV files.
- :func:`lasercal.scan.register.register_scan`: the scan frame to the body frame through the hull fiducials.
"""

from .picks import read_picks
from .read import (SCAN_EXTENSIONS, GridImages, Scan, ScanPart, looks_like_millimetres, normalise_intensity,
                   read_scan)
from .targets import DetectOptions, DetectReport, ScanTarget, detect_targets

__all__ = ["SCAN_EXTENSIONS", "DetectOptions", "DetectReport", "GridImages", "Scan", "ScanPart", "ScanTarget",
           "detect_targets", "looks_like_millimetres", "normalise_intensity", "read_picks", "read_scan"]
