"""Headless Chromium for the tests: find it, or install Debian's ``chromium`` package; render a page.

    .venv/bin/python tools/browser.py --install          # find or install; prints the path and the time taken
    .venv/bin/python tools/browser.py PAGE.html --screenshot shot.png [--dom dom.html]

:func:`find_chromium` looks on PATH; :func:`ensure_chromium` also installs it with ``apt-get install -y chromium``
(running ``apt-get update`` first when the package lists are empty) if the process is root on Debian/Ubuntu. When it
cannot, :class:`BrowserUnavailable` carries the reason (for ``pytest.skip``). Every run uses a new, empty profile
folder and the flags that stop Chromium from reaching the network on its own (no sync, updates, QUIC, first-run).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--hide-scrollbars", "--mute-audio")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's lasercal, not the one the venv's editable install points at


class BrowserUnavailable(RuntimeError):
    """No headless Chromium, and it could not be installed; the message says why."""


def find_chromium() -> str | None:
    """Path of a Chromium / Chrome executable on PATH, or None."""
    for name in CANDIDATES:
        path = shutil.which(name)
        if path:
            return path
    return None


def _apt(args: list[str], timeout_s: float) -> subprocess.CompletedProcess:
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    return subprocess.run(["apt-get", *args], capture_output=True, text=True, timeout=timeout_s, env=env)


def ensure_chromium(install: bool = True, timeout_s: float = 1800.0) -> tuple[str, float]:
    """``(path, install_seconds)`` of a headless Chromium; installs Debian's ``chromium`` when missing.

    install_seconds is 0.0 when it was already there. Raises :class:`BrowserUnavailable` with the reason when it is
    missing and cannot be installed (not root, no apt-get, the package manager failed).
    """
    path = find_chromium()
    if path:
        return path, 0.0
    # Test workers (pytest -n 2) may ask at once: one installs, the others wait for it and then find it.
    from lasercal.errors import InputError
    from lasercal.model.history import locked

    try:    # the waiter allows for an install that takes its whole time, twice (update, then install)
        with locked(Path(tempfile.gettempdir()) / "lasercal-chromium-install", timeout_s=3 * timeout_s):
            path = find_chromium()
            if path:
                return path, 0.0
            return _install(install, timeout_s)
    except InputError as e:
        raise BrowserUnavailable(f"another process has been installing chromium for too long ({e})") from None


def _install(install: bool, timeout_s: float) -> tuple[str, float]:
    """Install Debian's chromium (the caller holds the install lock); ``(path, seconds)``."""
    if not install:
        raise BrowserUnavailable("chromium is not installed (install it with: apt-get install -y chromium)")
    if shutil.which("apt-get") is None:
        raise BrowserUnavailable("chromium is not installed and there is no apt-get to install it with")
    if os.geteuid() != 0:
        raise BrowserUnavailable("chromium is not installed and installing it needs root "
                                 "(run: sudo apt-get install -y chromium)")
    t0 = time.monotonic()
    try:
        r = _apt(["install", "-y", "--no-install-recommends", "chromium"], timeout_s)
        if r.returncode != 0 and ("Unable to locate package" in r.stderr or "has no installation candidate"
                                  in r.stderr):
            u = _apt(["update"], timeout_s)
            if u.returncode != 0:
                raise BrowserUnavailable(f"apt-get update failed: {_last_line(u.stderr)}")
            r = _apt(["install", "-y", "--no-install-recommends", "chromium"], timeout_s)
    except subprocess.TimeoutExpired:
        raise BrowserUnavailable(f"apt-get install chromium took more than {timeout_s:.0f} s") from None
    if r.returncode != 0:
        raise BrowserUnavailable(f"apt-get install -y chromium failed: {_last_line(r.stderr or r.stdout)}")
    path = find_chromium()
    if not path:
        raise BrowserUnavailable("apt-get installed chromium but no chromium executable is on PATH")
    return path, time.monotonic() - t0


def _last_line(text: str) -> str:
    lines = [ln for ln in (text or "").strip().splitlines() if ln.strip()]
    return lines[-1] if lines else "(no output)"


def _run(chromium: str, page: Path, extra: list[str], window: tuple[int, int], timeout_s: float):
    with tempfile.TemporaryDirectory(prefix="lasercal-chromium-") as profile:
        cmd = [chromium, *FLAGS, f"--user-data-dir={profile}", f"--window-size={window[0]},{window[1]}", *extra,
               Path(page).resolve().as_uri()]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, cwd=profile,
                           env={**os.environ, "HOME": profile})
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {r.returncode}: {_last_line(r.stderr)}")
    return r


def dump_dom(chromium: str, page, window: tuple[int, int] = (1400, 4000), timeout_s: float = 120.0) -> str:
    """The DOM of ``page`` after Chromium has loaded it (``--dump-dom``), as HTML text."""
    return _run(chromium, Path(page), ["--dump-dom"], window, timeout_s).stdout


def screenshot(chromium: str, page, png_path, window: tuple[int, int] = (1400, 4000),
               timeout_s: float = 120.0) -> Path:
    """Render ``page`` headless into ``png_path`` (window-sized PNG); returns the path."""
    png_path = Path(png_path).resolve()
    png_path.parent.mkdir(parents=True, exist_ok=True)
    if png_path.exists():
        png_path.unlink()
    _run(chromium, Path(page), [f"--screenshot={png_path}"], window, timeout_s)
    if not png_path.exists():
        raise RuntimeError(f"chromium did not write {png_path}")
    return png_path


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("page", nargs="?", help="HTML file to render")
    p.add_argument("--install", action="store_true", help="find or install chromium, print its path and time")
    p.add_argument("--screenshot", help="PNG to write")
    p.add_argument("--dom", help="write the rendered DOM here")
    p.add_argument("--window", default="1400,4000", help="W,H in pixels (default 1400,4000)")
    args = p.parse_args(argv)
    try:
        chromium, seconds = ensure_chromium()
    except BrowserUnavailable as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.install or not args.page:
        print(f"{chromium} (install took {seconds:.1f} s)" if seconds else chromium)
        return 0
    window = tuple(int(v) for v in args.window.split(","))
    if args.screenshot:
        print(screenshot(chromium, args.page, args.screenshot, window))
    if args.dom:
        Path(args.dom).write_text(dump_dom(chromium, args.page, window))
    return 0


if __name__ == "__main__":
    sys.exit(main())
