"""Transport over CAN (python-can): SocketCAN (vcan0 or real), udp_multicast (netns only), virtual.

Frames are defined by protocol/grinding.dbc and produced by protocol.can_codec. One transport item is the
tuple of frames of one message, so the fault injector drops / delays / duplicates whole messages, and
corrupts one frame of it (flip data bytes, change the DLC, or change the id).

Receive path (one thread): frame -> CanCodec.decode (reassembly, counter, range; rejections counted in
`rejects` under the codec's reasons, plus "bus" for a failing recv) -> Transport._deliver ->
InboundFilter (the same role / sender / seq / range checks as every transport) -> queue.

Sender identity: CAN data frames carry no sender id (the CAN id is the sender). Data frames are attributed
to the peer the InboundFilter paired with (by the peer's Heartbeat, which carries its 32-bit sender id),
so data before pairing is rejected as "sender", exactly as over Zenoh. A heartbeat with another SenderId
is refused by the codec before it can touch any stream state. Without authentication a second node
sending the same ids shows up as "counter" rejections (its counters interleave with the legitimate
ones); with it (`auth`, security.mode mac) its messages fail the MAC ("mac").

udp_multicast: every bus also receives its own frames; frames with ids this role transmits are dropped
(counted in `own_frames_dropped`). It may only be used inside a private network namespace whose only
interface is loopback (tools/netns_run.sh): the constructor checks socket.if_nameindex() and refuses
otherwise, so a stray config can never send multicast onto a real network.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import can

from protocol.can_codec import CanCodec
from protocol.can_config import CanConfig  # noqa: F401  (re-exported)
from protocol.codec import DecodeError
from protocol.faults import FaultConfig
from protocol.messages import Heartbeat, Hello, JointState, Message, Role, TorqueCommand
from protocol.transport import InboundFilterConfig, Transport

log = logging.getLogger(__name__)


def only_loopback() -> bool:
    """True if this process's network namespace has no interface but lo (safe for multicast)."""
    try:
        names = [name for _, name in socket.if_nameindex()]
    except OSError:
        return False
    return names == ["lo"]


def open_bus(config: CanConfig) -> can.BusABC:
    """The python-can bus for a config (refuses udp_multicast outside a loopback-only namespace)."""
    fd = config.layout == "fd"
    if config.interface == "udp_multicast":
        if not only_loopback():
            raise RuntimeError(
                "udp_multicast refused: this network namespace has interfaces other than lo "
                "(run inside tools/netns_run.sh)"
            )
        return can.Bus(interface="udp_multicast", channel=config.udp_group, port=config.udp_port,
                       hop_limit=1, fd=fd, receive_own_messages=False)  # fmt: skip
    if config.interface == "socketcan":
        return can.Bus(interface="socketcan", channel=config.channel, fd=fd,
                       receive_own_messages=config.receive_own_messages)  # fmt: skip
    return can.Bus(interface="virtual", channel=config.channel,
                   receive_own_messages=config.receive_own_messages)  # fmt: skip


class CanTransport(Transport):
    """Plant: sends JointState + its Heartbeat, receives TorqueCommand + the controller's Heartbeat.
    Controller: the mirror image. See the module docstring."""

    def __init__(
        self,
        role: Role | str,
        config: CanConfig | None = None,
        filter_config: InboundFilterConfig | None = None,
        faults: FaultConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        name: str = "",
        bus: can.BusABC | None = None,
        auth=None,
        restart_holdoff_s: float = 0.5,
    ):
        self.config = config or CanConfig()
        role = Role.of(role)
        name = name or f"can-{role.label}"
        super().__init__(role, filter_config, faults, clock=clock, name=name, auth=auth,
                         restart_holdoff_s=restart_holdoff_s)
        # data under the session key (none yet: refused as "session"), the handshake's Hellos under the rig key
        self.codec = CanCodec(
            self.config.layout, self.config.max_counter_gap, self.config.resync_after,
            on_reject=self.filter.reject, auth=self.data_auth, seq_window=self.filter.config.seq_window,
            restart_holdoff_ns=int(restart_holdoff_s * 1e9), hello_auth=self.hello_auth,
        )  # fmt: skip
        self._codec_lock = threading.RLock()  # the rx thread decodes; a session change resets streams
        self._my_role = role
        self._tx_types = (JointState, Heartbeat, Hello) if role is Role.PLANT else (TorqueCommand, Heartbeat, Hello)
        self._own_ids = self.codec.tx_ids(self._my_role)
        # Own frames come back only over udp_multicast (socketcan/virtual honour receive_own_messages).
        self._drop_own = self.config.interface == "udp_multicast"
        self.own_frames_dropped = 0
        self.frames_received = 0
        self.hellos_received = 0  # session Hellos that verified (the handshake's, and replays of them)
        self._bus = bus if bus is not None else open_bus(self.config)
        self._tx_lock = threading.Lock()
        self._paired = threading.Event()
        self._rx = threading.Thread(target=self._rx_loop, name=f"{name}-rx", daemon=True)
        self._rx.start()

    # ---- Transport hooks ---------------------------------------------------------------------------
    def _encode(self, msg: Message) -> tuple[can.Message, ...]:
        if type(msg) not in self._tx_types or (type(msg) in (Heartbeat, Hello) and msg.role != self._my_role):
            raise TypeError(f"{self.role.label} does not send {type(msg).__name__}")
        return tuple(self.codec.encode(msg))

    def _decode(self, item: Any) -> Message:
        return item  # the rx thread hands over messages already reassembled by the codec

    def _session_changed(self, auth) -> None:
        with self._codec_lock:
            self.codec.set_session(auth, self.role.peer)

    def _write(self, item: tuple[can.Message, ...]) -> None:
        with self._tx_lock:
            for frame in item:
                self._bus.send(frame)

    def _corrupt_item(self, item: tuple[can.Message, ...], rng, n_bytes: int) -> tuple[can.Message, ...]:
        frames = list(item)
        i = rng.randrange(len(frames))
        frames[i] = corrupt_frame(frames[i], rng, n_bytes)
        return tuple(frames)

    def _close_backend(self) -> None:
        self._rx.join(timeout=2.0 + self.config.rx_poll_s)
        try:
            self._bus.shutdown()
        except Exception as exc:  # already shut down
            log.debug("can bus shutdown: %s", exc)

    # ---- receive thread ----------------------------------------------------------------------------
    def _rx_loop(self) -> None:
        bus, codec, poll = self._bus, self.codec, self.config.rx_poll_s
        while not self._closed:
            try:
                frame = bus.recv(timeout=poll)
            except Exception as exc:  # bus gone (closed underneath us) or an OS error: log, keep going
                if self._closed:
                    return
                self.filter.reject("bus", f"bus recv failed: {exc}")
                time.sleep(poll)
                continue
            if frame is None:
                continue
            self.frames_received += 1
            if self._drop_own and frame.arbitration_id in self._own_ids:
                self.own_frames_dropped += 1
                continue
            try:
                with self._codec_lock:
                    msg = codec.decode(frame, data_sender_id=self.filter.peer_id or 0)
            except DecodeError as exc:
                self.filter.reject(exc.reason, exc)
                continue
            except Exception as exc:  # a codec bug must not kill the receive thread
                self.filter.reject("bus", exc)
                continue
            if msg is None:
                continue
            if type(msg) is Hello:
                self.hellos_received += 1  # verified (rig key): answered, never queued (Transport._on_hello)
            self._deliver(msg)
            if type(msg) is Heartbeat and self.filter.peer_id is not None:
                self._paired.set()

    # ---- extras ----------------------------------------------------------------------------------
    def wait_for_peer(self, timeout_s: float | None = None) -> bool:
        """Block until a Heartbeat of the peer has been accepted (pairing). CAN has no subscriptions to
        match, so the peer must be sending heartbeats meanwhile; keep sending yours while waiting."""
        return self._paired.wait(timeout_s)

    @property
    def codec_stats(self) -> dict[str, int]:
        return dict(self.codec.stats)

    @property
    def carries_heartbeat_extras(self) -> bool:
        return False  # the heartbeat frames carry the fixed fields only

    def backend_metrics(self) -> dict:
        """Frame counts, the codec's loss / resync counters, and whether the state's send time travels on
        the wire (classic frames have no room for it: the receiver stamps its own receive time, so a classic
        run's state_age_us and state_to_command_us start at the state's receipt; the plant's rtt_us is exact)."""
        return {
            "interface": self.config.interface,
            "layout": self.codec.layout,
            "frames_received": self.frames_received,
            "own_frames_dropped": self.own_frames_dropped,
            "codec": dict(self.codec.stats),
            "state_send_time": "carried" if self.codec.is_fd else "receipt",
            "hellos_received": self.hellos_received,
            "socket_drops": self.socket_drops(),
        }

    def socket_drops(self) -> int | None:
        """udp_multicast: the datagrams the kernel dropped at this bus's receive socket so far (receive
        buffer full while the rx thread was not reading: the `drops` column of /proc/net/udp, found by the
        socket's inode). None for other interfaces or where it cannot be read."""
        if self.config.interface != "udp_multicast":
            return None
        try:
            return udp_socket_drops(self._bus.fileno())
        except (OSError, ValueError, NotImplementedError):
            return None


def udp_socket_drops(fd: int) -> int | None:
    """The kernel's drop count of the UDP socket `fd` (/proc/net/udp, udp6: the last column, by inode)."""
    import os

    inode = str(os.fstat(fd).st_ino)
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            with open(table) as f:
                next(f)
                for line in f:
                    cols = line.split()
                    if len(cols) >= 13 and cols[9] == inode:
                        return int(cols[12])
        except FileNotFoundError:
            continue
    return None


def corrupt_frame(frame: can.Message, rng, n_bytes: int = 1) -> can.Message:
    """A corrupted copy of a frame: flip bits in n_bytes data bytes, change the DLC, or change the id."""
    data = bytearray(frame.data)
    mode = rng.randrange(3)
    arb = frame.arbitration_id
    if mode == 0 and data:
        for i in rng.sample(range(len(data)), min(n_bytes, len(data))):
            data[i] ^= rng.randrange(1, 256)
    elif mode == 1 or not data:
        # Another valid length for the frame kind, so the bus accepts it and the receiver must catch it.
        lengths = [n for n in ((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64) if frame.is_fd
                               else range(9)) if n != len(data)]  # fmt: skip
        n = rng.choice(lengths)
        data = (data + bytes(64))[:n]
    else:
        arb = arb ^ (1 << rng.randrange(11))
    return can.Message(arbitration_id=arb, data=bytes(data), is_extended_id=False, is_fd=frame.is_fd,
                       bitrate_switch=frame.bitrate_switch, check=False)  # fmt: skip
