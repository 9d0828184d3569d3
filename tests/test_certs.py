"""`agents certs make`: the CA and one certificate per role (common name = role), usable by
Zenoh's mutual TLS as they are."""

from __future__ import annotations

import json
import shutil
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from agents.apps.certs import CertsError, make, roles
from transport.session import free_tcp_port

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")

ROLES_4 = ["router", "hardware", "supervisor", "agent-1", "agent-2", "agent-3", "agent-4",
           "observer"]


def _x509(pem: Path, *args: str) -> str:
    return subprocess.run(["openssl", "x509", "-in", str(pem), "-noout", *args],
                          capture_output=True, text=True, check=True).stdout


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("certs") / "team"
    done = subprocess.run([sys.executable, "-m", "agents", "certs", "make", str(directory),
                           "--agents", "4", "--host", "127.0.0.1", "--host", "localhost"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return directory


def test_roles_are_the_contract_names() -> None:
    assert roles(4) == ROLES_4
    with pytest.raises(CertsError):
        roles(0)


def test_every_role_has_a_certificate_signed_by_the_ca_with_its_common_name(certs: Path
                                                                              ) -> None:
    assert (certs / "ca.pem").is_file()
    for role in ROLES_4:
        pem, key = certs / f"{role}.pem", certs / f"{role}.key"
        assert pem.is_file() and key.is_file(), role
        assert stat.S_IMODE(key.stat().st_mode) == 0o600, role
        verified = subprocess.run(["openssl", "verify", "-CAfile", str(certs / "ca.pem"),
                                   str(pem)], capture_output=True, text=True)
        assert verified.returncode == 0, verified.stdout + verified.stderr
        assert _x509(pem, "-subject", "-nameopt", "RFC2253").strip() == f"subject=CN={role}"
        # the key is the certificate's
        cert_pub = subprocess.run(["openssl", "x509", "-in", str(pem), "-noout", "-pubkey"],
                                  capture_output=True, text=True, check=True).stdout
        key_pub = subprocess.run(["openssl", "pkey", "-in", str(key), "-pubout"],
                                 capture_output=True, text=True, check=True).stdout
        assert cert_pub == key_pub, role
    router_ext = _x509(certs / "router.pem", "-ext", "subjectAltName")
    assert "IP Address:127.0.0.1" in router_ext and "DNS:localhost" in router_ext


def test_an_existing_set_is_kept_unless_forced(certs: Path, tmp_path: Path) -> None:
    before = (certs / "ca.pem").read_bytes()
    done = subprocess.run([sys.executable, "-m", "agents", "certs", "make", str(certs)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert done.stderr.strip().count("\n") == 0 and "--force" in done.stderr
    assert (certs / "ca.pem").read_bytes() == before
    other = tmp_path / "again"
    make(other, 1, ("localhost",))
    first = (other / "ca.pem").read_bytes()
    make(other, 1, ("localhost",), force=True)
    assert (other / "ca.pem").read_bytes() != first


def test_bad_input_is_one_line(tmp_path: Path) -> None:
    for args in (["--agents", "0"], ["--host", "not a host"], ["--days", "0"]):
        done = subprocess.run([sys.executable, "-m", "agents", "certs", "make",
                               str(tmp_path / "x"), *args], capture_output=True, text=True,
                              timeout=60)
        assert done.returncode == 2, args
        assert done.stderr.startswith("agents: error: ") and done.stderr.count("\n") == 1


def _tls(mode: str, certs: Path, role: str | None, **endpoints: list[str]) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    for what, eps in endpoints.items():
        config.insert_json5(f"{what}/endpoints", json.dumps(eps))
    tls: dict[str, object] = {"root_ca_certificate": str(certs / "ca.pem"), "enable_mtls": True}
    if role is not None:
        for side in ("listen", "connect"):
            tls[f"{side}_certificate"] = str(certs / f"{role}.pem")
            tls[f"{side}_private_key"] = str(certs / f"{role}.key")
    config.insert_json5("transport/link/tls", json.dumps(tls))
    return config


def test_zenoh_mutual_tls_accepts_them_and_names_the_peer_by_its_role(certs: Path) -> None:
    endpoint = f"tls/localhost:{free_tcp_port()}"
    seen: list[str] = []
    with zenoh.open(_tls("router", certs, "router", listen=[endpoint])) as router:
        listener = router.info.declare_link_events_listener(
            lambda ev: seen.append(str(ev.link.auth_identifier)))
        with zenoh.open(_tls("peer", certs, "agent-3", connect=[endpoint])) as peer:
            deadline = time.monotonic() + 10
            while not peer.info.routers_zid() and time.monotonic() < deadline:
                time.sleep(0.02)
            assert peer.info.routers_zid()
        assert "agent-3" in seen
        # Without a certificate the router refuses the link.
        with zenoh.open(_tls("peer", certs, None, connect=[endpoint])) as stranger:
            time.sleep(1.0)
            assert not stranger.info.routers_zid()
        listener.undeclare()
