"""``lasercal pick``: the workbench's logic (snap, live pose, journal, save) and the server's security.

Security, against a real uvicorn server over a socket (raw HTTP, so no client normalises a path): no token and a
wrong token (also a second session's token) are 403 on every route; ``..``, encoded and double-encoded traversal,
absolute paths and symlinks leaving the session are 404 and leak nothing; a huge body is 413 whether announced or
streamed; a second session's files (by path and by capture id) are refused; a save writes only picks/ and
session.yaml; the command listens on 127.0.0.1 and prints one URL with the token.
"""

from __future__ import annotations

import hashlib
import http.client
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from lasercal.model import load_session
from lasercal.model.picks import read_image_picks
from lasercal.scan.picks import read_picks
from lasercal.sim.picks import PickNoise, picked_session

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scans" / "roaz2_demo"
SECRET = "the-other-session-secret"


def make_session(folder: Path, picked_captures=frozenset()) -> Path:
    """A picks session of the demo (picked scan, real images), robot named by absolute path."""
    s = picked_session(DEMO, folder, PickNoise(seed=1), picked_captures=set(picked_captures), blank_images=False)
    data = yaml.safe_load((s / "session.yaml").read_text())
    data["robot"] = str((ROOT / "robots" / "roaz2.yaml").resolve())
    (s / "session.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return s


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    root = tmp_path_factory.mktemp("pick")
    a = make_session(root / "a", {"c001"})
    b = make_session(root / "b")
    (b / "secret.txt").write_text(SECRET)
    (root / "outside.txt").write_text(SECRET)
    os.symlink(root / "outside.txt", a / "link_out.txt")
    os.symlink(b / "secret.txt", a / "link_b.txt")
    os.symlink(a / "truth.yaml", a / "link_in.yaml")
    return root, a, b


@pytest.fixture(scope="module")
def servers(sessions):
    from lasercal.pipeline.workbench import Workbench
    from lasercal.web.server import Server

    _, a, b = sessions
    sa = Server(Workbench(load_session(a))).start()
    sb = Server(Workbench(load_session(b))).start()
    yield sa, sb
    sa.stop()
    sb.stop()


def request(server, method, path, body=None, headers=None):
    """Raw HTTP/1.1: ``path`` is sent exactly as given."""
    c = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
    c.putrequest(method, path, skip_accept_encoding=True)
    for k, v in (headers or {}).items():
        c.putheader(k, v)
    if body is not None:
        c.putheader("Content-Length", str(len(body)))
    c.endheaders()
    if body is not None:
        c.send(body)
    r = c.getresponse()
    data = r.read()
    c.close()
    return r.status, data


def tok(server, path):
    return path + ("&" if "?" in path else "?") + "token=" + server.token


# --- security ---------------------------------------------------------------------------------------------------

def test_listens_on_loopback(servers):
    sa, _ = servers
    assert sa.host == "127.0.0.1" and sa.url.startswith(f"http://127.0.0.1:{sa.port}/?token=")
    assert len(sa.token) >= 40


ROUTES = [("GET", "/"), ("GET", "/static/app.js"), ("GET", "/api/state"), ("GET", "/api/panorama/0.png"),
          ("GET", "/api/image/c001/thermal.png"), ("GET", "/files/session.yaml"), ("POST", "/api/save")]


@pytest.mark.parametrize("method, path", ROUTES)
def test_no_token_wrong_token_other_sessions_token_are_403(servers, method, path):
    sa, sb = servers
    body = b"{}" if method == "POST" else None
    assert request(sa, method, path, body)[0] == 403
    assert request(sa, method, path + "?token=" + "x" * len(sa.token), body)[0] == 403
    assert request(sa, method, tok(sb, path), body)[0] == 403
    assert request(sa, method, path, body, headers={"X-Lasercal-Token": sb.token})[0] == 403
    assert request(sa, method, tok(sa, path + "?a=1")[:-len(sa.token)] + sa.token[:-1], body)[0] == 403


@pytest.mark.parametrize("method, path", ROUTES[:-1])
def test_the_token_opens_every_route(servers, method, path):
    sa, _ = servers
    status, _ = request(sa, method, tok(sa, path))
    assert status == 200
    assert request(sa, method, path, headers={"X-Lasercal-Token": sa.token})[0] == 200


TRAVERSALS = ["/files/../b/secret.txt", "/files/../../etc/passwd", "/files/%2e%2e/b/secret.txt",
              "/files/%2E%2E%2Fb%2Fsecret.txt", "/files/..%2f..%2fetc%2fpasswd", "/files/%252e%252e/b/secret.txt",
              "/files/picks/../../b/secret.txt", "/files//etc/passwd", "/files/%2fetc%2fpasswd",
              "/files/%5c..%5cb%5csecret.txt", "/files/..\\b\\secret.txt", "/files/link_out.txt",
              "/files/link_b.txt", "/files/picks", "/files/", "/files/nonexistent.yaml",
              "/files/%00session.yaml", "/../b/secret.txt", "/static/../../b/secret.txt", "/static/index.html",
              "/static/%2e%2e%2fserver.py", "/api/image/c001/../../b/secret.txt"]


@pytest.mark.parametrize("path", TRAVERSALS)
def test_path_traversal_and_symlinks_are_404(sessions, servers, path):
    sa, _ = servers
    status, data = request(sa, "GET", tok(sa, path))
    assert status == 404, (path, status)
    assert SECRET.encode() not in data and b"root:" not in data


def test_files_serves_the_sessions_own_files(sessions, servers):
    _, a, _ = sessions
    sa, _ = servers
    status, data = request(sa, "GET", tok(sa, "/files/session.yaml"))
    assert status == 200 and data == (a / "session.yaml").read_bytes()
    status, data = request(sa, "GET", tok(sa, "/files/link_in.yaml"))     # a link that stays inside
    assert status == 200 and data == (a / "truth.yaml").read_bytes()


def test_a_second_sessions_captures_are_refused(sessions, servers):
    """Session b has the same capture ids: a's server answers from a's images only; unknown ids are 404."""
    sa, sb = servers
    _, img_a = request(sa, "GET", tok(sa, "/api/image/c001/thermal.png"))
    _, img_b = request(sb, "GET", tok(sb, "/api/image/c001/thermal.png"))
    assert img_a and img_b
    assert request(sa, "GET", tok(sa, "/api/image/c999/thermal.png"))[0] == 404
    assert request(sa, "GET", tok(sa, "/api/image/c002/visible.png"))[0] == 404   # c002 has no visible image
    assert request(sa, "GET", tok(sa, "/api/panorama/1.png"))[0] == 404


def test_huge_bodies_are_413(servers):
    sa, _ = servers
    big = b"{" + b" " * (1 << 20) + b"}"
    assert request(sa, "POST", tok(sa, "/api/image-pick"), big)[0] == 413
    # announced small, streamed without a length (chunked): counted as it arrives
    c = http.client.HTTPConnection("127.0.0.1", sa.port, timeout=30)
    c.request("POST", tok(sa, "/api/image-pick"), body=iter([b"{" + b" " * 40000] * 4 + [b"}"]),
              headers={"Transfer-Encoding": "chunked"}, encode_chunked=True)
    assert c.getresponse().status == 413
    c.close()
    assert request(sa, "GET", tok(sa, "/api/state?" + "x" * 10000))[0] in (414, 431, 400)


def test_bad_commands_change_nothing(servers):
    sa, _ = servers
    before = json.loads(request(sa, "GET", tok(sa, "/api/state"))[1])
    for body in (b"not json", b"[1, 2]", json.dumps({"capture": "c001", "camera": "thermal", "id": "S07",
                                                      "u": 5000.0, "v": 1.0}).encode(),
                 json.dumps({"capture": "c001", "camera": "thermal", "id": "a,b", "u": 5.0, "v": 1.0}).encode(),
                 json.dumps({"capture": "c001", "camera": "thermal", "id": "S07", "u": "5", "v": 1.0}).encode()):
        status, _ = request(sa, "POST", tok(sa, "/api/image-pick"), body)
        assert status in (400, 422), body
    assert request(sa, "POST", tok(sa, "/api/image-pick"),
                   json.dumps({"capture": "zz", "camera": "thermal", "id": "S07", "u": 5.0, "v": 1.0}).encode()
                   )[0] == 404
    assert request(sa, "POST", tok(sa, "/api/rm-rf"), b"{}")[0] == 404
    after = json.loads(request(sa, "GET", tok(sa, "/api/state"))[1])
    assert before["captures"] == after["captures"] and before["targets"] == after["targets"]


def _snapshot(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in folder.rglob("*") if p.is_file() and not p.is_symlink()}


def test_save_writes_only_the_picks_files(tmp_path, sessions):
    """A scan click, an image pick and a save: what changed in the session folder is picks/ and session.yaml, and
    nothing outside it."""
    from lasercal.pipeline.workbench import Workbench
    from lasercal.web.server import Server

    root, _, b = sessions
    s = make_session(tmp_path / "s")
    before, before_b = _snapshot(s), _snapshot(b)
    outside = {p.name for p in tmp_path.iterdir()}
    srv = Server(Workbench(load_session(s))).start()
    try:
        status, data = request(srv, "POST", tok(srv, "/api/scan-pick"),
                               json.dumps({"part": 0, "x": 640.0, "y": 200.0, "snap": False}).encode())
        assert status == 200, data
        pid = json.loads(data)["result"]["id"]
        status, data = request(srv, "POST", tok(srv, "/api/image-pick"), json.dumps(
            {"capture": "c002", "camera": "thermal", "id": pid, "u": 100.25, "v": 50.5, "snap": False}).encode())
        assert status == 200, data
        status, data = request(srv, "POST", tok(srv, "/api/save"), b"{}")
        assert status == 200, data
    finally:
        srv.stop()
    after = _snapshot(s)
    changed = {k for k in set(before) | set(after) if before.get(k) != after.get(k)}
    assert changed and all(k.startswith("picks/") or k == "session.yaml" for k in changed), changed
    assert {"picks/scan_picks.txt", "picks/c002_thermal.csv", "session.yaml"} <= changed
    assert _snapshot(b) == before_b and {p.name for p in tmp_path.iterdir()} == outside
    picks = read_image_picks(s / "picks" / "c002_thermal.csv")
    assert picks.ids == [pid] and picks.picks[0].uv == (100.25, 50.5)
    assert load_session(s).capture("c002").picks["thermal"] == s / "picks" / "c002_thermal.csv"


def test_command_prints_one_loopback_url_and_guards(tmp_path):
    """``lasercal pick SESSION --port 0``: one ``open http://127.0.0.1:PORT/?token=...`` line; the token opens
    the page, its absence is 403. The process is ended by its own pid."""
    s = make_session(tmp_path / "s")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([sys.executable, "-m", "lasercal", "pick", str(s), "--port", "0", "--quiet"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
    try:
        line = p.stdout.readline().strip()
        assert line.startswith("open http://127.0.0.1:"), (line, p.stderr.read() if p.poll() is not None else "")
        url = line.split(" ", 1)[1]
        port = int(url.split(":")[2].split("/")[0])
        token = url.split("token=")[1]

        class S:
            pass
        srv = S()
        srv.port, srv.token = port, token
        assert request(srv, "GET", "/")[0] == 403
        status, html = request(srv, "GET", tok(srv, "/"))
        assert status == 200 and token.encode() in html and b"http://" not in html and b"https://" not in html
    finally:
        p.terminate()
        p.wait(20)


# --- the workbench's logic --------------------------------------------------------------------------------------

@pytest.fixture()
def bench_session(tmp_path):
    return make_session(tmp_path / "s")


def test_scan_click_is_the_scan_point_and_snap_takes_the_target(bench_session, tmp_path):
    """With detected scan targets (a copy whose scan.targets are the demo's kinds): a click near a detected sphere
    in the panorama takes its fitted centre and sigma; a click on bare surface takes the scan point there."""
    from lasercal.pipeline.workbench import Workbench

    data = yaml.safe_load((bench_session / "session.yaml").read_text())
    data["scan"]["targets"] = yaml.safe_load((DEMO / "session.yaml").read_text())["scan"]["targets"]
    (bench_session / "session.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    wb = Workbench(load_session(bench_session))
    assert len(wb.detected) >= 20
    t = next(t for t in wb.detected if t.kind == "sphere")
    x, y = wb.panoramas[0].pixels_of(t.center[None], wb.scan.points)[0]
    p = wb.place_scan(0, x + 2.0, y - 1.0)
    assert p.id == t.id and p.source == "snap" and np.allclose(p.xyz, t.center) and p.sigma_m < 0.002
    pano = wb.panoramas[0]
    yy, xx = np.nonzero(pano.index >= 0)
    k = len(yy) // 3
    q = wb.place_scan(0, float(xx[k]), float(yy[k]), snap=False)
    assert q.id == "P1" and np.allclose(q.xyz, wb.scan.points[pano.index[yy[k], xx[k]]])
    out = wb.save()
    assert "picks/scan_picks.txt" in out["written"]
    s2 = load_session(bench_session)
    assert s2.scan_targets.kind == "picked"
    ids = [i for i, _ in read_picks(s2.scan_targets.file)]
    assert t.id in ids and "P1" in ids and len(ids) == len(wb.detected) + 1


def test_live_pose_shows_a_wrong_pick(bench_session):
    """Picks at the true pixels of the demo's c001 thermal image (0.7 px noise) give a pose whose reprojection
    of the other targets lands within a few px of their truth; a pick moved by 25 px is flagged."""
    from lasercal.pipeline.workbench import Workbench

    truth = yaml.safe_load((bench_session / "truth.yaml").read_text())
    seen = truth["captures"]["c001"]["cameras"]["thermal"]["targets_px"]
    wb = Workbench(load_session(bench_session))
    rng = np.random.default_rng(4)
    ids = list(seen)
    for i in ids[:3]:
        wb.place_image("c001", "thermal", i, *(np.array(seen[i]) + rng.normal(0, 0.7, 2)), snap=False)
    assert "3 of 4" in wb.live_pose("c001", "thermal")["status"]
    for i in ids[3:]:
        wb.place_image("c001", "thermal", i, *(np.array(seen[i]) + rng.normal(0, 0.7, 2)), snap=False)
    pose = wb.live_pose("c001", "thermal")
    assert pose["rms_px"] < 2.0 and not any(r["suspect"] for r in pose["residuals"].values()), pose
    err = [np.hypot(*(np.array(pose["reprojected"][i]) - seen[i])) for i in ids]
    assert max(err) < 3.0, err
    bad = ids[int(np.argmin([seen[i][0] for i in ids]))]        # the leftmost: moved 25 px right stays inside
    wb.place_image("c001", "thermal", bad, *(np.array(seen[bad]) + [25.0, 0.0]), snap=False)
    pose = wb.live_pose("c001", "thermal")
    assert pose["residuals"][bad]["suspect"], pose["residuals"]


def test_image_snap_takes_the_detection_and_its_sigma(bench_session):
    from lasercal.pipeline.workbench import SNAP_IMAGE_PX, Workbench

    wb = Workbench(load_session(bench_session))
    wb.image_png("c002", "thermal")
    wb.wait_for_detections()
    dets = wb.detections("c002", "thermal")
    assert dets, "the demo's thermal image has detectable targets"
    uv, sig, _ = dets[0]
    p = wb.place_image("c002", "thermal", "S01", uv[0] + 0.5 * SNAP_IMAGE_PX, uv[1])
    assert np.allclose(p.uv, uv) and np.allclose(p.sigma_px, sig)
    far = wb.place_image("c002", "thermal", "S02", 5.0, 5.0)
    assert far.uv == (5.0, 5.0) and far.sigma_px is None


def test_journal_restores_unsaved_picks_after_a_crash(bench_session):
    """Picks placed and never saved come back when the session is opened again (the journal), and the picks
    files are untouched until a save."""
    from lasercal.pipeline.workbench import Workbench

    wb = Workbench(load_session(bench_session))
    wb.place_image("c003", "thermal", "S04", 120.5, 80.25, snap=False)
    wb.place_scan(0, 500.0, 200.0, snap=False)
    assert not (bench_session / "picks" / "c003_thermal.csv").exists()
    del wb                                                   # the process dies here: no save
    wb2 = Workbench(load_session(bench_session))
    assert not wb2.saved and "restored" in wb2.message
    assert [p.id for p in wb2.image_picks[("c003", "thermal")]] == ["S04"]
    assert any(p.id == "P1" for p in wb2.scan_picks)
    wb2.delete_image("c003", "thermal", "S04")
    wb2.place_image("c003", "thermal", "S05", 10.0, 20.0, snap=False)
    wb2.save()
    wb3 = Workbench(load_session(bench_session))
    assert wb3.saved and [p.id for p in wb3.image_picks[("c003", "thermal")]] == ["S05"]


def test_a_malformed_picks_file_is_one_error_and_is_not_overwritten(tmp_path, capsys):
    """``lasercal pick`` on a session whose picks file is broken: exit 2 with the file and line; the file stays."""
    from lasercal.cli import main

    s = make_session(tmp_path / "s", {"c001"})
    f = s / "picks" / "c001_thermal.csv"
    f.write_text(f.read_text() + "S01,1,2,,\n" * 2)
    before = f.read_bytes()
    assert main(["pick", str(s), "--port", "0", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and str(f) in err and "duplicate id" in err
    assert f.read_bytes() == before
