"""The bad-input table: every hostile input or fault found so far, one row each, run through the command line.

Each row makes its own input in a fresh folder and says what the command must do: the exit status (2 for bad
input, 3 for a partial result, 1 where the command's contract says so), a fragment of the one ``error:`` line (or
of the first line printed for a partial result), text that must NOT appear (file contents, whole values), and
which folder the command may write into. The runner then checks, for every row: one line on stderr for exit 2, no
traceback, nothing written outside the allowed folder, and every file that existed before unchanged (no earlier
result damaged). A new bug found is a new row (``@case("...")``).

Fast: no row solves a calibration (``lasercal calibrate`` rows use :mod:`fake_run`), no row decodes a large image
or allocates what a header claims (that is what they test).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml

import hostile_files as hf
from fake_run import fake_run, patch_calibrate
from lasercal.cli import main

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Case:
    argv: list
    rc: int
    says: str                              # fragment of the error line (rc 2) / first stdout line (rc 3) / stdout
    not_in: tuple = ()                     # must not appear anywhere in stdout or stderr
    writes: Path | None = None             # the only folder the command may create or change files in
    subprocess: bool = False               # run as a child process (a hang must not hang the suite)
    then: object = None                    # then(tmp_path, out, err): further checks


CASES: dict = {}


def case(name):
    def register(make):
        CASES[name] = make
        return make
    return register


# --- YAML --------------------------------------------------------------------------------------------------------

@case("session.yaml alias bomb (billion laughs)")
def _(tmp, mp):
    return Case(["validate", str(hf.yaml_bomb(tmp / "session.yaml"))], 2, "aliases", not_in=("lol",))


@case("session.yaml 10,000-deep nested list")
def _(tmp, mp):
    return Case(["validate", str(hf.yaml_deep(tmp / "session.yaml"))], 2, "nested more than 64")


@case("robot file that is not YAML is not printed")
def _(tmp, mp):
    prose = tmp / "notes.txt"
    prose.write_text("SECRET first line of a private note\n" + "more private text " * 500 + "\n")
    session = hf.demo_session(tmp / "s", lambda d: d.update(robot=str(prose)))
    return Case(["validate", str(session), "--no-scan"], 2, "top level is a string", not_in=("private text",))


@case("picks path pointing at a system file shows none of it")
def _(tmp, mp):
    secret = tmp / "shadow"
    secret.write_text("root:$6$SECRETHASH$abcdefghijklmnop:19000:0:99999:7:::\n")

    def edit(d):
        d["captures"][0]["picks"] = {"thermal": str(secret)}
    return Case(["validate", str(hf.demo_session(tmp / "s", edit)), "--no-scan"], 2, "not the header 'id,u,v'",
                not_in=("SECRETHASH", "root:"))


@case("session pan_rad 1.0e+300")
def _(tmp, mp):
    def edit(d):
        d["captures"][0]["pan_tilt"]["ptu"]["pan_rad"] = 1.0e300
    return Case(["validate", str(hf.demo_session(tmp / "s", edit)), "--no-scan"], 2, "pan_rad")


@case("calibration xyz 1e308")
def _(tmp, mp):
    cal = _fake_calibration(tmp)
    text = cal.read_text()
    data = yaml.safe_load(text)
    data["cameras"]["visible"]["T_body_cam"]["xyz_m"][0] = 1e308
    cal.write_text(yaml.safe_dump(data, sort_keys=False))
    return Case(["pose", str(cal), "--camera", "visible", "--json"], 2, "xyz_m[0]")


@case("camera named ../../evilcam in a calibration")
def _(tmp, mp):
    cal = _fake_calibration(tmp)
    data = yaml.safe_load(cal.read_text())
    data["cameras"]["../../evilcam"] = data["cameras"].pop("visible")
    data["covariance"]["../../evilcam"] = data["covariance"].pop("visible")
    cal.write_text(yaml.safe_dump(data, sort_keys=False))
    return Case(["export", str(cal), "--format", "camera_info", "--robot", str(hf.ROBOT), "--out",
                 str(tmp / "ci")], 2, "names become file names", writes=tmp / "ci")


@case("camera named ../../evilcam in a robot file")
def _(tmp, mp):
    data = yaml.safe_load(hf.ROBOT.read_text())
    data["cameras"]["../../evilcam"] = data["cameras"].pop("visible")
    for name in ("visible.yaml", "thermal.yaml"):
        src = hf.ROBOT.parent / data["cameras"].get("thermal", {}).get("intrinsics", name)
        if src.is_file():
            (tmp / src.name).write_bytes(src.read_bytes())
    for cam in data["cameras"].values():
        src = hf.ROBOT.parent / cam["intrinsics"]
        (tmp / Path(cam["intrinsics"]).name).write_bytes(src.read_bytes())
        cam["intrinsics"] = Path(cam["intrinsics"]).name
    robot = tmp / "robot.yaml"
    robot.write_text(yaml.safe_dump(data, sort_keys=False))
    session = hf.demo_session(tmp / "s", lambda d: d.update(robot=str(robot)))
    return Case(["validate", str(session), "--no-scan"], 2, "names become file names")


# --- scans that lie about their size -----------------------------------------------------------------------------

@case("E57 claiming 10^12 records for 1,000 points")
def _(tmp, mp):
    return Case(["scan-info", str(hf.e57_lying(tmp / "lie.e57"))], 2, "1,000,000,000,000 points")


@case("LAS header claiming 4e9 points for 100")
def _(tmp, mp):
    return Case(["scan-info", str(hf.las_lying(tmp / "lie.las"))], 2, "4,000,000,000 points")


@case("LAS header claiming 842 million variable length records")
def _(tmp, mp):
    return Case(["scan-info", str(hf.las_many_vlrs(tmp / "vlr.las"))], 2, "842,478,385 variable length records",
                subprocess=True)


@case("binary PLY of 100,000 vertices holding 10")
def _(tmp, mp):
    return Case(["scan-info", str(hf.ply_lying(tmp / "lie.ply")), "--units", "m"], 2, "100,000 vertex")


@case("binary PCD of 100,000 points holding 10")
def _(tmp, mp):
    return Case(["scan-info", str(hf.pcd_lying(tmp / "lie.pcd")), "--units", "m"], 2, "100,000 points")


@case("scan file that is a FIFO")
def _(tmp, mp):
    fifo = tmp / "scan.ply"
    os.mkfifo(fifo)
    return Case(["scan-info", str(fifo)], 2, "named pipe", subprocess=True)


# --- images ------------------------------------------------------------------------------------------------------

@case("PNG header of 65535 x 65535")
def _(tmp, mp):
    png = hf.png_header(tmp / "big.png", 65535, 65535)
    return Case(["intrinsics", str(png), "--board", "chessboard:9x6:0.05", "--out", str(tmp / "o" / "c.yaml")], 2,
                "65535 x 65535 px", writes=tmp / "o")


@case("PNG of 20000 x 20000 in validate")
def _(tmp, mp):
    png = hf.png_header(tmp / "big.png", 20000, 20000)

    def edit(d):
        d["captures"][0]["images"]["thermal"] = str(png)
    return Case(["validate", str(hf.demo_session(tmp / "s", edit)), "--no-scan"], 1, "20000 x 20000 px")


@case("TIFF of 200 bytes claiming a 128 MB strip")
def _(tmp, mp):
    tif = hf.tiff_strip(tmp / "strip.tif", 8000, 8000, 128_000_000)
    return Case(["intrinsics", str(tif), "--board", "chessboard:9x6:0.05", "--out", str(tmp / "o" / "c.yaml")], 2,
                "strips claim 128.0 MB", writes=tmp / "o")


@case("1x1 image to intrinsics")
def _(tmp, mp):
    import cv2

    cv2.imwrite(str(tmp / "one.png"), np.zeros((1, 1), np.uint8))
    return Case(["intrinsics", str(tmp / "one.png"), "--board", "chessboard:9x6:0.05", "--out",
                 str(tmp / "o" / "c.yaml")], 2, "1 x 1 px", writes=tmp / "o")


@case("thermal image that is a FIFO does not hang validate")
def _(tmp, mp):
    fifo = tmp / "c001.png"
    os.mkfifo(fifo)

    def edit(d):
        d["captures"][0]["images"]["thermal"] = str(fifo)
    return Case(["validate", str(hf.demo_session(tmp / "s", edit)), "--no-scan"], 1, "named pipe", subprocess=True)


@case("thermal image that is a device")
def _(tmp, mp):
    def edit(d):
        d["captures"][0]["images"]["thermal"] = "/dev/zero"
    return Case(["validate", str(hf.demo_session(tmp / "s", edit)), "--no-scan"], 1, "character device")


# --- command-line numbers -----------------------------------------------------------------------------------------

@case("pose --pan-rad 1e308")
def _(tmp, mp):
    return Case(["pose", str(_fake_calibration(tmp)), "--camera", "thermal", "--pan-rad", "1e308", "--tilt-rad",
                 "0"], 2, "--pan-rad 1e+308 is outside")


@case("intrinsics --outlier-factor nan")
def _(tmp, mp):
    return Case(["intrinsics", str(tmp), "--board", "chessboard:9x6:0.05", "--out", str(tmp / "c.yaml"),
                 "--outlier-factor", "nan"], 2, "--outlier-factor nan is not a finite number")


@case("check --tolerance-m inf")
def _(tmp, mp):
    return Case(["check", str(tmp), "--calibration", str(tmp / "c.yaml"), "--tolerance-m", "inf"], 2,
                "--tolerance-m inf is not a finite number")


# --- lasercal's own records, damaged -------------------------------------------------------------------------------

@case("report on a details file with wrong types")
def _(tmp, mp):
    out = _fake_output(tmp, mp)
    det = out / "history" / "0001-calibrate" / "calibration_details.json"
    data = json.loads(det.read_text())
    data["cameras"]["thermal"]["width"] = "640"
    det.chmod(0o644)
    det.write_text(json.dumps(data))
    return Case(["report", str(out)], 2, "cameras.thermal.width", writes=out)


@case("history on a check version with invalid JSON")
def _(tmp, mp):
    out = _fake_output(tmp, mp)
    from lasercal.model.history import add_version

    add_version(out, "check", {"check.json": b'{"status": "pass", "pan_t'}, {"command": "t"})
    return Case(["history", str(out), "--no-plot"], 3, "PARTIAL: 1 of 2 versions", writes=out)


@case("history on a check version with incomplete JSON")
def _(tmp, mp):
    out = _fake_output(tmp, mp)
    from lasercal.model.history import add_version

    add_version(out, "check", {"check.json": b'{"status": "pass", "pan_tilts": {"ptu": {}}}'}, {"command": "t"})
    return Case(["history", str(out), "--no-plot"], 3, "PARTIAL: 1 of 2 versions", writes=out)


# --- output places ---------------------------------------------------------------------------------------------------

@case("calibrate --out that is an existing file: refused before the work")
def _(tmp, mp):
    calls = patch_calibrate(mp)
    (tmp / "out").write_text("a file\n")
    return Case(["calibrate", str(hf.demo_session(tmp / "s")), "--out", str(tmp / "out"), "--no-report"], 2,
                "is a file, not a folder", then=lambda *a: _never(calls))


@case("calibrate --out in a read-only place: refused before the work")
def _(tmp, mp):
    calls = patch_calibrate(mp)
    import lasercal.model.history as h

    def read_only(*a, **k):
        raise PermissionError(30, "Read-only file system")
    mp.setattr(h.tempfile, "mkstemp", read_only)
    return Case(["calibrate", str(hf.demo_session(tmp / "s")), "--out", str(tmp / "out"), "--no-report"], 2,
                "Read-only file system", then=lambda *a: _never(calls))


@case("calibrate --out on a full disk: refused before the work")
def _(tmp, mp):
    calls = patch_calibrate(mp)
    import lasercal.model.history as h

    class Full:
        f_bavail, f_frsize = 10, 4096
    mp.setattr(h.os, "statvfs", lambda p: Full())
    return Case(["calibrate", str(hf.demo_session(tmp / "s")), "--out", str(tmp / "out"), "--no-report"], 2,
                "MB free", then=lambda *a: _never(calls))


@case("disk full while writing a version: nothing published, the previous result intact")
def _(tmp, mp):
    out = _fake_output(tmp, mp)
    patch_calibrate(mp)
    import lasercal.model.history as h

    real = h.Path.write_bytes

    def full(self, data):
        if ".tmp-" in str(self):
            raise OSError(28, "No space left on device")
        return real(self, data)
    mp.setattr(h.Path, "write_bytes", full)

    def then(tmp_path, out_text, err):
        from lasercal.model.history import versions

        assert [v.number for v in versions(out)] == [1]
        assert not [p for p in (out / "history").iterdir() if p.name.startswith(".tmp-")]
    return Case(["calibrate", str(tmp / "s" / "session.yaml"), "--out", str(out), "--no-report",
                 "--quiet"], 2, "No space left on device", writes=out, then=then)


@case("calibrate into a folder with a calibration.yaml lasercal did not write: kept as version 0")
def _(tmp, mp):
    patch_calibrate(mp)
    out = tmp / "out"
    out.mkdir()
    (out / "calibration.yaml").write_text("# hand-made, precious\nschema_version: 1\n")

    def then(tmp_path, out_text, err):
        kept = out / "history" / "0000-adopted" / "calibration.yaml"
        assert kept.read_text() == "# hand-made, precious\nschema_version: 1\n"
        assert (out / "calibration.yaml").resolve().parent.name == "0001-calibrate"
    return Case(["calibrate", str(hf.demo_session(tmp / "s")), "--out", str(out), "--no-report"], 0, "version 1",
                writes=out, then=then)


@case("stale temporary files of a killed run are cleaned by the next")
def _(tmp, mp):
    out = _fake_output(tmp, mp)
    patch_calibrate(mp)
    dead = 2 ** 22 + 12345  # above pid_max: no such process
    (out / f".calibration.yaml.p{dead}.abcdefgh.tmp").write_text("half")
    (out / "history" / ".tmp-killed").mkdir()
    (out / "history" / ".tmp-killed" / "calibration.yaml").write_text("half")

    def then(tmp_path, out_text, err):
        left = [p.name for p in list(out.iterdir()) + list((out / "history").iterdir()) if ".tmp" in p.name]
        assert left == []
    return Case(["calibrate", str(tmp / "s" / "session.yaml"), "--out", str(out), "--no-report"], 0, "version 2",
                writes=out, then=then)


# --- results that are partial, or implausible --------------------------------------------------------------------

@case("every thermal image unusable: partial result, exit 3, said on the first line")
def _(tmp, mp):
    patch_calibrate(mp, left_out=("thermal",))
    out = tmp / "out"
    return Case(["calibrate", str(hf.demo_session(tmp / "s")), "--out", str(out), "--no-report"], 3,
                "PARTIAL RESULT: camera 'thermal' left out", writes=out)


@case("intrinsics from weak views: principal point outside the image is refused")
def _(tmp, mp):
    import lasercal.image.intrinsics as ii

    real = ii.calibrate

    def weak(views, board, size, *args, **kw):  # the figure the campaign measured on six weak views
        from dataclasses import replace

        res = real(views, board, size, *args, **kw)
        K = np.array(res.camera.K, float)
        K[0, 2] = -161.9
        return replace(res, camera=replace(res.camera, K=K))
    import lasercal.image.board_views as bv

    mp.setattr(bv, "calibrate", weak)   # board_views imports calibrate from image.intrinsics by name
    boards = _board_images(tmp)
    return Case(["intrinsics", *map(str, boards), "--board", "chessboard:9x6:0.03", "--force", "--out",
                 str(tmp / "o" / "c.yaml")], 2, "principal point (-161.9", writes=tmp / "o")


# --- the runner ------------------------------------------------------------------------------------------------------

def _never(calls):
    assert calls == [], "the work started before the output place was checked"


def _fake_calibration(tmp: Path) -> Path:
    from lasercal.model import load_session
    from lasercal.model.calibration import write_calibration

    session = load_session(hf.demo_session(tmp / "cal_session"))
    return write_calibration(tmp / "cal" / "calibration.yaml", fake_run(session).calibration, "test")


def _fake_output(tmp: Path, mp) -> Path:
    """An output folder with one published (fake) calibration, made by the real command."""
    with pytest.MonkeyPatch.context() as m:
        patch_calibrate(m)
        assert main(["calibrate", str(hf.demo_session(tmp / "s")), "--out", str(tmp / "out"), "--no-report",
                     "--quiet"]) == 0
    return tmp / "out"


def _board_images(tmp: Path) -> list:
    """Six synthetic views of a 9x6 chessboard (30 mm squares) seen nearly face-on: weak views."""
    import cv2

    paths = []
    for k in range(6):
        img = np.full((480, 640), 255, np.uint8)
        x0, y0, s = 120 + 10 * k, 90 + 8 * k, 36
        for r in range(7):
            for c in range(10):
                if (r + c) % 2 == 0:
                    img[y0 + r * s:y0 + (r + 1) * s, x0 + c * s:x0 + (c + 1) * s] = 0
        img = cv2.GaussianBlur(img, (3, 3), 0.8)
        p = tmp / f"board{k}.png"
        cv2.imwrite(str(p), img)
        paths.append(p)
    return paths


def _snapshot(root: Path) -> dict:
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in filenames + [d for d in dirnames if os.path.islink(os.path.join(dirpath, d))]:
            p = os.path.join(dirpath, name)
            if os.path.islink(p):
                out[p] = "link:" + os.readlink(p)
            elif os.path.isfile(p):
                with open(p, "rb") as f:
                    out[p] = hashlib.sha256(f.read()).hexdigest()
            else:
                out[p] = "special"
    return out


def _run_child(argv, timeout_s=120):
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    r = subprocess.run([sys.executable, "-m", "lasercal", *argv], capture_output=True, text=True,
                       timeout=timeout_s, env=env)
    return r.returncode, r.stdout, r.stderr


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input(name, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("LASERCAL_LOG_DIR", str(tmp_path / "internal-error-logs"))
    c = CASES[name](tmp_path, monkeypatch)
    if c is None:
        pytest.skip("its input is not available here")
    capsys.readouterr()
    before = _snapshot(tmp_path)
    if c.subprocess:
        rc, out, err = _run_child(c.argv)
    else:
        try:
            rc = main(c.argv)
        finally:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
        out, err = capsys.readouterr()
    shown = f"rc {rc}\nstdout: {out[-2000:]}\nstderr: {err[-2000:]}"
    assert rc == c.rc, shown
    assert "Traceback" not in out + err and "internal error" not in err, shown
    if rc == 2:
        assert err.count("\n") == 1 and err.startswith("error: "), shown
        assert c.says in err, shown
        assert len(err) < 700, shown
    elif rc == 3:
        assert c.says in out.splitlines()[0], shown
    else:
        assert c.says in out + err, shown
    for text in c.not_in:
        assert text not in out + err, f"{text!r} leaked: {shown}"
    after = _snapshot(tmp_path)
    allowed = str(c.writes) if c.writes else None
    for p, digest in before.items():
        if allowed and p.startswith(allowed + os.sep):
            continue
        assert after.get(p) == digest, f"{p} changed or vanished"
    new = [p for p in after if p not in before]
    outside = [p for p in new if not (allowed and p.startswith(allowed + os.sep))]
    assert outside == [], f"written outside {allowed}: {outside}"
    if allowed:  # an earlier published version is never changed
        for p, digest in before.items():
            if p.startswith(allowed + os.sep) and "/history/0" in p and "/history/.tmp" not in p:
                assert after.get(p) == digest, f"{p}: an earlier version changed"
    if c.then is not None:
        c.then(tmp_path, out, err)
