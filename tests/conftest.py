"""Shared fixtures: repository paths and a known-good config."""

from __future__ import annotations

import tomllib
from collections.abc import Generator
from pathlib import Path
from typing import Any

import pytest

from swarmd.daemon.build import prepare_kernels


def pytest_sessionstart(session: pytest.Session) -> None:
    """Compile the numeric kernels (or load them from the disk cache) once per test process, as
    the daemon does before READY: a cold compile takes seconds, which must not fall inside a
    real-time test on a fresh clone."""
    prepare_kernels(100)  # > EXACT_MAX_N: the GAP heuristic's kernels too


CALL_FAILED = pytest.StashKey[bool]()
"""Set on a test item once its call phase has a report: whether the test body failed (fixtures
read it in teardown, which a test's exception never reaches)."""


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(
    item: pytest.Item, call: pytest.CallInfo[None]
) -> Generator[None, pytest.TestReport, pytest.TestReport]:
    report = yield
    if report.when == "call":
        item.stash[CALL_FAILED] = report.failed
    return report


REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared"


@pytest.fixture
def repo_root() -> Path:
    return REPO


@pytest.fixture
def circle4_path() -> Path:
    return REPO / "configs" / "circle4.toml"


@pytest.fixture
def circle4_data(circle4_path: Path) -> dict[str, Any]:
    return tomllib.loads(circle4_path.read_text())
