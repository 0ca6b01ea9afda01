"""Zenoh TLS and access control, configured the stringpose way (``zenoh.config_file``), on loopback.

TLS: certificates made here (the ``cryptography`` package): a CA and a certificate for 127.0.0.1/localhost.
The emulator, the core (listening on ``tls/127.0.0.1:PORT``) and the API all get the same stringpose config whose
``zenoh.config_file`` holds the CA and the listener's key pair; a PoseSubscriber given the CA receives samples,
the API sees the core alive through TLS, and a client without the CA -- or speaking plain TCP to the TLS port --
gets nothing.

Access control: a core whose ``zenoh.config_file`` denies incoming command queries and outgoing raw counts: a
subscriber gets its poses but never a count, a command gets no answer (and the core's state does not change),
the configuration query still works. The deployment examples in config/zenoh/ are checked to be what zenoh accepts.
"""

from __future__ import annotations

import contextlib
import datetime
import ipaddress
import json
import time
from pathlib import Path

import httpx
import msgpack
import pytest
import yaml
import zenoh

from stringpose.config import PUBLISHED_CALIBRATION_FILE
from stringpose_client.messages import Keys, encode_map
from stringpose_client.session import open_session
from stringpose_client.subscriber import PoseSubscriber
from tests.support.processes import REPO, free_tcp_port, free_udp_port, spawn, stringpose_cmd, wait_until

pytestmark = pytest.mark.integration

x509 = pytest.importorskip("cryptography.x509")
from cryptography.hazmat.primitives import hashes, serialization  # noqa: E402
from cryptography.hazmat.primitives.asymmetric import ec  # noqa: E402
from cryptography.x509.oid import NameOID  # noqa: E402

TOKEN = "tls-test-token-0123456789abcdef"


def make_pki(d: Path) -> dict[str, Path]:
    """A CA, and a server certificate signed by it for 127.0.0.1 and localhost (PEM files in ``d``)."""
    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "stringpose test CA")])
    ca = (
        x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                     content_commitment=False, key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
        .sign(ca_key, hashes.SHA256())
    )  # fmt: skip
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "stringpose-core")]))
        .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                                    x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )  # fmt: skip
    out = {"ca": d / "ca.pem", "cert": d / "core.pem", "key": d / "core.key"}
    out["ca"].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    out["cert"].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    out["key"].write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                             serialization.NoEncryption()))  # fmt: skip
    return out


def _http_status(url: str) -> dict:
    try:
        return httpx.get(url, timeout=1.0).json()
    except (httpx.HTTPError, ValueError):
        return {}


def test_the_rig_runs_over_tls_and_a_client_without_the_ca_gets_nothing(tmp_path):
    rig = "tlsrig"
    keys = Keys(rig)
    pki = make_pki(tmp_path)
    zconf = tmp_path / "zenoh-tls.json5"
    zconf.write_text(json.dumps({"transport": {"link": {"tls": {
        "root_ca_certificate": str(pki["ca"]), "listen_certificate": str(pki["cert"]),
        "listen_private_key": str(pki["key"])}}}}))  # fmt: skip
    client_conf = tmp_path / "client-tls.json5"
    client_conf.write_text(json.dumps({"transport": {"link": {"tls": {"root_ca_certificate": str(pki["ca"])}}}}))
    udp, http = free_udp_port(), free_tcp_port()
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    cfg = tmp_path / "rig.yaml"
    cfg.write_text(yaml.safe_dump({
        "rig": {"id": rig}, "board": {"port": udp}, "emulator": {"port": udp},
        "zenoh": {"listen": [ep], "config_file": str(zconf)},
        "core": {"calibration_store": str(tmp_path / "store")},
        "api": {"port": http, "state_dir": str(tmp_path / "api"), "zenoh_connect": [ep]},
    }))  # fmt: skip
    with contextlib.ExitStack() as stack:
        core = stack.enter_context(spawn(stringpose_cmd("core", "--config", str(cfg), "--calibration",
                                                        str(PUBLISHED_CALIBRATION_FILE)), tmp_path, "core"))
        emu = stack.enter_context(spawn(stringpose_cmd("emulator", "--config", str(cfg), "--zenoh-connect", ep),
                                        tmp_path, "emulator"))  # fmt: skip
        api = stack.enter_context(spawn(stringpose_cmd("api", "--config", str(cfg)), tmp_path, "api",
                                        env={"STRINGPOSE_API_TOKEN": TOKEN}))  # fmt: skip
        got = []
        sub = PoseSubscriber(rig, [ep], config_file=str(client_conf), on_sample=got.append, open_timeout_s=30)
        stack.callback(sub.close)
        wait_until(lambda: len(got) > 50, 60, "samples over TLS", core)
        # the board link works (the emulator reached the core's TLS listener too: its truth arrives)
        truth = []
        stack.callback(sub.session.declare_subscriber(keys.emulator_truth, truth.append).undeclare)
        wait_until(lambda: truth, 30, "the emulator's truth over TLS", emu)
        # the API is a Zenoh client of the core over TLS as well
        wait_until(lambda: (_http_status(f"http://127.0.0.1:{http}/api/v1/status").get("core") or {}).get("alive"),
                   60, "the API seeing the core alive over TLS", api)  # fmt: skip
        assert got[-1].seq > got[0].seq

        # no CA: the handshake fails (zenoh falls back to Mozilla's roots, which did not sign this certificate)
        with pytest.raises(zenoh.ZError):
            open_session("client", [ep], [])
        # plain TCP to the TLS port: no Zenoh session either
        with pytest.raises(zenoh.ZError):
            open_session("client", [ep.replace("tls/", "tcp/")], [])
        assert core.alive() and emu.alive() and api.alive()
    assert TOKEN not in api.log()


def test_access_control_denies_commands_and_raw_counts(tmp_path):
    rig = "aclrig"
    keys = Keys(rig)
    acl = {"access_control": {
        "enabled": True, "default_permission": "allow",
        "rules": [
            {"id": "no-commands", "permission": "deny", "flows": ["ingress"], "messages": ["query"],
             "key_exprs": [f"stringpose/{rig}/cmd/**"]},
            {"id": "no-counts", "permission": "deny", "flows": ["egress"], "messages": ["put", "declare_subscriber"],
             "key_exprs": [f"stringpose/{rig}/counts"]},
        ],
        "subjects": [{"id": "loopback", "interfaces": ["lo"]}],
        "policies": [{"rules": ["no-commands", "no-counts"], "subjects": ["loopback"]}],
    }}  # fmt: skip
    zconf = tmp_path / "acl.json5"
    zconf.write_text(json.dumps(acl))
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg = tmp_path / "core.yaml"
    cfg.write_text(yaml.safe_dump({"rig": {"id": rig}, "board": {"port": free_udp_port()},
                                   "zenoh": {"listen": [ep], "config_file": str(zconf)}}))  # fmt: skip
    with spawn(stringpose_cmd("core", "--config", str(cfg), "--publish-counts"), tmp_path, "core") as core:
        seen = {"pose": 0, "counts": 0}

        def on(kind):
            return lambda s: seen.__setitem__(kind, seen[kind] + 1)

        sub = PoseSubscriber(rig, [ep], on_sample=on("pose"), open_timeout_s=30)
        try:
            counts_sub = sub.session.declare_subscriber(keys.counts, on("counts"))
            wait_until(lambda: seen["pose"] > 200, 60, "poses (allowed)", core)
            time.sleep(0.3)
            assert seen["counts"] == 0, "raw counts were delivered although the ACL denies them"
            # a command is denied: no reply, and the core's state is unchanged
            replies = list(sub.session.get(keys.cmd_homing, payload=encode_map(
                {"action": "set_offsets", "offsets_counts": [1000] * 6}), timeout=2.0))  # fmt: skip
            assert not [r for r in replies if r.ok is not None], "a denied command was answered"
            cfg_reply = [r.ok for r in sub.session.get(keys.config, timeout=5.0) if r.ok is not None]
            assert cfg_reply, "the configuration query (allowed) got no answer"
            assert msgpack.unpackb(cfg_reply[0].payload.to_bytes())["homed"] is False
            counts_sub.undeclare()
        finally:
            sub.close()
        assert core.alive()


@pytest.mark.parametrize("name", ["tls.json5", "acl.json5"])
def test_the_deployment_examples_are_valid_zenoh_configs(name):
    path = REPO / "config" / "zenoh" / name
    conf = zenoh.Config.from_file(str(path))  # zenoh refuses unknown keys and values
    assert conf is not None
    if name == "acl.json5":
        # and a session accepts the rules, subjects and policies as a whole (no listener: nothing is opened)
        from stringpose_client.session import zenoh_config

        s = zenoh.open(zenoh_config("peer", [], [], path))
        s.close()
