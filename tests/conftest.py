"""Shared fixtures: the shared G-code corpus (beside the repository as ``../shared``) and rs274.

Tests that read the corpus skip when it is absent; tests that need LinuxCNC's ``rs274`` skip only
when the executable is truly missing from PATH.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DIR = REPO / ".." / "shared"
CORPUS_DIR = SHARED_DIR / "gcode-corpus"

# The tests import their helpers (rs274ref) as plain modules.
if str(Path(__file__).resolve().parent) not in sys.path:
    sys.path.insert(0, str(Path(__file__).resolve().parent))


@pytest.fixture(scope="session")
def corpus_dir() -> Path:
    """The shared G-code corpus folder; skips the test when it is absent."""
    if not CORPUS_DIR.is_dir():
        pytest.skip("shared G-code corpus ../shared/gcode-corpus is absent")
    return CORPUS_DIR


@pytest.fixture(scope="session")
def rs274() -> str:
    """Path of LinuxCNC's standalone interpreter; skips the test when it is not installed."""
    path = shutil.which("rs274")
    if path is None:
        pytest.skip("LinuxCNC rs274 is not installed (apt-get install linuxcnc-uspace)")
    return path


def pytest_terminal_summary(terminalreporter, exitstatus, config) -> None:  # noqa: ARG001
    """Print the rs274 differential table when the differential tests ran."""
    outcomes = config.stash.get(OUTCOMES_KEY, None)
    if not outcomes:
        return
    import rs274ref

    terminalreporter.section("rs274 differential")
    terminalreporter.write(rs274ref.markdown_table(sorted(outcomes, key=lambda o: o.case)))


OUTCOMES_KEY = pytest.StashKey[list]()


@pytest.fixture(scope="session")
def rs274_outcomes(request) -> list:
    """Session-wide list the differential tests append their outcomes to (for the summary table)."""
    return request.config.stash.setdefault(OUTCOMES_KEY, [])
