"""Certificates for mutual TLS (mTLS) between a run's router and its processes.

``ddfsim credentials --tls HOST`` makes a run's own certificate authority, a router
certificate naming the hosts clients reach it by, and one client certificate per process
(common name = its Zenoh user), all signed by that CA. The router then accepts a TLS link
only from a client whose certificate the run's CA signed, and a client only a router
whose certificate it signed: outsiders cannot even open a link, and nothing on the wire is
readable. The CA's private key is never written: once the files exist no one can add a
certificate to the run (make new credentials instead).

Keys are ECDSA P-256, certificates X.509 v3 (the ``cryptography`` package); files PEM,
keys PKCS#8 unencrypted, each mode 0600 (the caller's writer). Validity: from an hour
before now to ``days`` after (certificate time is the one wall clock here; it never enters
an estimate). Pure: no transport.
"""

from __future__ import annotations

import datetime
import ipaddress
from collections.abc import Sequence

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

DEFAULT_HOSTS = ("localhost", "127.0.0.1")
VALID_DAYS = 30


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _san(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def check_hosts(hosts: Sequence[str]) -> list[str]:
    """The router's host names or IP addresses, checked: non-empty, no spaces or slashes,
    at most 64 of at most 253 characters; ValueError naming the bad one."""
    out = []
    for h in hosts:
        h = h.strip()
        if not h or len(h) > 253 or any(c in h for c in " /\\:") and not _is_ip(h):
            raise ValueError(f"--tls: {h!r} is not a host name or IP address")
        out.append(h)
    if not out or len(out) > 64:
        raise ValueError("--tls: give 1 to 64 host names or addresses of the router")
    return out


def _is_ip(h: str) -> bool:
    try:
        ipaddress.ip_address(h)
        return True
    except ValueError:
        return False


def _pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _pem_cert(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def make(run: str, hosts: Sequence[str], clients: Sequence[str],
         days: int = VALID_DAYS) -> dict[str, bytes]:
    """PEM files of a run's mTLS: ``ca.pem`` (the CA certificate), ``router.pem`` /
    ``router.key`` (server certificate for ``hosts``) and ``<client>.pem`` /
    ``<client>.key`` per client name. The CA key is dropped when this returns."""
    hosts = check_hosts(hosts)
    now = datetime.datetime.now(datetime.UTC) - datetime.timedelta(hours=1)
    until = now + datetime.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = _name(f"ddfsim run {run} CA")
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now).not_valid_after(until)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(
              digital_signature=True, key_cert_sign=True, crl_sign=True,
              content_commitment=False, key_encipherment=False, data_encipherment=False,
              key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))

    def leaf(cn: str, server: bool) -> tuple[bytes, bytes]:
        key = ec.generate_private_key(ec.SECP256R1())
        b = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca_name)
             .public_key(key.public_key()).serial_number(x509.random_serial_number())
             .not_valid_before(now).not_valid_after(until)
             .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
             .add_extension(x509.ExtendedKeyUsage(
                 [ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH]),
                 critical=False))
        if server:
            b = b.add_extension(x509.SubjectAlternativeName([_san(h) for h in hosts]),
                                critical=False)
        return _pem_cert(b.sign(ca_key, hashes.SHA256())), _pem_key(key)

    files = {"ca.pem": _pem_cert(ca)}
    files["router.pem"], files["router.key"] = leaf("router", True)
    for name in clients:
        files[f"{name}.pem"], files[f"{name}.key"] = leaf(name, False)
    return files
