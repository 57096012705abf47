"""Fuzz-suite bookkeeping: how many generated cases each fuzz target ran, printed at the end.

The count is printed in pytest's terminal summary (also with ``-q``), so CI logs show how
much input the suite really tried, not only that it passed.
"""

from __future__ import annotations

import pytest

FUZZ_CASES: dict[str, int] = {}


@pytest.fixture(scope="session")
def fuzz_cases() -> dict[str, int]:
    """Counter shared by the fuzz tests: target name -> cases run."""
    return FUZZ_CASES


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    if not FUZZ_CASES:
        return
    terminalreporter.write_sep("-", "fuzz cases run")
    for name, count in sorted(FUZZ_CASES.items()):
        terminalreporter.write_line(f"{name}: {count}")
    total = sum(count for name, count in FUZZ_CASES.items() if " (" not in name)  # outcome tallies excluded
    terminalreporter.write_line(f"total: {total}")
