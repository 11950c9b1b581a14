"""Tests of lasercal.image.sync and `lasercal sync`: nearest-adjacent-time pairing of a 9 Hz thermal and a 15 Hz
visible stream with NUC gaps and clock jitter, against the known capture times."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np
import pytest

from lasercal.cli import main
from lasercal.errors import InputError
from lasercal.image.sync import SyncOptions, parse_iso_stamp, read_stamps, sync_streams
from lasercal.sim.plans import StreamOptions, make_streams

THERMAL_HZ, VISIBLE_HZ = 9.0, 15.0
JITTER_S = 0.002
NUCS = [(14.3, 14.3 + 1.62), (41.7, 41.7 + 1.88)]   # true NUC pauses of the thermal camera (s)
EPOCH = 1702371600.0                                  # 2023-12-12T09:00:00Z


def streams(seed: int, duration_s: float = 60.0):
    """True capture times and jittered stamps of both streams (thermal frames inside a NUC are not captured)."""
    rng = np.random.default_rng(seed)
    th_true = np.arange(int(duration_s * THERMAL_HZ)) / THERMAL_HZ + rng.uniform(0, 1 / THERMAL_HZ)
    th_true = th_true[~np.any([(th_true >= a) & (th_true < b) for a, b in NUCS], axis=0)]
    vi_true = np.arange(int(duration_s * VISIBLE_HZ)) / VISIBLE_HZ + rng.uniform(0, 1 / VISIBLE_HZ)
    th = th_true + rng.normal(scale=JITTER_S, size=len(th_true))
    vi = vi_true + rng.normal(scale=JITTER_S, size=len(vi_true))
    return th_true, vi_true, th, vi


def expected_pairs(th, vi, threshold_s, nuc_gap_s=1.5):
    """Brute force truth: each thermal frame with the nearest visible frame within the threshold that does not lie
    inside a thermal NUC gap (between the last thermal frame before and the first after)."""
    gaps = [(th[k], th[k + 1]) for k in np.flatnonzero(np.diff(th) > nuc_gap_s)]
    out = {}
    for i, t in enumerate(th):
        ok = [j for j in range(len(vi)) if abs(vi[j] - t) <= threshold_s
              and not any(a < vi[j] < b for a, b in gaps)
              and not any(min(t, vi[j]) < b and max(t, vi[j]) > a for a, b in gaps)]
        if ok:
            out[i] = min(ok, key=lambda j: abs(vi[j] - t))
    assert len(set(out.values())) == len(out), "test streams must not have conflicts at 9/15 Hz"
    return out


@pytest.mark.parametrize("seed", range(8))
def test_pairs_are_exactly_the_valid_ones(seed):
    th_true, vi_true, th, vi = streams(seed)
    result = sync_streams(th, vi, names=("thermal", "visible"))
    thr = result.threshold_s
    assert thr == pytest.approx(0.5 / THERMAL_HZ, rel=0.01)
    assert result.interval_a_s == pytest.approx(1 / THERMAL_HZ, rel=0.01)
    assert result.interval_b_s == pytest.approx(1 / VISIBLE_HZ, rel=0.01)
    got = {int(i): int(j) for i, j in result.index_pairs}
    assert got == expected_pairs(th, vi, thr)
    # each frame at most once
    assert len(set(got)) == len(got) == len(set(got.values()))
    for (i, j), p in zip(result.index_pairs, result.pairs):
        assert p.stamp_a == th[i] and p.stamp_b == vi[j] and p.dt_s == pytest.approx(vi[j] - th[i])
        assert abs(p.dt_s) <= thr
        # true capture times: within the threshold up to the jitter (6 sigma of the difference of two stamps)
        assert abs(vi_true[j] - th_true[i]) <= thr + 6 * np.sqrt(2) * JITTER_S
        for a, b in NUCS:  # no pair spans (or reaches into) a true NUC pause
            assert not (min(th_true[i], vi_true[j]) < b and max(th_true[i], vi_true[j]) > a)
    # every thermal frame is paired except at most one at each side of each NUC gap
    assert len(result.pairs) >= len(th) - 2 * len(NUCS)
    assert len(result.dropped_a) == len(th) - len(result.pairs)
    assert len(result.dropped_b) == len(vi) - len(result.pairs)
    # the visible frames captured during a NUC are dropped as such
    reasons_b = {d.frame: d.reason for d in result.dropped_b}
    for a, b in NUCS:
        inside = np.flatnonzero((vi > a + 0.12) & (vi < b - 0.01))
        assert len(inside) >= 20
        assert all(reasons_b[int(j)] == "inside_nuc_gap" for j in inside)


@pytest.mark.parametrize("seed", range(4))
def test_nuc_gaps_found_with_durations(seed):
    _, _, th, vi = streams(seed)
    result = sync_streams(th, vi, names=("thermal", "visible"))
    assert [g.stream for g in result.nuc_gaps] == ["thermal", "thermal"]
    for (a, b), gap in zip(NUCS, result.nuc_gaps):
        # the gap runs from the last frame before the pause (within one interval) to the first after it
        assert a - 1 / THERMAL_HZ - 4 * JITTER_S <= gap.start_s <= a + 4 * JITTER_S
        assert b - 4 * JITTER_S <= gap.end_s <= b + 1 / THERMAL_HZ + 4 * JITTER_S
        assert b - a - 8 * JITTER_S <= gap.duration_s <= b - a + 2 / THERMAL_HZ + 8 * JITTER_S
    s = result.summary()
    assert [g["duration_s"] for g in s["nuc_gaps"]] == [g.duration_s for g in result.nuc_gaps]
    assert s["pairs_kept"] == len(result.pairs)
    assert s["dropped"]["thermal"]["total"] == len(result.dropped_a)
    assert s["abs_dt_max_s"] <= result.threshold_s
    assert s["abs_dt_median_s"] < 0.25 / VISIBLE_HZ + 2 * JITTER_S   # nearest of a 15 Hz stream: median ~ T/4
    json.dumps(s)  # JSON-ready


def test_first_thermal_frame_after_nuc_not_paired_into_the_gap():
    # visible at 15 Hz throughout; thermal stops 10.0 .. 11.7; the first thermal frame after the NUC at 11.70 has
    # a visible frame at 11.68 (inside the gap, 20 ms away) and the next at 11.7467 (47 ms, on its own side)
    th = np.concatenate([np.arange(0, 10.0, 1 / 9), 11.70 + np.arange(0, 5, 1 / 9)])
    vi = 11.68 + (np.arange(-300, 80)) / 15.0
    r = sync_streams(th, vi, names=("thermal", "visible"))
    first_after = int(np.flatnonzero(th >= 11.7)[0])
    pair = [p for (i, _), p in zip(r.index_pairs, r.pairs) if i == first_after]
    assert len(pair) == 1 and pair[0].stamp_b > 11.70  # paired on its own side, never with 11.68
    assert all(not (10.0 - 1 / 9 < p.stamp_b < 11.70) or p.stamp_a < 10.0 for p in r.pairs)
    for p in r.pairs:
        assert not (min(p.stamp_a, p.stamp_b) < 11.70 and max(p.stamp_a, p.stamp_b) > th[first_after - 1])


def test_conflict_goes_to_smallest_dt_and_override_warns():
    a = np.array([0.0, 0.1, 0.2, 0.3])
    b = np.array([0.04, 0.2, 0.3, 0.4])
    r = sync_streams(a, b, options=SyncOptions(threshold_s=0.08, interval_a_s=0.1, interval_b_s=0.1))
    assert [tuple(p) for p in r.index_pairs] == [(0, 0), (2, 1), (3, 2)]
    assert [(d.frame, d.reason) for d in r.dropped_a] == [(1, "not_nearest")]
    assert r.warnings and "above half" in r.warnings[0]


def test_slower_stream_second_gives_the_same_pairs():
    _, _, th, vi = streams(3)
    r1 = sync_streams(th, vi, names=("thermal", "visible"))
    r2 = sync_streams(vi, th, names=("visible", "thermal"))
    assert r2.slower == "thermal" and r1.slower == "thermal"
    assert np.array_equal(r1.index_pairs, r2.index_pairs[:, ::-1][np.argsort(r2.index_pairs[:, 1])])
    assert [p.dt_s for p in r1.pairs] == pytest.approx([-p.dt_s for p in sorted(r2.pairs, key=lambda p: p.stamp_b)])


@pytest.mark.parametrize("seed", range(3))
def test_make_streams_invariants(seed):
    th, vi, nucs = make_streams(90.0, np.random.default_rng(seed), StreamOptions())
    r = sync_streams(th, vi, names=("thermal", "visible"))
    assert len(r.nuc_gaps) == len(nucs)
    for (a, b), g in zip(nucs, r.nuc_gaps):
        assert g.start_s < a + 0.01 and g.end_s > b - 0.01
    for p in r.pairs:
        assert abs(p.dt_s) <= r.threshold_s
        assert not any(min(p.stamp_a, p.stamp_b) < g.end_s and max(p.stamp_a, p.stamp_b) > g.start_s
                       for g in r.nuc_gaps)
    assert len(r.pairs) >= len(th) - 2 * len(nucs) - 2   # ends of the recording may lack a partner


# --- files ----------------------------------------------------------------------------------------------------------


def write_csv(path: Path, stamps, fmt="{:.6f}", header=True):
    lines = (["frame,stamp"] if header else []) + [f"f{k:05d}," + fmt.format(s) for k, s in enumerate(stamps)]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_csv_round_trip_and_iso(tmp_path):
    _, _, th, vi = streams(1, duration_s=20)
    th_epoch, vi_epoch = EPOCH + th, EPOCH + vi
    write_csv(tmp_path / "th.csv", th_epoch)
    iso = [np.datetime_as_string(np.datetime64(int(round(s * 1e9)), "ns"), unit="ns") + "Z" for s in vi_epoch]
    (tmp_path / "vi.csv").write_text("frame,stamp\n" + "".join(f"v{k},{s}\n" for k, s in enumerate(iso)))
    a, b = read_stamps(tmp_path / "th.csv"), read_stamps(tmp_path / "vi.csv")
    assert a.unit == "s" and a.frames[3] == "f00003"
    assert np.max(np.abs(a.stamps_s - th_epoch)) < 1e-6
    assert np.max(np.abs(b.stamps_s - vi_epoch)) < 1e-6
    r_files = sync_streams(a.stamps_s, b.stamps_s)
    r_arrays = sync_streams(th, vi)
    assert np.array_equal(r_files.index_pairs, r_arrays.index_pairs)


def test_iso_parsing():
    assert parse_iso_stamp("2026-12-12T10:00:00.123Z") == pytest.approx(1797069600.123, abs=1e-6)
    assert parse_iso_stamp("2026-12-12T12:00:00.123+02:00") == pytest.approx(1797069600.123, abs=1e-6)
    assert parse_iso_stamp("2026-12-12 10:00:00") == pytest.approx(1797069600.0)
    assert parse_iso_stamp("1797069600.5") is None and parse_iso_stamp("2026-13-12T10:00:00Z") is None


@pytest.mark.parametrize("unit,fmt", [("s", "{:.6f}"), ("ms", "{:.3f}"), ("us", "{:.0f}"), ("ns", "{:.0f}")])
def test_csv_units_detected(tmp_path, unit, fmt):
    scale = {"s": 1, "ms": 1e3, "us": 1e6, "ns": 1e9}[unit]
    stamps = EPOCH + np.arange(20) / 9.0
    values = [int(round(s * 1e9)) // int(1e9 / scale) if unit in ("us", "ns") else s * scale for s in stamps]
    path = write_csv(tmp_path / "s.csv", values, fmt=fmt)
    s = read_stamps(path)
    assert s.unit == unit and s.unit_detected
    assert np.max(np.abs(s.stamps_s - stamps)) < 2e-6


def test_folder_of_images(tmp_path):
    _, _, th, vi = streams(2, duration_s=10)
    th_epoch, vi_epoch = EPOCH + th, EPOCH + vi
    (tmp_path / "th").mkdir()
    (tmp_path / "vi").mkdir()
    (tmp_path / "fr").mkdir()
    (tmp_path / "ros").mkdir()
    for k, s in enumerate(th_epoch):
        (tmp_path / "th" / f"thermal_{s:.6f}.png").touch()
        (tmp_path / "fr" / f"frame_{k:06d}_{s:.3f}.png").touch()
        ns = int(round(s * 1e9))
        (tmp_path / "ros" / f"{ns // 10**9}_{ns % 10**9:09d}.tiff").touch()
    for s in vi_epoch:
        (tmp_path / "vi" / f"{int(round(s * 1e9))}.png").touch()
    (tmp_path / "vi" / "notes.txt").write_text("not an image")
    a, b = read_stamps(tmp_path / "th"), read_stamps(tmp_path / "vi")
    assert a.unit == "s" and b.unit == "ns"
    assert np.max(np.abs(a.stamps_s - th_epoch)) < 1e-6
    assert np.max(np.abs(b.stamps_s - vi_epoch)) < 1e-6
    assert a.frames[0] == f"thermal_{th_epoch[0]:.6f}.png"
    f = read_stamps(tmp_path / "fr")
    assert np.max(np.abs(f.stamps_s - th_epoch)) < 0.5e-3 + 1e-6
    ros = read_stamps(tmp_path / "ros")
    assert np.max(np.abs(ros.stamps_s - th_epoch)) < 1e-6
    r = sync_streams(a.stamps_s, b.stamps_s, frames_a=a.frames, frames_b=b.frames)
    assert np.array_equal(r.index_pairs, sync_streams(th, vi).index_pairs)
    assert r.pairs[0].frame_a.startswith("thermal_") and r.pairs[0].frame_b.endswith(".png")


# --- bad input ------------------------------------------------------------------------------------------------------


def _error(path, match, **kw):
    with pytest.raises(InputError, match=match) as e:
        read_stamps(path, **kw)
    return str(e.value)


def test_bad_inputs(tmp_path):
    assert str(tmp_path / "nope.csv") in _error(tmp_path / "nope.csv", "not found")
    p = tmp_path / "back.csv"
    p.write_text("frame,stamp\n0,1.0\n1,1.1\n2,1.05\n3,1.2\n")
    msg = _error(p, "line 4: stamp goes back in time")
    assert str(p) in msg and "1.05" in msg and "capture order" in msg
    p.write_text("frame,stamp\n0,1.0\n1,1.1\n2,1.1\n")
    _error(p, "line 4: duplicate stamp")
    p.write_text("frame,stamp\n0,1.0\n")
    _error(p, "1 frame.*at least 2")
    p.write_text("frame,stamp\n0,1.0\n1,yesterday\n")
    _error(p, "line 3: stamp 'yesterday' is neither a number nor an ISO 8601")
    p.write_text("frame,time\n0,1.0\n1,1.1\n")
    _error(p, "line 1: the header lacks a 'stamp' column")
    p.write_text("frame,stamp\n" + "".join(f"{k},{1702371600123 + 100 * k}\n" for k in range(5)))
    assert read_stamps(p).unit == "ms"
    _error(p, "implausible.*read in s", unit="s")
    d = tmp_path / "imgs"
    d.mkdir()
    (d / "thermal_1702371600.100.png").touch()
    (d / "thermal.png").touch()
    msg = _error(d, "no stamp in the file name 'thermal.png'")
    assert str(d) in msg
    (d / "thermal.png").unlink()
    (d / "other_1702371600.1.png").touch()
    _error(d, "duplicate stamp.*thermal_1702371600.100.png|duplicate stamp.*other_1702371600.1.png")
    e = tmp_path / "empty"
    e.mkdir()
    (e / "only_1702371600.1.png").touch()
    _error(e, "1 image file")
    n = tmp_path / "numbered"
    n.mkdir()
    for k in range(5):
        (n / f"frame_{k:06d}.png").touch()
    _error(n, "consecutive frame numbers")


def test_bad_arrays():
    with pytest.raises(InputError, match="decreasing"):
        sync_streams([0.0, 0.2, 0.1], [0.0, 0.1, 0.2])
    with pytest.raises(InputError, match="at least 2"):
        sync_streams([0.0], [0.0, 0.1])
    with pytest.raises(InputError, match="not longer than the frame interval"):
        sync_streams([0.0, 2.0, 4.0], [0.0, 0.1, 0.2])


# --- CLI -------------------------------------------------------------------------------------------------------------


def test_cli_text_and_csv(tmp_path, capsys):
    _, _, th, vi = streams(5)
    a = write_csv(tmp_path / "thermal.csv", EPOCH + th)
    b = write_csv(tmp_path / "visible.csv", EPOCH + vi)
    out = tmp_path / "pairs.csv"
    assert main(["sync", str(a), str(b), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    first = text.splitlines()[0]
    r = sync_streams(th, vi)
    assert first.startswith(f"kept {len(r.pairs)} pairs, dropped {len(r.dropped_a)} thermal / "
                            f"{len(r.dropped_b)} visible frames, 2 NUC gaps (")
    assert "|dt| median" in first and " ms, max " in first
    rows = list(csv.reader(out.open()))
    assert rows[0] == ["frame_a", "frame_b", "stamp_a", "stamp_b", "dt_s"]
    assert len(rows) - 1 == len(r.pairs)
    for row, p in zip(rows[1:], r.pairs):
        assert row[0] == f"f{p.frame_a:05d}" and row[1] == f"f{p.frame_b:05d}"
        assert float(row[4]) == pytest.approx(p.dt_s, abs=2e-6)
    assert sorted(os.listdir(tmp_path)) == ["pairs.csv", "thermal.csv", "visible.csv"]  # no temp file left


def test_cli_json(tmp_path, capsys):
    _, _, th, vi = streams(6)
    a = write_csv(tmp_path / "a.csv", th)
    b = write_csv(tmp_path / "b.csv", vi)
    out = tmp_path / "p.csv"
    assert main(["sync", str(a), str(b), "--names", "lwir", "rgb", "--out", str(out), "--json",
                 "--nuc-gap-s", "1.2", "--threshold-s", "auto"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert set(s["streams"]) == {"lwir", "rgb"} and s["slower_stream"] == "lwir"
    assert len(s["nuc_gaps"]) == 2 and s["nuc_gap_s"] == 1.2
    assert s["pairs_kept"] == len(out.read_text().splitlines()) - 1
    assert s["abs_dt_max_s"] <= s["threshold_s"]
    assert main(["sync", str(a), str(b), "--out", str(out), "--json", "--threshold-s", "0.02"]) == 0
    s2 = json.loads(capsys.readouterr().out)
    assert s2["threshold_s"] == 0.02 and not s2["threshold_auto"] and s2["pairs_kept"] < s["pairs_kept"]


def test_cli_bad_input(tmp_path, capsys):
    a = write_csv(tmp_path / "a.csv", [0.0, 0.1, 0.05])
    b = write_csv(tmp_path / "b.csv", np.arange(10) / 15)
    assert main(["sync", str(a), str(b), "--out", str(tmp_path / "p.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and str(a) in err[0] and "line 4" in err[0]
    assert main(["sync", str(tmp_path / "missing"), str(b)]) == 2
    assert "missing" in capsys.readouterr().err
    far = write_csv(tmp_path / "far.csv", 1000 + np.arange(10) / 9)
    assert main(["sync", str(far), str(b), "--out", str(tmp_path / "p.csv")]) == 2
    assert "no pairs" in capsys.readouterr().err
    assert not (tmp_path / "p.csv").exists()
