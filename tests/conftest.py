"""Fixtures shared by the test modules that talk to a real Zenoh router."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from transport.session import free_tcp_port, open_session, router_config, tcp_endpoint


@pytest.fixture(scope="module")
def router_endpoint() -> Iterator[str]:
    """A Zenoh router on a free loopback port, for the module's tests."""
    endpoint = tcp_endpoint(free_tcp_port())
    with open_session(router_config([endpoint])):
        yield endpoint
