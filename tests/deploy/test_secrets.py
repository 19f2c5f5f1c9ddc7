"""`jitfleet secrets`: the files it writes, their modes, and that Zenoh loads them as they are."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
from pathlib import Path

import zenoh

from deploy.secrets import make_secrets, tls_endpoint
from shared.bus.errors import BusError
from shared.bus.session import client_config, load_fragment, router_config

ROOT = Path(__file__).resolve().parents[2]


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def test_secrets_files_modes_and_dictionary(tmp_path):
    sec = make_secrets(tmp_path / "s", "t", ["r1", "r2"], "tcp/127.0.0.1:7447")
    d = sec.dir
    assert sec.users == ["coordinator", "world", "operator", "viewer", "r1", "r2"]
    lines = (d / "credentials.txt").read_text().splitlines()
    assert [ln.split(":")[0] for ln in lines] == sec.users
    assert all(len(ln.split(":", 1)[1]) >= 24 for ln in lines)
    assert _mode(d / "credentials.txt") == 0o600 and _mode(d) == 0o700
    for u in sec.users:
        assert _mode(sec.auth(u)) == 0o600
        frag = json.loads("\n".join(sec.auth(u).read_text().splitlines()[1:]))
        assert frag["transport"]["auth"]["usrpwd"]["user"] == u
    again = make_secrets(tmp_path / "s", "t", ["r1", "r2"], "tcp/127.0.0.1:7447")
    assert (again.dir / "credentials.txt").read_text() != "\n".join(lines) + "\n"  # fresh passwords each time


def test_fragments_load_with_zenoh_from_file_and_paths_resolve_against_their_directory(tmp_path):
    sec = make_secrets(tmp_path / "s", "t", ["r1"], "tcp/127.0.0.1:7447", tls=True, hosts=("10.213.0.1",))
    assert sec.endpoint == "tls/127.0.0.1:7447"
    zenoh.Config.from_file(str(sec.auth("r1")))  # as it is
    c = load_fragment(sec.auth("r1"))
    assert json.loads(c.get_json("transport/link/tls/root_ca_certificate")) == str(sec.dir / "ca.pem")
    r = router_config(None, str(sec.router_config))
    assert json.loads(r.get_json("listen/endpoints")) == ["tls/127.0.0.1:7447"]
    assert json.loads(r.get_json("transport/auth/usrpwd/dictionary_file")) == str(sec.dir / "credentials.txt")
    c2 = client_config("tls/127.0.0.1:7000", auth=str(sec.auth("r1")))
    assert json.loads(c2.get_json("connect/endpoints")) == ["tls/127.0.0.1:7000"]
    for name in ("ca.pem", "router.pem", "r1.pem"):
        assert _mode(sec.dir / name) == 0o644
    for name in ("router-key.pem", "r1-key.pem"):
        assert _mode(sec.dir / name) == 0o600
    assert not (sec.dir / "ca-key.pem").exists()


def test_certificates_name_the_user_and_the_router_hosts(tmp_path):
    from cryptography import x509

    sec = make_secrets(tmp_path / "s", "t", ["r1"], "tcp/10.213.0.1:7447", tls=True)
    cert = x509.load_pem_x509_certificate((sec.dir / "r1.pem").read_bytes())
    assert cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value == "r1"
    router = x509.load_pem_x509_certificate((sec.dir / "router.pem").read_bytes())
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "10.213.0.1" in [str(ip) for ip in san.get_values_for_type(x509.IPAddress)]
    ca = x509.load_pem_x509_certificate((sec.dir / "ca.pem").read_bytes())
    cert.verify_directly_issued_by(ca)


def test_with_tls_the_routers_log_in_to_each_other_with_their_own_certificate_and_password(tmp_path):
    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID

    sec = make_secrets(tmp_path / "s", "t", ["r1"], "tcp/127.0.0.1:7447", tls=True)
    creds = dict(ln.split(":", 1) for ln in (sec.dir / "credentials.txt").read_text().splitlines())
    r = router_config(None, str(sec.router_config), connect=["tls/10.0.0.1:7447"])
    assert json.loads(r.get_json("transport/auth/usrpwd/user")) == "router"
    assert json.loads(r.get_json("transport/auth/usrpwd/password")) == creds["router"]
    assert json.loads(r.get_json("transport/link/tls/connect_certificate")) == str(sec.dir / "router.pem")
    assert json.loads(r.get_json("connect/endpoints")) == ["tls/10.0.0.1:7447"]
    cert = x509.load_pem_x509_certificate((sec.dir / "router.pem").read_bytes())
    usage = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert set(usage) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
    assert "router" not in sec.users  # not a client: its file is the router's config (a robot may not be called so)


def test_a_secured_router_without_tls_or_to_a_plain_endpoint_refuses_to_link_and_says_why(tmp_path):
    plain = make_secrets(tmp_path / "p", "t", ["r1"], "tcp/127.0.0.1:7447")
    for connect, why in ((["tcp/10.0.0.1:7447"], "proves who it is to another only by its certificate"),):
        try:
            router_config(None, str(plain.router_config), connect=connect)
        except BusError as e:
            assert why in str(e) and "jitfleet secrets --tls" in str(e) and "\n" not in str(e)
        else:
            raise AssertionError("a secured router without TLS must not link")
    router_config(None, str(plain.router_config))  # without --connect it runs as before
    tls = make_secrets(tmp_path / "t", "t", ["r1"], "tcp/127.0.0.1:7447", tls=True)
    try:
        router_config(None, str(tls.router_config), connect=["tcp/10.0.0.1:7447"])
    except BusError as e:
        assert "--connect to tls/HOST:PORT, not tcp/10.0.0.1:7447" in str(e)
    else:
        raise AssertionError("a TLS router must link over TLS")
    router_config("tcp/127.0.0.1:7000", None, connect=["tcp/10.0.0.1:7447"])  # open routers link as before


def test_a_missing_auth_file_is_one_plain_line(tmp_path):
    try:
        client_config(auth=str(tmp_path / "nope.json5"))
    except BusError as e:
        assert "no such file" in str(e) and "\n" not in str(e)
    else:
        raise AssertionError("a missing auth file must raise BusError")


def test_tls_endpoint():
    assert tls_endpoint("tcp/10.0.0.1:7447") == "tls/10.0.0.1:7447"
    assert tls_endpoint("tls/h:1") == "tls/h:1"


def test_cli_writes_the_secrets_of_a_fleet_config(tmp_path):
    p = subprocess.run([sys.executable, "-m", "deploy.cli", "secrets", str(ROOT / "deploy/configs/fleet.toml"),
                        "--out", str(tmp_path / "d")], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "router.json5" in p.stdout and (tmp_path / "d" / "operator.json5").exists()
    bad = subprocess.run([sys.executable, "-m", "deploy.cli", "secrets", str(tmp_path / "missing.toml"),
                          "--out", str(tmp_path / "e")], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert bad.returncode == 2 and "no such config file" in bad.stderr and "Traceback" not in bad.stderr
