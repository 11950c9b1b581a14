"""Honesty of the scan targets' sigmas on repeated simulated scans (lasercal.sim.repeat).

For each kind (spheres, quadrant targets, disks) and each of its placements (near and far, square and oblique), the
same target is scanned ``--repeats`` times by the realistic scanner (lasercal.sim.scanner.ScannerOptions.realistic:
strength-dependent range noise, dark range bias, beam footprint and mixed pixels, encoder noise, wobble, range-zero
drift), each time with the grid shifted by a random fraction of a step, and detected with the noise model set from
the same data sheet. The spread of the centres over the repeats (in the frame of the mean reported covariance) is
set against the reported sigma; the goal is sigma / spread within 20 % per kind (tests/test_scan_sigma.py asserts
it). Also printed: the mean error against the truth (a bias the spread does not show).

  .venv/bin/python tools/bench_scan_sigma.py               # 16 repeats: about 2 minutes
  .venv/bin/python tools/bench_scan_sigma.py --repeats 40 --out out/bench/bench_scan_sigma.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's lasercal, not the one the venv's editable install points at


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=16, help="scans of each placement (default 16)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--kind", action="append", choices=["sphere", "checkerboard", "circle"])
    p.add_argument("--out", default=None, help="also write the figures as JSON")
    args = p.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    import numpy as np

    from lasercal.sim.repeat import sigma_honesty

    doc = {"repeats": args.repeats, "seed": args.seed, "kinds": {}}
    print(f"{'kind':<13}{'dist m':>7}{'inc deg':>8}{'found':>7}{'spread/sigma':>13}  per axis (largest sigma first)"
          f"{'':>4}sigma mm{'':>16}spread mm{'':>15}bias mm")
    for kind in args.kind or ["sphere", "checkerboard", "circle"]:
        t = time.perf_counter()
        res = sigma_honesty(kind, n=args.repeats, seed=args.seed)
        rows = []
        for r in res["rows"]:
            pl = r["placement"]
            axes = " ".join(f"{a:4.2f}" for a in r.get("axes", []))
            sig = " ".join(f"{1000 * s:6.3f}" for s in r.get("sigma_m", []))
            spr = " ".join(f"{1000 * s:6.3f}" for s in r.get("spread_m", []))
            print(f"{kind:<13}{pl.distance_m:7.1f}{pl.incidence_deg:8.0f}{r['found']:4d}/{r['n']:<3d}"
                  f"{r.get('whitened', float('nan')):12.2f}  {axes:<30}{sig:<24}{spr:<24}"
                  f"{1000 * r.get('bias_m', float('nan')):6.3f}")
            rows.append({"distance_m": pl.distance_m, "incidence_deg": pl.incidence_deg, "found": r["found"],
                         "n": r["n"], "spread_over_sigma": r.get("whitened"),
                         "axes": [float(a) for a in r.get("axes", [])],
                         "sigma_m": [float(a) for a in r.get("sigma_m", [])],
                         "spread_m": [float(a) for a in r.get("spread_m", [])], "bias_m": r.get("bias_m")})
        ratio = 1 / res["pooled"]
        print(f"{kind}: reported sigma / spread {ratio:.3f} over its placements (goal 0.8-1.2), "
              f"{time.perf_counter() - t:.0f} s")
        doc["kinds"][kind] = {"sigma_over_spread": ratio, "placements": rows}
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(doc, indent=1, default=float))
        print(f"written {args.out}")
    del np
    return 0


if __name__ == "__main__":
    sys.exit(main())
