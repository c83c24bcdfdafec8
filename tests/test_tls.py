"""Mutual TLS between a run's router and its processes (common/tls.py, ``--tls``).

The certificates: signed by the run's own CA, the router's valid for the hosts asked for,
one client certificate per process, no CA key on disk. The files: a credentials file can
point only inside its own folder. A run with ``ddfsim run --tls`` gives the estimates of
one without; an outsider holding the run's CA certificate but no client certificate, one
with another run's certificates, and one speaking plain TCP to the TLS port cannot open a
session.
"""

from __future__ import annotations

import ipaddress
import json

import pytest
import zenoh
from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from e2e_util import LIGHT, ddfsim, launcher, memory_run

from common import credentials, tls
from common.transport import ZenohBus, zenoh_client_config


def test_the_certificates_chain_to_the_runs_ca_and_name_the_hosts():
    files = tls.make("r1", ["router", "10.0.0.5"], ["world", "agent-3"])
    assert sorted(files) == ["agent-3.key", "agent-3.pem", "ca.pem", "router.key",
                             "router.pem", "world.key", "world.pem"]  # no CA key
    ca = x509.load_pem_x509_certificate(files["ca.pem"])
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for name, server in (("router", True), ("world", False), ("agent-3", False)):
        cert = x509.load_pem_x509_certificate(files[f"{name}.pem"])
        cert.verify_directly_issued_by(ca)  # raises if the CA did not sign it
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        usage = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert list(usage) == [ExtendedKeyUsageOID.SERVER_AUTH if server
                               else ExtendedKeyUsageOID.CLIENT_AUTH]
    san = x509.load_pem_x509_certificate(files["router.pem"]).extensions \
        .get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["router"]
    assert san.get_values_for_type(x509.IPAddress) == [ipaddress.ip_address("10.0.0.5")]
    other = tls.make("r1", ["router"], [])
    with pytest.raises(InvalidSignature):  # another run's CA signed nothing of this run
        x509.load_pem_x509_certificate(files["router.pem"]).verify_directly_issued_by(
            x509.load_pem_x509_certificate(other["ca.pem"]))
    from cryptography.hazmat.primitives.serialization import load_pem_private_key
    key = load_pem_private_key(files["world.key"], None)
    assert isinstance(key, ec.EllipticCurvePrivateKey)
    assert key.public_key() == x509.load_pem_x509_certificate(files["world.pem"]).public_key()


@pytest.mark.parametrize("hosts", [[""], ["a b"], ["x/y"], [], ["h"] * 65])
def test_a_bad_host_list_is_refused(hosts):
    with pytest.raises(ValueError, match="--tls"):
        tls.make("r1", hosts, [])


def test_credentials_with_tls_are_private_and_cannot_point_outside_their_folder(tmp_path):
    folder = credentials.write(tmp_path / "c", "r1", [[0, 1], [2]], tls_hosts=["localhost"])
    for p in [*folder.iterdir(), *(folder / "tls").iterdir()]:
        if p.is_file():
            assert p.stat().st_mode & 0o777 == 0o600, p
    assert (folder / "tls").stat().st_mode & 0o777 == 0o700
    ident = credentials.identity_for(folder / "pool-0-1.json", [0, 1])
    assert ident.tls.cert.endswith("tls/pool-0-1.pem") and ident.tls.ca.endswith("tls/ca.pem")
    assert credentials.load_router(folder / "router.json")["tls"].key.endswith("router.key")
    doc = json.loads((folder / "world.json").read_text())
    for bad in ("../../etc/passwd", "/etc/passwd", ""):
        (folder / "evil.json").write_text(json.dumps({**doc, "tls": {**doc["tls"],
                                                                     "key": bad}}))
        with pytest.raises(credentials.CredentialsError, match="tls.key"):
            credentials.load_identity(folder / "evil.json")
    (folder / "evil.json").write_text(json.dumps({**doc, "tls": {"ca": "tls/ca.pem"}}))
    with pytest.raises(credentials.CredentialsError, match="expected ca, cert and key"):
        credentials.load_identity(folder / "evil.json")


def test_a_tls_endpoint_without_tls_credentials_is_exit_code_2(tmp_path):
    res = ddfsim("router", "--listen", "tls/127.0.0.1:0")
    assert res.returncode == 2 and "a TLS endpoint needs --credentials" in res.stderr
    res = ddfsim("world", "default.yaml", "--connect", "tls/127.0.0.1:7447", "--run-id", "r1",
                 "--out", str(tmp_path / "w"))
    assert res.returncode == 2 and "--connect tls/127.0.0.1:7447: a TLS endpoint" in res.stderr


@pytest.mark.slow
def test_a_run_over_mutual_tls_keeps_its_estimates_and_outsiders_out(tmp_path):
    """``ddfsim run --tls`` (pool mode, 100 steps): the router listens on tls/, every
    client shows its certificate, and final_estimates.json is byte for byte the memory
    run's. While it runs: the run's CA without a client certificate, a client certificate
    of another run's CA, another run's complete credentials, and plain TCP to the same port
    are all refused a session, while the run's own world credentials open one."""
    la = launcher(tmp_path, "pool", LIGHT, steps=100, tls=True)
    other = credentials.write(tmp_path / "other", la.run_id, [[0]], tls_hosts=["localhost"])
    try:
        la.start()
        assert la.endpoint.startswith("tls/127.0.0.1:")
        own = credentials.load_identity(la.credentials_dir / "world.json")
        ok = ZenohBus.connect(la.endpoint, connect_timeout_ms=3000,
                              auth=(own.user, own.password), tls=own.tls)
        assert ok.router_connected()
        ok.close()
        stranger = credentials.load_identity(other / "world.json")
        # The run's CA and a real user, but no client certificate at all.
        ca_only = zenoh_client_config(la.endpoint.replace("tls/", "tcp/"),
                                      connect_timeout_ms=1500, auth=(own.user, own.password))
        ca_only.insert_json5("connect/endpoints", json.dumps([la.endpoint]))
        ca_only.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(own.tls.ca))
        # A client certificate of another run's CA, with this run's CA to check the router.
        foreign_cert = credentials.TlsFiles(ca=own.tls.ca, cert=stranger.tls.cert,
                                            key=stranger.tls.key)
        for cfg in (ca_only,
                    zenoh_client_config(la.endpoint, connect_timeout_ms=1500,
                                        tls=foreign_cert, auth=(own.user, own.password)),
                    zenoh_client_config(la.endpoint, connect_timeout_ms=1500,
                                        tls=stranger.tls,
                                        auth=(stranger.user, stranger.password))):
            with pytest.raises(zenoh.ZError):
                ZenohBus(cfg)
        with pytest.raises(zenoh.ZError):
            ZenohBus(zenoh_client_config(la.endpoint.replace("tls/", "tcp/"),
                                         connect_timeout_ms=1500,
                                         auth=(own.user, own.password)))
        la.wait()
    finally:
        la.stop()
    assert (la.out / "final_estimates.json").read_bytes() == (
        memory_run() / "final_estimates.json").read_bytes()
