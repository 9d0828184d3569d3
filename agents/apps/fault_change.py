"""`agents faults set` on the wire: send a fault change to a running experiment and collect every
agent's answer.

Who must answer is learnt from the agents' liveliness tokens and estimates (until no new agent
has shown up for `SETTLE_S`), not from a topology given on the command line. The change carries an id; until
every running agent has answered, it is sent again every `RESEND_S` (a first message can go out
before the routes to every subscriber exist), and an agent that has seen the id answers again
without applying it twice.
"""

from __future__ import annotations

import logging
import time
import uuid
from pathlib import Path
from typing import Any

from transport import codec, keys
from transport.bridge import Publisher
from transport.session import TransportError, open_session, peer_config

log = logging.getLogger(__name__)

RESEND_S = 0.25
SETTLE_S = 1.5  # no new liveliness token for this long: every running agent is known


def send_fault_change(spec: dict[str, Any], *, namespace: str, connect: list[str] | None,
                      zenoh_config: Path | None, timeout_s: float) -> dict[int, dict | None]:
    """Every running agent's answer (a decoded `faults_ack`, or None if none came within
    `timeout_s`). Raises TransportError when no agent is running."""
    change_id = uuid.uuid4().hex
    answers: dict[int, dict | None] = {}
    config = peer_config(connect=connect, config_file=zenoh_config)
    if zenoh_config is None:
        # A client of the router, not a peer: a new peer hears each agent only once it has a
        # direct link to it (measured: one agent of four missing for over half a second).
        config.insert_json5("mode", '"client"')
        config.insert_json5("listen/endpoints", "[]")
    with open_session(config) as session:
        acks = session.declare_subscriber(keys.faults_ack_wildcard(namespace))
        # A running agent has a token and publishes estimates; keep learning both while
        # waiting for the answers.
        tokens = session.liveliness().declare_subscriber(keys.alive_agents_wildcard(namespace),
                                                         history=True)
        estimates = session.declare_subscriber(keys.estimate_wildcard(namespace))
        pub = Publisher(session, keys.faults_key(namespace), "faults")
        started = time.monotonic()
        deadline = started + timeout_s
        last_new = started
        next_send = 0.0
        try:
            while time.monotonic() < deadline:
                now = time.monotonic()
                if _learn_agents(tokens, namespace, answers) | _learn_agents(
                        estimates, namespace, answers):
                    last_new = now
                settled = now - last_new >= SETTLE_S
                if answers and settled and all(a is not None for a in answers.values()):
                    break
                if answers and now >= next_send:
                    pub.put({"v": 1, "spec": spec, "id": change_id})
                    next_send = now + RESEND_S
                sample = acks.try_recv()
                if sample is None:
                    time.sleep(0.01)
                    continue
                _collect(sample, namespace, change_id, answers)
        finally:
            pub.close()
            acks.undeclare()
            tokens.undeclare()
            estimates.undeclare()
    if not answers:
        raise TransportError(f"no agent of namespace {namespace!r} is running "
                             f"(no liveliness token within {timeout_s:g} s)")
    return answers


def _learn_agents(samples: Any, namespace: str, answers: dict[int, dict | None]) -> bool:
    """Add the agents that sent the waiting samples (tokens, estimates); whether one was new."""
    new = False
    sample = samples.try_recv()
    while sample is not None:
        try:
            _kind, agent = keys.parse_key(namespace, str(sample.key_expr))
        except keys.KeyExprError:
            agent = None
        if agent is not None and agent not in answers:
            answers[agent] = None
            new = True
        sample = samples.try_recv()
    return new


def _collect(sample: Any, namespace: str, change_id: str,
             answers: dict[int, dict | None]) -> None:
    try:
        _kind, agent = keys.parse_key(namespace, str(sample.key_expr))
        ack = codec.decode("faults_ack", sample.payload.to_bytes())
    except (keys.KeyExprError, codec.MessageError) as exc:
        log.warning("ignored an answer on %s: %s", sample.key_expr, exc)
        return
    if ack.get("id") == change_id and agent in answers:
        answers[agent] = ack
