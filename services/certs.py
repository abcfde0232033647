"""A lab's certificates for Zenoh over TLS: one CA, then one key and certificate per service,
per operator and per observer (`qspm certs init DIR`).

The certificate's common name is the principal's name (`qspm-motor`, `operator-alice`,
...), which is what the router's access control matches (`cert_common_names`; docs/safety.md); the
router's certificate also names the hosts and addresses clients dial (subject alternative
names). Keys are ECDSA P-256, written with mode 0600; nothing is overwritten unless asked.
The directory also gets the router's access-control config for exactly these principals
(services/access.py), so a certificate and its rights are made together.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

from services.access import ACL_FILE, write_acl

SERVICES = ("encoder", "motor", "planner", "orchestrator", "recorder")
ROLE_OF_SERVICE = {
    "encoder": "encoder",
    "motor": "motor",
    "planner": "planner",
    "orchestrator": "orchestrator",
    "recorder": "recorder",
}


@dataclass(frozen=True)
class Principal:
    name: str  # the certificate's common name
    role: str  # a role of services/access.py
    server: bool = False


def principals(operators: list[str], observers: list[str]) -> list[Principal]:
    out = [Principal("qspm-router", "router", server=True)]
    out += [Principal(f"qspm-{s}", ROLE_OF_SERVICE[s]) for s in SERVICES]
    out += [Principal(f"operator-{n}", "operator") for n in operators]
    out += [Principal(f"observer-{n}", "observer") for n in observers]
    return out


def _write(path: Path, data: bytes, private: bool) -> None:
    """Written whole and, for a key, created 0600 (never readable by others, not even briefly)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)


def init(
    directory: Path, operators: list[str], observers: list[str], hosts: list[str], days: int = 825, force: bool = False
) -> dict:
    """Create the CA and every principal's key and certificate in `directory`."""
    everyone = principals(operators, observers)
    _check_names(everyone, operators + observers)
    directory.mkdir(parents=True, exist_ok=True)
    files = [directory / "ca.pem", directory / "ca-key.pem", directory / ACL_FILE]
    files += [directory / f"{p.name}{suffix}" for p in everyone for suffix in (".pem", "-key.pem")]
    existing = [str(f) for f in files if f.exists()]
    if existing and not force:
        raise FileExistsError(f"{len(existing)} files exist already (first: {existing[0]}); --force replaces them")

    signer = _Signer(days)
    _write(directory / "ca-key.pem", _key_bytes(signer.ca_key), private=True)
    _write(directory / "ca.pem", _cert_bytes(signer.ca), private=False)
    made = []
    for p in everyone:
        key, cert = signer.leaf(p, hosts)
        _write(directory / f"{p.name}-key.pem", _key_bytes(key), private=True)
        _write(directory / f"{p.name}.pem", _cert_bytes(cert), private=False)
        made.append(
            {
                "name": p.name,
                "role": p.role,
                "certificate": str(directory / f"{p.name}.pem"),
                "key": str(directory / f"{p.name}-key.pem"),
            }
        )
    members: dict[str, list[str]] = {}
    for p in everyone:
        members.setdefault(p.role, []).append(p.name)
    write_acl(directory / ACL_FILE, members)
    return {
        "ok": True,
        "ca": str(directory / "ca.pem"),
        "access_control": str(directory / ACL_FILE),
        "ca_key": str(directory / "ca-key.pem"),
        "principals": made,
        "router_names": hosts,
        "valid_days": days,
    }


def _check_names(everyone: list[Principal], given: list[str]) -> None:
    """Names become common names the access control matches: unique, and nothing to escape."""
    names = [p.name for p in everyone]
    if len(set(names)) != len(names):
        raise ValueError("operator and observer names must be unique")
    for n in given:
        if not n or not all(c.isalnum() or c in "-_." for c in n):
            raise ValueError(f"a name is letters, digits, '-', '_' or '.', got {n!r}")


def _key_bytes(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _cert_bytes(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


class _Signer:
    """The lab CA (made on construction) and the leaf certificates it signs, all valid `days`."""

    def __init__(self, days: int) -> None:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import NameOID

        self.days = days
        self.now = dt.datetime.now(dt.UTC)
        self.ca_key = ec.generate_private_key(ec.SECP256R1())
        self.ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "qspm lab CA")])
        usage = x509.KeyUsage(
            digital_signature=True,
            key_cert_sign=True,
            crl_sign=True,
            content_commitment=False,
            key_encipherment=False,
            data_encipherment=False,
            key_agreement=False,
            encipher_only=False,
            decipher_only=False,
        )
        self.ca = (
            self._builder(self.ca_name, self.ca_key.public_key())
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(usage, critical=True)
            .sign(self.ca_key, hashes.SHA256())
        )

    def _builder(self, subject, public_key):
        from cryptography import x509

        return (
            x509.CertificateBuilder()
            .subject_name(subject)
            .issuer_name(self.ca_name)
            .public_key(public_key)
            .serial_number(x509.random_serial_number())
            .not_valid_before(self.now - dt.timedelta(minutes=5))
            .not_valid_after(self.now + dt.timedelta(days=self.days))
        )

    def leaf(self, p: Principal, hosts: list[str]):
        """A fresh key and its certificate for `p`; a server's also names the hosts clients dial."""
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

        key = ec.generate_private_key(ec.SECP256R1())
        usage = [ExtendedKeyUsageOID.CLIENT_AUTH] + ([ExtendedKeyUsageOID.SERVER_AUTH] if p.server else [])
        b = (
            self._builder(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, p.name)]), key.public_key())
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
        )
        if p.server:  # the names and addresses clients dial (a router in a container: its service name too)
            b = b.add_extension(x509.SubjectAlternativeName([_general_name(h) for h in hosts]), critical=False)
        return key, b.sign(self.ca_key, hashes.SHA256())


def _general_name(host: str):
    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)
