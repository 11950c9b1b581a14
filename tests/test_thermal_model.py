"""The thermal model PLY: written atomically, read back exactly, and readable by open3d with every property; and its
E57 form (lasercal.model.thermal_model_e57) with the same fields."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lasercal.errors import InputError
from lasercal.model.thermal_model import ThermalModel, read_thermal_model, write_thermal_model


def _model(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    t = rng.uniform(280, 330, n).astype(np.float32)
    t[rng.random(n) < 0.3] = np.nan
    return ThermalModel(points_body=rng.normal(size=(n, 3)) * 10 + [531_000.0, 4_571_000.0, 12.0],
                        temperature_k=t, rgb=rng.integers(0, 256, (n, 3)).astype(np.uint8),
                        n_views=rng.integers(0, 13, n).astype(np.uint8),
                        temperature_std_k=rng.random(n).astype(np.float32), body_frame="base_link",
                        comments=("command: lasercal colorize s --calibration c --out m.ply",))


def test_round_trip(tmp_path):
    m = _model()
    path = write_thermal_model(tmp_path / "m.ply", m)
    r = read_thermal_model(path)
    assert np.array_equal(r.points_body, m.points_body)          # doubles, exactly (georeferenced scale)
    assert np.array_equal(r.temperature_k, m.temperature_k, equal_nan=True)
    assert np.array_equal(r.rgb, m.rgb) and np.array_equal(r.n_views, m.n_views)
    assert r.unit == "kelvin" and r.body_frame == "base_link" and r.comments == m.comments
    assert [p.name for p in tmp_path.iterdir()] == ["m.ply"]      # no temp file left behind


def test_open3d_reads_every_property(tmp_path):
    o3d = pytest.importorskip("open3d")
    m = _model(500)
    write_thermal_model(tmp_path / "m.ply", m)
    pc = o3d.t.io.read_point_cloud(str(tmp_path / "m.ply"))
    assert np.array_equal(pc.point.positions.numpy(), m.points_body)
    assert np.array_equal(pc.point.temperature_k.numpy()[:, 0], m.temperature_k, equal_nan=True)
    assert np.array_equal(pc.point.colors.numpy(), m.rgb)
    assert np.array_equal(pc.point.n_views.numpy()[:, 0], m.n_views)
    legacy = o3d.io.read_point_cloud(str(tmp_path / "m.ply"))
    assert len(legacy.points) == 500 and legacy.has_colors()


def test_truncated_file_is_an_error(tmp_path):
    path = write_thermal_model(tmp_path / "m.ply", _model(100))
    data = path.read_bytes()
    path.write_bytes(data[:-10])
    with pytest.raises(InputError, match="truncated"):
        read_thermal_model(path)


def test_e57_round_trip(tmp_path):
    """The E57 form holds the same fields exactly (NaN kept), standard readers get the points and colours, and a
    file that is not a thermal model is one InputError naming it."""
    import pye57

    from lasercal.model.thermal_model_e57 import read_thermal_model_e57, write_thermal_model_e57

    m = _model()
    m.rgb[::4] = 0                                   # unseen by the visible camera
    path = write_thermal_model_e57(tmp_path / "m.e57", m)
    r = read_thermal_model_e57(path)
    assert np.array_equal(r.points_body, m.points_body)
    assert np.array_equal(r.temperature_k, m.temperature_k, equal_nan=True)
    assert np.array_equal(r.temperature_std_k, m.temperature_std_k)
    assert np.array_equal(r.rgb, m.rgb) and np.array_equal(r.n_views, m.n_views)
    assert r.unit == "kelvin" and r.body_frame == "base_link"
    assert [p.name for p in tmp_path.iterdir()] == ["m.e57"]
    std = pye57.E57(str(path)).read_scan(0, colors=True, ignore_missing_fields=True)   # standard fields only
    assert np.array_equal(std["cartesianX"], m.points_body[:, 0])
    assert np.array_equal(std["colorGreen"], m.rgb[:, 1])
    scan = Path(__file__).resolve().parents[1] / "scans" / "roaz2_demo" / "scan.e57"
    with pytest.raises(InputError, match="not a lasercal thermal model"):
        read_thermal_model_e57(scan)


def test_e57_output_folder_made_and_unwritable_place_is_an_output_error(tmp_path):
    """A missing folder is made (as for the PLY); a file standing where the folder should be is one OutputError
    naming the path, not an internal error after the whole colorize run, and nothing is left behind."""
    from lasercal.errors import OutputError
    from lasercal.model.thermal_model_e57 import read_thermal_model_e57, write_thermal_model_e57

    m = _model()
    path = write_thermal_model_e57(tmp_path / "new" / "deeper" / "m.e57", m)
    assert np.array_equal(read_thermal_model_e57(path).points_body, m.points_body)
    (tmp_path / "afile").write_text("x")
    with pytest.raises(OutputError) as e:
        write_thermal_model_e57(tmp_path / "afile" / "m.e57", m)
    assert "afile" in str(e.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "new"]
