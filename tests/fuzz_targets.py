"""Property-based fuzzing of every parser of user files: whatever the bytes, the only exception is LasercalError.

Shared by the bounded run in the tests (``tests/test_fuzz_parsers.py``: a fixed seed, a few seconds a parser) and
the long run in ``tools/fuzz_parsers.py``. Each target is ``(name, strategy, check)``: ``check(example, folder)``
feeds one generated input to one parser; the property is that it returns or raises
:class:`lasercal.errors.LasercalError` and nothing else (no KeyError, RecursionError, MemoryError, OpenCV assertion,
numpy warning turned error, ...).

Inputs are valid documents and files (the demo's session and robot, a calibration and its details made by the
writers, small scan files written here) changed at random: a value replaced by a hostile one (None, 1e308, nan,
-1, a huge integer, a long string, a deep list, a path out of the folder), a key removed or added, the YAML text or
the file's bytes spliced; and plain random text.
"""

from __future__ import annotations

import copy
import json
import math
import struct
from pathlib import Path

import numpy as np
import yaml
from hypothesis import strategies as st

from lasercal.errors import LasercalError

ROOT = Path(__file__).resolve().parents[1]

HOSTILE_VALUES = [None, True, False, 0, -1, 1, 2 ** 64, -(2 ** 70), 1e308, -1e308, math.nan, math.inf, 1e-320,
                  0.5, "", "x", "x" * 5000, "../../evil", "/dev/zero", "\u0000", "nan", "1e308", [], {}, [[[[[]]]]],
                  [1, 2], [1, 2, 3], [1, 2, 3, 4], [0, 0, 0, 0], [math.nan] * 3, {"a": 1}, [None] * 6,
                  "2026-13-45T99:99:99Z", 3.14159, -0.0]

YAML_TOKENS = ["&a ", "*a", "[", "]", "{", "}", ": ", "- ", "\n  ", "!!python/object:os.system ", ".nan", ".inf",
               "1e308", "~", "? ", "|", ">", "'", '"', "#", "\t", "\u00ff", "%YAML 1.1\n", "---\n", "...\n", "<<: *a"]


class Reject(Exception):
    """Raised by a check for an input that is not worth a parser's time (never escapes the tests)."""


def _paths(data, prefix=()):
    """Every (path, value) of nested dicts and lists."""
    yield prefix, data
    if isinstance(data, dict):
        for k, v in data.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            yield from _paths(v, prefix + (i,))


def _set(data, path, value):
    node = data
    for p in path[:-1]:
        node = node[p]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value


_DELETE = object()


@st.composite
def mutated(draw, base: dict, max_changes: int = 3):
    """``base`` with 1..max_changes values replaced by hostile ones, keys removed or unknown keys added."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, max_changes))):
        paths = [p for p, _ in _paths(doc) if p]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        how = draw(st.sampled_from(["value", "value", "value", "delete", "add"]))
        try:
            if how == "value":
                _set(doc, path, copy.deepcopy(draw(st.sampled_from(HOSTILE_VALUES))))
            elif how == "delete" and isinstance(path[-1], str):
                _set(doc, path, _DELETE)
            else:
                parent = path[:-1]
                node = doc
                for p in parent:
                    node = node[p]
                if isinstance(node, dict):
                    node[draw(st.sampled_from(["extra", "schema_version", "id", "../x", 7]))] = 1
        except (KeyError, IndexError, TypeError):
            continue
    return doc


@st.composite
def spliced_text(draw, base: str):
    """``base`` with a few slices replaced by YAML tokens or random text."""
    text = base
    for _ in range(draw(st.integers(1, 4))):
        if not text:
            break
        i = draw(st.integers(0, len(text) - 1))
        j = min(len(text), i + draw(st.integers(0, 12)))
        ins = draw(st.one_of(st.sampled_from(YAML_TOKENS), st.text(max_size=8)))
        text = text[:i] + ins + text[j:]
    return text


@st.composite
def spliced_bytes(draw, base: bytes, region: tuple[int, int] | None = None):
    """``base`` with a few bytes changed inside ``region`` (default the whole file), or cut short."""
    data = bytearray(base)
    lo, hi = region or (0, len(data))
    hi = min(hi, len(data))
    for _ in range(draw(st.integers(1, 6))):
        i = draw(st.integers(lo, max(lo, hi - 1)))
        how = draw(st.sampled_from(["byte", "int32", "digits", "cut"]))
        if how == "byte":
            data[i] = draw(st.integers(0, 255))
        elif how == "int32" and i + 4 <= len(data):
            data[i:i + 4] = struct.pack("<I", draw(st.sampled_from([0, 1, 2 ** 31 - 1, 2 ** 32 - 1, 10 ** 9])))
        elif how == "digits":
            data[i:i] = str(draw(st.sampled_from([0, -1, 10 ** 12, 2 ** 63]))).encode()
        elif how == "cut":
            data = data[:max(i, 1)]
            hi = min(hi, len(data))
    return bytes(data)


# --- the documents ------------------------------------------------------------------------------------------------

def _demo_docs(folder: Path) -> dict:
    """Valid session, robot, calibration and details documents (plain data) with absolute paths."""
    import hostile_files as hf
    from fake_run import fake_run
    from lasercal.model import load_session
    from lasercal.model.calibration import calibration_yaml_bytes
    from lasercal.model.details import details_to_dict

    session_path = hf.demo_session(folder / "session")
    session = load_session(session_path)
    run = fake_run(session)
    robot = yaml.safe_load(hf.ROBOT.read_text())
    for cam in robot["cameras"].values():
        cam["intrinsics"] = str(hf.ROBOT.parent / cam["intrinsics"])
    return {"session": yaml.safe_load(session_path.read_text()), "robot": robot,
            "calibration": yaml.safe_load(calibration_yaml_bytes(run.calibration, "fuzz")[0]),
            "details": json.loads(json.dumps(details_to_dict(run.details)))}


def _expect_only_lasercal_errors(call):
    try:
        call()
    except LasercalError as exc:
        text = str(exc)
        assert "\n" not in text and len(text) <= 700, f"error message of {len(text)} characters: {text[:300]}"


def targets(folder: Path) -> list:
    """The fuzz targets: (name, strategy, check(example)). ``folder`` holds their scratch files."""
    from lasercal.model.calibration import calibration_from_dict
    from lasercal.model.details import details_from_dict
    from lasercal.model.picks import JOURNAL_SCHEMA_VERSION, image_picks_from_text, journal_from_dict
    from lasercal.model.robot import robot_from_dict
    from lasercal.model.session import session_from_dict
    from lasercal.model.yamlio import read_yaml

    folder.mkdir(parents=True, exist_ok=True)
    docs = _demo_docs(folder)
    session_file = folder / "session" / "session.yaml"
    robot_file = folder / "robot.yaml"
    cal_file = folder / "calibration.yaml"
    parsers = {"session": lambda d: session_from_dict(d, session_file),
               "robot": lambda d: robot_from_dict(d, robot_file),
               "calibration": lambda d: calibration_from_dict(d, cal_file),
               "details": lambda d: details_from_dict(d, folder / "calibration_details.json")}
    out = []
    for name, parse in parsers.items():
        out.append((f"{name} document, values changed", mutated(docs[name]),
                    lambda d, parse=parse: _expect_only_lasercal_errors(lambda: parse(d))))
        base_text = yaml.safe_dump(docs[name], sort_keys=False)

        def from_text(text, parse=parse, name=name):
            path = folder / f"fuzz_{name}.yaml"
            path.write_text(text, encoding="utf-8", errors="surrogatepass")

            def call():
                data = read_yaml(path)
                parse(data)
            _expect_only_lasercal_errors(call)
        out.append((f"{name} YAML text, spliced", spliced_text(base_text), from_text))

    picks_base = "id,u,v,su,sv\nT07,100.5,200.25,1.0,1.0\nT08,300,400,,\n"
    out.append(("image picks CSV, spliced", spliced_text(picks_base),
                lambda t: _expect_only_lasercal_errors(lambda: image_picks_from_text(t, folder / "p.csv"))))
    out.append(("image picks CSV, random text", st.text(max_size=200),
                lambda t: _expect_only_lasercal_errors(lambda: image_picks_from_text(t, folder / "p.csv"))))
    out.append(("pick journal, values changed",
                mutated({"schema_version": JOURNAL_SCHEMA_VERSION, "scan": [{"id": "P1", "xyz": [1.0, 2.0, 3.0]}],
                         "images": [{"capture": "c001", "camera": "thermal",
                                     "picks": [{"id": "T07", "uv": [1.0, 2.0], "sigma_px": None}]}]}),
                lambda d: _expect_only_lasercal_errors(lambda: journal_from_dict(d, folder / "j.json"))))
    out += _csv_targets(folder)
    out += _scan_targets(folder)
    return out


def _csv_targets(folder: Path) -> list:
    from lasercal.scan.picks import read_picks
    from lasercal.scan.target_list import read_target_list

    targets_base = ("id,x,y,z,sx,sy,sz\nT01,1.0,2.0,3.0,0.001,0.001,0.001\nT02,4,5,6,1e-3,1e-3,1e-3\n"
                    "T03,7,8,9.5,0.002,0.002,0.002\n")
    picks_base = "# CloudCompare point list\nPoint #1,1.0,2.0,3.0\nPoint #2,4.0,5.0,6.0\nPoint #3,7,8,9\n"

    def target_list(text):
        path = folder / "targets.csv"
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
        _expect_only_lasercal_errors(lambda: read_target_list(path, 0.003))

    def scan_picks(text):
        path = folder / "picks.txt"
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
        _expect_only_lasercal_errors(lambda: read_picks(path))
    return [("target list CSV, spliced", spliced_text(targets_base), target_list),
            ("scan picks (CloudCompare list), spliced", spliced_text(picks_base), scan_picks)]


def _scan_targets(folder: Path) -> list:
    import hostile_files as hf
    from lasercal.scan.read import read_scan

    def reader(suffix):
        def check(data):
            path = folder / f"fuzz{suffix}"
            path.write_bytes(data)
            _expect_only_lasercal_errors(lambda: read_scan(path, units="m"))
        return check

    rng = np.random.default_rng(0)
    xyz = rng.uniform(1, 5, (50, 3))
    ply = (b"ply\nformat binary_little_endian 1.0\nelement vertex 50\nproperty double x\nproperty double y\n"
           b"property double z\nend_header\n" + xyz.astype("<f8").tobytes())
    ply_ascii = (b"ply\nformat ascii 1.0\nelement vertex 50\nproperty float x\nproperty float y\nproperty float z\n"
                 b"end_header\n" + b"".join(b"%.3f %.3f %.3f\n" % tuple(p) for p in xyz))
    pcd = (b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 50\nHEIGHT 1\n"
           b"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 50\nDATA binary\n" + xyz.astype("<f4").tobytes())
    las = hf.las_lying(folder / "base.las", claimed=50, real=50).read_bytes()
    e57 = hf.e57_points(folder / "base.e57", 50).read_bytes()
    return [("PLY binary header, spliced", spliced_bytes(ply, (0, 120)), reader(".ply")),
            ("PLY ascii, spliced", spliced_bytes(ply_ascii, (0, 200)), reader(".ply")),
            ("PCD header, spliced", spliced_bytes(pcd, (0, 130)), reader(".pcd")),
            ("LAS header, spliced", spliced_bytes(las, (0, 230)), reader(".las")),
            ("E57 header and XML, spliced", spliced_bytes(e57, (0, len(e57))), reader(".e57"))]
