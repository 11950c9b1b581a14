"""calibration_details.json: the typed record's writer and strict reader, on what lasercal calibrate really writes.

The real output of the demo (tests/demo_output.py) reads back into the record and writes out again to the same
JSON; every way of breaking the file (a missing, unknown, mistyped or renamed key, another schema_version, invalid
JSON) is one error naming the file, the dotted key and the fix.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from demo_output import calibrated_demo
from lasercal.errors import InputError, ValidationError
from lasercal.model import load_calibration
from lasercal.model.details import (DETAILS_NAME, details_bytes, details_from_dict, details_path, details_to_dict,
                                    load_details)


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory):
    return calibrated_demo(tmp_path_factory)


@pytest.fixture(scope="module")
def raw(demo_out):
    return json.loads((demo_out / DETAILS_NAME).read_text())


def _same(a, b, where=""):
    """Equal JSON values; floats to 1 ulp-ish (a quaternion read back through a rotation matrix moves its last
    digit)."""
    if isinstance(a, dict):
        assert list(a) == list(b), where
        for k in a:
            _same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{where}[{i}]")
    elif isinstance(a, float):
        assert isinstance(b, float) and math.isclose(a, b, rel_tol=0, abs_tol=1e-15), (where, a, b)
    else:
        assert a == b and type(a) is type(b), (where, a, b)


def test_round_trip_of_the_real_output(demo_out, raw):
    d = load_details(demo_out / DETAILS_NAME)
    _same(details_to_dict(d), raw)
    _same(json.loads(details_bytes(d)), raw)
    assert details_path(demo_out) == details_path(demo_out / "calibration.yaml") == demo_out / DETAILS_NAME
    # the record agrees with calibration.yaml it was written with
    cal = load_calibration(demo_out / "calibration.yaml")
    assert d.provenance.command == cal.generated["command"] and d.provenance.time == cal.generated["time"]
    assert d.robot_file == cal.robot_file
    for cid, per_cam in cal.captures.items():
        for cam, r in per_cam.items():
            im = d.image(cid, cam)
            assert im.used and len(im.residuals_px) >= r.n_points
            matched = [x for x in im.detections if x.target is not None]
            assert {x.target for x in matched} == set(im.residuals_px)
    assert set(d.joint.per_camera) == set(cal.cameras)
    assert d.joint.n_observations == sum(len(im.residuals_px) for c in d.captures.values()
                                         for im in c.cameras.values())
    assert np.all(np.array([t.sigma_m for t in d.targets.values()]) > 0)


def _broken(raw, change):
    d = json.loads(json.dumps(raw))
    change(d)
    return d


def _first_image(d):
    return next(iter(next(iter(d["captures"].values()))["cameras"].values()))


ERRORS = [
    (lambda d: d.update(schema_version=2), "schema_version", "not supported"),
    (lambda d: d.update(schema_version="1"), "schema_version", "not supported"),
    (lambda d: d.pop("targets"), "targets", "missing required key"),
    (lambda d: d["scan"].update(point=d["scan"].pop("points")), "scan.point", "unknown key"),
    (lambda d: d["joint"].update(n_params="12"), "joint.n_params", "expected an integer"),
    (lambda d: next(iter(d["targets"].values())).update(xyz_body=[1.0, 2.0]), ".xyz_body",
     "expected a list of 3 numbers"),
    (lambda d: _first_image(d).update(status="fine"), ".status", "expected one of ok, skipped"),
    (lambda d: _first_image(d)["detections"][0].pop("uv"), ".detections[0].uv", "missing required key"),
    (lambda d: d["diagnostics"]["outliers"].append({"capture": "c001", "camera": "thermal"}),
     "diagnostics.outliers[0].target", "missing required key"),
    (lambda d: d.pop("inputs"), "inputs", "missing required key"),
    (lambda d: d.update(extra_key=1), "extra_key", "unknown key"),
]


@pytest.mark.parametrize("change, key, words", ERRORS)
def test_strict_reader_names_file_key_and_fix(raw, tmp_path, change, key, words):
    path = tmp_path / DETAILS_NAME
    path.write_text(json.dumps(_broken(raw, change)))
    with pytest.raises(ValidationError) as e:
        load_details(path)
    msg = str(e.value)
    assert str(path) in msg and key in msg and words in msg and ";" in msg, msg


def test_unreadable_details(tmp_path):
    path = tmp_path / DETAILS_NAME
    with pytest.raises(InputError, match="file not found"):
        load_details(path)
    path.write_text('{"schema_version": 1,')
    with pytest.raises(InputError, match="not valid JSON"):
        load_details(path)
    path.write_text("[1, 2]")
    with pytest.raises(ValidationError, match="not a JSON object"):
        load_details(path)


def test_writer_refuses_nan(demo_out, raw):
    from dataclasses import replace

    d = load_details(demo_out / DETAILS_NAME)
    bad = replace(d, diagnostics=replace(d.diagnostics, chi2_reduced=float("nan")))
    with pytest.raises(ValidationError, match="diagnostics.chi2_reduced"):
        details_bytes(bad)
    assert details_from_dict(raw, "x").diagnostics.chi2_reduced == raw["diagnostics"]["chi2_reduced"]
