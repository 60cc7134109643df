"""Shared fixtures: paths of the repository and its missions, and a writer of small mission files."""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MISSIONS_DIR = REPO / "missions"
SHIPPED_MISSIONS = sorted(MISSIONS_DIR.glob("*.yaml"))
BROKEN_DIR = Path(__file__).parent / "data" / "broken"
DUALTRACK = Path(sys.executable).parent / "dualtrack"  # the installed console script


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "slow: a slow integration test (minutes: a fresh install, a whole flight); `make test` runs it"
    )


@pytest.fixture
def write_mission(tmp_path):
    """Write mission YAML text (dedented) to a file in tmp_path and return its path."""

    def write(text: str, name: str = "mission.yaml") -> Path:
        path = tmp_path / name
        path.write_text(textwrap.dedent(text).lstrip(), encoding="utf-8")
        return path

    return write


def mission_text(
    obstacles: str = "[]", points: str = "[[0, 0, -2], [10, 0, -2]]", kind: str = "polyline", extra: str = ""
) -> str:
    """A valid mission (straight line north at 2 m) with the given obstacles block."""
    return (
        "name: test\nframe: NED\nstart: [0, 0, -2]\n"
        f"reference: {{kind: {kind}, points: {points}, speed_mps: 1.0}}\n"
        "goal_radius_m: 0.3\ntimeout_s: 120\n"
        f"obstacles: {obstacles}\n{extra}"
    )


@pytest.fixture
def cleanup():
    """Things a test started (a SITL, a flight process, a socket, a gate): closed or stopped afterwards, the
    last first, whatever the test's outcome."""
    things: list = []
    yield things
    for thing in reversed(things):
        (thing.close if hasattr(thing, "close") else thing.stop)()
