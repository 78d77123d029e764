"""The shared-memory ring's format: the one contract between the producer (hil_core/telemetry/producer.py,
in the daemon) and the consumer (hil_core/telemetry/sender.py, the telemetry process).

A header (the producer's write position; the consumer's read position and record count; the capacity)
and `ring_kib` of records, each 24 bytes (kind, id, plant time, payload length) plus its payload padded
to 8 bytes, wrapping at the end. The producer writes the record, then publishes its new position (one
aligned 8-byte store); the consumer reads the position, copies the records out, then publishes how far
it has read. x86-64 keeps stores in order, which is all this needs; a weakly ordered CPU would need a
fence between the record and the position. At most `queue_cycles` records are in flight.

Record kinds: K_SCHEMA (JSON {channel, names}: the layout of later K_SCALARS records with the same id),
K_SCALARS (float64 values), K_ARM (joints, wheel centre and radii), K_SURFACE (x then heights; id 0 =
before, 1 = after), K_STYLE (JSON series style), K_STATIC (a pickled archetype), K_SCENE (JSON scene
parameters). A K_SCHEMA record is not counted against `queue_cycles` (only log calls are).
"""

from __future__ import annotations

import struct

RING_HEADER_BYTES = 192  # producer line, consumer line, constants: one 64-byte cache line each
HEAD_OFF = 0  # u64 bytes written (producer)
TAIL_OFF = 64  # u64 bytes read, u64 records read (consumer)
CAP_OFF = 128  # u64 capacity in bytes, u32 magic
RING_MAGIC = 0x47524E44
REC = struct.Struct("<IIdI4x")  # kind, id, plant time (s; NaN = static), payload bytes
U64 = struct.Struct("<Q")
U64x2 = struct.Struct("<QQ")
# record kinds
K_SCHEMA, K_SCALARS, K_ARM, K_SURFACE, K_STYLE, K_STATIC, K_SCENE = 1, 2, 3, 4, 5, 6, 7


def record_size(payload_bytes: int) -> int:
    return REC.size + ((payload_bytes + 7) & ~7)
