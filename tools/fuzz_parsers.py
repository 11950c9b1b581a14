"""The long, random fuzz run of every parser (the suite's tests/test_fuzz_parsers.py is its bounded, fixed-seed
part). The property: whatever the input, a parser returns or raises lasercal's own error type (LasercalError, one
line of at most 700 characters), never another exception.

    PYTHONPATH=. python tools/fuzz_parsers.py --examples 2000            # every target, random seeds
    PYTHONPATH=. python tools/fuzz_parsers.py --examples 500 --only LAS  # targets whose name holds 'LAS'

Prints one line per target (examples run, seconds) and the falsifying input of the first failure; exit 1 then.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def _runner(strategy, check, examples, settings, given, health_check):
    """A Hypothesis test of ``check`` over ``strategy`` and its example counter."""
    count = [0]

    @settings(max_examples=examples, deadline=None, database=None, suppress_health_check=list(health_check))
    @given(strategy)
    def run(example):
        count[0] += 1
        check(example)
    return run, count


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=1000, help="examples per target (default 1000)")
    parser.add_argument("--only", default="", help="run only targets whose name contains this text")
    args = parser.parse_args(argv)

    from hypothesis import HealthCheck, given, settings

    from fuzz_targets import targets

    failed = 0
    with tempfile.TemporaryDirectory() as tmp:
        for name, strategy, check in targets(Path(tmp)):
            if args.only.lower() not in name.lower():
                continue
            run, count = _runner(strategy, check, args.examples, settings, given, HealthCheck)

            t0 = time.perf_counter()
            try:
                run()
                status = "ok"
            except Exception as exc:  # noqa: BLE001 - report and go on with the next target
                status = f"FAILED: {type(exc).__name__}: {str(exc)[:300]}"
                failed += 1
            print(f"{name:45s} {count[0]:6d} examples {time.perf_counter() - t0:7.1f} s  {status}", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
