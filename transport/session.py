"""Zenoh session set-up (DESIGN.md, "Zenoh (contract)").

Default deployment: the supervisor opens a **router** listening on ``tcp/127.0.0.1:7447``; every
other process opens a **peer** connecting to it. Multicast scouting and shared memory are off
unless a config file (``--zenoh-config FILE``, JSON5) sets them; ``--connect EP`` (repeatable)
adds endpoints.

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
import os
import re
import socket
import tempfile
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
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
    if config_file is None or "shared_memory" not in Path(config_file).read_text(errors="replace"):
        # Zenoh moves messages of 3 kB or more through a 16 MB shared-memory pool it maps on
        # the first one: with ring:16's shares that was a page-faulting stall in every process
        # at once, 0.5 s into the run (p99 87 against 45 ms without); these messages are a few
        # kB, and a copy over loopback costs less. A config file that names it decides.
        _insert(config, "transport/shared_memory/enabled", False)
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


# -- split runs: processes of several machines joined to one router -------------------------------
#
# What the namespace tests found (docs/multi-host.md, "Why clients, not peers"): a process that
# joins from another machine must be a Zenoh *client* (peers open direct links whose full queues
# block the publisher when a host goes away), and every process and the router must give up on a
# full queue quickly: the project publishes with CongestionControl.BLOCK, and Zenoh's default
# `wait_before_close` of 5 s stalls the whole team for 5 s when one host goes away.

SPLIT_BLOCK_CLOSE_US = 500_000  # Zenoh's default: 5 000 000
SPLIT_CONNECT_TIMEOUT_MS = 15_000
_BLOCK_CLOSE_KEY = "transport/link/tx/queue/congestion_control/block/wait_before_close"


def split_run_defaults(config: zenoh.Config) -> zenoh.Config:
    """The settings a multi-host run needs, where the config file does not set them: a short
    ``wait_before_close`` and quick reconnection (every 0.25-1 s)."""
    if not _is_set(config, _BLOCK_CLOSE_KEY):
        _insert(config, _BLOCK_CLOSE_KEY, SPLIT_BLOCK_CLOSE_US)
    if not _is_set(config, "connect/retry"):
        _insert(config, "connect/retry", {"period_init_ms": 250, "period_max_ms": 1000,
                                          "period_increase_factor": 1.5})
    return config


def client_config(connect: Sequence[str], config_file: str | Path | None = None,
                  timeout_ms: int = SPLIT_CONNECT_TIMEOUT_MS) -> zenoh.Config:
    """A client of the router at ``connect`` (a process of a split run, `agents watch`): the
    file's other settings (lease...) kept, :func:`split_run_defaults` where it sets nothing,
    listening on nothing. ``open()`` waits up to ``timeout_ms`` for the router (unless the file
    says otherwise), then fails."""
    config = _base_config(config_file)
    _insert(config, "mode", "client")
    _insert(config, "connect/endpoints", _endpoints("connect", connect))
    _insert(config, "listen/endpoints", [])
    if not _is_set(config, "connect/timeout_ms"):
        _insert(config, "connect/timeout_ms", timeout_ms)
    return split_run_defaults(config)


def local_endpoint(listen: str) -> str:
    """The endpoint a process on the router's own machine connects to for a router listening on
    ``listen``: a wildcard address (``0.0.0.0``, ``[::]``) becomes the loopback address
    (``localhost`` for ``tls/``, the name the router's certificate carries)."""
    proto, _, address = listen.partition("/")
    host, sep, port = address.rpartition(":")
    if sep and host in ("0.0.0.0", "[::]", "::", ""):
        host = "localhost" if proto == "tls" else "127.0.0.1"
        return f"{proto}/{host}:{port}"
    return listen


ONE_IO_THREAD = "(rx: (handover: app), net: (handover: app), acc: (handover: app), " \
    "tx: (handover: app))"
"""Zenoh's runtimes (``ZENOH_RUNTIME``, read once per process when the first session opens) all
on its one application thread. By default it runs five — two receiving, one sending, one for the
network, one accepting — and a message woke three of them: at a few hundred messages a second
per process that was a tenth of a line4 run's CPU (README, "Live"), for no latency gained. An
environment that sets ``ZENOH_RUNTIME`` decides for itself."""


def open_session(config: zenoh.Config) -> zenoh.Session:
    """Open a Zenoh session; use the result as a context manager so that it gets closed.

    Raises :class:`TransportError` when Zenoh refuses (e.g. a listen port already in use).
    """
    # Before the process's first session, and inherited by the processes it starts.
    os.environ.setdefault("ZENOH_RUNTIME", ONE_IO_THREAD)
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


# -- secure runs: mutual TLS and access control by role --------------------------------------------
#
# Why these choices (deploy/README.md, "Secure runs"):
#
# - Every link is TLS with a certificate of the run's own CA (`agents certs make`), checked both
#   ways (mTLS); the certificate's common name is the role, and the router's access-control
#   rules grant rights by it. A process without a valid certificate cannot even connect.
# - A secured process is a Zenoh *client*: it listens on nothing and talks only to the router.
#   A peer would accept direct connections from other peers, and traffic on those never passes
#   the router's rules — a rule the router alone enforces would then be a hole.
# - Everyone enrolled may subscribe to (and receive) anything of the run's namespace; writes are
#   what is restricted: `hardware` puts `NS/rig/**` (and `NS/ctl/stop`: the rig is the clock and
#   ends the run at its duration), `agent-i` puts `NS/agent/<i>/**` and declares only its own
#   liveliness token, `supervisor` puts `NS/ctl/**`, `observer` writes nothing. Everything else
#   is denied (default deny).

DEFAULT_SECURE_ENDPOINT = "tls/localhost:7447"
SECURE_CONNECT_TIMEOUT_MS = 10_000

_READ_DECLARATIONS = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_DELIVERIES = ["put", "delete", "liveliness_token", "reply"]
_WRITES = ["put", "delete"]


def _role_files(directory: Path, role: str) -> tuple[Path, Path, Path]:
    d = Path(directory)
    files = (d / "ca.pem", d / f"{role}.pem", d / f"{role}.key")
    if not d.is_dir():
        raise TransportError(f"--secure {str(d)!r} is not a directory (make one with "
                             "`agents certs make DIR`)")
    for f in files:
        if not f.is_file():
            raise TransportError(f"--secure {str(d)!r} has no {f.name} (role {role!r}; "
                                 "`agents certs make DIR --agents N` writes it)")
    return files


def tls_settings(directory: str | Path, role: str) -> dict[str, Any]:
    """``transport/link/tls`` for ``role``: the CA, the role's certificate on both the listening
    and the connecting side, and client certificates required (mTLS)."""
    ca, cert, key = _role_files(Path(directory), role)
    return {"root_ca_certificate": str(ca), "enable_mtls": True,
            "listen_certificate": str(cert), "listen_private_key": str(key),
            "connect_certificate": str(cert), "connect_private_key": str(key),
            "verify_name_on_connect": True}


def _only_tls(name: str, endpoints: Sequence[str]) -> list[str]:
    out = _endpoints(name, endpoints)
    plain = [ep for ep in out if not ep.startswith("tls/")]
    if plain:
        raise TransportError(f"--secure needs tls/ {name} endpoints, got {plain[0]!r} "
                             f"(e.g. {DEFAULT_SECURE_ENDPOINT})")
    return out


def secure_client_config(directory: str | Path, role: str, connect: Sequence[str] | None = None,
                         config_file: str | Path | None = None,
                         timeout_ms: int = SECURE_CONNECT_TIMEOUT_MS) -> zenoh.Config:
    """A process's configuration in a secure run: a TLS client of the router as ``role``.

    ``connect`` defaults to the file's endpoints, else :data:`DEFAULT_SECURE_ENDPOINT`; every
    endpoint must be ``tls/``. The file's other settings (lease, retries...) are kept.
    """
    config = _base_config(config_file)
    if connect:
        endpoints = _only_tls("connect", connect)
    else:
        try:
            current = json.loads(config.get_json("connect/endpoints"))
        except (zenoh.ZError, ValueError):
            current = None
        if isinstance(current, dict):
            current = current.get("client") or []
        endpoints = _only_tls("connect", current or [DEFAULT_SECURE_ENDPOINT])
    _insert(config, "mode", "client")
    _insert(config, "connect/endpoints", endpoints)
    if not _is_set(config, "connect/timeout_ms"):
        # A client's open() fails at once when the router is not up yet; wait a while (a lab
        # machine started before the ODROID), not for ever (a one-shot command must end).
        _insert(config, "connect/timeout_ms", timeout_ms)
    _insert(config, "listen/endpoints", [])
    _insert(config, "transport/link/tls", tls_settings(directory, role))
    return config


def agent_roles(directory: str | Path) -> list[int]:
    """The agent ids that have a certificate in ``directory`` (``agent-<i>.pem``)."""
    ids = []
    for pem in Path(directory).glob("agent-*.pem"):
        chunk = pem.stem.split("-", 1)[1]
        if chunk.isdigit() and not chunk.startswith("0"):
            ids.append(int(chunk))
    return sorted(ids)


def access_control(namespace: str, agent_ids: Sequence[int]) -> dict[str, Any]:
    """Zenoh ``access_control`` settings for the router: rights by certificate common name.

    Flows are the router's: *ingress* is what a session sends to the router, *egress* what the
    router forwards to it.
    """
    ns = namespace
    everyone = ["router", "hardware", "supervisor", "observer",
                *(f"agent-{i}" for i in agent_ids)]
    rules: list[dict[str, Any]] = [
        {"id": "read", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": _READ_DECLARATIONS, "key_exprs": [f"{ns}/**"]},
        {"id": "receive", "permission": "allow", "flows": ["egress"],
         "messages": _DELIVERIES, "key_exprs": [f"{ns}/**"]},
        {"id": "rig-writes", "permission": "allow", "flows": ["ingress"], "messages": _WRITES,
         "key_exprs": [f"{ns}/rig/**", f"{ns}/ctl/stop"]},
        {"id": "rig-token", "permission": "allow", "flows": ["ingress"],
         "messages": ["liveliness_token"], "key_exprs": [f"{ns}/alive/rig"]},
        {"id": "ctl-writes", "permission": "allow", "flows": ["ingress"], "messages": _WRITES,
         "key_exprs": [f"{ns}/ctl/**"]},
    ]
    subjects: list[dict[str, Any]] = [
        {"id": "everyone", "cert_common_names": everyone},
        {"id": "hardware", "cert_common_names": ["hardware"]},
        {"id": "supervisor", "cert_common_names": ["supervisor"]},
    ]
    policies: list[dict[str, Any]] = [
        {"id": "everyone-reads", "rules": ["read", "receive"], "subjects": ["everyone"]},
        {"id": "hardware-writes", "rules": ["rig-writes", "rig-token"], "subjects": ["hardware"]},
        {"id": "supervisor-writes", "rules": ["ctl-writes"], "subjects": ["supervisor"]},
    ]
    for i in agent_ids:
        rules += [
            {"id": f"agent-{i}-writes", "permission": "allow", "flows": ["ingress"],
             "messages": _WRITES, "key_exprs": [f"{ns}/agent/{i}/**"]},
            {"id": f"agent-{i}-token", "permission": "allow", "flows": ["ingress"],
             "messages": ["liveliness_token"], "key_exprs": [f"{ns}/alive/agent/{i}"]},
        ]
        subjects.append({"id": f"agent-{i}", "cert_common_names": [f"agent-{i}"]})
        policies.append({"id": f"agent-{i}-writes", "rules": [f"agent-{i}-writes",
                                                             f"agent-{i}-token"],
                         "subjects": [f"agent-{i}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def secure_router(config: zenoh.Config, directory: str | Path, namespace: str) -> zenoh.Config:
    """Make a router configuration secure: TLS-only listeners with mTLS as ``router``, and the
    access control of :func:`access_control` for the agents that have certificates."""
    try:
        listen = json.loads(config.get_json("listen/endpoints"))
    except (zenoh.ZError, ValueError):
        listen = None
    if isinstance(listen, dict):
        listen = listen.get("router")
    _insert(config, "listen/endpoints", _only_tls("listen", listen or []))
    _insert(config, "transport/link/tls", tls_settings(directory, "router"))
    ids = agent_roles(directory)
    if not ids:
        raise TransportError(f"--secure {str(directory)!r} has no agent-<i>.pem certificates")
    _insert(config, "access_control", access_control(namespace, ids))
    return config


def write_config(config: zenoh.Config, path: str | Path) -> Path:
    """Write ``config`` as a complete JSON file that ``--zenoh-config`` reads back as is (how a
    secure configuration reaches a process that only takes a file)."""
    p = Path(path)
    p.write_text(str(config), encoding="utf-8")
    p.chmod(0o600)
    return p


@contextmanager
def secure_config_file(directory: str | Path | None, role: str, connect: Sequence[str] | None,
                       config_file: str | Path | None
                       ) -> Iterator[tuple[Path | None, tuple[str, ...]]]:
    """``(zenoh_config, connect)`` for a process that takes a config file and endpoints.

    Without ``directory``: both unchanged. With it: a temporary, complete configuration file of
    :func:`secure_client_config` (endpoints inside it, so ``connect`` comes back empty), removed
    on exit — the file holds paths to the key, not the key.
    """
    if directory is None:
        yield (Path(config_file) if config_file is not None else None, tuple(connect or ()))
        return
    config = secure_client_config(directory, role, connect, config_file)
    with tempfile.TemporaryDirectory(prefix="rospo-zenoh-") as tmp:
        yield write_config(config, Path(tmp) / f"{role}.json5"), ()
