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
from protocol.loopback import LoopbackTransport, loopback_pair
from protocol.messages import Hello, JointState
from protocol.security import Authenticator
from tests.conftest import CONFIGS
from tests.lockstep_pair import run_pair

AUTH = Authenticator(bytes(range(32)))
CYCLES = 300


def _run(sets: list[str], warm: bool, monkeypatch) -> tuple:
    encodes = []
    real = transport_mod.joint_state_encoder

    def counting_encoder(auth=None):  # send_state's and warm_send_state's encoder of a key, every frame counted
        encode = real(auth)

        def counting(*a):
            out = encode(*a)
            encodes.append(out)
            return out

        return counting

    monkeypatch.setattr(transport_mod, "joint_state_encoder", counting_encoder)
    warms = []

    def before_cycle(k, plant, controller):
        if warm and k > 0:  # as the daemon's loop: the first tick has no sleep before it
            plant.warm_cycle()
            warms.append(plant.data.tau1)

    tap: list[bytes] = []
    run = run_pair(load_config(CONFIGS / "case3_1khz_tuned.yaml", ["scenario.passes=1", *sets]), cycles=CYCLES,
                   auth=AUTH, before_cycle=before_cycle, plant_tap=tap, done_phase=False)
    monkeypatch.setattr(transport_mod, "joint_state_encoder", real)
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
    # plant_metrics.json counts the warm-ups run (the live loop's timer skips some): here one before every cycle
    # but the first; the plain run called none (warm_cycle is on in both: the count is 0, not null)
    assert warm.plant.metrics()["timing"]["warm_ups"] == len(warms)
    assert plain.plant.metrics()["timing"]["warm_ups"] == 0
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
    # and the scratch drive chose the command the plant's drive had applied, in (nearly) every warm-up
    drive = warm.plant._warm_drive
    assert drive.counts["commands_applied"] >= len(warms) - 2 and drive.last_cmd is not None


def test_warm_send_state_writes_and_counts_nothing_and_needs_the_session_key():
    plant = LoopbackTransport("plant", auth=AUTH)
    written = []
    plant._write = written.append
    fields = (7, 1, 10**9, 5, 0.1, 0.2, 0.3, 0.4, 1.0, 2.0, 0, 1)
    plant.warm_send_state(*fields)  # a handshaking transport without a session key: nothing encoded
    assert plant._state_encoding[1] is None and plant.unsent_no_session == 0
    plant.adopt_session(5, 6)
    plant.warm_send_state(*fields)
    assert written == [] and plant.sent == 0 and plant.unsent_no_session == 0
    key, encode = plant._state_encoding  # the encoder the warm-up made: the session's key
    assert key is plant.session_auth
    made = []
    plant._state_encoding = (key, lambda *f: made.append(encode(*f)) or made[-1])
    plant.warm_send_state(*fields)
    assert written == [] and plant.sent == 0
    plant.send_state(*fields)
    assert len(made) == 2 and made[0] == made[1] == written[0]  # the very bytes send_state then wrote
    assert written[0] == codec.encode_joint_state(*fields, plant.session_auth)
    assert plant.sent == 1


def test_send_state_seals_under_the_key_of_the_session_it_runs_in():
    """send_state keeps its encoder per key: after a new session (plant.serve's next controller) its frames carry
    the new session's tag, and the old session's key no longer verifies them."""
    plant = LoopbackTransport("plant", auth=AUTH)
    written = []
    plant._write = written.append
    fields = (7, 1, 10**9, 5, 0.1, 0.2, 0.3, 0.4, 1.0, 2.0, 0, 1)
    first = plant.adopt_session(5, 6)
    plant.send_state(*fields)
    plant.warm_send_state(*fields)
    second = plant.adopt_session(7, 8)
    plant.send_state(*fields)
    assert written[0] == codec.encode_joint_state(*fields, first)
    assert written[1] == codec.encode_joint_state(*fields, second) != written[0]
    assert type(codec.decode(written[1], second, hello_auth=AUTH)) is JointState
    with pytest.raises(codec.DecodeError, match="mac"):
        codec.decode(written[1], first, hello_auth=AUTH)


def test_warm_cycle_key_is_a_bool():
    with pytest.raises(ConfigError, match="plant.warm_cycle"):
        config_from_dict({"plant": {"warm_cycle": "sometimes"}})


@pytest.mark.parametrize("where", ["encoding", "kernel_call"])
def test_a_warm_up_that_raises_ends_nothing_and_is_turned_off(where, monkeypatch, caplog):
    """The warm-up is optional work in the timer's spin: whatever goes wrong inside it must not leave the loop
    (an exception there would end the live plant with the arm mid-cut). It is logged once, not tried again this
    session, and the run is the one without it."""
    plain, *_ = _run([], False, monkeypatch)
    tries = []

    def broken(*_a, **_kw):
        tries.append(1)
        raise RuntimeError("warm-up broke")

    def before_cycle(k, plant, controller):
        if k == 1:
            if where == "encoding":
                plant.transport.warm_send_state = broken
            else:
                plant._warm_data = object()  # not a PlantData: the scratch plant's step raises
                tries.append(1)
        if k > 0:
            plant.warm_cycle()  # as the daemon's loop: every cycle after the first

    with caplog.at_level("WARNING", logger="plant"):
        run = run_pair(load_config(CONFIGS / "case3_1khz_tuned.yaml", ["scenario.passes=1"]), cycles=CYCLES,
                       auth=AUTH, before_cycle=before_cycle, done_phase=False)
    assert run.cycles_run == CYCLES
    assert len(tries) == 1  # not tried again after the first failure
    assert sum("warm_cycle" in r.getMessage() for r in caplog.records) == 1
    np.testing.assert_array_equal(run.rows, plain.rows)
    assert run.counts == plain.counts
    # and plant_metrics.json says so (the key is there only after a failure)
    assert (where == "encoding") == ("warm-up broke" in run.plant.metrics()["timing"]["warm_cycle_error"])
    assert "warm_cycle_error" not in plain.plant.metrics()["timing"]


def test_on_can_the_warm_up_encodes_nothing_and_leaves_the_codec_as_it_was():
    """The CAN codec's encoding is not stateless (a state's counter and send time are kept to check the commands
    answering it): its transport has no codec-bytes wire item, so warm_send_state builds nothing there and only the
    kernel's call is warmed. Pinned: a warm-up that ran the CAN encoding would file a state never sent."""
    from protocol.can_transport import CanConfig, CanTransport

    bus_cfg = CanConfig(interface="virtual", channel="test-warm-cycle-can", layout="fd")
    plant = CanTransport("plant", bus_cfg, auth=AUTH)
    try:
        plant.adopt_session(5, 6)
        encodes = []
        plant.codec.encode = lambda msg: encodes.append(msg) or []
        written = []
        plant._write = written.append
        plant.warm_send_state(7, 1, 10**9, 5, 0.1, 0.2, 0.3, 0.4, 1.0, 2.0, 0, 0)
        assert encodes == [] and written == [] and plant.sent == 0 and plant.unsent_no_session == 0
        plant.send_state(7, 1, 10**9, 5, 0.1, 0.2, 0.3, 0.4, 1.0, 2.0, 0, 0)  # the real send does encode
        assert len(encodes) == 1 and plant.sent == 1
    finally:
        plant.close()


@pytest.mark.parametrize("on", [True, False])
def test_the_daemons_loop_hands_the_warm_up_to_its_timer_only_with_the_key_on(on, monkeypatch):
    """PlantDaemon._loop: timer.wait(before_spin) gets the plant's warm_cycle with plant.warm_cycle on, nothing
    with it off (the key must switch the warm-up, which the lockstep tests above call by hand)."""
    import plant_emulator.daemon as daemon_mod
    from hil_core.scheduler import Tick
    from tests.lockstep_pair import NOWHERE

    handed = []

    class Timer:
        def __init__(self, period_s, **_kw):
            self.period_ns = int(round(period_s * 1e9))

        def start(self):
            pass

        def wait(self, before_spin=None):
            handed.append(before_spin)
            return Tick(len(handed) - 1, len(handed) * self.period_ns, 0, 0)

        def deadline_ns(self, index):
            return 0  # (the daemon's clock stands at 0: its wait for an answer is over at once)

    monkeypatch.setattr(daemon_mod, "FixedRateTimer", Timer)
    cfg = load_config(CONFIGS / "case3_1khz_tuned.yaml", ["scenario.passes=1", f"plant.warm_cycle={str(on).lower()}"])
    plant = daemon_mod.PlantDaemon(cfg, NOWHERE, clock_ns=lambda: 0)
    plant.use_transport(loopback_pair()[0])  # (its wait for an answer between the cycles: none comes)
    monkeypatch.setattr(plant, "tick", lambda *a, **kw: len(handed) < 3)  # three cycles, then the loop ends
    plant._loop()
    assert len(handed) == 3
    assert all(h == plant.warm_cycle for h in handed) if on else handed == [None] * 3
