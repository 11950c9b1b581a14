"""Is a calibrated camera physically plausible? Checks a wrong calibration fails, with the numbers and the cause.

A calibration can converge, with a small RMS even, and still be wrong: scrambled corner grids from a detector
gave fx/fy = 1.73 and the principal point at 12 % of the width with an exit status of 0 (issue 11). These checks
compare the result with physics, and with what the user or the robot file says the camera is:

- ``aspect``: fx / fy within ``MAX_ASPECT_DEVIATION`` of 1 (square pixels; analog video digitised at 720 x 480 or
  576 is the worst real case, ~0.9);
- ``principal_point``: cx, cy in the central part of the image (within ``MAX_PRINCIPAL_OFFSET_FRACTION`` of the
  width / height from the centre);
- ``field_of_view``: the horizontal field of view within ``MAX_FOV_DEVIATION`` (relative) of the nominal's (the
  robot file's camera, or a nominal field of view given by the user); skipped without one;
- ``rms``: RMS reprojection error below an absolute limit per modality (``MAX_RMS_PX``);
- ``sigmas``: the reported standard deviations small enough to mean something: fx, fy within
  ``MAX_FOCAL_SIGMA_FRACTION`` of their value, cx, cy within ``MAX_PRINCIPAL_SIGMA_FRACTION`` of the image size.
  (Distortion coefficients are not checked one by one: they are strongly correlated, a k3 of 0.9 +- 1.4 can still
  project well where the data are. Propagating their covariance to a fixed ray through an image corner, without
  mrcal's compensation of the camera frame by the board poses, gave 9-24 px on real sets that calibrate well, so
  that test is not made.)
- ``stability``: when the bootstrap over the views ran, the plain standard deviation of its resamples within the
  same limits. About a third of the resamples lack any one view; if they scatter far, the result rests on one or two
  views (7 views of partial grids: fx +-160 px), even when the spread of the rest (the reported bootstrap sigma, a
  robust one) looks small.

:func:`check_plausibility` returns a :class:`Plausibility`; ``passed`` False is exit status 2 in the CLI unless
``--force``, and every check (numbers, limit, verdict, likely cause) is printed and written in the output's header.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_ASPECT_DEVIATION = 0.15
MAX_PRINCIPAL_OFFSET_FRACTION = 0.2
MAX_FOV_DEVIATION = 0.15
MAX_RMS_PX = {"visible": 1.0, "thermal": 1.5}
"""Sub-pixel corners give 0.1-0.3 px on visible boards, 0.3-0.7 px on 8-bit thermal video (0.46 px on the 47 real
LWIR views); a pixel or more is misplaced corners or a lens the model does not fit."""
MAX_FOCAL_SIGMA_FRACTION = 0.03
MAX_PRINCIPAL_SIGMA_FRACTION = 0.05


@dataclass(frozen=True)
class Check:
    """One plausibility check: name, what was measured (text with numbers), the limit (text), passed, and the likely
    cause when it failed."""

    name: str
    measured: str
    limit: str
    passed: bool
    cause: str = ""

    def line(self) -> str:
        verdict = "ok" if self.passed else "FAILED"
        text = f"{self.name}: {self.measured} (limit {self.limit}) {verdict}"
        return text + (f": {self.cause}" if not self.passed and self.cause else "")


@dataclass(frozen=True)
class Plausibility:
    """All checks of one calibration; ``passed`` when every check passed."""

    checks: tuple

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    @property
    def failed(self) -> tuple:
        return tuple(c for c in self.checks if not c.passed)

    def lines(self) -> list[str]:
        return [c.line() for c in self.checks]

    def summary(self) -> str:
        """One line: "plausible" or the failed checks with their numbers and causes."""
        if self.passed:
            return "plausible (" + ", ".join(c.name for c in self.checks) + " checked)"
        return "; ".join(c.line() for c in self.failed)


def check_plausibility(result, modality: str = "visible", nominal=None, nominal_hfov_deg: float | None = None
                       ) -> Plausibility:
    """Plausibility of an :class:`~lasercal.image.intrinsics.IntrinsicsResult`.

    modality : "visible" or "thermal" (sets the RMS limit)
    nominal : a :class:`~lasercal.geometry.camera.CameraModel` the camera should resemble (the robot file's), or None
    nominal_hfov_deg : the nominal horizontal field of view, degrees (instead of ``nominal``)
    """
    if modality not in MAX_RMS_PX:
        raise ValueError(f"modality={modality!r} but expected one of {sorted(MAX_RMS_PX)}")
    cam = result.camera
    w, h = cam.width, cam.height
    checks = []
    ratio = cam.fx / cam.fy
    checks.append(Check("aspect", f"fx/fy {ratio:.3f}", f"1 +- {MAX_ASPECT_DEVIATION:g}",
                        abs(ratio - 1.0) <= MAX_ASPECT_DEVIATION,
                        "corners in the wrong order or a scrambled grid (a wrong board spec?), or views that do not "
                        "constrain the focal lengths"))
    off_x, off_y = (cam.cx - (w - 1) / 2) / w, (cam.cy - (h - 1) / 2) / h
    checks.append(Check("principal_point", f"cx {cam.cx:.1f} ({100 * (cam.cx + 0.5) / w:.0f} % of the width), "
                                           f"cy {cam.cy:.1f} ({100 * (cam.cy + 0.5) / h:.0f} % of the height)",
                        f"within {100 * MAX_PRINCIPAL_OFFSET_FRACTION:.0f} % of the centre",
                        max(abs(off_x), abs(off_y)) <= MAX_PRINCIPAL_OFFSET_FRACTION,
                        "scrambled corners, or views too alike (tilt the board left, right, up and down) to separate "
                        "the principal point from the board poses"))
    hfov = _hfov_deg(cam)
    nom = None
    if nominal is not None:
        nom, source = _hfov_deg(nominal), "the robot file's"
    elif nominal_hfov_deg is not None:
        nom, source = float(nominal_hfov_deg), "the nominal"
    if nom is not None:
        dev = hfov / nom - 1.0
        checks.append(Check("field_of_view", f"horizontal {hfov:.1f} deg, {source} {nom:.1f} deg ({100 * dev:+.0f} %)",
                            f"+-{100 * MAX_FOV_DEVIATION:.0f} %", abs(dev) <= MAX_FOV_DEVIATION,
                            "another lens or camera than the nominal one, a wrong image size, or scrambled corners"))
    limit = MAX_RMS_PX[modality]
    checks.append(Check("rms", f"{result.rms_px:.3f} px", f"{limit:g} px for {modality}", result.rms_px <= limit,
                        "misplaced corners (blur, a wrong board spec, a board that is not flat) or a lens the model "
                        "does not fit (try --model rational or fisheye)"))
    s = result.std
    worst_f = max(s["fx"] / cam.fx, s["fy"] / cam.fy)
    worst_c = max(s["cx"] / w, s["cy"] / h)
    ok = worst_f <= MAX_FOCAL_SIGMA_FRACTION and worst_c <= MAX_PRINCIPAL_SIGMA_FRACTION
    checks.append(Check("sigmas", f"fx +-{s['fx']:.2f}, fy +-{s['fy']:.2f}, cx +-{s['cx']:.2f}, cy +-{s['cy']:.2f} px",
                        f"{100 * MAX_FOCAL_SIGMA_FRACTION:g} % of f, {100 * MAX_PRINCIPAL_SIGMA_FRACTION:g} % of the "
                        "image size", ok,
                        "too few views, or views that do not cover the image (see the coverage picture)"
                        + _free_terms_hint(result)))
    sc = getattr(result, "sigma_check", None)
    b = sc.std_bootstrap_all if sc is not None else {}
    if all(k in b for k in ("fx", "fy", "cx", "cy")):
        worst_f = max(b["fx"] / cam.fx, b["fy"] / cam.fy)
        worst_c = max(b["cx"] / w, b["cy"] / h)
        checks.append(Check("stability", f"bootstrap over {sc.n_bootstrap} resamples of the views: fx +-{b['fx']:.2f}, "
                                         f"fy +-{b['fy']:.2f}, cx +-{b['cx']:.2f}, cy +-{b['cy']:.2f} px",
                            f"{100 * MAX_FOCAL_SIGMA_FRACTION:g} % of f, {100 * MAX_PRINCIPAL_SIGMA_FRACTION:g} % of "
                            "the image size",
                            worst_f <= MAX_FOCAL_SIGMA_FRACTION and worst_c <= MAX_PRINCIPAL_SIGMA_FRACTION,
                            "the result rests on one or two views (without them it moves that far): add views that "
                            "tilt the board and cover the image"))
    return Plausibility(tuple(checks))


def _free_terms_hint(result) -> str:
    """The fix flag to suggest for undetermined distortion: the highest radial term from k3 up that the run leaves
    free, else the tangential pair; nothing when the run holds those fixed already (a flag given is not suggested)."""
    options = getattr(result, "options", None)
    fixed = set(options.fix) if options is not None else set()
    names = set(result.param_names)
    for k in ("k6", "k5", "k4", "k3"):
        if k in names and k not in fixed:
            return f"; fix the distortion terms the data cannot determine (--fix-{k})"
    if "p1" in names and "tangent" not in fixed:
        return "; fix the distortion terms the data cannot determine (--zero-tangent)"
    return ""


def _hfov_deg(camera) -> float:
    """Horizontal field of view through the lens model: the angle between the rays of the left and right image
    edges at mid-height, degrees (for a pinhole without distortion 2 atan(w / 2 fx))."""
    y = (camera.height - 1) / 2
    rays = camera.unproject(np.array([[-0.5, y], [camera.width - 0.5, y]]))
    a, b = rays[0] / np.linalg.norm(rays[0]), rays[1] / np.linalg.norm(rays[1])
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))
