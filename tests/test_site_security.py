"""Secure by default, without a network: services are clients only, credentials come from a file,
``t2h certs`` makes certificates rustls accepts for each role, the router warns about plain TCP."""
from __future__ import annotations

import json
import stat
import subprocess
import sys

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from t2h.services.haptics.config import HapticsSettings
from t2h.services.runtime.config import ConfigError, ZenohConfig, load_settings
from t2h.services.runtime.service import read_password, zenoh_config
from t2h.services.tools import certs
from t2h.services.tools.router import RouterConfig, open_plain_endpoints, router_config

from .util import ROOT


@pytest.mark.parametrize("override", [
    'zenoh.mode="peer"', 'zenoh.mode="router"', 'zenoh.listen=["tcp/0.0.0.0:7447"]',
    'zenoh.options={mode = "\\"peer\\""}', 'zenoh.options={"listen/endpoints" = "[\\"tcp/0.0.0.0:0\\"]"}',
    'zenoh.options={"scouting/multicast/autoconnect" = "\\"peer\\""}',
    'zenoh.options={"transport/auth/usrpwd/password" = "\\"x\\""}',
    'zenoh.user="robot"',  # without a password file
])
def test_services_refuse_peer_mode_listeners_and_inline_passwords(override):
    with pytest.raises(ConfigError):
        load_settings(HapticsSettings, overrides=[override], env={})


def test_a_config_file_cannot_make_a_service_a_peer(tmp_path):
    f = tmp_path / "peer.json5"
    f.write_text('{mode: "peer", listen: {endpoints: ["tcp/127.0.0.1:0"]}}')
    conf = zenoh_config(ZenohConfig(config_file=str(f)))
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("listen/endpoints")) == []


def test_credentials_come_from_the_password_file(tmp_path):
    pw = tmp_path / "robot.password"
    pw.write_text("s3cret-token\n")
    conf = zenoh_config(ZenohConfig(user="robot", password_file=str(pw)))
    assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == "robot"
    assert json.loads(conf.get_json("transport/auth/usrpwd/password")) == "s3cret-token"
    # the settings themselves (logged at start, shown by --print-config) hold only the path
    s = load_settings(HapticsSettings, overrides=['zenoh.user="robot"', f'zenoh.password_file="{pw}"'], env={})
    assert "s3cret" not in s.model_dump_json()


@pytest.mark.parametrize("content", [b"", b"\n  \n", b"two\nlines\n", b"x" * 2000, b"\xff\xfe"])
def test_a_bad_password_file_is_refused(tmp_path, content):
    f = tmp_path / "pw"
    f.write_bytes(content)
    with pytest.raises(ValueError):
        read_password(str(f))
    with pytest.raises(ValueError, match="cannot read"):
        read_password(str(tmp_path / "missing"))


def test_router_config_and_plain_tcp_warning(tmp_path):
    pw = tmp_path / "operator.password"
    pw.write_text("pw\n")
    conf = router_config(RouterConfig(listen=["tcp/127.0.0.1:7447"], connect=["tls/robot:7448"],
                                      user="operator", password_file=str(pw)))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tls/robot:7448"]
    assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == "operator"
    assert open_plain_endpoints(["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:1", "tls/0.0.0.0:7448",
                                 "tcp/0.0.0.0:7447", "tcp/10.0.0.2:7447#iface=eth0"]) == [
        "tcp/0.0.0.0:7447", "tcp/10.0.0.2:7447#iface=eth0"]
    with pytest.raises(ValueError):
        RouterConfig(user="operator")  # without a password file


def _cert(path):
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_certs_makes_a_ca_and_one_identity_per_role(tmp_path):
    made = certs.make_all(tmp_path, ["localhost", "127.0.0.1", "robot.lab.example", "10.0.0.2"], days=30)
    assert {"ca.pem", "robot-site.pem", "operator.pem", "viewer.pem", "robot.password"} <= set(made)
    ca = _cert(tmp_path / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for stem, cn in (("robot-site", certs.ROBOT_SITE_CN), ("operator", certs.OPERATOR_CN),
                     ("viewer", certs.VIEWER_CN)):
        c = _cert(tmp_path / f"{stem}.pem")
        assert c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == cn
        assert c.issuer == ca.subject
        ca.public_key().verify(c.signature, c.tbs_certificate_bytes, ec.ECDSA(c.signature_hash_algorithm))
        assert not c.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        eku = c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert ExtendedKeyUsageOID.SERVER_AUTH in eku and ExtendedKeyUsageOID.CLIENT_AUTH in eku
    san = _cert(tmp_path / "robot-site.pem").extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "robot.lab.example" in san.get_values_for_type(x509.DNSName)
    assert "10.0.0.2" in [str(a) for a in san.get_values_for_type(x509.IPAddress)]
    # private files are the owner's only; the user lists match the password files
    for name in ("ca-key.pem", "robot-site-key.pem", "operator-key.pem", "robot.password", "robot-site-users.txt",
                 "operator-site-users.txt"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o600, name
    users = dict(line.split(":", 1) for line in (tmp_path / "robot-site-users.txt").read_text().split())
    assert set(users) == {"robot", "operator", "viewer"}
    assert users["operator"] == (tmp_path / "operator.password").read_text().strip()
    assert (tmp_path / "operator-site-users.txt").read_text() == f"operator:{users['operator']}\n"
    # a second run keeps what exists (a CA is not replaced under the sites' feet)
    before = (tmp_path / "ca.pem").read_bytes()
    assert certs.make_all(tmp_path, ["localhost"]) == []
    assert (tmp_path / "ca.pem").read_bytes() == before


def test_certs_cli(tmp_path):
    r = subprocess.run([sys.executable, "-m", "t2h", "certs", "--out", str(tmp_path / "c"), "--robot-host",
                        "robot.example.org"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "made ca.pem" in r.stdout and (tmp_path / "c" / "robot-site-key.pem").exists()
    bad = subprocess.run([sys.executable, "-m", "t2h", "certs", "--out", str(tmp_path / "d"), "--robot-host", "a b"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2


def test_a_router_with_tls_and_acl_starts_from_the_deploy_file(tmp_path):
    """The deploy file parses and its certificates load (the router refuses a file it cannot use)."""
    d = tmp_path / "certs"
    certs.make_all(d, ["localhost", "127.0.0.1"])
    cfg = tmp_path / "robot.json5"
    cfg.write_text((ROOT / "deploy" / "zenoh-robot.json5").read_text().replace("/etc/t2h/certs", str(d)))
    from .util import free_port

    session = zenoh.open(router_config(RouterConfig(listen=[f"tls/127.0.0.1:{free_port()}"],
                                                    config_file=str(cfg))))
    session.close()
