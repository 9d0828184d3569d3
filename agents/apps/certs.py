"""`agents certs make DIR --agents N`: a private CA and one certificate per role.

Why: with ``--secure`` every Zenoh link is mutual TLS, and the router's access control grants
rights by the peer certificate's common name — so the common name *is* the role (``router``,
``hardware``, ``supervisor``, ``agent-1`` … ``agent-N``, ``observer``). A lab needs its own CA
for that (public CAs do not issue such names), and one command that makes the whole set.

Made with the ``openssl`` command line tool, which every Linux machine of the lab and the
ODROID have; it avoids a compiled Python dependency on the ODROID (armhf, no wheels).

Choices, and why:

- ECDSA P-256 keys: small, quick handshakes on the ODROID, supported by rustls (Zenoh's TLS).
- Every leaf certificate carries both ``serverAuth`` and ``clientAuth``: a process connecting
  to the router is a TLS client, but a peer may also accept connections from other peers.
- The router's certificate names the hosts it is reached by (``--host``, as DNS names or IP
  addresses in the subjectAltName): rustls checks the name a client connects to against them,
  not against the common name.
- ``ca.key`` is written next to ``ca.pem`` (mode 0600), so that a later run can add roles with
  the same CA; keep it on the machine that makes certificates, not on the robots.
- An existing directory's files are never overwritten unless ``--force`` is given: replacing a
  CA silently would lock out every machine that has the old one.
"""

from __future__ import annotations

import ipaddress
import logging
import os
import secrets
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

log = logging.getLogger(__name__)

CA_NAME = "rospo-agents CA"
DEFAULT_ROUTER_HOSTS = ("localhost", "127.0.0.1", "rospo-odroid.local")
DEFAULT_DAYS = 825


class CertsError(ValueError):
    """A problem making certificates, with a one-line message for the user."""


def roles(n_agents: int) -> list[str]:
    """The roles (= common names) of a team of ``n_agents``, in the order they are made."""
    if n_agents < 1:
        raise CertsError(f"--agents must be at least 1, got {n_agents}")
    return ["router", "hardware", "supervisor", *(f"agent-{i}" for i in
                                                   range(1, n_agents + 1)), "observer"]


def _openssl(*args: str) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise CertsError("the openssl command is not installed (apt install openssl)")
    done = subprocess.run([exe, *args], capture_output=True, text=True, timeout=60)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["failed"])[-1]
        raise CertsError(f"openssl {args[0]} failed: {last}")


def _san(hosts: Sequence[str]) -> str:
    parts = []
    for host in hosts:
        try:
            ipaddress.ip_address(host)
            parts.append(f"IP:{host}")
        except ValueError:
            if not host or any(c in host for c in " ,/:"):
                raise CertsError(f"--host {host!r} is neither a host name nor an IP address"
                                 ) from None
            parts.append(f"DNS:{host}")
    return ",".join(parts)


def _private(path: Path) -> None:
    os.chmod(path, 0o600)


def make(directory: Path, n_agents: int, router_hosts: Sequence[str] = DEFAULT_ROUTER_HOSTS,
         days: int = DEFAULT_DAYS, force: bool = False) -> list[Path]:
    """Write ``ca.pem`` (and ``ca.key``) and ``<role>.pem`` / ``<role>.key`` for every role into
    ``directory``; returns the paths written."""
    names = roles(n_agents)
    if days < 1:
        raise CertsError(f"--days must be at least 1, got {days}")
    san = _san(router_hosts) if router_hosts else ""
    if directory.exists() and not directory.is_dir():
        raise CertsError(f"{directory} exists and is not a directory")
    targets = [directory / "ca.pem", directory / "ca.key"] + [
        directory / f"{r}.{ext}" for r in names for ext in ("pem", "key")]
    existing = [p.name for p in targets if p.exists()]
    if existing and not force:
        raise CertsError(f"{directory} already has {', '.join(existing[:3])}"
                         f"{' ...' if len(existing) > 3 else ''}: give --force to replace them")
    directory.mkdir(parents=True, exist_ok=True)
    ca_pem, ca_key = directory / "ca.pem", directory / "ca.key"
    curve = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl("req", "-x509", *curve, "-keyout", str(ca_key), "-out", str(ca_pem),
             "-days", str(days), "-subj", f"/CN={CA_NAME}", "-sha256",
             "-addext", "basicConstraints=critical,CA:TRUE,pathlen:0",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    _private(ca_key)
    written = [ca_pem, ca_key]
    with tempfile.TemporaryDirectory(prefix="rospo-certs-") as tmp:
        for role in names:
            key, pem = directory / f"{role}.key", directory / f"{role}.pem"
            csr, ext = Path(tmp) / f"{role}.csr", Path(tmp) / f"{role}.ext"
            _openssl("req", "-new", *curve, "-keyout", str(key), "-out", str(csr),
                     "-subj", f"/CN={role}")
            _private(key)
            lines = ["basicConstraints=critical,CA:FALSE",
                     "keyUsage=critical,digitalSignature,keyEncipherment",
                     "extendedKeyUsage=serverAuth,clientAuth"]
            if role == "router" and san:
                lines.append(f"subjectAltName={san}")
            ext.write_text("\n".join(lines) + "\n")
            _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca_pem), "-CAkey", str(ca_key),
                     "-set_serial", f"0x{secrets.token_hex(16)}", "-days", str(days),
                     "-sha256", "-extfile", str(ext), "-out", str(pem))
            written += [pem, key]
    log.info("wrote %d files to %s", len(written), directory)
    return written
