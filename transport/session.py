"""Zenoh session set-up (DESIGN.md, "Zenoh (contract)").

Default deployment: the supervisor opens a **router** listening on ``tcp/127.0.0.1:7447``; every
other process opens a **peer** connecting to it. Multicast scouting is off unless a config file
(``--zenoh-config FILE``, JSON5) sets it; ``--connect EP`` (repeatable) adds endpoints.

Zenoh facts this module and its callers respect:

- close every session (use the returned session as a context manager), or the interpreter
  hangs at exit;
- never fork after opening a session (child processes are started with ``subprocess``, which
  execs at once);
- ``Config.insert_json5`` takes JSON5 *text*, hence the ``json.dumps`` around every value.

Problems a user can cause (unreadable or invalid config file, bad endpoint, port in use) raise
:class:`TransportError` with a one-line message.
"""

from __future__ import annotations

import json
import logging
import re
import socket
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

log = logging.getLogger(__name__)

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"

_LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]")


class TransportError(Exception):
    """A Zenoh configuration or session problem, with a one-line message for the user."""


def _one_line(exc: BaseException) -> str:
    # Zenoh's messages carry multi-line parser excerpts, Rust debug wrappers
    # (`Message { msg: "..." }`) and source locations (" at /root/.cargo/..."); what a user can
    # act on is the inner message, on one line.
    text = " ".join(str(exc).split())
    inner = re.search(r'msg: "(.*?)"(?:, location|\s*\})', text)
    if inner:
        text = inner.group(1)
    cut = text.find(" at /")
    if cut > 0:
        text = text[:cut]
    return text if len(text) <= 200 else text[:197] + "..."


def _insert(config: zenoh.Config, key: str, value: Any) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise TransportError(f"invalid Zenoh setting {key} = {value!r}: {_one_line(exc)}") from None


def _is_set(config: zenoh.Config, key: str) -> bool:
    """Whether ``key`` has a value of its own (Zenoh reports unset options as ``null``)."""
    try:
        return json.loads(config.get_json(key)) is not None
    except (zenoh.ZError, ValueError):
        return False


def load_config_file(path: str | Path) -> zenoh.Config:
    """Read a Zenoh JSON5 config file; :class:`TransportError` if unreadable or invalid."""
    p = Path(path)
    if not p.is_file():
        raise TransportError(f"Zenoh config file {str(p)!r} does not exist or is not a file")
    try:
        with p.open("rb") as f:
            f.read(1)
    except OSError as exc:
        raise TransportError(f"cannot read Zenoh config file {str(p)!r}: {exc.strerror}") from None
    try:
        return zenoh.Config.from_file(str(p))
    except zenoh.ZError as exc:
        raise TransportError(f"invalid Zenoh config file {str(p)!r}: {_one_line(exc)}") from None


def _base_config(config_file: str | Path | None) -> zenoh.Config:
    config = zenoh.Config() if config_file is None else load_config_file(config_file)
    if not _is_set(config, "scouting/multicast/enabled"):
        # Multicast scouting would join any other run on the LAN; the config file decides.
        _insert(config, "scouting/multicast/enabled", False)
    return config


def _endpoints(name: str, endpoints: Sequence[str]) -> list[str]:
    if isinstance(endpoints, str):
        # A bare string would be taken letter by letter.
        endpoints = [endpoints]
    out = list(endpoints)
    for ep in out:
        if not isinstance(ep, str) or "/" not in ep:
            raise TransportError(f"bad {name} endpoint {ep!r}: expected <protocol>/<address>")
    return out


def router_config(
    listen: Sequence[str] | None = None,
    connect: Sequence[str] = (),
    config_file: str | Path | None = None,
) -> zenoh.Config:
    """Configuration of the supervisor's router.

    ``listen`` defaults to ``[DEFAULT_ROUTER_ENDPOINT]`` without a config file, and to the file's
    endpoints with one. ``connect`` (e.g. other routers) is added when given.
    """
    config = _base_config(config_file)
    _insert(config, "mode", "router")
    if listen is not None:
        _insert(config, "listen/endpoints", _endpoints("listen", listen))
    elif config_file is None:
        _insert(config, "listen/endpoints", [DEFAULT_ROUTER_ENDPOINT])
    if connect:
        _insert(config, "connect/endpoints", _endpoints("connect", connect))
    if not _is_set(config, "scouting/delay"):
        # open() otherwise waits 500 ms for scouting replies that, without multicast, never come.
        _insert(config, "scouting/delay", 0)
    return config


def _all_loopback(endpoints: Sequence[str]) -> bool:
    return bool(endpoints) and all(
        ep.split("/", 1)[1].startswith(_LOOPBACK_HOSTS) for ep in endpoints if "/" in ep
    )


def peer_config(
    connect: Sequence[str] | None = None,
    config_file: str | Path | None = None,
    listen: Sequence[str] | None = None,
) -> zenoh.Config:
    """Configuration of an agent / hardware / CLI process.

    Without a config file: peer mode, connect to ``connect`` (default: the local router) and,
    when every endpoint is on this machine, listen on loopback only (peers of one machine then
    reach each other directly without opening a port to the network). With a config file the
    file's mode, listen and connect settings hold; a non-empty ``connect`` (``--connect``)
    replaces the file's connect endpoints and ``listen`` its listen endpoints.
    """
    config = _base_config(config_file)
    if connect is None:
        connect = [DEFAULT_ROUTER_ENDPOINT] if config_file is None else []
    connect = _endpoints("connect", connect)
    if not _is_set(config, "mode"):
        _insert(config, "mode", "peer")
    if connect:
        _insert(config, "connect/endpoints", connect)
    if listen is not None:
        _insert(config, "listen/endpoints", _endpoints("listen", listen))
    elif config_file is None and _all_loopback(connect):
        _insert(config, "listen/endpoints", ["tcp/127.0.0.1:0"])
    return config


def open_session(config: zenoh.Config) -> zenoh.Session:
    """Open a Zenoh session; use the result as a context manager so that it gets closed.

    Raises :class:`TransportError` when Zenoh refuses (e.g. a listen port already in use).
    """
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        message = _one_line(exc)
        if "Address already in use" in message:
            where = re.search(r"bound to (\S+?): ", message)
            message = f"{where.group(1) if where else 'a listen endpoint'} is already in use"
        raise TransportError(f"cannot open Zenoh session: {message}") from None
    log.debug("opened Zenoh session %s", session.zid())
    return session


def wait_for_router(session: zenoh.Session, timeout_s: float = 5.0, poll_s: float = 0.01) -> bool:
    """Block until ``session`` is connected to at least one router; False after ``timeout_s``.

    A peer's ``open()`` returns even if the router is not up yet (Zenoh keeps retrying), so a
    process that must not start without the router calls this first.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        if session.info.routers_zid():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (for tests and ad-hoc runs; racy by nature)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def tcp_endpoint(port: int, host: str = "127.0.0.1") -> str:
    """Zenoh endpoint text for a TCP ``host:port``."""
    return f"tcp/{host}:{port}"
