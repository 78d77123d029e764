"""The authenticated wire across hosts for real: plant, controller and an intruder in three network namespaces the test
makes itself (inside a private network + mount namespace: nothing of it is visible outside, nothing can
leave), joined by veth pairs on a bridge that carries nothing else. The pair runs over Zenoh TLS with the
plant's access-control file (configs/zenoh/plant-acl.json5) and the MAC on. The intruder's sessions, one
as a mere observer and one with the controller's stolen password (the ACL no longer helps), send a
shadow controller's commands, a CMD_FINAL, a huge seq and a command on the heartbeat key: the run
finishes ok, nothing forged is applied, and what the ACL let through is rejected by the MAC."""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from conftest import CONFIGS, ROOT
from test_live import SHORT
from test_zenoh_tls import make_ca, openssl

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None or shutil.which("openssl") is None
                       or shutil.which("unshare") is None, reason="needs root, ip, unshare and openssl"),
]

PLANT_IP, CTRL_IP, ROGUE_IP = "10.213.0.1", "10.213.0.2", "10.213.0.3"
PORT = 7447
MARK = 123.456

ROGUE = textwrap.dedent('''
    import sys, time, zenoh
    from protocol import codec
    from protocol.keys import rig_keys
    from protocol.messages import CMD_FINAL, CMD_SAFE_STOP, ROLE_CONTROLLER, Heartbeat, TorqueCommand
    from protocol.security import Authenticator
    from protocol.zenoh_transport import ZenohConfig
    endpoint, ca, user, password, out = sys.argv[1:6]
    zc = ZenohConfig(connect_endpoints=[endpoint], tls_root_ca_path=ca, connect_timeout_s=10.0,
                     json5_overrides={"transport/auth/usrpwd": {"user": user, "password": password}})
    s = zenoh.open(zc.to_zenoh_config("controller"))
    keys = rig_keys(zc.prefix, zc.rig)
    cmd_pub = s.declare_publisher(keys.command, express=True)
    hb_pub = s.declare_publisher(keys.heartbeat_controller)
    deadline = time.monotonic() + 20
    while not cmd_pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.8)  # inside the run
    guess = Authenticator(bytes(32))  # no key: a guess
    n = 0
    for i in range(300):
        now = time.monotonic_ns()
        for key in (None, guess):
            # the shadow controller: real sender id, seqs above the real controller's, its own torques
            cmd_pub.put(codec.encode(TorqueCommand(2, 10_000 + i, 10_000 + i, 0, now, (%(mark)r, -%(mark)r)), key))
            n += 1
        if i %% 100 == 0:
            cmd_pub.put(codec.encode(TorqueCommand(2, 2**63, 0, 0, now, (0.0, 0.0), 0.0,
                                                   CMD_FINAL | CMD_SAFE_STOP), guess))  # one frame to stop it
            hb_pub.put(codec.encode(TorqueCommand(2, 20_000 + i, 0, 0, now, (%(mark)r, 0.0)), guess))
            hb_pub.put(codec.encode(Heartbeat(2, 0, now, ROLE_CONTROLLER, 2, extra={"status": "forged"}), guess))
            n += 3
        time.sleep(0.001)
    s.close()
    open(out, "w").write(str(n))
''') % {"mark": MARK}

SETUP = textwrap.dedent('''
    set -eu
    mkdir -p /run/netns && mount -t tmpfs grind-netns /run/netns   # private mount namespace: gone with us
    ip link set lo up
    ip link add grbr0 type bridge && ip link set grbr0 up
    i=1
    for ns in plant ctrl rogue; do
        ip netns add "$ns"
        ip link add "v$ns" type veth peer name eth0 netns "$ns"
        ip link set "v$ns" master grbr0 up
        ip netns exec "$ns" ip link set lo up
        ip netns exec "$ns" ip addr add "10.213.0.$i/24" dev eth0
        ip netns exec "$ns" ip link set eth0 up
        i=$((i + 1))
    done
    cd "$REPO"
    ip netns exec plant bash "$DIR/plant.sh" > "$OUT-plant.log" 2>&1 &
    p=$!
    sleep 1
    ip netns exec ctrl bash "$DIR/controller.sh" > "$OUT-controller.log" 2>&1 &
    c=$!
    ip netns exec rogue bash "$DIR/observer.sh" > "$OUT-observer.log" 2>&1 &
    o=$!
    ip netns exec rogue bash "$DIR/stolen.sh" > "$OUT-stolen.log" 2>&1 || echo "stolen-credentials intruder failed: $?"
    wait $o || echo "observer intruder failed: $?"
    wait $p; echo "plant exit $?"
    wait $c; echo "controller exit $?"
''')


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki13")
    make_ca(d, "grind-test-ca")
    openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "plant.key", "-out", "plant.csr",
            "-subj", "/CN=plant", cwd=d)  # fmt: skip
    (d / "san.cnf").write_text(f"subjectAltName=IP:{PLANT_IP}\n")
    openssl("x509", "-req", "-in", "plant.csr", "-CA", "grind-test-ca.pem", "-CAkey", "grind-test-ca.key",
            "-CAcreateserial", "-out", "plant.pem", "-days", "2", "-extfile", "san.cnf", cwd=d)  # fmt: skip
    return d


def _script(path, argv: list[str]) -> None:
    path.write_text("exec " + shlex.join(argv) + "\n")


def test_third_namespace_can_neither_command_nor_stop_the_plant(tmp_path, pki):
    creds = tmp_path / "creds.txt"
    creds.write_text("controller:pw-c\nobserver:pw-o\n")
    endpoint = f"tls/{PLANT_IP}:{PORT}"
    # watchdogs of 1 s: this 2-vCPU VM stalls for 100s of ms under load, which is not what is tested here;
    # 10 passes (11 s): the intruder's 300 sleeps of 1 ms last 10-30 ms each at load 10+, and its puts
    # must all come while the plant runs (one that comes after it stopped reaches no one, counted nowhere)
    common = [*SHORT, "plant.watchdog_s=1.0", "timing.consecutive_miss_limit_s=1.0", "scenario.passes=10",
              "transport.ready_timeout_s=30"]
    plant_sets = common + [
        f"transport.zenoh.base_config_path={CONFIGS / 'zenoh' / 'plant-acl.json5'}",
        f"transport.zenoh.listen_endpoints=[{endpoint}]",
        f"transport.zenoh.tls_cert_path={pki / 'plant.pem'}", f"transport.zenoh.tls_key_path={pki / 'plant.key'}",
        "transport.zenoh.json5_overrides=" + json.dumps(
            {"transport/auth/usrpwd": {"user": "plant", "password": "pw-p", "dictionary_file": str(creds)}}),
    ]
    ctrl_sets = common + [
        f"transport.zenoh.connect_endpoints=[{endpoint}]", "transport.zenoh.connect_timeout_s=10",
        f"transport.zenoh.tls_root_ca_path={pki / 'grind-test-ca.pem'}",
        "transport.zenoh.json5_overrides=" + json.dumps(
            {"transport/auth/usrpwd": {"user": "controller", "password": "pw-c"}}),
    ]
    rogue = tmp_path / "rogue.py"
    rogue.write_text(ROGUE)
    script = tmp_path / "setup.sh"
    script.write_text(SETUP)
    out = tmp_path / "run"
    config = str(CONFIGS / "case3_1khz_tuned.yaml")
    for role, sets in (("plant", plant_sets), ("controller", ctrl_sets)):
        argv = [sys.executable, "-m", "grind.cli", role, config, "--out", str(out), "--rerun", "off"]
        _script(tmp_path / f"{role}.sh", argv + [a for s in sets for a in ("--set", s)])
    ca = str(pki / "grind-test-ca.pem")
    for name, user, password in (("observer", "observer", "pw-o"), ("stolen", "controller", "pw-c")):
        _script(tmp_path / f"{name}.sh", [sys.executable, str(rogue), endpoint, ca, user, password,
                                           f"{out}-{name}.n"])  # fmt: skip
    env = dict(os.environ, REPO=str(ROOT), DIR=str(tmp_path), OUT=str(out), PYTHONPATH=str(ROOT),
               RERUN_ANALYTICS="0")
    r = subprocess.run(["unshare", "--net", "--mount", "--propagation", "private", "bash", str(script)],
                       env=env, capture_output=True, text=True, timeout=240)  # fmt: skip
    logs = r.stdout + r.stderr + "".join(
        f"\n--- {p.name}\n" + p.read_text() for p in sorted(tmp_path.glob("run-*.log")))
    assert r.returncode == 0 and "plant exit 0" in r.stdout and "controller exit 0" in r.stdout, logs
    assert "intruder failed" not in r.stdout, logs
    pm = json.loads((out / "plant_metrics.json").read_text())
    m = json.loads((out / "metrics.json").read_text())
    assert pm["status"] == "ok" and m["status"] == "ok", logs
    sent_observer = int((tmp_path / "run-observer.n").read_text())
    sent_stolen = int((tmp_path / "run-stolen.n").read_text())
    assert sent_observer > 0 and sent_stolen > 0
    rejects = pm["transport"]["rejects"]
    # the observer's puts were stopped by the ACL (never reached the plant); the stolen-password session's
    # reached it and failed the MAC (the command on the heartbeat key too: its tag is checked first), or came
    # before the session handshake (nothing but a Hello is read then)
    forged = rejects.get("mac", 0) + rejects.get("session", 0)
    assert 0.9 * sent_stolen <= forged <= sent_stolen, (rejects, logs)
    assert set(rejects) <= {"mac", "session"}, rejects
    ts = np.genfromtxt(out / "plant_timeseries.csv", delimiter=",", names=True)
    for c in ("tau1", "tau2"):
        assert not np.any(np.isclose(np.abs(ts[c]), MARK, atol=1e-6))
    assert pm["commands"]["future_state_seq"] == 0
    # the pair really talked across namespaces over TLS
    assert f"tls/{PLANT_IP}:{PORT}" in (tmp_path / "run-plant.log").read_text().splitlines()[0]
    # its stop line names the rejections: MAC failures, or puts that came before the session handshake
    plant_log = (tmp_path / "run-plant.log").read_text()
    assert "forged" in plant_log or "before the session handshake" in plant_log
