"""Which lane this pytest run is in, for the tests that scale their own work.

Plain ``pytest`` is the fast lane: ``addopts`` in pyproject deselect the tests marked
``slow``, ``ray``, ``distributed`` and ``e2e`` (tests/conftest.py sets the markers), and
property-based tests run a tenth of their cases (at least 5). ``scripts/test.sh`` (the
README's test command, which CI runs) passes ``-m ""``: every test, every case. The lane
is decided once in ``pytest_configure`` and handed over in ``TSFREQ_TEST_LANE``, so that
decorators evaluated at import see it; set that variable yourself to force a lane.
"""

from __future__ import annotations

import os

FULL = "full"
QUICK = "quick"


def lane() -> str:
    return os.environ.get("TSFREQ_TEST_LANE", QUICK)


def examples(full: int) -> int:
    """``full`` cases in the full run; a tenth of them (at least 5, at most ``full``) in the fast lane."""
    return full if lane() == FULL else min(full, max(5, full // 10))
