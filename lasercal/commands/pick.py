"""lasercal pick: the browser workbench for picked points (scan and images) of a session.

Opens SESSION, shows its scan as a zoomable panorama beside each capture's thermal and visible images, and serves
a page on http://127.0.0.1:PORT/ with a random token in the URL (printed; every request without it gets 403). In
the page: click to place a point, drag to move it, Delete to remove it; scan clicks near a detected target snap to
its centre, image clicks near a detected target to its sub-pixel centre. With 4 picks of scan targets in an image,
the live pose (PnP) and the reprojection of every scan target show with each pick's residual. Every change is kept
in SESSION/picks/.journal.json at once; Save writes SESSION/picks/scan_picks.txt (CloudCompare point list),
SESSION/picks/CAPTURE_CAMERA.csv (id,u,v,su,sv) and names them in session.yaml, each file atomically.

Listens on 127.0.0.1 only, unless --host is given. Stop with Ctrl+C.
"""

from __future__ import annotations

import argparse


def register(sub) -> None:
    p = sub.add_parser("pick", help="browser workbench to pick points in the scan and the images",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", help="session folder or its session.yaml")
    p.add_argument("--port", type=int, default=8765, help="TCP port (default 8765; 0 picks a free one)")
    p.add_argument("--host", default=None,
                   help="address to listen on (default 127.0.0.1; anything else exposes the session to the network "
                        "beyond the token: give it explicitly only on a trusted network)")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(func=run)


def run(args) -> int:
    import sys
    import time

    from ..errors import InputError
    from ..model import load_session
    from ..pipeline.workbench import Workbench
    from ..web.server import DEFAULT_HOST, Server

    if not 0 <= args.port <= 65535:
        raise InputError(f"port {args.port} is not a TCP port", key="--port", fix="give 0..65535")
    t0 = time.monotonic()

    def say(msg):
        if not args.quiet:
            print(f"[{time.monotonic() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    wb = Workbench(load_session(args.session), progress=say)
    host = args.host if args.host is not None else DEFAULT_HOST
    server = Server(wb, host=host, port=args.port)
    if host != DEFAULT_HOST:
        print(f"warning: listening on {host}, not only on this machine; the token is the only protection",
              file=sys.stderr)
    if wb.message:
        say(wb.message)
    print(f"open {server.url}", flush=True)
    try:
        server.run()
    except KeyboardInterrupt:
        pass
    print("unsaved picks are kept in the journal (open the session again to restore them)" if not wb.saved
          else "picks saved", file=sys.stderr)
    return 0
