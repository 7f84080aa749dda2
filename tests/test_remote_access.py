"""Remote access through the documented gateway (deploy/zenoh/remote-router.json5), on
loopback with certificates made here (openssl CLI): a client with a certificate of the studio
CA receives the stream through the bridged gateway; its publications to control or input keys
never reach the studio (which goes on publishing); a client without a certificate, or with
one the CA did not sign, is refused."""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from appliance.bus.session import BusSettings, free_local_port, open_session

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI")


def _certs(d: Path) -> None:
    """A CA, the gateway's certificate (localhost / 127.0.0.1), a client certificate (CN
    mocap-client) signed by the CA, and a self-signed rogue one with the same CN."""
    def run(*args):
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True, timeout=60)

    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
                               "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n")
    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=mocap-test-ca")
    for name, cn in (("gateway", "localhost"), ("client", "mocap-client")):
        run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={cn}")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "2", "-extfile", "ext.cnf")
    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "rogue.key", "-out", "rogue.pem", "-days", "2",
        "-subj", "/CN=mocap-client", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1")


def _client_config(d: Path, gw_port: int, cert: str | None):
    import zenoh

    text = (REPO / "deploy/zenoh/remote-client.json5").read_text()
    text = text.replace("tls/studio.example.org:7448", f"tls/127.0.0.1:{gw_port}").replace('"ca.pem"', f'"{d}/ca.pem"')
    if cert:
        text = text.replace('"client.pem"', f'"{d}/{cert}.pem"').replace('"client.key"', f'"{d}/{cert}.key"')
    else:
        text = text.replace("enable_mtls: true", "enable_mtls: false").replace(
            'connect_certificate: "client.pem",', "").replace('connect_private_key: "client.key",', "")
    cfg = zenoh.Config.from_json5(text)
    cfg.insert_json5("connect/timeout_ms", json.dumps({"router": 3000, "peer": 3000, "client": 3000}))
    cfg.insert_json5("connect/exit_on_failure", json.dumps({"router": True, "peer": True, "client": True}))
    return cfg


def _wait(pred, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not pred() and time.monotonic() < deadline:
        time.sleep(0.05)
    return pred()


def test_gateway_lets_certified_clients_subscribe_and_nothing_else(tmp_path):
    import zenoh

    from appliance.client import StudioClient
    from appliance.commands.gateway import open_gateway

    _certs(tmp_path)
    studio_port, gw_port = free_local_port(), free_local_port()
    text = (REPO / "deploy/zenoh/remote-router.json5").read_text()
    text = text.replace("/etc/mocap/tls/", f"{tmp_path}/").replace("tls/0.0.0.0:7448", f"tls/127.0.0.1:{gw_port}")
    text = text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{studio_port}")
    gw_file = tmp_path / "remote-router.json5"
    gw_file.write_text(text)
    studio = BusSettings(rig="studio", endpoint=f"tcp/127.0.0.1:{studio_port}")
    inside = {"control": [], "smplx": []}
    with open_session(studio, mode="router"), open_session(studio) as local, open_gateway(str(gw_file)):
        local.declare_subscriber("mocap/studio/control/**", lambda s: inside["control"].append(s))
        local.declare_subscriber("mocap/studio/smplx", lambda s: inside["smplx"].append(bytes(s.payload.to_bytes())))
        pub = local.declare_publisher("mocap/studio/smplx")
        remote = StudioClient(rig="studio", zenoh_config=_client_config(tmp_path, gw_port, "client"), timeout_s=5)
        with remote:
            got = []
            remote._session.declare_subscriber("mocap/studio/smplx", lambda s: got.append(bytes(s.payload.to_bytes())))
            assert _wait(lambda: (pub.put(b"studio frame"), bool(got))[1]), "the remote client got no stream"
            for _ in range(20):
                remote._session.put("mocap/studio/control/stop", b"stop")
                remote._session.put("mocap/studio/smplx", b"forged frame")
                time.sleep(0.02)
            # the studio side hears its own control messages (the subscriber works) ...
            local.put("mocap/studio/control/probe", b"probe")
            assert _wait(lambda: len(inside["control"]) >= 1)
            time.sleep(0.5)
            # ... but none of the remote client's, nor its forged stream frames
            assert [bytes(s.payload.to_bytes()) for s in inside["control"]] == [b"probe"]
            assert b"forged frame" not in inside["smplx"]
            n = len(got)
            assert _wait(lambda: (pub.put(b"studio frame"), len(got) > n)[1]), "the stream stopped"
        for cert in ("rogue", None):
            with pytest.raises(Exception):
                zenoh.open(_client_config(tmp_path, gw_port, cert)).close()
