"""Helpers of the operations tests: a Zenoh router subprocess, configs derived from
docker/zenoh/*.json5, service subprocesses, test certificates.

Everything runs on 127.0.0.1 with free ports, multicast scouting off and explicit
endpoints.  Readiness is awaited on liveliness tokens or on a process's "ready" line,
never with sleeps.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import zenoh

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
ZCONF = DOCKER / "zenoh"
ENC = zenoh.Encoding("application/msgpack")

#: The example credentials of docker/zenoh/users.txt.
PASSWORDS = dict(line.split(":", 1) for line in (ZCONF / "users.txt").read_text().split())


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def derive_config(src: Path, dest: Path, overrides: dict[str, Any]) -> Path:
    """``src`` (a docker/zenoh json5 file) with ``overrides`` (config path -> value) applied,
    written to ``dest`` as JSON.  Loading through ``zenoh.Config`` validates both."""
    conf = zenoh.Config.from_file(str(src))
    for key, value in overrides.items():
        conf.insert_json5(key, json.dumps(value))
    dest.write_text(str(conf))
    zenoh.Config.from_file(str(dest))
    return dest


def client_overrides(endpoint: str, *, user: str | None = None) -> dict[str, Any]:
    """Endpoint (and credentials) for a client config; give up connecting after 5 s."""
    out: dict[str, Any] = {"connect/endpoints": [endpoint], "connect/timeout_ms": 5000}
    if user is not None:
        out["transport/auth/usrpwd/user"] = user
        out["transport/auth/usrpwd/password"] = PASSWORDS[user]
    return out


class Router:
    """``tests/ops/zrouter.py CONFIG`` as a subprocess (a stand-in for zenohd)."""

    def __init__(self, config: Path, log: Path) -> None:
        self._log = open(log, "wb")
        self.log_path = log
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).with_name("zrouter.py")), str(config)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log)
        assert self.proc.stdout is not None
        while True:  # zenoh's own log lines (RUST_LOG) may come first
            line = self.proc.stdout.readline().decode(errors="replace")
            if not line or line.startswith("ready"):
                break
            self._log.write(line.encode())
        if not line.startswith("ready"):
            self.proc.kill()
            self._log.flush()
            raise RuntimeError(f"router did not start: {log.read_text(errors='replace')}")
        self._drain = threading.Thread(target=self._copy, daemon=True)
        self._drain.start()

    def _copy(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                self._log.write(line)
            except ValueError:  # closed
                return

    def close(self) -> None:
        if self.proc.poll() is None:
            assert self.proc.stdin is not None
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()


class Tokens:
    """Service liveliness tokens seen by a session (subscriber with history)."""

    def __init__(self, session: zenoh.Session) -> None:
        self._cond = threading.Condition()
        self.alive: set[str] = set()
        self.seen: list[str] = []
        self._sub = session.liveliness().declare_subscriber("mu/service/*", self._on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        inst = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(inst)
                self.seen.append(inst)
            else:
                self.alive.discard(inst)
            self._cond.notify_all()

    def wait_new(self, known: int, timeout: float, proc: subprocess.Popen[bytes] | None = None) -> str:
        """The first token seen after the first ``known`` ones."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while len(self.seen) <= known:
                if proc is not None and proc.poll() is not None:
                    raise RuntimeError(f"service exited with {proc.returncode}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError("no service token")
                self._cond.wait(min(left, 0.5))
            return self.seen[known]

    def wait_gone(self, inst: str, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: inst not in self.alive, timeout)

    def close(self) -> None:
        self._sub.undeclare()


class Service:
    """``python -m mu_service`` as a subprocess with the given arguments."""

    def __init__(self, args: list[str], log: Path, env: dict[str, str] | None = None) -> None:
        self.args = [sys.executable, "-m", "mu_service", *args]
        self.log_path = log
        self._log = open(log, "ab")
        self.proc = subprocess.Popen(self.args, cwd=ROOT, stdout=self._log, stderr=subprocess.STDOUT,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1", **(env or {})))
        self.instance: str | None = None

    @property
    def pid(self) -> int:
        return self.proc.pid

    def wait_ready(self, tokens: Tokens, known: int, timeout: float = 90.0) -> str:
        try:
            self.instance = tokens.wait_new(known, timeout, self.proc)
        except Exception as exc:
            raise RuntimeError(f"{exc}:\n{self.output()}") from None
        return self.instance

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            rc = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        self._log.close()
        return rc


def ask(session: zenoh.Session, key: str, obj: Any = None, *, raw: bytes | None = None,
        timeout: float = 10.0) -> list[tuple[bool, dict[str, Any]]]:
    """Every reply of a query as (ok, decoded payload)."""
    payload = raw if raw is not None else (msgpack.packb(obj) if obj is not None else None)
    out = []
    for rep in session.get(key, payload=payload, encoding=ENC if payload is not None else None, timeout=timeout):
        sample = rep.ok if rep.ok is not None else rep.err
        out.append((rep.ok is not None, msgpack.unpackb(sample.payload.to_bytes(), strict_map_key=False)))
    return out


def rss_kib(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


# ------------------------------------------------------------ certificates
def make_ca(name: str) -> tuple[Any, Any]:
    """A self-signed CA: (private key, certificate)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=2))
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False),
                           critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def make_leaf(ca: tuple[Any, Any], name: str, *, server: bool) -> tuple[Any, Any]:
    """A certificate for ``name`` signed by ``ca`` (server: SAN localhost and 127.0.0.1)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    ca_key, ca_cert = ca
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    builder = (x509.CertificateBuilder()
               .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
               .issuer_name(ca_cert.subject).public_key(key.public_key())
               .serial_number(x509.random_serial_number())
               .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=1))
               .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
               .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                              critical=False)
               .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH if server
                                                     else ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False))
    if server:
        builder = builder.add_extension(x509.SubjectAlternativeName(
            [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
    else:
        builder = builder.add_extension(x509.SubjectAlternativeName([x509.DNSName(name)]), critical=False)
    return key, builder.sign(ca_key, hashes.SHA256())


def write_pem(directory: Path, stem: str, pair: tuple[Any, Any]) -> tuple[Path, Path]:
    """Write ``stem.pem`` (certificate) and ``stem-key.pem`` (PKCS#8 key); returns both paths."""
    from cryptography.hazmat.primitives import serialization

    key, cert = pair
    cert_path = directory / f"{stem}.pem"
    key_path = directory / f"{stem}-key.pem"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
    return cert_path, key_path
