"""lasercal sync: pair the frames of two camera streams by time stamp, skipping thermal NUC gaps.

For each frame of the slower stream, the nearest frame of the other stream is kept if |dt| is at most half the
slower stream's frame interval (the nearest adjacent time rule). A stamp gap longer than --nuc-gap-s in either
stream is a non-uniformity correction (NUC): no pair spans it, frames next to it are paired only on their own
side, never with a frame from inside the gap. Each frame is used at most once (the smallest |dt| wins).

Each stream A, B is either
  - a CSV file with the header frame,stamp: stamp in seconds (or ms/us/ns, detected from the magnitude) or
    ISO 8601 (2026-12-12T10:00:00.123Z; no zone means UTC), one frame a line in capture order; or
  - a folder of images whose names end with the stamp, the last number of the name: thermal_1702371600.123456.png,
    1702371600123456789.png (ns), frame_000123_1702371600.123.png, 1702371600_123456789.png (sec_nsec).
Numeric stamps are read as s below 1e11, ms below 1e14, us below 1e17, else ns (epoch stamps); give
--stamp-unit for stamps counted from boot in ms/us/ns.

Writes OUT (default pairs.csv) atomically with the header frame_a,frame_b,stamp_a,stamp_b,dt_s
(dt_s = stamp_b - stamp_a, seconds) and prints a summary; --json prints the summary as one JSON object.
"""

from __future__ import annotations

import argparse


def _threshold(text: str):
    if text == "auto":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not 'auto' or a number of seconds") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r}: give a positive number of seconds")
    return value


def register(subparsers) -> None:
    parser = subparsers.add_parser("sync", help="pair thermal and visible frames by stamp, skipping NUC gaps",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("a", metavar="A", help="first stream: frame,stamp CSV or folder of stamped images")
    parser.add_argument("b", metavar="B", help="second stream: frame,stamp CSV or folder of stamped images")
    parser.add_argument("--names", nargs=2, metavar=("NAME_A", "NAME_B"), default=("thermal", "visible"),
                        help="names of the two streams (default: thermal visible)")
    parser.add_argument("--out", default="pairs.csv", help="pairs CSV to write (default pairs.csv)")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    parser.add_argument("--nuc-gap-s", type=float, default=1.5,
                        help="a stamp gap longer than this is a NUC (default 1.5 s)")
    parser.add_argument("--threshold-s", type=_threshold, default=None, metavar="auto|SECONDS",
                        help="max |dt| of a kept pair (default auto: half the slower stream's frame interval)")
    parser.add_argument("--interval-s", nargs=2, type=float, metavar=("A_S", "B_S"), default=None,
                        help="frame intervals of A and B (default: median stamp difference of each)")
    parser.add_argument("--stamp-unit", choices=["auto", "s", "ms", "us", "ns"], default="auto",
                        help="unit of numeric stamps (default auto, from the magnitude)")
    parser.set_defaults(func=run)


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:.0f} ms" if seconds >= 0.0095 else f"{seconds * 1e3:.2g} ms"


def summary_text(summary: dict) -> list[str]:
    """The printed summary: one mrcal-style line, then the details."""
    a, b = summary["streams"]
    drop = summary["dropped"]
    gaps = summary["nuc_gaps"]
    line = (f"kept {summary['pairs_kept']} pairs, dropped {drop[a]['total']} {a} / {drop[b]['total']} {b} frames, "
            f"{len(gaps)} NUC gap{'s' if len(gaps) != 1 else ''}")
    if gaps:
        line += " (" + ", ".join(f"{g['duration_s']:.2f} s" for g in gaps) + ")"
    if summary["pairs_kept"]:
        line += f", |dt| median {_ms(summary['abs_dt_median_s'])}, max {_ms(summary['abs_dt_max_s'])}"
    lines = [line]
    slow = summary["slower_stream"]
    how = f"half the {slow} frame interval" if summary["threshold_auto"] else "given"
    rates = ", ".join(f"{n} {s['rate_hz']:.3g} Hz ({s['frames']} frames)" for n, s in summary["streams"].items())
    lines.append(f"  streams: {rates}; threshold {summary['threshold_s'] * 1e3:.1f} ms ({how})")
    for name in (a, b):
        reasons = drop[name]["by_reason"]
        if reasons:
            lines.append(f"  dropped {name}: " + ", ".join(f"{n} {r.replace('_', ' ')}" for r, n in reasons.items()))
    for g in gaps:
        lines.append(f"  NUC gap in {g['stream']}: {g['start_s']:.3f} .. {g['end_s']:.3f} s ({g['duration_s']:.2f} s)")
    lines.extend(f"warning: {w}" for w in summary["warnings"])
    return lines


def _write_pairs_csv(path, pairs) -> None:
    """pairs.csv (frame_a,frame_b,stamp_a,stamp_b,dt_s), written to a temp file and renamed over ``path``."""
    import csv
    import io

    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["frame_a", "frame_b", "stamp_a", "stamp_b", "dt_s"])
    for p in pairs:
        writer.writerow([p.frame_a, p.frame_b, f"{p.stamp_a:.6f}", f"{p.stamp_b:.6f}", f"{p.dt_s:.6f}"])
    data = buf.getvalue().encode("utf-8")
    try:
        from ..model.yamlio import write_bytes_atomic
    except ImportError:  # the model layer under construction: same temp-file + rename here
        import os
        import tempfile
        from pathlib import Path

        target = Path(path)
        fd, tmp = tempfile.mkstemp(dir=target.parent if str(target.parent) else ".", prefix=f".{target.name}.")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, target)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return
    write_bytes_atomic(path, data)


def run(args) -> int:
    import json
    from pathlib import Path

    from ..errors import InputError
    from ..image.sync import SyncOptions, read_stamps, sync_streams

    if args.names[0] == args.names[1]:
        raise InputError(f"--names {args.names[0]} {args.names[1]}", fix="give the two streams different names")
    if not args.nuc_gap_s > 0:
        raise InputError(f"--nuc-gap-s {args.nuc_gap_s}", fix="give a positive gap in seconds (default 1.5)")
    out = Path(args.out)
    if out.is_dir():
        raise InputError("--out is a folder", path=str(out), fix="give a file name such as pairs.csv")
    if not out.parent.exists():
        raise InputError("--out folder does not exist", path=str(out.parent), fix="create it or give another --out")
    stream_a = read_stamps(args.a, unit=args.stamp_unit)
    stream_b = read_stamps(args.b, unit=args.stamp_unit)
    interval_a, interval_b = args.interval_s if args.interval_s else (None, None)
    options = SyncOptions(nuc_gap_s=args.nuc_gap_s, threshold_s=args.threshold_s,
                          interval_a_s=interval_a, interval_b_s=interval_b)
    result = sync_streams(stream_a.stamps_s, stream_b.stamps_s, frames_a=stream_a.frames, frames_b=stream_b.frames,
                          names=tuple(args.names), options=options)
    summary = result.summary()
    if not result.pairs:
        a, b = args.names
        raise InputError(f"no pairs: {a} stamps span {stream_a.stamps_s[0]:.3f}..{stream_a.stamps_s[-1]:.3f} s, "
                         f"{b} {stream_b.stamps_s[0]:.3f}..{stream_b.stamps_s[-1]:.3f} s "
                         f"(threshold {result.threshold_s * 1e3:.1f} ms)", path=f"{args.a}, {args.b}",
                         fix="stamp both streams on the same clock and unit (see --stamp-unit)")
    _write_pairs_csv(out, result.pairs)
    summary["inputs"] = {args.names[0]: {"path": stream_a.path, "stamp_unit": stream_a.unit},
                         args.names[1]: {"path": stream_b.path, "stamp_unit": stream_b.unit}}
    summary["pairs_csv"] = str(out)
    if args.json:
        print(json.dumps(summary))
        return 0
    for line in summary_text(summary):
        print(line)
    print(f"wrote {out}")
    return 0
