"""Fixtures shared by the telemetry tests: zenoh sessions and fake daemons, closed at teardown."""
from __future__ import annotations

import pytest
import zenoh

from telemetry_fixtures import FakeDaemon, session


@pytest.fixture
def zopen():
    """``zopen(*endpoints, **auth)`` opens a zenoh session on loopback; all are closed at teardown."""
    opened: list[zenoh.Session] = []

    def factory(*endpoints: str, **auth: str) -> zenoh.Session:
        opened.append(session(*endpoints, **auth))
        return opened[-1]

    yield factory
    for z in opened:
        z.close()


@pytest.fixture
def daemons():
    """A list to put started FakeDaemons in; each is killed at teardown."""
    started: list[FakeDaemon] = []
    yield started
    for d in started:
        d.kill()
