"""The credentials, access rules and certificates of a fleet (`jitfleet secrets`: deploy/secrets_cmd.py).

Writes, for the fleet config's namespace and robots (the roles and rules come from shared/access.py, which
derives them from the one key registry shared/keys.py):

    DIR/credentials.txt     the router's user:password dictionary (Zenoh's format), mode 0600
    DIR/router.json5        the router's config: listen endpoint, dictionary, access control (default deny),
                            TLS (mutual) with --tls; run it with `jitfleet router --config DIR/router.json5`;
                            with --tls it also lets one router link to another (`--connect`, one router
                            per site, every site's router with the same file: shared/access.py says how)
    DIR/<user>.json5        one Zenoh client fragment per user (coordinator, world, operator, viewer and each
                            robot by its id), mode 0600: `--auth DIR/<user>.json5` or JITFLEET_AUTH
    DIR/ca.pem, DIR/<user>.pem, DIR/<user>-key.pem, DIR/router.pem, DIR/router-key.pem   with --tls:
                            a fleet CA and one certificate per user, its common name the user (mTLS)

File paths inside the fragments are relative to DIR: copy DIR (or a user's files) to another host as it is.
The CA's private key is not kept: to add a robot, make the fleet's secrets again.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import secrets as pysecrets
from dataclasses import dataclass, field
from pathlib import Path

from shared.access import ROUTER, acl_config, users

PASSWORD_BYTES = 24


@dataclass
class Secrets:
    """What `make_secrets` wrote: the directory, the router's endpoint, the users and their auth files."""

    dir: Path
    endpoint: str
    users: list[str]
    tls: bool = False
    files: dict[str, Path] = field(default_factory=dict)

    def auth(self, user: str) -> Path:
        """The client auth file of `user`."""
        return self.dir / f"{user}.json5"

    @property
    def router_config(self) -> Path:
        return self.dir / "router.json5"


def tls_endpoint(endpoint: str) -> str:
    """`tcp/h:p` -> `tls/h:p` (a tls endpoint is kept)."""
    proto, _, rest = endpoint.partition("/")
    return f"tls/{rest}" if proto in ("tcp", "tls") else endpoint


def endpoint_host(endpoint: str) -> str:
    """The host of `proto/host:port` (an IPv6 `[...]` host without its brackets)."""
    rest = endpoint.partition("/")[2]
    host = rest.rsplit(":", 1)[0]
    return host.strip("[]")


def _write(path: Path, text: str | bytes, private: bool) -> None:
    """Write a file; a private one is created with mode 0600 (never readable by others, not even briefly)."""
    data = text.encode() if isinstance(text, str) else text
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600 if private else 0o644)


def _json5(obj: object) -> str:
    """JSON is JSON5; one header line says what the file is."""
    return json.dumps(obj, indent=2) + "\n"


def make_secrets(out: str | Path, ns: str, robots: list[str], endpoint: str, tls: bool = False,
                 hosts: tuple[str, ...] = ()) -> Secrets:
    """Write the fleet's secrets into `out` (created, mode 0700); raises AccessError for bad robot ids.

    `endpoint` is where the router listens and the clients connect (made `tls/` with `tls`); `hosts` are
    extra names or addresses the router's certificate is valid for (its endpoint's host, localhost and
    127.0.0.1 always are)."""
    everyone = users(robots)
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    ep = tls_endpoint(endpoint) if tls else endpoint
    sec = Secrets(d, ep, everyone, tls)
    # with TLS the routers log in to each other as ROUTER (a router linked to another: `jitfleet router --connect`)
    passwords = {u: pysecrets.token_urlsafe(PASSWORD_BYTES) for u in (*everyone, *((ROUTER,) if tls else ()))}
    _write(d / "credentials.txt", "".join(f"{u}:{p}\n" for u, p in passwords.items()), private=True)
    sec.files["credentials"] = d / "credentials.txt"
    router: dict[str, object] = {
        "mode": "router",
        "listen": {"endpoints": [ep]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": "credentials.txt"}}},
        "access_control": acl_config(ns, robots, tls=tls),
    }
    if tls:
        names = (ROUTER, *everyone)
        sans = tuple(dict.fromkeys((endpoint_host(ep), "localhost", "127.0.0.1", *hosts)))
        for name, data in _make_certs(names, sans).items():
            _write(d / name, data, private=name.endswith("-key.pem"))
        router["transport"] = {
            "auth": {"usrpwd": {"dictionary_file": "credentials.txt", "user": ROUTER, "password": passwords[ROUTER]}},
            "link": {"tls": {"root_ca_certificate": "ca.pem", "listen_private_key": "router-key.pem",
                             "listen_certificate": "router.pem", "connect_private_key": "router-key.pem",
                             "connect_certificate": "router.pem", "enable_mtls": True}},
        }
    _write(d / "router.json5", "// jitfleet router config (jitfleet secrets): jitfleet router --config FILE\n"
           + _json5(router), private=True)
    for u in everyone:
        transport: dict[str, object] = {"auth": {"usrpwd": {"user": u, "password": passwords[u]}}}
        if tls:
            transport["link"] = {"tls": {"root_ca_certificate": "ca.pem", "connect_private_key": f"{u}-key.pem",
                                         "connect_certificate": f"{u}.pem", "enable_mtls": True}}
        frag = {"mode": "client", "scouting": {"multicast": {"enabled": False}}, "transport": transport}
        _write(sec.auth(u), f"// jitfleet client credentials of {u!r}: --auth FILE (the endpoint is added)\n"
               + _json5(frag), private=True)
    return sec


def _make_certs(names: tuple[str, ...], router_sans: tuple[str, ...]) -> dict[str, bytes]:
    """A CA and, for each name, a key and a certificate signed by it with the name as common name; the
    first name is the router (a server certificate valid for `router_sans`, and a client one for its links to
    other routers), the others clients."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = dt.datetime.now(dt.UTC)
    start, end = now - dt.timedelta(minutes=5), now + dt.timedelta(days=365)

    def pem_key(k: ec.EllipticCurvePrivateKey) -> bytes:
        return k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                               serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "jitfleet fleet CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False),
                         critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
          .sign(ca_key, hashes.SHA256()))
    out = {"ca.pem": ca.public_bytes(serialization.Encoding.PEM)}
    for i, name in enumerate(names):
        key = ec.generate_private_key(ec.SECP256R1())
        server = i == 0
        sans: list[x509.GeneralName] = []
        for h in (router_sans if server else (name,)):
            try:
                sans.append(x509.IPAddress(ipaddress.ip_address(h)))
            except ValueError:
                sans.append(x509.DNSName(h))
        b = (x509.CertificateBuilder()
             .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])).issuer_name(ca_name)
             .public_key(key.public_key()).serial_number(x509.random_serial_number())
             .not_valid_before(start).not_valid_after(end)
             .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
             .add_extension(x509.SubjectAlternativeName(sans), critical=False)
             .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
                                                  if server else [ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
             .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                            critical=False))
        cert = b.sign(ca_key, hashes.SHA256())
        out[f"{name}.pem"] = cert.public_bytes(serialization.Encoding.PEM)
        out[f"{name}-key.pem"] = pem_key(key)
    return out
