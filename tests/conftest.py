"""Fixtures shared by the test modules that talk to a real Zenoh router."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest
import zenoh

from transport.session import (
    free_tcp_port,
    open_session,
    peer_config,
    router_config,
    tcp_endpoint,
    wait_for_router,
)

ROUTER_WAIT_S = 15.0  # generous: only reached when something is broken


@pytest.fixture(scope="module")
def router_endpoint() -> Iterator[str]:
    """A Zenoh router on a free loopback port, for the module's tests."""
    endpoint = tcp_endpoint(free_tcp_port())
    with open_session(router_config([endpoint])):
        yield endpoint


@pytest.fixture
def open_peer(router_endpoint: str) -> Iterator[Callable[[], zenoh.Session]]:
    """Opens peers connected to the module's router (each waits until it sees the router);
    all are closed after the test."""
    sessions: list[zenoh.Session] = []

    def _open() -> zenoh.Session:
        session = open_session(peer_config([router_endpoint]))
        sessions.append(session)
        assert wait_for_router(session, ROUTER_WAIT_S)
        return session

    yield _open
    for session in sessions:
        session.close()
