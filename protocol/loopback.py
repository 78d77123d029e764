"""An in-process transport pair: the same Transport API, codec, InboundFilter and fault injection as the
Zenoh and CAN backends, with no threads and no sockets (ros2_control's mock hardware, for our wire).

    plant, controller = loopback_pair(clock=fake_clock)
    controller.send(cmd)          # encoded, through the sender's FaultInjector, decoded + filtered
    plant.recv(0.0)               # at the receiver, queued in arrival order
    plant.pump_due()              # delayed / reordered items whose (injected) time has come

Delivery is synchronous: a send() that is not delayed by a fault is in the peer's queue when it
returns, so a test drives both sides cycle by cycle, deterministically.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from protocol import codec
from protocol.faults import FaultConfig
from protocol.messages import Message, Role
from protocol.transport import InboundFilterConfig, Transport


class LoopbackTransport(Transport):
    def __init__(self, role: Role | str, filter_config: InboundFilterConfig | None = None,
                 faults: FaultConfig | None = None, clock: Callable[[], float] = time.monotonic, name: str = "",
                 auth=None, restart_holdoff_s: float = 0.5):
        super().__init__(role, filter_config, faults, clock=clock, name=name or f"loopback-{Role.of(role).label}",
                         pump_thread=False, auth=auth, restart_holdoff_s=restart_holdoff_s)
        self.peer: LoopbackTransport | None = None

    def _encode(self, msg: Message) -> bytes:
        return codec.encode(msg, self._auth_for(msg))

    def _control_item(self, payload: bytes) -> bytes:
        return payload

    def _decode(self, item: bytes) -> Message:
        return codec.decode(item, self.data_auth, hello_auth=self.hello_auth)

    def _write(self, item: bytes) -> None:
        peer = self.peer
        if peer is not None and not peer._closed:
            peer._deliver(item)

    def _close_backend(self) -> None:
        self.peer = None

    def wait_for_peer(self, timeout_s: float | None = None) -> bool:
        return self.peer is not None


def loopback_pair(*, plant_filter: InboundFilterConfig | None = None,
                  controller_filter: InboundFilterConfig | None = None, plant_faults: FaultConfig | None = None,
                  controller_faults: FaultConfig | None = None,
                  clock: Callable[[], float] = time.monotonic,
                  auth=None) -> tuple[LoopbackTransport, LoopbackTransport]:
    """(plant end, controller end), joined. Faults apply on the named side's sends; auth: a
    protocol.security.Authenticator (both ends tag and verify, as with security.mode mac)."""
    plant = LoopbackTransport("plant", plant_filter, plant_faults, clock, auth=auth)
    controller = LoopbackTransport("controller", controller_filter, controller_faults, clock, auth=auth)
    plant.peer, controller.peer = controller, plant
    return plant, controller
