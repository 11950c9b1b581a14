"""Target specs: how fiducials and scene targets appear in the scan and in the images (FORMATS.md "Target spec").

``{kind: sphere, diameter_m}`` · ``{kind: checkerboard, size_m}`` (two-by-two quadrant target, full side length) ·
``{kind: circle, diameter_m}`` (flat disk) · ``{kind: picked, file}`` (CloudCompare point list or CSV ``id,x,y,z`` in
the scan frame, path relative to the YAML file that names it). Sizes are metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .yamlio import Fields, resolve

KINDS = ("sphere", "checkerboard", "circle", "picked")
SIZE_MIN_M = 0.005
"""Smaller sizes are taken for a units mistake."""
SIZE_MAX_M = 2.0
"""Larger sizes are taken for a units mistake (millimetres written as metres)."""


@dataclass(frozen=True)
class TargetSpec:
    """One kind of target. ``diameter_m`` for sphere / circle, ``size_m`` for checkerboard, ``file`` (absolute) for
    picked; the other fields are None."""

    kind: str
    diameter_m: float | None = None
    size_m: float | None = None
    file: Path | None = None

    @property
    def radius_m(self) -> float | None:
        return None if self.diameter_m is None else self.diameter_m / 2

    def to_dict(self) -> dict:
        """The file form, e.g. ``{kind: sphere, diameter_m: 0.145}`` (``file`` as an absolute path)."""
        out: dict = {"kind": self.kind}
        if self.diameter_m is not None:
            out["diameter_m"] = self.diameter_m
        if self.size_m is not None:
            out["size_m"] = self.size_m
        if self.file is not None:
            out["file"] = self.file.as_posix()
        return out


def _size(f: Fields, name: str) -> float:
    value = f.req(name, float)
    if value <= 0:
        raise f.error(name, f"must be positive, got {value}", fix="give the size in metres, e.g. 0.145")
    if value < SIZE_MIN_M or value > SIZE_MAX_M:
        raise f.error(name, f"{value} m is obviously wrong units (millimetres?)",
                      fix=f"give the size in metres, between {SIZE_MIN_M} and {SIZE_MAX_M} (145 mm is 0.145)")
    return value


def parse_target_spec(mapping, path, key: str) -> TargetSpec:
    """Parse the target spec at dotted ``key`` of YAML file ``path`` (strict: unknown keys are errors)."""
    f = Fields(mapping, path, key)
    kind = f.req("kind", str)
    if kind not in KINDS:
        raise f.error("kind", f"unknown target kind {kind!r}", fix=f"use one of: {', '.join(KINDS)}")
    if kind in ("sphere", "circle"):
        spec = TargetSpec(kind, diameter_m=_size(f, "diameter_m"))
    elif kind == "checkerboard":
        spec = TargetSpec(kind, size_m=_size(f, "size_m"))
    else:
        file = resolve(path, f.req("file", str))
        if not file.is_file():
            raise f.error("file", f"picked-points file {file} not found",
                          fix="the path is relative to the YAML file; export the picks from CloudCompare there")
        spec = TargetSpec(kind, file=file)
    f.done()
    return spec
