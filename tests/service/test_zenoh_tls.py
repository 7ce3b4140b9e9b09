"""TLS: publisher and subscriber over tls/127.0.0.1:PORT with a CA made here; without the CA, no access."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import time

import pytest
import zenoh

from service.client import ClientError, StrainClient
from service.publisher import StrainPublisher, key_prefix_for
from service.zenoh_config import build_config

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ssl(d, *args: str) -> None:
    subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True, timeout=30)


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _ssl(d, "req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "1", "-subj", "/CN=test-ca")
    _ssl(d, "req", *ec, "-keyout", "router.key", "-out", "router.csr", "-subj", "/CN=127.0.0.1")
    (d / "ext.cnf").write_text("subjectAltName=IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
                               "keyUsage=digitalSignature\nextendedKeyUsage=serverAuth\n")
    _ssl(d, "x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
         "-out", "router.pem", "-days", "1", "-extfile", "ext.cnf")
    _ssl(d, "req", "-x509", *ec, "-keyout", "other.key", "-out", "other.pem", "-days", "1", "-subj", "/CN=other-ca")
    return d


def test_tls_publish_subscribe_and_reject_without_ca(pki, tmp_path):
    ep = f"tls/127.0.0.1:{free_port()}"
    router_file = tmp_path / "router.json5"
    router_file.write_text(json.dumps({"mode": "router", "transport": {"link": {"tls": {
        "listen_private_key": str(pki / "router.key"), "listen_certificate": str(pki / "router.pem")}}}}))
    client_file = tmp_path / "client.json5"
    client_file.write_text(json.dumps({"transport": {"link": {"tls": {"root_ca_certificate": str(pki / "ca.pem")}}}}))
    wrong_file = tmp_path / "wrong.json5"
    wrong_file.write_text(json.dumps({"transport": {"link": {"tls": {"root_ca_certificate": str(pki / "other.pem")}}}}))

    with zenoh.open(build_config(config_file=router_file, listen=[ep])) as _router, \
            zenoh.open(build_config(config_file=client_file, connect=[ep])) as s_pub:
        pub = StrainPublisher(s_pub, key_prefix_for("rig1"), rig_id="rig1")
        with StrainClient("rig1", [ep], zenoh_config=client_file) as client:
            it = client.samples(timeout_s=2.0)
            deadline = time.monotonic() + 5
            while client.alive_rigs() != ["rig1"] and time.monotonic() < deadline:
                time.sleep(0.05)
            for i in range(10):
                pub.publish({"frame": i, "t_s": i / 30, "status": "lost", "reason": "test"},
                            t_capture_ns=time.time_ns())
            got = [s["seq"] for _, s in zip(range(10), it)]
        # no CA / the wrong CA: the TLS handshake fails, the client cannot connect, so cannot subscribe
        for conf_file in (wrong_file, None):
            with pytest.raises(ClientError, match="cannot open"):
                StrainClient("rig1", [ep], zenoh_config=conf_file, connect_timeout_s=0.5).open()
        # the same router does not accept plain TCP either (it only listens on TLS)
        with pytest.raises(ClientError, match="cannot open"):
            StrainClient("rig1", [ep.replace("tls/", "tcp/")], connect_timeout_s=0.5).open()
        pub.close()
    assert got == list(range(10))
