"""Fixtures the brain's in-process tests share."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import zenoh


@pytest.fixture
def lone_session() -> Iterator[zenoh.Session]:
    """A zenoh peer that neither listens nor scouts: the brain's publishers need a session, no peer."""
    config = zenoh.Config.from_json5('{mode: "peer", listen: {endpoints: []}, scouting: {multicast: {enabled: false}}}')
    session = zenoh.open(config)
    yield session
    session.close()
