"""Zenoh over TLS on loopback, with a CA and a server certificate made by openssl at test time."""

import shutil
import subprocess
import time

import pytest
import zenoh
from conftest import free_port

from protocol.messages import ROLE_CONTROLLER, Heartbeat, TorqueCommand
from protocol.zenoh_transport import ZenohConfig, ZenohTransport

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")




def openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def make_ca(d, name):
    openssl(
        "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.pem",
        "-days", "2", "-subj", f"/CN={name}", cwd=d,
    )  # fmt: skip
    return d / f"{name}.pem"


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    ca = make_ca(d, "grind-test-ca")
    openssl(
        "req", "-newkey", "rsa:2048", "-nodes", "-keyout", "server.key", "-out", "server.csr",
        "-subj", "/CN=localhost", cwd=d,
    )  # fmt: skip
    (d / "san.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    openssl(
        "x509", "-req", "-in", "server.csr", "-CA", "grind-test-ca.pem", "-CAkey", "grind-test-ca.key",
        "-CAcreateserial", "-out", "server.pem", "-days", "2", "-extfile", "san.cnf", cwd=d,
    )  # fmt: skip
    other_ca = make_ca(d, "unrelated-ca")
    return {"ca": ca, "cert": d / "server.pem", "key": d / "server.key", "other_ca": other_ca}


def tls_plant(pki, closing):
    """A plant listening on a fresh TLS endpoint with the test CA's server certificate: (endpoint, plant)."""
    endpoint = f"tls/localhost:{free_port()}"
    plant = ZenohTransport(
        "plant",
        ZenohConfig(listen_endpoints=[endpoint], tls_cert_path=str(pki["cert"]), tls_key_path=str(pki["key"])),
    )
    closing(plant)
    return endpoint, plant


def test_tls_session_carries_a_command(pki, closing):
    endpoint, plant = tls_plant(pki, closing)
    ctrl = ZenohTransport("controller", ZenohConfig(connect_endpoints=[endpoint], tls_root_ca_path=str(pki["ca"])))
    closing(ctrl)
    assert ctrl.wait_for_peer(5.0)
    links = ctrl.session.info.links()
    assert links and all(str(link.src).startswith("tls/") for link in links)
    ctrl.send(Heartbeat(2, 0, time.monotonic_ns(), ROLE_CONTROLLER, 1))
    # Pair first: heartbeats travel at a lower priority and may be overtaken by a command.
    assert isinstance(plant.recv(3.0), Heartbeat)
    ctrl.send(TorqueCommand(2, 1, 7, 0, time.monotonic_ns(), (3.25, -1.5), kn=0.01))
    cmd = plant.recv(3.0)
    assert isinstance(cmd, TorqueCommand) and cmd.tau == (3.25, -1.5) and cmd.state_seq == 7
    assert plant.rejects == {}


def test_tls_rejects_a_server_signed_by_another_ca(pki, closing):
    endpoint, _ = tls_plant(pki, closing)
    with pytest.raises(zenoh.ZError):
        ZenohTransport(
            "controller",
            ZenohConfig(connect_endpoints=[endpoint], tls_root_ca_path=str(pki["other_ca"]), connect_timeout_s=1.0),
        )
