"""Message authentication: the run key, its file, and the truncated MAC every command and heartbeat carries.

Why: CRC32 catches corruption, not forgery. Anyone who can reach an endpoint (a third process on the same
host opening a Zenoh session, a node on the CAN bus) can read the state key and answer it with its own
torques, sender id and sequence numbers. With `security.mode: mac` (the default) every message carries a
keyed MAC over its whole encoding, and nothing is acted on unless the tag verifies.

MAC: keyed BLAKE2s (hashlib, the standard library; BLAKE2 in keyed mode is a PRF, no HMAC construction
needed), truncated as AUTOSAR SecOC does: 64 bits on Zenoh and CAN FD, 32 bits on classic CAN (one extra
8-byte authenticator frame per message; see protocol/can_codec.py). The freshness value is the message's
sequence number, inside the MAC'd data; receivers accept it only strictly above the last one and at most
`transport.inbound.seq_window` ahead (protocol/transport.py InboundFilter).

Session keys (protocol.session, docs/security.md): the run key signs only the session handshake's Hellos;
every other message is tagged under the session's key, derive_session_key(run key, both sides' nonces), so
nothing recorded in one session verifies in another.

Keys: one 256-bit run key, two direction keys derived from it and from each session key (BLAKE2s
personalisation "gh-plant" / "gh-ctrl "): what the plant signs can never verify as something the controller
sent, and the other way round. The key lives in a file that only its owner may read (mode 0600 or 0400, a
regular file, not a symlink); anything else is refused (a ConfigError: exit 2). `grind up` makes a fresh key
per run in its private 0700 temporary directory and removes it as soon as both children have read it; services
read `security.key_path` (`grind keygen PATH` writes one).

Key file format: the key as hex on one line (32..128 hex digits = 16..64 bytes).
"""

from __future__ import annotations

import atexit
import hashlib
import hmac
import os
import secrets
import shutil
import stat
import tempfile
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from protocol.messages import NONCE_BITS, ROLE_CONTROLLER, ROLE_PLANT

KEY_BYTES = 32
MIN_KEY_BYTES = 16
MAX_KEY_BYTES = 64  # BLAKE2s keys are at most 32 bytes: longer keys are hashed down first
KEY_PATH_ENV = "GRIND_KEY_PATH"  # a PATH (never the key) used when security.key_path is null
_PERSON = {ROLE_PLANT: b"gh-plant", ROLE_CONTROLLER: b"gh-ctrl "}
_SESSION_PERSON = b"gh-sess "
_SESSION_LABEL = b"grind-hil session key v1"


class KeyFileError(ValueError):
    """The key file is missing, unreadable, too open, or does not hold a key."""


class SecurityConfig(BaseModel):
    """The `security` section: message authentication on both transports."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["mac", "off"] = Field(
        default="mac",
        description="mac: every message carries a keyed MAC and unauthenticated input is rejected; off: "
        "no MAC (printed in the start line)",
    )
    key_path: str | None = Field(
        default=None,
        description=f"run key file (hex, mode 0600 or 0400, else refused); null = ${KEY_PATH_ENV}; "
        "`grind up` sets one per run",
    )
    restart_holdoff_s: float = Field(
        default=0.5,
        ge=0.0,
        le=3600.0,
        description="a peer's restart heartbeat (seq 0) is honoured only after this long without a valid "
        "message from it, s (a replayed one during a run changes nothing)",
    )

    @field_validator("mode", mode="before")
    @classmethod
    def _yaml_off(cls, v):
        # YAML 1.1 reads a bare `off` as false: `security.mode: off` must still mean "off"
        return "off" if v is False else v


def generate_key() -> bytes:
    return secrets.token_bytes(KEY_BYTES)


def write_key_file(path: str | Path, key: bytes | None = None) -> Path:
    """Create PATH (it must not exist) with mode 0600 and a key (fresh unless given). Returns the path."""
    key = generate_key() if key is None else key
    path = Path(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    try:
        os.fchmod(fd, 0o600)  # whatever the umask
        os.write(fd, key.hex().encode() + b"\n")
    finally:
        os.close(fd)
    return path


def ephemeral_key_file() -> Path:
    """A fresh run key in a private (0700) temporary directory, removed when this interpreter exits: for
    tests and benchmarks that start the daemons themselves (`grind up` removes its own once both are ready)."""
    d = tempfile.mkdtemp(prefix="grind-key-")
    atexit.register(shutil.rmtree, d, True)
    return write_key_file(Path(d) / "run.key")


def load_key(path: str | Path) -> bytes:
    """The key in PATH; KeyFileError unless it is a regular file only its owner can read or write."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except OSError as e:
        raise KeyFileError(f"cannot open key file {path}: {e.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise KeyFileError(f"key file {path} is not a regular file")
        mode = stat.S_IMODE(st.st_mode)
        if mode & 0o077 or mode & 0o100:
            raise KeyFileError(f"key file {path} has mode {mode:04o}: it must be 0600 (or 0400), readable by "
                               "its owner only")
        if st.st_uid != os.geteuid():
            raise KeyFileError(f"key file {path} belongs to uid {st.st_uid}, not to this process ({os.geteuid()})")
        text = os.read(fd, 4 * MAX_KEY_BYTES + 64)
    finally:
        os.close(fd)
    try:
        key = bytes.fromhex(text.decode("ascii").strip())
    except (UnicodeDecodeError, ValueError):
        raise KeyFileError(f"key file {path} does not hold a hex key") from None
    if not MIN_KEY_BYTES <= len(key) <= MAX_KEY_BYTES:
        raise KeyFileError(f"key in {path} is {len(key)} bytes, expected {MIN_KEY_BYTES}..{MAX_KEY_BYTES}")
    return key


def new_nonce() -> int:
    """A session nonce: NONCE_BITS random bits, never 0 (0 means "no nonce" in a Hello)."""
    while True:
        n = secrets.randbits(NONCE_BITS)
        if n:
            return n


def derive_session_key(rig_key: bytes, nonce_plant: int, nonce_controller: int) -> bytes:
    """The session key: keyed BLAKE2s (a PRF, as HKDF's expand step) of both sides' nonces under the rig key,
    with its own personalisation, so it is independent of the rig key's direction keys and of every other
    session's key: 32 bytes = BLAKE2s(key = rig key, person = "gh-sess ", label || nonce_plant || nonce_controller)."""
    if len(rig_key) > 32:
        rig_key = hashlib.blake2s(rig_key).digest()
    for n in (nonce_plant, nonce_controller):
        if not 0 < n < 1 << NONCE_BITS:
            raise ValueError(f"nonce must be 1..2**{NONCE_BITS} - 1")
    data = _SESSION_LABEL + nonce_plant.to_bytes(8, "little") + nonce_controller.to_bytes(8, "little")
    return hashlib.blake2s(data, key=rig_key, person=_SESSION_PERSON).digest()


class Authenticator:
    """Truncated keyed-BLAKE2s tags for the two directions of one rig (or of one session). Thread-safe (no
    shared mutable state).

    tag(role, data, n): the first n bytes of BLAKE2s(direction key of `role`, data), n <= 32.
    verify(role, data, tag): constant-time comparison against tag(role, data, len(tag)).
    session(nonce_plant, nonce_controller): the Authenticator of the session key derived from this key.
    """

    __slots__ = ("_key", "_proto", "tag_bytes")

    def __init__(self, key: bytes, tag_bytes: int = 8):
        if not MIN_KEY_BYTES <= len(key) <= MAX_KEY_BYTES:
            raise ValueError(f"key must be {MIN_KEY_BYTES}..{MAX_KEY_BYTES} bytes")
        if len(key) > 32:
            key = hashlib.blake2s(key).digest()
        self._key = key
        self.tag_bytes = tag_bytes
        # One keyed, personalised prototype per (direction, length): copy() skips the key block per call.
        self._proto = {
            (role, n): hashlib.blake2s(key=hashlib.blake2s(key, person=person).digest(), digest_size=n)
            for role, person in _PERSON.items()
            for n in (4, 8)
        }

    def session(self, nonce_plant: int, nonce_controller: int) -> Authenticator:
        return Authenticator(derive_session_key(self._key, nonce_plant, nonce_controller), self.tag_bytes)

    def prototype(self, role: int, n: int):
        """The keyed hash object of `role`'s n-byte tags; copy() it and update the copy (tag() does that)."""
        return self._proto[(role, n)]

    def tag(self, role: int, data, n: int | None = None) -> bytes:
        h = self._proto[(role, n or self.tag_bytes)].copy()
        h.update(data)
        return h.digest()

    def verify(self, role: int, data, tag: bytes) -> bool:
        proto = self._proto.get((role, len(tag)))
        if proto is None:
            return False
        h = proto.copy()
        h.update(data)
        return hmac.compare_digest(h.digest(), tag)


def authenticator_for(config: SecurityConfig) -> Authenticator | None:
    """None when mode is off; else an Authenticator with the configured key (KeyFileError if none)."""
    if config.mode == "off":
        return None
    path = config.key_path or os.environ.get(KEY_PATH_ENV)
    if not path:
        raise KeyFileError(f"security.mode is mac but no key: set security.key_path (or ${KEY_PATH_ENV}); "
                           "`grind keygen PATH` writes one, `grind up` makes one per run")
    return Authenticator(load_key(path))


def describe(config: SecurityConfig) -> str:
    """The start line's security part."""
    if config.mode == "off":
        return "security OFF (no MAC: anyone who reaches the endpoints can command this rig)"
    return "security mac (BLAKE2s, 64-bit tags; 32-bit on classic CAN)"
