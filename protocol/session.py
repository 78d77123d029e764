"""Per-session keys: the handshake both sides run before any state, command or heartbeat may pass.

Why: the rig key (a service's key file) outlives its processes. Messages tagged with it alone stay valid
forever, so a recording of an earlier session, replayed into a later one, carries valid tags; the seq rules
and the plant's check of the state seqs it sent stop most of it, but replayed STATES could still pre-empt the
real plant's seqs at the controller (a denial of service). With a key per session nothing of one session
verifies in another.

Messages. Hello(role, nonce, echo), tagged under the rig key's direction keys; every other message is tagged
under the session key's (protocol.security: derive_session_key, BLAKE2s keyed with the rig key over both
nonces). Nonces are NONCE_BITS random bits; echo = the peer's nonce a Hello answers (0: none).

    plant                                                   controller
      Hello(np, 0)          "pair with me: my pending nonce"  ->
                       <-   Hello(nc, np)  "I answer np with my nonce nc"
      key K(np, nc); a fresh pending nonce
      Hello(np, nc)         "session (np, nc) is on"          ->   key K(np, nc)

Why it resists replay: the plant takes a session only from a Hello echoing its PENDING nonce, fresh and used
once (no recording can echo it: that takes the rig key); the controller takes a session only from a Hello
echoing its own nonce, fresh per controller process, and never goes back to a plant nonce it used before.
A replayed Hello of any kind is answered (Hellos are cheap and 1:1) but changes no key: a controller that is in
session is only re-confirmed.

Who sends what. The plant, while it has no session, offers Hello(pending, 0) with each heartbeat it sends; the
controller, until confirmed, sends Hello(nc, last offer seen or 0) with each of its heartbeats. Every Hello
received is answered at once: the plant confirms a controller in session (Hello(np, nc)) or offers its pending
nonce; the controller answers an offer (Hello(nc, offer)), unless it said it is leaving (a STOPPING heartbeat) or it
is in a session whose plant is still talking (restart holdoff: the offer is a replay, or meant for another
controller).

Re-pairing. A restarted controller (new process, new nonce) gets the plant's pending nonce in answer to its
first Hello and takes over at once: the plant switches keys and forgets the old controller's streams (the old
key verifies nothing any more). A serving plant drops its key at the end of each session (`end_session`:
plant.serve re-arms, after its parting STOPPING heartbeat) and offers a fresh nonce; a controller still
listening answers it and is re-keyed; a restarted plant's offers are answered once the old one has been silent
for the restart holdoff.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable

from protocol.messages import Hello, Role
from protocol.security import Authenticator, new_nonce

RETIRED_NONCES = 64  # plant nonces a controller remembers having used (it never goes back to one)


class SessionHandshake:
    """One side's handshake state machine: no I/O; thread-safe (the receive threads and the sender call it).

    offer(sender_id) -> Hello | None           what to send with an own heartbeat (None: nothing)
    on_hello(hello, sender_id) -> (reply or None, new session Authenticator or None)
    auth                                       the current session's Authenticator (None: no session)
    """

    def __init__(self, role: Role, rig: Authenticator, nonce: Callable[[], int] = new_nonce):
        self.role = Role.of(role)
        self.rig = rig
        self._new_nonce = nonce
        self._lock = threading.Lock()
        self._seq = 0
        self.auth: Authenticator | None = None
        self.nonces: tuple[int, int] | None = None  # (plant nonce, controller nonce) of the current session
        self.sessions = 0  # session keys taken
        self.leaving = False  # the controller said STOPPING: it answers no more offers
        if self.role is Role.PLANT:
            self.pending = nonce()  # the nonce the next session will use
        else:
            self.nonce = nonce()
            self._offer = 0  # the latest plant offer seen
            self._retired: deque[int] = deque(maxlen=RETIRED_NONCES)

    def _hello(self, sender_id: int, nonce: int, echo: int) -> Hello:
        self._seq += 1
        return Hello(sender_id, self._seq, self.role, nonce, echo)

    def offer(self, sender_id: int) -> Hello | None:
        with self._lock:
            if self.role is Role.PLANT:
                return self._hello(sender_id, self.pending, 0) if self.auth is None else None
            if self.auth is None and not self.leaving:
                return self._hello(sender_id, self.nonce, self._offer)
            return None

    def on_hello(self, h: Hello, sender_id: int, peer_quiet: bool = True) -> tuple[Hello | None, Authenticator | None]:
        """A verified Hello of the peer's role: what to answer, and the new session's Authenticator when this
        Hello began one (the caller switches keys before it sends the answer). peer_quiet: the peer sent
        nothing valid for the restart holdoff, or said it leaves (a controller in session answers offers only
        then: its plant re-armed or restarted, rather than an offer replayed or meant for another controller)."""
        with self._lock:
            if self.role is Role.PLANT:
                return self._plant_on_hello(h, sender_id)
            return self._controller_on_hello(h, sender_id, peer_quiet)

    def _plant_on_hello(self, h: Hello, sender_id: int):
        current = self.nonces
        if current is not None and h.nonce == current[1]:  # the controller in session: confirm again
            return self._hello(sender_id, current[0], current[1]), None
        if h.echo == self.pending:  # answers the pending nonce: a live key holder, a new session
            np = self.pending
            self.pending = self._new_nonce()
            self._take(np, h.nonce)
            return self._hello(sender_id, np, h.nonce), self.auth
        return self._hello(sender_id, self.pending, 0), None  # anything else: offer the pending nonce

    def _controller_on_hello(self, h: Hello, sender_id: int, peer_quiet: bool):
        if h.echo == self.nonce:  # a plant confirms a session with our nonce
            if self.nonces is not None and self.nonces[0] == h.nonce:
                return None, None  # the one we are in
            if h.nonce in self._retired:
                return None, None  # an earlier session of ours, replayed
            if self.nonces is not None:
                self._retired.append(self.nonces[0])
            self._take(h.nonce, self.nonce)
            return None, self.auth
        if h.echo == 0 and not self.leaving and (self.auth is None or peer_quiet):  # an offer: answer it
            self._offer = h.nonce
            return self._hello(sender_id, self.nonce, h.nonce), None
        return None, None  # a confirmation for another controller

    def _take(self, nonce_plant: int, nonce_controller: int) -> None:
        self.nonces = (nonce_plant, nonce_controller)
        self.auth = self.rig.session(nonce_plant, nonce_controller)
        self.sessions += 1

    def end_session(self) -> None:
        """Drop the session key (a serving plant between sessions): nothing of it verifies any more."""
        with self._lock:
            if self.role is Role.CONTROLLER and self.nonces is not None:
                self._retired.append(self.nonces[0])
            self.auth = None
            self.nonces = None
            self.leaving = False

    def adopt(self, nonce_plant: int, nonce_controller: int) -> Authenticator:
        """Take the session (nonce_plant, nonce_controller) as if a handshake had made it (tests and benches
        that inject encoded messages)."""
        with self._lock:
            self._take(nonce_plant, nonce_controller)
            return self.auth
