"""`agents router`: a Zenoh router on its own, without zenohd.

Why: in a split run (the ODROID runs the hardware process, lab machines run agents) something
must route between hosts for the whole experiment, independent of which processes come and go.
zenohd is a separate Rust binary that is not on PyPI for every platform (armhf ODROIDs); the
zenoh-python wheel already contains a complete router, so opening a session in router mode and
keeping it open is all a router is.

The router is namespace-agnostic (it routes every key); ``--namespace`` matters only with
``--secure``: the access-control rules grant each role its keys under that namespace, and
nothing outside it.

It logs every peer that connects or leaves (with its certificate's common name under TLS), so a
lab operator can see from the router's log who joined, and runs until SIGINT/SIGTERM.
"""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

from transport.session import DEFAULT_SECURE_ENDPOINT, open_session, router_config, secure_router

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RouterOptions:
    listen: tuple[str, ...] = ()  # empty: the config file's endpoints (or the default)
    zenoh_config: Path | None = None
    connect: tuple[str, ...] = ()
    namespace: str = "rospo"
    secure: Path | None = None  # certificate directory of `agents certs make`


def build_config(opts: RouterOptions) -> Any:
    """The router's Zenoh configuration (TLS and access control with ``secure``)."""
    listen = list(opts.listen) or None
    if opts.secure is not None and listen is None and opts.zenoh_config is None:
        listen = [DEFAULT_SECURE_ENDPOINT]
    config = router_config(listen=listen, connect=opts.connect, config_file=opts.zenoh_config)
    if opts.secure is not None:
        secure_router(config, opts.secure, opts.namespace)
    return config


def _describe_link(link: Any) -> str:
    who = f" as {link.auth_identifier!r}" if getattr(link, "auth_identifier", None) else ""
    return f"{link.dst} (zid {link.zid}){who}"


def run_router(opts: RouterOptions, ready: threading.Event | None = None,
               stop: threading.Event | None = None) -> int:
    """Open the router and keep it open until SIGINT/SIGTERM (or ``stop`` is set).

    ``ready`` is set once the router listens (for callers running it in a thread); signal
    handlers are installed only from the main thread.
    """
    from agents.apps.console import err_console

    stop = stop or threading.Event()
    installed: list[tuple[int, Any]] = []
    if threading.current_thread() is threading.main_thread():
        def on_signal(signum: int, _frame: FrameType | None) -> None:
            log.info("router: %s, closing", signal.Signals(signum).name)
            stop.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            installed.append((sig, signal.signal(sig, on_signal)))
    config = build_config(opts)
    try:
        with open_session(config) as session:
            def on_link(event: Any) -> None:
                kind = str(event.kind).rsplit(".", 1)[-1].lower()
                verb = "joined" if kind == "put" else "left"
                log.info("router: link %s: %s", verb, _describe_link(event.link))

            listener = session.info.declare_link_events_listener(on_link)
            endpoints = _listen_endpoints(config)
            err_console.print(f"router {session.zid()} listening on {', '.join(endpoints)}"
                              + (" (mutual TLS, access control)" if opts.secure else "")
                              + "; Ctrl-C stops it")
            log.info("router %s listening on %s", session.zid(), endpoints)
            if ready is not None:
                ready.set()
            while not stop.wait(0.5):
                pass
            listener.undeclare()
    finally:
        for sig, previous in installed:
            signal.signal(sig, previous)
    err_console.print("router stopped")
    return 0


def _listen_endpoints(config: Any) -> Sequence[str]:
    import json

    try:
        value = json.loads(config.get_json("listen/endpoints"))
    except ValueError:
        return ["?"]
    if isinstance(value, dict):  # per-mode form {router: [...], peer: [...]}
        value = value.get("router", [])
    return [str(v) for v in value or []]
