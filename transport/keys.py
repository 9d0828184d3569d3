"""Zenoh key expressions of the rospo-agents contract (docs/design.md, "Zenoh (contract)").

Every key is built from a namespace ``NS`` (default ``rospo``) so that concurrent runs on one
network stay apart. Pure functions: strings in, strings (or a parsed tuple) out.

Keys (builder -> ``parse_key`` kind)::

    NS/rig/meas/<i>          meas_key(ns, i)         "meas"
    NS/rig/truth             truth_key(ns)           "truth"
    NS/rig/status            status_key(ns)          "status"
    NS/agent/<i>/share       share_key(ns, i)        "share"
    NS/agent/<i>/estimate    estimate_key(ns, i)     "estimate"
    NS/agent/<i>/command     command_key(ns, i)      "command"
    NS/agent/<i>/faults_ack  faults_ack_key(ns, i)   "faults_ack"
    NS/agent/<i>/desired     desired_key(ns, i)      "desired"
    NS/agent/<i>/load        load_key(ns, i)         "load"
    NS/ctl/faults            faults_key(ns)          "faults"
    NS/ctl/stop              stop_key(ns)            "stop"
    NS/alive/agent/<i>       alive_agent_key(ns, i)  "alive_agent"
    NS/alive/rig             alive_rig_key(ns)       "alive_rig"

The payload kinds (``meas`` ... ``stop``) are the message kinds of :mod:`transport.codec`;
the two liveliness kinds carry no payload.
"""

from __future__ import annotations

DEFAULT_NAMESPACE = "rospo"

# Characters Zenoh gives a meaning to inside a key expression (wildcards, verbatim chunks,
# selector parameters); a namespace containing one would silently match other runs' keys.
_FORBIDDEN_CHARS = frozenset("*$#?")

#: Kinds of key that carry a codec payload (the rest are liveliness tokens).
PAYLOAD_KINDS = frozenset(
    {"meas", "truth", "status", "share", "estimate", "command", "faults", "stop", "faults_ack",
     "desired", "load"}
)
LIVELINESS_KINDS = frozenset({"alive_agent", "alive_rig"})

_AGENT_LEAVES = frozenset({"share", "estimate", "command", "faults_ack", "desired", "load"})
_RIG_LEAVES = frozenset({"truth", "status"})
_CTL_LEAVES = frozenset({"faults", "stop"})


class KeyExprError(ValueError):
    """A namespace, agent id or key expression that does not fit the key contract."""


def validate_namespace(ns: str) -> str:
    """Return ``ns`` unchanged if it can prefix our keys, else raise :class:`KeyExprError`.

    A namespace is one or more ``/``-separated non-empty chunks without Zenoh's special
    characters ``* $ # ?``.
    """
    if not isinstance(ns, str) or not ns:
        raise KeyExprError("namespace must be a non-empty string")
    bad = sorted(_FORBIDDEN_CHARS.intersection(ns))
    if bad:
        raise KeyExprError(f"namespace {ns!r} contains forbidden character {bad[0]!r}")
    if any(not chunk for chunk in ns.split("/")):
        raise KeyExprError(f"namespace {ns!r} has an empty chunk (leading, trailing or '//')")
    if any(chunk != chunk.strip() for chunk in ns.split("/")):
        raise KeyExprError(f"namespace {ns!r} has a chunk with leading or trailing whitespace")
    return ns


def _agent_chunk(agent_id: int) -> str:
    # bool is an int subclass; `meas_key(ns, True)` is a bug, not agent 1.
    if type(agent_id) is not int or agent_id < 1:
        raise KeyExprError(f"agent id must be a positive integer, got {agent_id!r}")
    return str(agent_id)


def meas_key(ns: str, agent_id: int) -> str:
    """Measurement for agent ``agent_id`` published by the hardware process."""
    return f"{validate_namespace(ns)}/rig/meas/{_agent_chunk(agent_id)}"


def truth_key(ns: str) -> str:
    """Ground truth (sim) or mocap-derived load state (rig)."""
    return f"{validate_namespace(ns)}/rig/truth"


def status_key(ns: str) -> str:
    """Rig status: rotor speeds, servo angles, battery, armed/fault state."""
    return f"{validate_namespace(ns)}/rig/status"


def share_key(ns: str, agent_id: int) -> str:
    """What agent ``agent_id`` shares with its neighbours every tick."""
    return f"{validate_namespace(ns)}/agent/{_agent_chunk(agent_id)}/share"


def estimate_key(ns: str, agent_id: int) -> str:
    """Current estimates of agent ``agent_id``."""
    return f"{validate_namespace(ns)}/agent/{_agent_chunk(agent_id)}/estimate"


def command_key(ns: str, agent_id: int) -> str:
    """Force command of agent ``agent_id`` for its actuator (closed loop)."""
    return f"{validate_namespace(ns)}/agent/{_agent_chunk(agent_id)}/command"


def desired_key(ns: str, agent_id: int) -> str:
    """The motion agent ``agent_id``'s controller tracks, and its phase (closed loop)."""
    return f"{validate_namespace(ns)}/agent/{_agent_chunk(agent_id)}/desired"


def desired_wildcard(ns: str) -> str:
    """Every agent's desired motion."""
    return f"{validate_namespace(ns)}/agent/*/desired"


def load_key(ns: str, agent_id: int) -> str:
    """Agent ``agent_id`` saying it fell behind (the rig then sends larger batches)."""
    return f"{validate_namespace(ns)}/agent/{_agent_chunk(agent_id)}/load"


def load_wildcard(ns: str) -> str:
    """Every agent's load reports."""
    return f"{validate_namespace(ns)}/agent/*/load"


def faults_key(ns: str) -> str:
    """New fault settings, applied at once."""
    return f"{validate_namespace(ns)}/ctl/faults"


def faults_ack_key(ns: str, agent_id: int) -> str:
    """Agent ``agent_id``'s answer to a fault change (the rig time it took effect, or why not)."""
    return f"{validate_namespace(ns)}/agent/{_agent_chunk(agent_id)}/faults_ack"


def faults_ack_wildcard(ns: str) -> str:
    """Every agent's answers to fault changes."""
    return f"{validate_namespace(ns)}/agent/*/faults_ack"


def stop_key(ns: str) -> str:
    """Orderly stop request."""
    return f"{validate_namespace(ns)}/ctl/stop"


def alive_agent_key(ns: str, agent_id: int) -> str:
    """Liveliness token of agent process ``agent_id``."""
    return f"{validate_namespace(ns)}/alive/agent/{_agent_chunk(agent_id)}"


def alive_rig_key(ns: str) -> str:
    """Liveliness token of the hardware process."""
    return f"{validate_namespace(ns)}/alive/rig"


# --- wildcards -----------------------------------------------------------------------------------


def all_keys_wildcard(ns: str) -> str:
    """Every key of the namespace (what the recorder subscribes to)."""
    return f"{validate_namespace(ns)}/**"


def meas_wildcard(ns: str) -> str:
    """Measurements of every agent."""
    return f"{validate_namespace(ns)}/rig/meas/*"


def share_wildcard(ns: str) -> str:
    """Share messages of every agent (a monitor's view; agents subscribe per neighbour)."""
    return f"{validate_namespace(ns)}/agent/*/share"


def estimate_wildcard(ns: str) -> str:
    """Estimates of every agent."""
    return f"{validate_namespace(ns)}/agent/*/estimate"


def command_wildcard(ns: str) -> str:
    """Force commands of every agent."""
    return f"{validate_namespace(ns)}/agent/*/command"


def ctl_wildcard(ns: str) -> str:
    """Control messages (faults, stop)."""
    return f"{validate_namespace(ns)}/ctl/*"


def alive_wildcard(ns: str) -> str:
    """Every liveliness token of the namespace (agents and rig)."""
    return f"{validate_namespace(ns)}/alive/**"


def alive_agents_wildcard(ns: str) -> str:
    """Liveliness tokens of the agent processes."""
    return f"{validate_namespace(ns)}/alive/agent/*"


# --- parsing -------------------------------------------------------------------------------------


def _parse_agent_id(chunk: str, key: str) -> int:
    # Leading zeros and signs are refused so that id <-> key stays a bijection.
    if not chunk.isascii() or not chunk.isdigit() or chunk[0] == "0":
        raise KeyExprError(f"key {key!r}: {chunk!r} is not an agent id")
    return int(chunk)


def parse_key(ns: str, key: str) -> tuple[str, int | None]:
    """Split a concrete key of namespace ``ns`` into ``(kind, agent_id)``.

    ``agent_id`` is ``None`` for keys without one (truth, status, ctl, rig liveliness).
    Raises :class:`KeyExprError` for a key outside the namespace or not in the contract.
    """
    prefix = ns + "/"
    if not key.startswith(prefix):
        raise KeyExprError(f"key {key!r} is not in namespace {ns!r}")
    parts = key[len(prefix) :].split("/")
    n = len(parts)
    head = parts[0]
    if head == "rig":
        if n == 2 and parts[1] in _RIG_LEAVES:
            return parts[1], None
        if n == 3 and parts[1] == "meas":
            return "meas", _parse_agent_id(parts[2], key)
    elif head == "agent":
        if n == 3 and parts[2] in _AGENT_LEAVES:
            return parts[2], _parse_agent_id(parts[1], key)
    elif head == "ctl":
        if n == 2 and parts[1] in _CTL_LEAVES:
            return parts[1], None
    elif head == "alive":
        if n == 2 and parts[1] == "rig":
            return "alive_rig", None
        if n == 3 and parts[1] == "agent":
            return "alive_agent", _parse_agent_id(parts[2], key)
    raise KeyExprError(f"key {key!r} is not a rospo-agents key")
