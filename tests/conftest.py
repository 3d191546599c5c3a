"""Shared test configuration.

- hypothesis runs derandomised, so every run checks the same examples.
- Tests that need an optional extra skip without it, with a reason that names it ("needs the
  'export' extra: pip install '.[export]'"), so that ``pip install ".[data,cli,test]" && python -m
  pytest`` runs the runtime's tests alone. Under CI (the ``CI`` environment variable set) such a
  skip is a failure for every extra that the README's test command installs: CI runs everything.
"""

from __future__ import annotations

import os
import re

import pytest
from hypothesis import settings

settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
settings.load_profile("ci")

# The extras that the README's test command (.ci/run) installs, directly or through [test].
CI_EXTRAS = frozenset({"data", "cli", "plots", "test", "export", "synth", "ray"})
_NEEDS_EXTRA = re.compile(r"needs the \[?'?([a-z]+)'?\]? extra|the \[([a-z]+)\] extra")


def missing_extra(reason: str) -> str | None:
    """The extra that a skip reason names as missing, or None."""
    m = _NEEDS_EXTRA.search(reason)
    return None if m is None else m.group(1) or m.group(2)


def _strict(report) -> None:
    """Under CI, turn a skip for a missing CI extra into a failure that says so."""
    if not (os.environ.get("CI") and report.skipped):
        return
    reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
    extra = missing_extra(reason)
    if extra in CI_EXTRAS:
        report.outcome = "failed"
        report.longrepr = f"CI is set but a test was skipped for the missing '{extra}' extra: {reason}"


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    _strict(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    _strict(outcome.get_result())
