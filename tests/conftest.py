"""The autopilot SITLs, booted as soon as the tests that fly them are collected (the markers
are registered in pyproject.toml)."""

from __future__ import annotations

import autopilots

# the test modules that fly each autopilot SITL (tests/autopilots.py)
_MODULES = {"test_ardupilot.py": "ardupilot", "test_px4.py": "px4"}


def pytest_collection_finish(session):
    """Boot the SITLs the selected autopilot tests fly now: in one plain `pytest` run their
    30-45 s boots overlap the tests before theirs (`make test` runs one session per SITL)."""
    if session.config.option.collectonly:
        return
    wanted = {
        _MODULES.get(item.path.name)
        for item in session.items
        if item.get_closest_marker("autopilot") is not None
    }
    for name in sorted(wanted - {None}):
        autopilots.start_early(name)


def pytest_sessionfinish(session):
    autopilots.stop_all()
