"""The command line around the pipeline: shell completion, lasercal doctor, progress bars, --robot for a copied
session, and repeatability refusing a session without repeated positions before it calibrates anything."""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lasercal.cli import main
from lasercal.progress import Progress, Reporter, bar_of

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scans" / "roaz2_demo"


def test_parsers_import_only_argparse():
    """Building every parser (and its help) imports argparse, lasercal's own command modules and the standard
    library's light modules (argparse itself loads some to format help), no third-party package: ``--help`` is
    instant; shtab, numpy and the rest come with the command that runs."""
    code = ("import sys, argparse; argparse.ArgumentParser(prog='x').format_help(); before = set(sys.modules); "
            "from lasercal.cli import build_parser; build_parser().format_help(); "
            "new = set(sys.modules) - before; "
            "print(','.join(sorted(m for m in new if not m.startswith('lasercal') "
            "and m.split('.')[0].lstrip('_') not in sys.stdlib_module_names)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=ROOT).stdout.strip()
    assert out == "", f"non-standard modules imported while building the parsers: {out}"


# --- completion -----------------------------------------------------------------------------------------------------

def _bash_complete(script: Path, words: list[str]) -> list[str]:
    line = " ".join(words)
    cmd = (f"source {script}; COMP_WORDS=({line}); COMP_CWORD={len(words) - 1}; COMP_LINE='{line}'; "
           f"COMP_POINT={len(line)}; _shtab_lasercal; printf '%s\\n' \"${{COMPREPLY[@]}}\"")
    r = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout.split()


@pytest.mark.skipif(shutil.which("bash") is None, reason="no bash to complete with")
def test_bash_completion_completes_commands_formats_and_paths(tmp_path, capsys):
    assert main(["completion", "bash"]) == 0
    script = tmp_path / "lasercal.bash"
    script.write_text(capsys.readouterr().out)
    assert _bash_complete(script, ["lasercal", "expo"]) == ["export"]
    assert _bash_complete(script, ["lasercal", "do"]) == ["doctor"]
    assert set(_bash_complete(script, ["lasercal", "export", "cal.yaml", "--format", "c"])) == {
        "camera_info", "cloudcompare"}
    assert _bash_complete(script, ["lasercal", "calibrate", "scans/roaz2_d"]) == ["scans/roaz2_demo"]


def test_zsh_completion(capsys):
    assert main(["completion", "zsh"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("#compdef lasercal") and "calibrate" in out and "cloudcompare" in out


# --- doctor ---------------------------------------------------------------------------------------------------------

def test_doctor_reports_versions_and_consumers(capsys):
    assert main(["doctor", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["lasercal"] and r["python"]["version"] == ".".join(map(str, sys.version_info[:3]))
    assert r["libraries"]["numpy"] == np.__version__
    assert all(v for v in r["libraries"].values()), r["libraries"]
    assert set(r["consumers"]) == {"chromium", "mrcal", "check_urdf", "xacro", "ros2", "camera_calibration_parsers"}
    for name, c in r["consumers"].items():
        assert c["present"] == (c["where"] is not None), name
        assert c["present"] or c["install"], name
    assert r["consumers"]["check_urdf"]["present"] == (shutil.which("check_urdf") is not None)
    assert main(["doctor"]) == 0
    text = capsys.readouterr().out
    assert "optional consumers" in text and "check_urdf" in text


# --- progress -------------------------------------------------------------------------------------------------------

class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_bar_on_a_terminal_and_in_a_log():
    out = _Tty()
    with Progress("observing images", stream=out) as bar:
        for k in range(0, 11):
            bar(k, 10)
    text = out.getvalue()
    assert text.startswith("\robserving images [") and "100 %" in text and text.endswith("\n")
    log = io.StringIO()
    with Progress("observing images", stream=log) as bar:     # a short step in a log: silent
        bar(5, 10)
    assert log.getvalue() == ""
    t = iter(range(0, 1000, 7))
    with Progress("observing images", stream=log, clock=lambda: float(next(t))) as bar:   # a long one: lines
        for k in range(5):
            bar(k + 1, 5)
    assert "observing images: 1/5 (20 %) after 7 s" in log.getvalue() and "done in" in log.getvalue()


def test_reporter_messages_clear_the_bar_and_quiet_is_silent():
    out = _Tty()
    rep = Reporter(out)
    bar = bar_of(rep, "observing images")
    bar(1, 4)
    rep("c001/thermal: 6 detected")
    bar.close()
    text = out.getvalue()
    assert "\r\033[K[" in text and "c001/thermal: 6 detected\n" in text
    quiet = _Tty()
    rep = Reporter(quiet, enabled=False)
    rep("x")
    bar_of(rep, "y")(1, 2)
    assert quiet.getvalue() == ""
    silent = bar_of(print, "plain callable")          # a pipeline given a plain callback draws nothing
    assert silent.enabled is False


# --- --robot for a copied session; repeatability without repeated positions -----------------------------------------

@pytest.fixture
def copied_demo(tmp_path):
    dst = tmp_path / "copied_session"
    shutil.copytree(DEMO, dst)
    return dst


def test_copied_session_needs_robot_and_takes_it(copied_demo, capsys):
    from lasercal.model import load_session

    assert main(["calibrate", str(copied_demo), "--out", str(copied_demo.parent / "out")]) == 2
    err = capsys.readouterr().err
    assert "robot file" in err and "--robot FILE" in err and err.count("\n") == 1
    s = load_session(copied_demo, ROOT / "robots" / "roaz2.yaml")
    assert s.robot.name == "roaz2" and s.robot_path == (ROOT / "robots" / "roaz2.yaml").resolve()
    assert main(["calibrate", str(copied_demo), "--out", str(copied_demo.parent / "out"), "--robot",
                 str(copied_demo / "nope.yaml")]) == 2
    assert "--robot" in capsys.readouterr().err


@pytest.mark.slow
def test_calibrate_a_copied_session_with_robot(copied_demo, capsys):
    out = copied_demo.parent / "out"
    assert main(["calibrate", str(copied_demo), "--out", str(out), "--robot", str(ROOT / "robots" / "roaz2.yaml"),
                 "--quiet", "--no-report"]) == 0
    assert (out / "calibration.yaml").is_file()


def test_repeatability_refuses_before_calibrating(tmp_path, capsys, monkeypatch):
    """The demo's thermal captures are each at their own pan-tilt position: refused at once, nothing calibrated."""
    import lasercal.pipeline.calibrate as calibrate_module
    from lasercal.geometry.pantilt import PanTiltChain
    from lasercal.model import CameraResult, Calibration, write_calibration

    def must_not_run(*a, **k):
        raise AssertionError("calibrate ran before the session was checked for repeated positions")

    monkeypatch.setattr(calibrate_module, "calibrate", must_not_run)
    cal = Calibration(robot="roaz2", body_frame="base_link", generated={}, T_body_scan=np.eye(4),
                      T_body_scan_rms_m=0.001,
                      cameras={"thermal": CameraResult("thermal_optical", "ptu", None)},
                      pan_tilts={"ptu": PanTiltChain(np.eye(4), np.eye(4), np.eye(4))})
    path = write_calibration(tmp_path / "calibration.yaml", cal, command="test")
    assert main(["repeatability", str(DEMO), "--calibration", str(path), "--camera", "thermal", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "no repeated position of camera 'thermal'" in err and "8 captures" in err and err.count("\n") == 1
