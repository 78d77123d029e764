"""Compact binary codec for the Zenoh transport (and any byte-oriented transport).

Layout (little-endian, no padding):

    header   magic b"GH" (2) | version u8 | msg_type u8 | sender_id u32 | seq u64      16 bytes
    body     fixed per type (see _BODY_FORMATS); Heartbeat adds a UTF-8 JSON blob (extra)
    trailer  CRC32 (zlib.crc32) of header + body, u32                                   4 bytes

JointState = 92 bytes, TorqueCommand = 72 bytes, Heartbeat = 58 bytes + len(extra JSON).

`decode` checks, in this order, and raises DecodeError(reason) with reason in DECODE_REASONS:
  "length"    shorter than header + CRC, longer than MAX_MESSAGE_BYTES, or wrong size for its type
  "crc"       CRC32 mismatch (corruption on the wire)
  "version"   magic or PROTOCOL_VERSION mismatch (another protocol, or a peer built from other code)
  "type"      unknown message type, or a Heartbeat whose extra blob is not a JSON object
  "nonfinite" NaN or +-inf in any float field
CRC comes before version so that a corrupted version byte counts as corruption, not as a foreign peer.

`encode` does not validate finiteness: the receiver is the guard (the controller's safety layer must
not emit NaN torques in the first place). Integers out of their field's range raise ValueError.
Non-finite numbers inside Heartbeat.extra are sent as JSON NaN/Infinity and arrive as None, so that
a NaN in a statistic never costs a heartbeat (heartbeats keep the watchdog fed).
"""

from __future__ import annotations

import json
import math
import struct
import zlib

from protocol.messages import PROTOCOL_VERSION, Heartbeat, JointState, TorqueCommand

MAGIC = b"GH"
MAX_MESSAGE_BYTES = 65536

MSG_JOINT_STATE = 1
MSG_TORQUE_COMMAND = 2
MSG_HEARTBEAT = 3

DECODE_REASONS = ("length", "version", "type", "crc", "nonfinite")

_HEADER = "<2sBBIQ"
# Full fixed part (header + body) per type; the CRC is packed separately.
_JS = struct.Struct(_HEADER + "qq6dII")  # plant_time_ns, send_time_ns, q[2], qdot[2], force_N[2], flags, pass
_TC = struct.Struct(_HEADER + "Qqq3dI")  # state_seq, state_send_time_ns, send_time_ns, tau[2], kn, flags
_HB = struct.Struct(_HEADER + "qBBQQId")  # send_time_ns, role, status, cycles, misses, max_consec, success
_HEAD = struct.Struct(_HEADER)
_CRC = struct.Struct("<I")
_MIN_LEN = _HEAD.size + _CRC.size

_isfinite = math.isfinite
_crc32 = zlib.crc32


class DecodeError(ValueError):
    """Bytes that are not a valid message. `reason` is one of DECODE_REASONS."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def encode(msg: JointState | TorqueCommand | Heartbeat) -> bytes:
    """Encode one message; ValueError for out-of-range integers, TypeError for a non-message."""
    try:
        if type(msg) is JointState:
            q, qd, f = msg.q, msg.qdot, msg.force_N
            body = _JS.pack(
                MAGIC, PROTOCOL_VERSION, MSG_JOINT_STATE, msg.sender_id, msg.seq,
                msg.plant_time_ns, msg.send_time_ns, q[0], q[1], qd[0], qd[1], f[0], f[1],
                msg.flags, msg.pass_index,
            )  # fmt: skip
        elif type(msg) is TorqueCommand:
            tau = msg.tau
            body = _TC.pack(
                MAGIC, PROTOCOL_VERSION, MSG_TORQUE_COMMAND, msg.sender_id, msg.seq,
                msg.state_seq, msg.state_send_time_ns, msg.send_time_ns, tau[0], tau[1], msg.kn, msg.flags,
            )  # fmt: skip
        elif type(msg) is Heartbeat:
            fixed = _HB.pack(
                MAGIC, PROTOCOL_VERSION, MSG_HEARTBEAT, msg.sender_id, msg.seq,
                msg.send_time_ns, msg.role, msg.status, msg.cycles, msg.misses,
                msg.max_consecutive_misses, msg.success_rate,
            )  # fmt: skip
            extra = json.dumps(msg.extra, separators=(",", ":")).encode() if msg.extra else b""
            body = fixed + extra
        else:
            raise TypeError(f"cannot encode {type(msg).__name__}")
    except struct.error as exc:
        raise ValueError(f"{type(msg).__name__}: field out of range: {exc}") from exc
    if len(body) + _CRC.size > MAX_MESSAGE_BYTES:
        raise ValueError(f"message of {len(body) + _CRC.size} bytes exceeds {MAX_MESSAGE_BYTES}")
    return body + _CRC.pack(_crc32(body))


def _nonfinite_to_none(name: str) -> None:
    # json.loads parse_constant hook: NaN, Infinity, -Infinity inside extra become None.
    return None


def decode(data: bytes) -> JointState | TorqueCommand | Heartbeat:
    """Decode one message or raise DecodeError(reason). Never raises anything else for any bytes input."""
    n = len(data)
    if n < _MIN_LEN or n > MAX_MESSAGE_BYTES:
        raise DecodeError("length", f"{n} bytes")
    body_end = n - 4
    (crc,) = _CRC.unpack_from(data, body_end)
    if _crc32(memoryview(data)[:body_end]) != crc:
        raise DecodeError("crc")
    magic, version, msg_type, _sender, _seq = _HEAD.unpack_from(data)
    if magic != MAGIC or version != PROTOCOL_VERSION:
        raise DecodeError("version", f"magic {magic!r} version {version}")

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
                extra = json.loads(bytes(data[_HB.size : body_end]).decode("utf-8"), parse_constant=_nonfinite_to_none)
            except (UnicodeDecodeError, ValueError, RecursionError) as exc:
                raise DecodeError("type", f"Heartbeat extra: {exc}") from None
            if not isinstance(extra, dict):
                raise DecodeError("type", "Heartbeat extra is not a JSON object")
        return Heartbeat(sender_id, seq, send_t, role, status, cycles, misses, max_consec, success, extra)

    raise DecodeError("type", f"message type {msg_type}")
