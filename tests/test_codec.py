import math
import random
import struct
import zlib

import pytest

from protocol import codec
from protocol.codec import DecodeError, decode, encode
from protocol.messages import PROTOCOL_VERSION, Heartbeat, JointState, TorqueCommand


def js(**kw):
    base = dict(
        sender_id=7, seq=123456789012, plant_time_ns=5_000_000, send_time_ns=987654321,
        q=(0.25, -1.5), qdot=(0.01, -0.02), force_N=(3.5, -40.25), flags=0b101, pass_index=3,
    )  # fmt: skip
    base.update(kw)
    return JointState(**base)


def tc(**kw):
    base = dict(
        sender_id=9, seq=42, state_seq=41, state_send_time_ns=111, send_time_ns=222,
        tau=(12.5, -7.75), kn=0.003, flags=1,
    )  # fmt: skip
    base.update(kw)
    return TorqueCommand(**base)


def hb(**kw):
    base = dict(
        sender_id=9, seq=5, send_time_ns=333, role=2, status=1, cycles=10_000, misses=3,
        max_consecutive_misses=2, success_rate=0.97, extra={"p99_us": 120.5, "note": "ok"},
    )  # fmt: skip
    base.update(kw)
    return Heartbeat(**base)


def reseal(data: bytes) -> bytes:
    """Recompute the CRC trailer after a deliberate edit, so a later check is what fails."""
    body = data[:-4]
    return body + struct.pack("<I", zlib.crc32(body))


@pytest.mark.parametrize("msg", [js(), tc(), hb(), hb(extra={}), js(flags=0, q=(-0.0, 1e300))])
def test_round_trip(msg):
    data = encode(msg)
    assert decode(data) == msg
    assert decode(bytearray(data)) == msg
    assert decode(memoryview(data)) == msg


def test_sizes_are_compact():
    assert len(encode(js())) == 92
    assert len(encode(tc())) == 72
    assert len(encode(hb(extra={}))) == 58


def test_heartbeat_extra_nonfinite_arrives_as_none():
    out = decode(encode(hb(extra={"mean": float("nan"), "max": float("inf"), "n": 2})))
    assert out.extra == {"mean": None, "max": None, "n": 2}


def test_short_and_long_inputs_are_length():
    data = encode(tc())
    for bad in (b"", b"GH", data[:19], b"\0" * (codec.MAX_MESSAGE_BYTES + 1)):
        with pytest.raises(DecodeError) as ei:
            decode(bad)
        assert ei.value.reason == "length"


def test_truncated_fixed_message_is_length():
    # Drop one float worth of body but keep a valid CRC: size is wrong for the type.
    data = encode(js())
    with pytest.raises(DecodeError) as ei:
        decode(reseal(data[:-12] + data[-4:]))
    assert ei.value.reason == "length"


def test_flipped_byte_is_crc():
    data = bytearray(encode(js()))
    data[30] ^= 0x40
    with pytest.raises(DecodeError) as ei:
        decode(bytes(data))
    assert ei.value.reason == "crc"


def test_wrong_version_and_magic():
    data = bytearray(encode(tc()))
    data[2] = PROTOCOL_VERSION + 1
    with pytest.raises(DecodeError) as ei:
        decode(reseal(bytes(data)))
    assert ei.value.reason == "version"
    data = bytearray(encode(tc()))
    data[0:2] = b"XX"
    with pytest.raises(DecodeError) as ei:
        decode(reseal(bytes(data)))
    assert ei.value.reason == "version"


def test_unknown_type():
    data = bytearray(encode(tc()))
    data[3] = 99
    with pytest.raises(DecodeError) as ei:
        decode(reseal(bytes(data)))
    assert ei.value.reason == "type"


def test_bad_heartbeat_extra_is_type():
    fixed = encode(hb(extra={}))[:-4]
    for blob in (b"{not json", b"[1,2]", b"\xff\xfe"):
        with pytest.raises(DecodeError) as ei:
            decode(reseal(fixed + blob + b"\0\0\0\0"))
        assert ei.value.reason == "type"


@pytest.mark.parametrize(
    "msg",
    [
        js(q=(math.nan, 0.0)), js(qdot=(0.0, math.inf)), js(force_N=(-math.inf, 0.0)),
        tc(tau=(math.nan, 0.0)), tc(tau=(0.0, -math.inf)), tc(kn=math.nan),
        hb(success_rate=math.nan),
    ],
)  # fmt: skip
def test_nonfinite_floats_rejected(msg):
    data = encode(msg)  # encode is permissive on purpose: the receiver is the guard
    with pytest.raises(DecodeError) as ei:
        decode(data)
    assert ei.value.reason == "nonfinite"


def test_encode_rejects_out_of_range_integers():
    with pytest.raises(ValueError):
        encode(js(sender_id=-1))
    with pytest.raises(ValueError):
        encode(tc(seq=2**64))
    with pytest.raises(TypeError):
        encode("not a message")


def test_random_garbage_only_raises_decode_error():
    rng = random.Random(1)
    good = [encode(js()), encode(tc()), encode(hb())]
    reasons = set()
    for i in range(3000):
        if i % 2:
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 120)))
        else:
            buf = bytearray(rng.choice(good))
            for _ in range(rng.randrange(1, 4)):
                buf[rng.randrange(len(buf))] ^= rng.randrange(1, 256)
            data = bytes(buf)
        try:
            decode(data)
        except DecodeError as exc:
            assert exc.reason in codec.DECODE_REASONS
            reasons.add(exc.reason)
    assert {"length", "crc"} <= reasons


def test_joint_state_bytes_are_the_documented_layout():
    """The JointState encoding, built here by hand from the module docstring's layout (header, body, CRC32,
    the first 8 bytes of keyed BLAKE2s under the plant's direction key), without and with a tag."""
    import hashlib

    from protocol.security import Authenticator

    m = js()
    body = struct.pack("<2sBBIQqq6dII", b"GH", PROTOCOL_VERSION, codec.MSG_JOINT_STATE, m.sender_id, m.seq,
                       m.plant_time_ns, m.send_time_ns, *m.q, *m.qdot, *m.force_N, m.flags, m.pass_index)
    plain = body + struct.pack("<I", zlib.crc32(body))
    assert encode(m) == plain
    key = bytes(range(32))
    tagged_body = body[:2] + bytes([PROTOCOL_VERSION | codec.AUTH_FLAG]) + body[3:]
    tagged = tagged_body + struct.pack("<I", zlib.crc32(tagged_body))
    plant_key = hashlib.blake2s(key, person=b"gh-plant").digest()
    tag = hashlib.blake2s(tagged, key=plant_key, digest_size=8).digest()
    assert encode(m, Authenticator(key)) == tagged + tag


def _documented_bytes(fmt: str, mtype: int, fields, key: bytes | None, person: bytes) -> bytes:
    """A state's or a command's encoding built by hand from the module docstring's layout (header, body, CRC32,
    then with a key the first 8 bytes of keyed BLAKE2s under the sender's direction key): not through the codec,
    which encode() and the from-fields functions share."""
    import hashlib

    version = PROTOCOL_VERSION if key is None else PROTOCOL_VERSION | codec.AUTH_FLAG
    body = struct.pack("<2sBB" + fmt, b"GH", version, mtype, *fields)
    out = body + struct.pack("<I", zlib.crc32(body))
    if key is None:
        return out
    direction_key = hashlib.blake2s(key, person=person).digest()
    return out + hashlib.blake2s(out, key=direction_key, digest_size=8).digest()


def test_encode_joint_state_from_fields_is_encode_of_the_message():
    """codec.encode_joint_state, the encoder of one key the plant's per-cycle path reuses (joint_state_encoder) and
    encode(JointState) give the documented layout's bytes (built by hand, not by the codec they share), for random
    fields, signs, non-finite floats and the range edges; out-of-range integers raise ValueError as encode does."""
    from protocol.security import Authenticator

    rng = random.Random(3)
    key = bytes(range(1, 33))
    auth = Authenticator(key)
    floats = [0.0, -0.0, 1e300, -1e-300, math.inf, -math.inf, math.nan]
    encoders = {None: codec.joint_state_encoder(None), auth: codec.joint_state_encoder(auth)}  # one per key, reused
    for i in range(300):
        f = [rng.choice(floats) if i % 5 == 0 else rng.uniform(-1e3, 1e3) for _ in range(6)]
        ints = [rng.randrange(2**32), rng.randrange(2**64), rng.randrange(-2**63, 2**63), rng.randrange(-2**63, 2**63)]
        flags, pass_index = rng.randrange(2**32), rng.randrange(2**32)
        m = JointState(ints[0], ints[1], ints[2], ints[3], (f[0], f[1]), (f[2], f[3]), (f[4], f[5]), flags, pass_index)
        for a, k in ((None, None), (auth, key)):
            want = _documented_bytes("IQqq6dII", codec.MSG_JOINT_STATE, (*ints, *f, flags, pass_index), k, b"gh-plant")
            assert codec.encode_joint_state(*ints, *f, flags, pass_index, a) == want
            assert encoders[a](*ints, *f, flags, pass_index) == want  # the plant's send_state's encoder
            assert encode(m, a) == want
    for bad in (dict(sender_id=2**32), dict(seq=-1), dict(flags=-1), dict(pass_index=2**32)):
        m = js(**bad)
        with pytest.raises(ValueError):
            codec.encode_joint_state(m.sender_id, m.seq, m.plant_time_ns, m.send_time_ns, *m.q, *m.qdot,
                                     *m.force_N, m.flags, m.pass_index)
        with pytest.raises(ValueError):
            encoders[auth](m.sender_id, m.seq, m.plant_time_ns, m.send_time_ns, *m.q, *m.qdot, *m.force_N, m.flags,
                           m.pass_index)


def test_encode_torque_command_from_fields_is_encode_of_the_message():
    """codec.encode_torque_command (the controller's per-cycle path) and encode(TorqueCommand) give the documented
    layout's bytes (built by hand), tagged with the controller's direction key (never verifying as the plant's)."""
    from protocol.security import Authenticator

    rng = random.Random(4)
    key = bytes(range(2, 34))
    auth = Authenticator(key)
    for i in range(300):
        f = [math.nan if i % 7 == 0 else rng.uniform(-300, 300) for _ in range(3)]
        ints = [rng.randrange(2**32), rng.randrange(2**64), rng.randrange(2**64), rng.randrange(-2**63, 2**63),
                rng.randrange(-2**63, 2**63)]
        flags = rng.randrange(2**32)
        m = TorqueCommand(*ints, (f[0], f[1]), f[2], flags)
        for a, k in ((None, None), (auth, key)):
            want = _documented_bytes("IQQqq3dI", codec.MSG_TORQUE_COMMAND, (*ints, *f, flags), k, b"gh-ctrl ")
            assert codec.encode_torque_command(*ints, *f, flags, a) == want
            assert encode(m, a) == want
    tagged = encode(tc(), auth)
    assert decode(tagged, auth) == tc()
    assert not auth.verify(1, tagged[:-8], tagged[-8:])  # ROLE_PLANT's key: another tag
    with pytest.raises(ValueError):
        codec.encode_torque_command(-1, 0, 0, 0, 0, 0.0, 0.0, 0.0, 0)
