"""Compact binary codec for the Zenoh transport (and any byte-oriented transport).

Layout (little-endian, no padding):

    header   magic b"GH" (2) | version u8 | msg_type u8 | sender_id u32 | seq u64      16 bytes
    body     fixed per type (see _BODY_FORMATS); Heartbeat adds a UTF-8 JSON blob (extra)
    trailer  CRC32 (zlib.crc32) of header + body, u32                                   4 bytes
    tag      authenticated messages only (security.mode mac): the first 8 bytes of keyed BLAKE2s over
             everything before it (header + body + CRC), with the sender role's direction key
             (protocol.security); such messages set bit 7 of the version byte (AUTH_FLAG)          8 bytes

JointState = 92 bytes, TorqueCommand = 72 bytes, Heartbeat = 58 bytes + len(extra JSON); + 8 with the tag.
Hello (the session handshake, protocol.session) = 37 bytes + the tag: role u8 | nonce u64 | echo u64.

Keys (protocol.session): a Hello is tagged under the rig key, everything else under the session key. A
receiver with sessions passes both (`auth` = the session's, None while it has none; `hello_auth` = the rig
key's); a message other than a Hello while it has no session is refused as "session".

`decode` checks, in this order, and raises DecodeError(reason) with reason in DECODE_REASONS:
  "length"    shorter than header + CRC, longer than MAX_MESSAGE_BYTES, or wrong size for its type
  "crc"       CRC32 mismatch (corruption on the wire)
  "version"   magic or PROTOCOL_VERSION mismatch (another protocol, or a peer built from other code)
  "mac"       with an Authenticator: no tag, or a tag that does not verify (forged, another key, or
              another session); without one: a tagged message (the peer runs security.mode mac, this side off)
  "session"   (sessions) a message other than a Hello before this side has a session key
  "key"       the message type does not belong to the key / channel it arrived on (`expect_type`)
  "type"      unknown message type, or a Heartbeat whose extra blob is not a JSON object
  "nonfinite" NaN or +-inf in any float field
CRC comes before version so that a corrupted version byte counts as corruption, not as a foreign peer;
the MAC comes before anything is parsed from the body, so nothing unauthenticated is ever interpreted.

`encode` does not validate finiteness: the receiver is the guard (the controller's safety layer must
not emit NaN torques in the first place). Integers out of their field's range raise ValueError.
Non-finite numbers inside Heartbeat.extra are sent as JSON NaN/Infinity and arrive as None, and so does
a number that overflows to inf when parsed (1e999), so that a NaN in a statistic never costs a heartbeat
(heartbeats keep the watchdog fed) and no extra is ever inf.
"""

from __future__ import annotations

import json
import math
import struct
import zlib

from protocol.messages import (
    PROTOCOL_VERSION,
    ROLE_CONTROLLER,
    ROLE_PLANT,
    Heartbeat,
    Hello,
    JointState,
    Message,
    TorqueCommand,
)

MAGIC = b"GH"
MAX_MESSAGE_BYTES = 65536

MSG_JOINT_STATE = 1
MSG_TORQUE_COMMAND = 2
MSG_HEARTBEAT = 3
MSG_HELLO = 4

DECODE_REASONS = ("length", "version", "type", "crc", "nonfinite", "mac", "key", "session")
AUTH_FLAG = 0x80  # in the version byte: a tag follows the CRC
TAG_BYTES = 8
_VERSION_AUTH = PROTOCOL_VERSION | AUTH_FLAG

_HEADER = "<2sBBIQ"
# Full fixed part (header + body) per type; the CRC is packed separately.
_JS = struct.Struct(_HEADER + "qq6dII")  # plant_time_ns, send_time_ns, q[2], qdot[2], force_N[2], flags, pass
_TC = struct.Struct(_HEADER + "Qqq3dI")  # state_seq, state_send_time_ns, send_time_ns, tau[2], kn, flags
_HB = struct.Struct(_HEADER + "qBBQQId")  # send_time_ns, role, status, cycles, misses, max_consec, success
_HELLO = struct.Struct(_HEADER + "BQQ")  # role, nonce, echo
_HEAD = struct.Struct(_HEADER)
_CRC = struct.Struct("<I")
_MIN_LEN = _HEAD.size + _CRC.size
_HB_ROLE_OFFSET = _HEAD.size + 8  # Heartbeat.role: after the header and send_time_ns
_HELLO_ROLE_OFFSET = _HEAD.size  # Hello.role: right after the header

_isfinite = math.isfinite
_crc32 = zlib.crc32


class DecodeError(ValueError):
    """Bytes that are not a valid message. `reason` is one of DECODE_REASONS."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def encode(msg: Message | Hello, auth=None) -> bytes:
    """Encode one message; ValueError for out-of-range integers, TypeError for a non-message.

    auth: a protocol.security.Authenticator to append the tag (signed with the sender role's key)."""
    version = PROTOCOL_VERSION if auth is None else PROTOCOL_VERSION | AUTH_FLAG
    if type(msg) is JointState:
        q, qd, f = msg.q, msg.qdot, msg.force_N
        return encode_joint_state(msg.sender_id, msg.seq, msg.plant_time_ns, msg.send_time_ns, q[0], q[1], qd[0],
                                  qd[1], f[0], f[1], msg.flags, msg.pass_index, auth)
    try:
        if type(msg) is TorqueCommand:
            tau = msg.tau
            return encode_torque_command(msg.sender_id, msg.seq, msg.state_seq, msg.state_send_time_ns,
                                         msg.send_time_ns, tau[0], tau[1], msg.kn, msg.flags, auth)
        if type(msg) is Heartbeat:
            fixed = _HB.pack(
                MAGIC, version, MSG_HEARTBEAT, msg.sender_id, msg.seq,
                msg.send_time_ns, msg.role, msg.status, msg.cycles, msg.misses,
                msg.max_consecutive_misses, msg.success_rate,
            )  # fmt: skip
            extra = json.dumps(msg.extra, separators=(",", ":")).encode() if msg.extra else b""
            body = fixed + extra
        elif type(msg) is Hello:
            body = _HELLO.pack(MAGIC, version, MSG_HELLO, msg.sender_id, msg.seq, msg.role, msg.nonce, msg.echo)
        else:
            raise TypeError(f"cannot encode {type(msg).__name__}")
    except struct.error as exc:
        raise ValueError(f"{type(msg).__name__}: field out of range: {exc}") from exc
    n = len(body) + _CRC.size + (0 if auth is None else TAG_BYTES)
    if n > MAX_MESSAGE_BYTES:
        raise ValueError(f"message of {n} bytes exceeds {MAX_MESSAGE_BYTES}")
    out = body + _CRC.pack(_crc32(body))
    if auth is None:
        return out
    role = ROLE_PLANT if type(msg) is JointState else ROLE_CONTROLLER if type(msg) is TorqueCommand else msg.role
    return out + auth.tag(role, out, TAG_BYTES)


def joint_state_encoder(auth=None):
    """The one JointState encoding, with its key bound: a function of the fields (sender_id, seq, plant_time_ns,
    send_time_ns, q1, q2, qd1, qd2, fx, fy, flags, pass_index) -> the frame (header + body, CRC32, the plant
    role's tag under `auth`). The plant's send every cycle (protocol.transport.Transport.send_state) keeps one per
    key: the struct, the CRC and the keyed hash state are looked up once, and a frame costs one Python call
    instead of three (on this VM right after the timer's sleep ~7.8 against ~8.7 us, bench/bench_cold_calls.py;
    docs/plant.md). encode_joint_state makes one per call."""
    version = PROTOCOL_VERSION if auth is None else _VERSION_AUTH
    pack, crc_pack, crc32 = _JS.pack, _CRC.pack, _crc32
    tag_copy = None if auth is None else auth.prototype(ROLE_PLANT, TAG_BYTES).copy

    def encode(sender_id: int, seq: int, plant_time_ns: int, send_time_ns: int, q1: float, q2: float, qd1: float,
               qd2: float, fx: float, fy: float, flags: int, pass_index: int) -> bytes:
        try:
            body = pack(MAGIC, version, MSG_JOINT_STATE, sender_id, seq, plant_time_ns, send_time_ns, q1, q2, qd1, qd2,
                        fx, fy, flags, pass_index)
        except struct.error as exc:
            raise ValueError(f"JointState: field out of range: {exc}") from exc
        out = body + crc_pack(crc32(body))
        if tag_copy is None:
            return out
        h = tag_copy()  # the keyed, personalised prototype's copy (protocol.security.Authenticator)
        h.update(out)
        return out + h.digest()

    return encode


def encode_joint_state(sender_id: int, seq: int, plant_time_ns: int, send_time_ns: int, q1: float, q2: float,
                       qd1: float, qd2: float, fx: float, fy: float, flags: int, pass_index: int,
                       auth=None) -> bytes:
    """encode(JointState(...), auth) from the fields themselves (encode calls it): joint_state_encoder(auth)'s
    frame."""
    return joint_state_encoder(auth)(sender_id, seq, plant_time_ns, send_time_ns, q1, q2, qd1, qd2, fx, fy, flags,
                                     pass_index)


def encode_torque_command(sender_id: int, seq: int, state_seq: int, state_send_time_ns: int, send_time_ns: int,
                          tau1: float, tau2: float, kn: float, flags: int, auth=None) -> bytes:
    """encode(TorqueCommand(...), auth) from the fields themselves: the one TorqueCommand encoding (encode calls
    it), and the controller's per-cycle send (Transport.send_command)."""
    try:
        body = _TC.pack(MAGIC, PROTOCOL_VERSION if auth is None else _VERSION_AUTH, MSG_TORQUE_COMMAND, sender_id,
                        seq, state_seq, state_send_time_ns, send_time_ns, tau1, tau2, kn, flags)
    except struct.error as exc:
        raise ValueError(f"TorqueCommand: field out of range: {exc}") from exc
    return _sealed(body, auth, ROLE_CONTROLLER)


def _sealed(body: bytes, auth, role: int) -> bytes:
    # body + CRC32, then (authenticated) the role's keyed tag over both, from the role's prepared hash state
    out = body + _CRC.pack(_crc32(body))
    if auth is None:
        return out
    h = auth.prototype(role, TAG_BYTES).copy()
    h.update(out)
    return out + h.digest()


def _nonfinite_to_none(name: str) -> None:
    # json.loads parse_constant hook: NaN, Infinity, -Infinity inside extra become None.
    return None


def _finite_float_or_none(text: str) -> float | None:
    # json.loads parse_float hook: 1e999 parses to inf; it arrives as None like a sent Infinity.
    v = float(text)
    return v if _isfinite(v) else None


# Heartbeat.extra's parser, made once: json.loads with hooks builds a JSONDecoder and its scanner per call (~8 us of
# Python on Zenoh's thread per heartbeat here, more when cold). decode() parses what json.loads(text, **hooks) does:
# a BOM or anything after the object is a ValueError from either.
_EXTRA_DECODER = json.JSONDecoder(parse_constant=_nonfinite_to_none, parse_float=_finite_float_or_none)

_MSG_ROLE = {MSG_JOINT_STATE: ROLE_PLANT, MSG_TORQUE_COMMAND: ROLE_CONTROLLER}


def decode(data: bytes, auth=None, expect_type: int | tuple[int, ...] | None = None,
           hello_auth=None) -> Message | Hello:
    """Decode one message or raise DecodeError(reason). Never raises anything else for any bytes input.

    auth: a protocol.security.Authenticator: the tag must verify (else "mac"); None: untagged only (unless
    hello_auth is given: then a session is expected and anything but a Hello is "session").
    hello_auth: the Authenticator a Hello's tag is verified with (None: auth's).
    expect_type: the msg_type (or types) the channel it arrived on carries (else "key")."""
    n = len(data)
    if n < _MIN_LEN or n > MAX_MESSAGE_BYTES:
        raise DecodeError("length", f"{n} bytes")
    tagged = n > _HEAD.size and data[2] & AUTH_FLAG
    end = n - TAG_BYTES if tagged else n
    if end < _MIN_LEN:
        raise DecodeError("length", f"{n} bytes")
    body_end = end - 4
    (crc,) = _CRC.unpack_from(data, body_end)
    if _crc32(memoryview(data)[:body_end]) != crc:
        raise DecodeError("crc")
    magic, version, msg_type, _sender, _seq = _HEAD.unpack_from(data)
    if magic != MAGIC or version & ~AUTH_FLAG != PROTOCOL_VERSION:
        raise DecodeError("version", f"magic {magic!r} version {version}")
    verifier = (hello_auth or auth) if msg_type == MSG_HELLO else auth
    if verifier is None and hello_auth is not None:
        raise DecodeError("session", f"type {msg_type} before the session handshake (sender {_sender}, seq {_seq})")
    if verifier is not None:
        if not tagged:
            raise DecodeError("mac", "message without a tag (the sender runs security.mode off?)")
        role = _MSG_ROLE.get(msg_type)
        if role is None and msg_type == MSG_HEARTBEAT and body_end > _HB_ROLE_OFFSET:
            role = data[_HB_ROLE_OFFSET]
        elif role is None and msg_type == MSG_HELLO and body_end > _HELLO_ROLE_OFFSET:
            role = data[_HELLO_ROLE_OFFSET]
        mv = memoryview(data)
        if role is None or not verifier.verify(role, mv[:end], bytes(mv[end:])):
            raise DecodeError("mac", f"tag does not verify (type {msg_type}, sender {_sender}, seq {_seq})")
    elif tagged:
        raise DecodeError("mac", "tagged message but security.mode is off here")
    if expect_type is not None and msg_type != expect_type and not (type(expect_type) is tuple
                                                                   and msg_type in expect_type):
        raise DecodeError("key", f"message type {msg_type} on the channel of type {expect_type}")

    if msg_type == MSG_JOINT_STATE:
        if body_end != _JS.size:
            raise DecodeError("length", f"JointState of {n} bytes")
        (_, _, _, sender_id, seq, plant_t, send_t, q0, q1, qd0, qd1, f0, f1, flags, pass_index) = _JS.unpack_from(data)
        if not (
            _isfinite(q0) and _isfinite(q1) and _isfinite(qd0) and _isfinite(qd1)
            and _isfinite(f0) and _isfinite(f1)
        ):  # fmt: skip
            raise DecodeError("nonfinite", "JointState")
        return JointState(sender_id, seq, plant_t, send_t, (q0, q1), (qd0, qd1), (f0, f1), flags, pass_index)

    if msg_type == MSG_TORQUE_COMMAND:
        if body_end != _TC.size:
            raise DecodeError("length", f"TorqueCommand of {n} bytes")
        (_, _, _, sender_id, seq, state_seq, state_send_t, send_t, t0, t1, kn, flags) = _TC.unpack_from(data)
        if not (_isfinite(t0) and _isfinite(t1) and _isfinite(kn)):
            raise DecodeError("nonfinite", "TorqueCommand")
        return TorqueCommand(sender_id, seq, state_seq, state_send_t, send_t, (t0, t1), kn, flags)

    if msg_type == MSG_HEARTBEAT:
        if body_end < _HB.size:
            raise DecodeError("length", f"Heartbeat of {n} bytes")
        (_, _, _, sender_id, seq, send_t, role, status, cycles, misses, max_consec, success) = _HB.unpack_from(data)
        if not _isfinite(success):
            raise DecodeError("nonfinite", "Heartbeat.success_rate")
        extra: dict = {}
        if body_end > _HB.size:
            try:
                extra = _EXTRA_DECODER.decode(bytes(data[_HB.size : body_end]).decode("utf-8"))
            except (UnicodeDecodeError, ValueError, RecursionError) as exc:
                raise DecodeError("type", f"Heartbeat extra: {exc}") from None
            if not isinstance(extra, dict):
                raise DecodeError("type", "Heartbeat extra is not a JSON object")
        return Heartbeat(sender_id, seq, send_t, role, status, cycles, misses, max_consec, success, extra)

    if msg_type == MSG_HELLO:
        if body_end != _HELLO.size:
            raise DecodeError("length", f"Hello of {n} bytes")
        (_, _, _, sender_id, seq, role, nonce, echo) = _HELLO.unpack_from(data)
        return Hello(sender_id, seq, role, nonce, echo)

    raise DecodeError("type", f"message type {msg_type}")
