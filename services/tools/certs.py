"""``t2h certs``: the certificates and passwords a two-site lab needs (a CA, each site's identity).

Made with pyca/cryptography (not the openssl command): the same code on Linux, macOS and Windows,
no dependence on which openssl/LibreSSL version is installed or how it parses ``-addext``, and
every extension rustls (Zenoh's TLS) checks is set explicitly: basic constraints, key usage,
extended key usage, subject alternative names. Keys are ECDSA P-256, private files mode 0600.

What it writes into ``--out`` (existing files are kept, so re-running adds only what is missing;
the CA key is needed only to issue, keep it off both sites):

============================  ==========================================  ======================
file                          what                                        goes to
============================  ==========================================  ======================
ca.pem                        the lab CA (trust anchor of every link)     both sites
ca-key.pem                    its private key                             offline
robot-site.pem / -key.pem     the robot site router (CN t2h-robot-site,   robot site
                              SAN = --robot-host names and addresses)
operator.pem / -key.pem       the operator (CN t2h-operator)              operator site
viewer.pem / -key.pem         a read-only client (CN t2h-viewer)          whoever only watches
robot.password                robot-site services' password (user robot)  robot site
operator.password             the operator's password (user operator)     both sites
viewer.password               the viewer's password (user viewer)         the viewer
robot-site-users.txt          the robot router's user:password list       robot site
operator-site-users.txt       the operator router's user:password list    operator site
============================  ==========================================  ======================

The common names and user names are the identities deploy/zenoh-robot.json5 and
deploy/zenoh-operator.json5 grant rights to (docs/deployment.md).
"""
from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
import secrets
import sys
from dataclasses import dataclass
from pathlib import Path

#: Identity -> (certificate common name, user name). The ACL files name these exact strings.
ROBOT_SITE_CN, OPERATOR_CN, VIEWER_CN = "t2h-robot-site", "t2h-operator", "t2h-viewer"
USERS = ("robot", "operator", "viewer")
DEFAULT_DAYS = 825  # the longest validity common TLS stacks accept for a leaf certificate


@dataclass(frozen=True)
class Leaf:
    """One certificate to issue: file stem, common name, alternative names, server use."""

    stem: str
    cn: str
    sans: tuple[str, ...]
    server: bool


def _crypto():
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:
        raise SystemExit("t2h certs needs the 'cryptography' package: pip install 't2h[certs]'") from None
    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _write(path: Path, data: bytes, private: bool) -> None:
    # Created with the final mode: a private key is never readable by others, even for a moment.
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC
    fd = os.open(path, flags, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600 if private else 0o644)


def _san(name: str):
    x509 = _crypto()[0]
    try:
        return x509.IPAddress(ipaddress.ip_address(name))
    except ValueError:
        return x509.DNSName(name)


def _new_key():
    ec = _crypto()[3]
    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key) -> bytes:
    serialization = _crypto()[2]
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def make_ca(out: Path, days: int) -> None:
    x509, hashes, serialization, _, _, NameOID = _crypto()
    key = _new_key()
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "t2h-lab-ca")])
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    _write(out / "ca-key.pem", _key_pem(key), private=True)
    _write(out / "ca.pem", cert.public_bytes(serialization.Encoding.PEM), private=False)


def issue(out: Path, leaf: Leaf, days: int, ca_dir: Path | None = None) -> None:
    """Sign ``leaf`` with the CA in ``ca_dir`` (default ``out``): ``<stem>.pem`` and ``<stem>-key.pem``."""
    x509, hashes, serialization, _, EKU, NameOID = _crypto()
    ca_dir = ca_dir or out
    ca_cert = x509.load_pem_x509_certificate((ca_dir / "ca.pem").read_bytes())
    ca_key = serialization.load_pem_private_key((ca_dir / "ca-key.pem").read_bytes(), password=None)
    key = _new_key()
    now = dt.datetime.now(dt.timezone.utc)
    # Both uses on every leaf: a router is a TLS server towards its clients and a TLS client when it
    # dials the other site; rustls rejects a certificate whose extended key usage lacks the one in use.
    usages = [EKU.SERVER_AUTH, EKU.CLIENT_AUTH]
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, leaf.cn)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=True, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
            .add_extension(x509.SubjectAlternativeName([_san(s) for s in leaf.sans]), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    _write(out / f"{leaf.stem}-key.pem", _key_pem(key), private=True)
    _write(out / f"{leaf.stem}.pem", cert.public_bytes(serialization.Encoding.PEM), private=False)


def leaves(robot_hosts: list[str]) -> list[Leaf]:
    return [Leaf("robot-site", ROBOT_SITE_CN, tuple(robot_hosts), server=True),
            Leaf("operator", OPERATOR_CN, (OPERATOR_CN,), server=False),
            Leaf("viewer", VIEWER_CN, (VIEWER_CN,), server=False)]


def make_all(out: Path, robot_hosts: list[str], days: int = DEFAULT_DAYS) -> list[str]:
    """Everything in the module docstring's table that is not in ``out`` yet; returns what was made."""
    out.mkdir(parents=True, exist_ok=True)
    made: list[str] = []
    if not (out / "ca.pem").exists():
        make_ca(out, days)
        made += ["ca.pem", "ca-key.pem"]
    for leaf in leaves(robot_hosts):
        if not (out / f"{leaf.stem}.pem").exists():
            if not (out / "ca-key.pem").exists():
                raise SystemExit(f"t2h certs: {leaf.stem}.pem is missing and ca-key.pem is not in {out}")
            issue(out, leaf, days)
            made += [f"{leaf.stem}.pem", f"{leaf.stem}-key.pem"]
    for user in USERS:
        p = out / f"{user}.password"
        if not p.exists():
            _write(p, (secrets.token_urlsafe(24) + "\n").encode(), private=True)
            made.append(p.name)
    pw = {u: (out / f"{u}.password").read_text().strip() for u in USERS}
    # The user lists are derived from the password files every time, so they always agree with them.
    _write(out / "robot-site-users.txt", "".join(f"{u}:{pw[u]}\n" for u in USERS).encode(), private=True)
    _write(out / "operator-site-users.txt", f"operator:{pw['operator']}\n".encode(), private=True)
    return made


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="t2h certs", description=__doc__.split("\n\n")[0],
                                epilog="Files and where each goes: docs/deployment.md.")
    p.add_argument("--out", type=Path, default=Path("deploy/certs"), help="folder to write into (default deploy/certs)")
    p.add_argument("--robot-host", action="append", default=[], metavar="NAME_OR_IP",
                   help="a DNS name or IP address the operator site dials to reach the robot site's router "
                        "(repeatable; localhost and 127.0.0.1 are always included)")
    p.add_argument("--days", type=int, default=DEFAULT_DAYS, help="validity of new certificates [days]")
    args = p.parse_args(argv)
    if not 1 <= args.days <= 3650:
        p.error("--days must be within 1..3650")
    hosts = list(dict.fromkeys(["localhost", "127.0.0.1", *args.robot_host]))
    for h in hosts:
        if not h or any(c.isspace() for c in h) or len(h) > 253:
            p.error(f"--robot-host {h!r} is not a host name or address")
    made = make_all(args.out, hosts, args.days)
    print(f"{args.out}: " + (f"made {', '.join(made)}" if made else "nothing missing") + " (user lists refreshed)")
    if "robot-site.pem" not in made and args.robot_host:
        print("note: robot-site.pem already existed; delete it (and re-run) to change its host names", file=sys.stderr)
    return 0
