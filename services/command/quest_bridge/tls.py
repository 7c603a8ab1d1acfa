"""The WebXR page's TLS certificate: self-signed, made on first run, kept in the bridge's state folder.

Quest Browser offers WebXR only in a secure context, so the page is served over HTTPS. A lab has no
public name for the robot PC, so the bridge makes its own certificate (an EC P-256 key, valid for
the machine's names and addresses, 825 days) the first time it starts and reuses it afterwards:
the browser asks once to accept it, and the SHA-256 fingerprint the bridge prints (and the page
shows) is what to compare against the one the browser's certificate details show.

Making a certificate needs ``cryptography`` (the ``webxr`` extra); loading one (made here, or a
lab's own from ``t2h certs`` or openssl) needs only the standard library.
"""
from __future__ import annotations

import datetime
import hashlib
import ipaddress
import os
import re
import socket
import ssl
from dataclasses import dataclass
from pathlib import Path

from t2h.services.runtime.state import atomic_write_bytes

VALID_DAYS = 825


@dataclass(frozen=True)
class TlsFiles:
    cert: Path
    key: Path
    fingerprint: str  # SHA-256 of the DER certificate, "AB:CD:..."
    created: bool


_PEM_CERT = re.compile(rb"-----BEGIN CERTIFICATE-----[A-Za-z0-9+/=\s]+-----END CERTIFICATE-----")


def fingerprint_sha256(cert_pem: bytes) -> str:
    """The (first) certificate's SHA-256 fingerprint as browsers show it (upper-case hex, colon-separated)."""
    m = _PEM_CERT.search(cert_pem)
    if m is None:
        raise ValueError("no PEM certificate in it")
    der = ssl.PEM_cert_to_DER_cert(m.group(0).decode("ascii"))
    return ":".join(f"{b:02X}" for b in hashlib.sha256(der).digest())


def machine_names() -> tuple[list[str], list[str]]:
    """(DNS names, IP addresses) this machine may be reached under (best effort, no traffic sent)."""
    dns = ["localhost"]
    host = socket.gethostname()
    if host and host not in dns:
        dns.append(host)
    ips = ["127.0.0.1", "::1"]
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("10.255.255.255", 1))  # picks the outgoing interface; a UDP connect sends nothing
            ips.append(s.getsockname()[0])
    except OSError:
        pass
    try:
        for info in socket.getaddrinfo(host, None, socket.AF_INET):
            ips.append(info[4][0])
    except OSError:
        pass
    return dns, list(dict.fromkeys(ips))


def create_self_signed(cert_path: Path, key_path: Path, common_name: str, dns: list[str], ips: list[str]) -> None:
    """A new key and a self-signed server certificate for those names (the key file is 0600)."""
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ModuleNotFoundError:
        raise RuntimeError("making the WebXR page's certificate needs the cryptography package: "
                           "pip install 't2h[webxr]' (or give quest_bridge.webxr.certificate/key files)") from None
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name[:64]),
                      x509.NameAttribute(NameOID.ORGANIZATION_NAME, "T2H (self-signed)")])
    alt = [x509.DNSName(d) for d in dns] + [x509.IPAddress(ipaddress.ip_address(i)) for i in ips]
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(days=1)).not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
            .add_extension(x509.SubjectAlternativeName(alt), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
            .sign(key, hashes.SHA256()))
    atomic_write_bytes(key_path, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                   serialization.NoEncryption()))
    os.chmod(key_path, 0o600)
    atomic_write_bytes(cert_path, cert.public_bytes(serialization.Encoding.PEM))


def load_or_create(cert_path: Path, key_path: Path, common_name: str) -> TlsFiles:
    """The certificate and key at these paths, made first if neither exists (one without the other
    is an error: a half-replaced pair is not silently overwritten)."""
    have_cert, have_key = cert_path.exists(), key_path.exists()
    created = False
    if have_cert != have_key:
        missing = key_path if have_cert else cert_path
        raise RuntimeError(f"{missing} is missing but its pair exists: restore it, or remove both to make new ones")
    if not have_cert:
        dns, ips = machine_names()
        create_self_signed(cert_path, key_path, common_name, dns, ips)
        created = True
    pem = cert_path.read_bytes()
    if len(pem) > 64 * 1024:
        raise RuntimeError(f"{cert_path} is over 64 KiB: not a certificate")
    try:
        fp = fingerprint_sha256(pem)
    except (ValueError, UnicodeDecodeError) as exc:
        raise RuntimeError(f"{cert_path} is not a PEM certificate: {exc}") from None
    return TlsFiles(cert_path, key_path, fp, created)


def server_context(files: TlsFiles) -> ssl.SSLContext:
    """TLS 1.2 or newer with the certificate loaded (a key that does not match fails here)."""
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        ctx.load_cert_chain(str(files.cert), str(files.key))
    except ssl.SSLError as exc:
        raise RuntimeError(f"cannot use {files.cert} with {files.key}: {exc}") from None
    return ctx
