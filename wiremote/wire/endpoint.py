"""One node on the wire, sans-IO: the node, its codec and the checks on what arrives.

In the manner of aioquic's QuicConnection, bytes and times go in, bytes and times come out:

    receive(datagram, addr, now_ns)   a datagram as it arrived, from where, when (the node's clock)
    handle_timer(now_ns, ...)         the timer it asked for fired
    datagrams_to_send()               [(peer, datagram, (sender, epoch, stream, message))] to send
    bodies_to_send()                  the same, the datagrams' bodies (Codec.sign adds the MAC)
    next_timer_ns()                   when it next wants handle_timer (None: never)
    take_events()                     the run log's records, rejections among them, in order

An arriving datagram passes the codec's checks (size, MAC, structure, replay window and
epochs, staleness against the node's own estimates of the sender's clock: wire/codec.py)
before the node sees it; a refused one is an `events.Rejected` with the codec's reason. A
newer epoch from a sender (a restarted process) is passed on to the node. A datagram of a
stream its sender does not send to this node (wire.codec.CARRIED) is refused before
anything else. The source of the latest accepted datagram of a stream the peer sends to
this node alone (BINDING_STREAMS: not the sync exchange, whose requests go to every peer
under one sequence) is the peer's address (`addresses`), as WireGuard does; a sync
datagram gives a peer its first address only (a robot learns the controller's so).

No socket, clock or asyncio: the simulator drives endpoints with the bytes its link
models carry, in virtual time; the services with a socket and the host's clock. Both
refuse the same datagrams for the same reasons.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Sequence

from wiremote.nodes import events as ev
from wiremote.nodes.events import Event
from wiremote.nodes.node import Node
from wiremote.wire.codec import (
    BINDING_STREAMS,
    STREAM_OF,
    Codec,
    Message,
    Parsed,
    ProtocolError,
    Streams,
    carried_to,
)

__all__ = ["Endpoint"]


class Endpoint:
    """A node (wiremote.nodes) and its end of the protocol (a Codec); see the module's text.

    `addresses` starts with the peers' given addresses (any hashable: a socket address, or a
    name in the simulator) and follows each peer's latest accepted datagram."""

    def __init__(
        self,
        node: Node,
        codec: Codec,
        addresses: dict[str, Hashable] | None = None,
        streams: Streams | None = None,
    ):
        self.node = node
        self.codec = codec
        codec.clocks = node.peer_clocks  # staleness judged against the node's own estimates
        self.addresses: dict[str, Hashable] = dict(addresses or {})
        # What this node is sent, per sender (default: the links', wire.codec.CARRIED).
        self.streams: Streams = carried_to(codec.name) if streams is None else streams
        self._events: list[Event] = []
        # The node's own methods, bound here: called after every input, they pass through.
        # handle_timer(now_ns, ...): the node's timer fired (each role's own inputs: the
        # camera's true pose); next_timer_ns(): when (the node's clock) it next wants that.
        self.handle_timer: Callable[..., None] = node.handle_timer  # type: ignore[attr-defined]
        self.next_timer_ns: Callable[[], int | None] = node.next_timer_ns

    def receive(
        self, datagram: bytes, addr: Hashable | None, now_ns: int, parsed: Parsed | None = None
    ) -> tuple[str, Message] | None:
        """One datagram from `addr` at now_ns (the node's clock): (sender, message) if accepted,
        after the node has handled it; None if refused (a Rejected event says why). `parsed`:
        what the datagram is known to parse to (Codec.decode)."""
        node = self.node
        try:
            sender, message = self.codec.decode(datagram, now_ns, self.streams, parsed)
        except ProtocolError as e:
            self._events.extend(node.take_events())  # the records stay in the order they happened
            where = "" if addr is None else f"{_address_text(addr)} "
            self._events.append(ev.Rejected(now_ns, e.reason, f"{where}{e.detail}"))
            return None
        if addr is not None and self.addresses.get(sender) != addr:  # the same place: most datagrams
            self._follow(sender, message, addr, now_ns)
        restarted = self.codec.restarted
        if restarted:
            for peer in restarted:
                node.peer_restarted(peer, now_ns)
            restarted.clear()
        node.handle_message(sender, message, now_ns)
        return sender, message

    def _follow(self, sender: str, message: Message, addr: Hashable, now_ns: int) -> None:
        """Where `sender` is now: a sync datagram gives only a first address; a datagram of a
        stream it sends this node alone moves it, if no datagram of that stream was sent later
        (a reordered one does not take the peer back), and the move is recorded."""
        known = self.addresses.get(sender)
        if known is None:
            self.addresses[sender] = addr
            return
        stream = STREAM_OF[type(message)]
        if stream not in BINDING_STREAMS:
            return
        if not self.codec.is_newest(sender, stream, message):
            return
        self.addresses[sender] = addr
        self._events.append(ev.PeerMoved(now_ns, sender, _address_text(addr), _address_text(known)))

    def datagrams_to_send(self) -> Sequence[tuple[str, bytes, Parsed]]:
        """What the node sent since the last call: (peer, its datagram, what that carries:
        sender, epoch, stream, message)."""
        sign = self.codec.sign
        return [(peer, sign(body), parsed) for peer, body, parsed in self.bodies_to_send()]

    def bodies_to_send(self) -> Sequence[tuple[str, bytes, Parsed]]:
        """As datagrams_to_send, each datagram's body without its MAC (Codec.sign appends it)."""
        outgoing = self.node.take_outgoing()
        if not outgoing:  # most calls: the simulator asks after every input
            return ()
        seal_body = self.codec.seal_body
        return [(peer, *seal_body(message)) for peer, message in outgoing]

    def take_events(self) -> Sequence[Event]:
        """The records since the last call, in the order they happened."""
        if not self._events:
            return self.node.take_events()
        out = self._events
        out.extend(self.node.take_events())
        self._events = []
        return out


def _address_text(addr: Hashable) -> str:
    if isinstance(addr, tuple) and len(addr) >= 2:
        return f"{addr[0]}:{addr[1]}"
    return str(addr)
