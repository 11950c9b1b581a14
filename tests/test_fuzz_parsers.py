"""Property-based fuzzing of every parser (bounded run): session, robot, calibration, details, picks, the pick
journal, target CSVs, scan picks, and the E57 / PLY / PCD / LAS readers. The property: no exception other than
:class:`lasercal.errors.LasercalError`, whose message is one line of at most 700 characters.

Fixed seed (``derandomize``), a bounded number of examples per parser: the same inputs on every run, a few seconds
each. The long, random run is ``tools/fuzz_parsers.py``.
"""

from __future__ import annotations

import pytest

hypothesis = pytest.importorskip("hypothesis", reason="hypothesis is in the test extra (pip install -e .[test])")
from hypothesis import HealthCheck, given, settings  # noqa: E402

from fuzz_targets import targets  # noqa: E402

EXAMPLES = 40
"""Examples per parser in the suite (a few seconds each on a loaded 2-core machine)."""


@pytest.fixture(scope="module")
def fuzz_targets(tmp_path_factory):
    return {name: (strategy, check) for name, strategy, check in targets(tmp_path_factory.mktemp("fuzz"))}


NAMES = ["session document, values changed", "session YAML text, spliced", "robot document, values changed",
         "robot YAML text, spliced", "calibration document, values changed", "calibration YAML text, spliced",
         "details document, values changed", "details YAML text, spliced", "image picks CSV, spliced",
         "image picks CSV, random text", "pick journal, values changed", "target list CSV, spliced",
         "scan picks (CloudCompare list), spliced", "PLY binary header, spliced", "PLY ascii, spliced",
         "PCD header, spliced", "LAS header, spliced", "E57 header and XML, spliced"]


@pytest.mark.parametrize("name", NAMES)
def test_parser_raises_only_lasercal_errors(name, fuzz_targets):
    strategy, check = fuzz_targets[name]

    @settings(max_examples=EXAMPLES, derandomize=True, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(strategy)
    def run(example):
        check(example)

    run()


def test_every_target_is_in_the_suite(fuzz_targets):
    assert sorted(fuzz_targets) == sorted(NAMES)
