"""HTTP for the picking workbench: token, size limits, routes to :class:`~lasercal.pipeline.workbench.Workbench`.

Security (FORMATS.md ``lasercal pick``):

- listens on 127.0.0.1 unless a host is given explicitly;
- a random token (``secrets.token_urlsafe``, 256 bits) is in the printed URL; every request must carry it (query
  ``?token=`` or header ``X-Lasercal-Token``), else 403, compared in constant time;
- serves the session's own files only: images and panoramas by capture id / camera / station number (never by
  path), and ``/files/PATH`` from inside the session folder, where ``..``, encoded traversal, absolute paths and
  symlinks whose target leaves the session are 404;
- writes nothing itself: the Workbench writes its picks files and session.yaml;
- request bodies are limited to :data:`MAX_BODY_BYTES` (413), URLs to :data:`MAX_URL_BYTES` (414);
- responses carry ``Cache-Control: no-store``, ``Referrer-Policy: no-referrer`` (the token never leaves in a
  Referer), ``X-Content-Type-Options: nosniff`` and a Content-Security-Policy that allows this origin only.
"""

from __future__ import annotations

import hmac
import json
import secrets
import socket
from importlib import resources
from pathlib import Path

from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Route

from ..errors import LasercalError

MAX_BODY_BYTES = 64 * 1024
"""A request body is one click or one command: a few hundred bytes. Anything larger is refused unread."""
MAX_URL_BYTES = 4096
MAX_FILE_BYTES = 512 * 1024 * 1024
"""Largest session file /files/ serves (a scan can be large; nothing bigger is a session's own file)."""
DEFAULT_HOST = "127.0.0.1"
STATIC_FILES = ("app.js", "style.css")
HEADERS = {"Cache-Control": "no-store", "Referrer-Policy": "no-referrer", "X-Content-Type-Options": "nosniff",
           "X-Frame-Options": "DENY",
           "Content-Security-Policy": "default-src 'self'; img-src 'self' blob: data:; style-src 'self'; "
                                      "script-src 'self'; connect-src 'self'; frame-ancestors 'none'"}


def _plain(status: int, text: str) -> Response:
    return Response(text + "\n", status_code=status, media_type="text/plain", headers=HEADERS)


class Guard:
    """ASGI middleware: the token on every request, bounded URL and body sizes."""

    def __init__(self, app, token: str):
        self.app = app
        self.token = token.encode()

    def _token_ok(self, scope) -> bool:
        from urllib.parse import parse_qs

        given = None
        for k, v in scope.get("headers", []):
            if k == b"x-lasercal-token":
                given = v
        if given is None:
            q = parse_qs(scope.get("query_string", b"").decode("latin-1"))
            if "token" in q:
                given = q["token"][-1].encode("latin-1")
        return given is not None and hmac.compare_digest(given, self.token)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            if scope["type"] == "lifespan":
                return await self.app(scope, receive, send)
            return  # no websockets
        if len(scope.get("raw_path", b"")) + len(scope.get("query_string", b"")) > MAX_URL_BYTES:
            return await _plain(414, "URL too long")(scope, receive, send)
        if not self._token_ok(scope):
            return await _plain(403, "forbidden: open the URL lasercal pick printed (it carries the token)")(
                scope, receive, send)
        length = None
        for k, v in scope.get("headers", []):
            if k == b"content-length":
                try:
                    length = int(v)
                except ValueError:
                    return await _plain(400, "bad Content-Length")(scope, receive, send)
        if length is not None and length > MAX_BODY_BYTES:
            return await _plain(413, f"request body over {MAX_BODY_BYTES} bytes")(scope, receive, send)
        body, more = b"", True         # read the (small) body here, counted as it arrives, then replay it
        while more:
            message = await receive()
            if message["type"] != "http.request":
                return                                   # the client went away
            body += message.get("body", b"")
            more = message.get("more_body", False)
            if len(body) > MAX_BODY_BYTES:
                return await _plain(413, f"request body over {MAX_BODY_BYTES} bytes")(scope, receive, send)
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


def _static(name: str) -> bytes:
    return resources.files("lasercal.web").joinpath("static", name).read_bytes()


def safe_session_file(root: Path, rel: str) -> Path | None:
    """The file ``rel`` inside the session folder ``root``, or None when it is not one: an absolute path, a ``..``
    component, a path whose resolved target (symlinks followed) leaves ``root``, not a regular file, too large."""
    if not rel or rel.startswith(("/", "\\")) or "\x00" in rel or ":" in rel.split("/")[0]:
        return None
    parts = rel.replace("\\", "/").split("/")
    if any(p in ("..", "") for p in parts):
        return None
    root = root.resolve()
    try:
        target = (root / Path(*parts)).resolve(strict=True)
    except (OSError, RuntimeError, ValueError):
        return None
    if not target.is_relative_to(root) or not target.is_file():
        return None
    if target.stat().st_size > MAX_FILE_BYTES:
        return None
    return target


def build_app(workbench, token: str):
    """The ASGI app of one workbench, guarded by ``token``."""

    def index(request: Request):
        html = _static("index.html").decode("utf-8").replace("__TOKEN__", token)
        return Response(html, media_type="text/html; charset=utf-8", headers=HEADERS)

    def static(request: Request):
        name = request.path_params["name"]
        if name not in STATIC_FILES:
            return _plain(404, "not found")
        media = "text/javascript" if name.endswith(".js") else "text/css"
        return Response(_static(name), media_type=f"{media}; charset=utf-8", headers=HEADERS)

    def state(request: Request):
        return JSONResponse(workbench.state(), headers=HEADERS)

    def pano(request: Request):
        try:
            part = int(request.path_params["part"])
            if not 0 <= part < len(workbench.panoramas):
                raise ValueError
        except ValueError:
            return _plain(404, "not found")
        return Response(workbench.panorama_png(part), media_type="image/png", headers=HEADERS)

    def image(request: Request):
        try:
            data = workbench.image_png(request.path_params["capture"], request.path_params["camera"])
        except KeyError:
            return _plain(404, "not found")
        except LasercalError as exc:
            return _plain(422, str(exc))
        return Response(data, media_type="image/png", headers=HEADERS)

    def files(request: Request):
        target = safe_session_file(workbench.root, request.path_params["path"])
        if target is None:
            return _plain(404, "not found")
        return FileResponse(target, headers=HEADERS)

    async def command(request: Request):
        try:
            body = json.loads(await request.body() or b"{}")
            if not isinstance(body, dict):
                raise ValueError("not an object")
        except (ValueError, UnicodeDecodeError) as exc:
            return JSONResponse({"error": f"the request is not a JSON object ({exc})"}, status_code=400,
                                headers=HEADERS)
        name = request.path_params["name"]
        from starlette.concurrency import run_in_threadpool

        try:
            answer = await run_in_threadpool(_run_command, workbench, name, body)
        except KeyError:
            return JSONResponse({"error": "no such capture or camera"}, status_code=404, headers=HEADERS)
        except (LasercalError, TypeError, ValueError) as exc:
            return JSONResponse({"error": str(exc), "state": workbench.state()}, status_code=422, headers=HEADERS)
        if answer is None:
            return JSONResponse({"error": f"unknown command {name!r}"}, status_code=404, headers=HEADERS)
        return JSONResponse({"result": answer, "state": workbench.state()}, headers=HEADERS)

    routes = [Route("/", index), Route("/static/{name}", static), Route("/api/state", state),
              Route("/api/panorama/{part}.png", pano), Route("/api/image/{capture}/{camera}.png", image),
              Route("/files/{path:path}", files), Route("/api/{name}", command, methods=["POST"])]
    app = Starlette(routes=routes)

    async def not_found(request, exc):
        return _plain(getattr(exc, "status_code", 404), "not found")

    app.add_exception_handler(404, not_found)
    app.add_exception_handler(405, lambda r, e: _plain(405, "method not allowed"))
    return Guard(app, token)


def _run_command(wb, name: str, body: dict):
    """One command of the page: the Workbench method it names, with the body's fields."""
    def num(k):
        v = body[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{k} must be a number")
        return float(v)

    snap = bool(body.get("snap", True))
    if name == "scan-pick":
        p = wb.place_scan(int(num("part")), num("x"), num("y"), body.get("id"), snap)
        return {"id": p.id, "xyz": list(p.xyz), "sigma_m": p.sigma_m, "source": p.source}
    if name == "scan-delete":
        wb.delete_scan(str(body["id"]))
        return {}
    if name == "image-pick":
        p = wb.place_image(str(body["capture"]), str(body["camera"]), str(body["id"]), num("u"), num("v"), snap)
        return {"id": p.id, "uv": list(p.uv), "sigma_px": None if p.sigma_px is None else list(p.sigma_px)}
    if name == "image-delete":
        wb.delete_image(str(body["capture"]), str(body["camera"]), str(body["id"]))
        return {}
    if name == "save":
        return wb.save()
    return None


def bind(host: str = DEFAULT_HOST, port: int = 0) -> socket.socket:
    """A listening TCP socket on ``host``:``port`` (0: a free port)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        from ..errors import InputError

        raise InputError(f"cannot listen on {host}:{port}: {exc.strerror}", key="--port",
                         fix="choose another --port (0 picks a free one)") from None
    sock.listen(64)
    sock.set_inheritable(True)
    return sock


def new_token() -> str:
    return secrets.token_urlsafe(32)


class Server:
    """A running workbench server (uvicorn in the calling thread via :meth:`run`, or :meth:`start` a thread)."""

    def __init__(self, workbench, host: str = DEFAULT_HOST, port: int = 0, token: str | None = None):
        import uvicorn

        self.token = token or new_token()
        self.sock = bind(host, port)
        self.host, self.port = self.sock.getsockname()[:2]
        config = uvicorn.Config(build_app(workbench, self.token), log_level="warning", lifespan="off",
                                h11_max_incomplete_event_size=MAX_URL_BYTES * 4, access_log=False)
        self.server = uvicorn.Server(config)
        self.thread = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/?token={self.token}"

    def run(self) -> None:
        self.server.run(sockets=[self.sock])

    def start(self):
        import threading
        import time

        self.thread = threading.Thread(target=self.run, name="lasercal-pick", daemon=True)
        self.thread.start()
        for _ in range(500):
            if self.server.started:
                break
            time.sleep(0.01)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        if self.thread is not None:
            self.thread.join(10)
        self.sock.close()
