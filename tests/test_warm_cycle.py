"""plant.warm_cycle: the live plant's cycle code run once on scratch data in the timer's spin before a deadline.
It must change nothing the plant does or sends: the same bytes on the wire, the same records, the same counts,
with the session key's tag; and it must really run the encoding and the kernel's call (or it warms nothing)."""

from __future__ import annotations

import numpy as np
import pytest

import protocol.transport as transport_mod
from hil_core.config import ConfigError
from hil_core.config_load import config_from_dict, load_config
from plant_emulator.elements import sensor
from protocol import codec
from protocol.loopback import LoopbackTransport
from protocol.messages import Hello, JointState
from protocol.security import Authenticator
from tests.conftest import CONFIGS
from tests.lockstep_pair import run_pair

AUTH = Authenticator(bytes(range(32)))
CYCLES = 300


def _run(sets: list[str], warm: bool, monkeypatch) -> tuple:
    encodes = []
    real = transport_mod.encode_joint_state

    def counting(*a, **kw):
        out = real(*a, **kw)
        encodes.append(out)
        return out

    monkeypatch.setattr(transport_mod, "encode_joint_state", counting)
    warms = []

    def before_cycle(k, plant, controller):
        if warm and k > 0:  # as the daemon's loop: the first tick has no sleep before it
            plant.warm_cycle()
            warms.append(plant.data.tau1)

    tap: list[bytes] = []
    run = run_pair(load_config(CONFIGS / "case3_1khz_tuned.yaml", ["scenario.passes=1", *sets]), cycles=CYCLES,
                   auth=AUTH, before_cycle=before_cycle, plant_tap=tap, done_phase=False)
    monkeypatch.setattr(transport_mod, "encode_joint_state", real)
    run.plant_tap = tap
    return run, tap, encodes, warms


def _messages(run) -> list:
    """The plant's written items decoded (its session's key), the handshake's Hellos left out (random nonces)."""
    key = run.plant.transport.session_auth
    out = []
    for raw in run.plant_tap:
        m = codec.decode(raw, key, hello_auth=AUTH)
        if type(m) is not Hello:
            out.append(m)
    return out


@pytest.mark.parametrize("sets", [[], ["plant.preset=industrial"], ["plant.kernel=python"]],
                         ids=["ideal", "industrial", "python_kernel"])
def test_warm_cycle_changes_nothing_the_plant_sends_or_records(sets, monkeypatch):
    plain, plain_tap, plain_encodes, _ = _run(sets, False, monkeypatch)
    warm, warm_tap, warm_encodes, warms = _run(sets, True, monkeypatch)
    assert len(warms) == CYCLES - 1
    # the warm-up encoded and sealed (under the session key) once per cycle, and none of it went out
    assert len(warm_encodes) == len(plain_encodes) + len(warms)
    # every item written: the same messages (each run has its own session nonces, so its own tags)
    assert len(warm_tap) == len(plain_tap)
    assert _messages(warm) == _messages(plain)
    assert warm.plant.transport.sent == plain.plant.transport.sent
    np.testing.assert_array_equal(warm.rows, plain.rows)  # every recorded column of every cycle, bit for bit
    assert warm.counts == plain.counts
    assert warm.plant.seq == plain.plant.seq
    # what it sealed is a valid state of this session: the key it used is the session's
    key = warm.plant.transport.session_auth
    assert key is not None
    assert type(codec.decode(warm_encodes[-1], key, hello_auth=AUTH)) is JointState
    # and the step ran on the scratch plant (it took the torque the plant held then), which never moved
    wd, pd = warm.plant._warm_data, plain.plant._warm_data
    assert wd.tau1 == warms[-1] != 0.0 and pd.tau1 == 0.0
    assert wd.k == pd.k == 0 and (wd.q1, wd.qd1) == (pd.q1, pd.qd1)
    if warm.plant.model.sensor_on:  # its noise block was drawn before the loop, not in a warm-up
        assert wd.ss[sensor.NOISE_I] == 0.0


def test_warm_send_state_writes_and_counts_nothing_and_needs_the_session_key():
    plant = LoopbackTransport("plant", auth=AUTH)
    written = []
    plant._write = written.append
    fields = (7, 1, 10**9, 5, 0.1, 0.2, 0.3, 0.4, 1.0, 2.0, 0, 1)
    made = []
    plant._control_item = lambda payload: made.append(payload) or payload
    plant.warm_send_state(*fields)  # a handshaking transport without a session key: nothing encoded
    assert made == [] and plant.unsent_no_session == 0
    plant.adopt_session(5, 6)
    plant.warm_send_state(*fields)
    assert written == [] and plant.sent == 0
    plant.send_state(*fields)
    assert len(made) == 2 and made[0] == made[1] == written[0]  # the very bytes send_state then wrote
    assert plant.sent == 1


def test_warm_cycle_key_is_a_bool():
    with pytest.raises(ConfigError, match="plant.warm_cycle"):
        config_from_dict({"plant": {"warm_cycle": "sometimes"}})
