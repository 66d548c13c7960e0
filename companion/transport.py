"""The swarm transport: carries s(t) and the estimates ŝ_i between companions (DESIGN.md §3-4).

Key expressions (built here and nowhere else):

- ``swarm/<name>/tx/<id>``: what vehicle <id> publishes (leader: PARAMS, followers: ESTIMATE);
- ``swarm/<name>/rx/<receiver>/<sender>``: what the network emulator (`sitl.router`) delivers;
- ``swarm/<name>/status/<id>``: a companion's `StatusReport` for the launcher;
- ``swarm/<name>/net/stats``: the router's per-edge statistics (JSON).

A companion receives on ``rx/<id>/*`` (``network.mode = "emulated"``: the router decides delay,
loss and topology) or on ``tx/*`` (``"direct"``: the deployment path through any Zenoh router,
where the physical network is the topology). Every received message goes through a
`companion.wire.Validator`; the newest accepted one per sender wins (the consensus of eq. 18 uses
the latest delayed value of each neighbour).

Zenoh calls back on its own threads: the callback only enqueues (key, bytes, arrival time) into
a bounded deque, and the node's tick validates what arrived with `drain`/`latest`. The arrival
time is read in the callback, because the stale check is about the message's age on arrival
(the delay d_ij of eq. 7), not about when the node's next tick happens to run (a
``RingChannel`` would keep the sample but lose that time).

`LoopbackTransport` has the same interface over an in-memory `LoopbackNetwork` (unit tests and
single-process simulations): same bytes, same validation, delivery times chosen by a function.
"""

from __future__ import annotations

import heapq
import itertools
import json
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, Protocol

import zenoh
from numpy.typing import ArrayLike

from companion.errors import ConfigError, TransportError
from companion.wire import (
    MAX_MESSAGE_BYTES,
    Kind,
    Message,
    Rules,
    StatusReport,
    Validator,
    encode,
)

if TYPE_CHECKING:
    from companion.config import ScenarioConfig

__all__ = [
    "DeliveryFn",
    "LoopbackNetwork",
    "LoopbackTransport",
    "NetMode",
    "SwarmMonitor",
    "check_endpoint",
    "Transport",
    "TransportStats",
    "ZenohTransport",
    "net_stats_key",
    "open_session",
    "parse_vehicle_id",
    "StatusSample",
    "deliver_now",
    "enqueue_callback",
    "own_kind",
    "rx_key",
    "rx_subscription",
    "status_key",
    "status_subscription",
    "tx_key",
    "tx_subscription",
    "zenoh_config",
]

log = logging.getLogger(__name__)

NetMode = Literal["emulated", "direct"]
Clock = Callable[[], float]
INBOX_SIZE = 4096  # arrivals held between two ticks; beyond this the oldest are dropped
TX_QUEUE_BATCHES = 16  # Zenoh's transmit queue per link for data messages (default 2, max 16)
RECONNECT_INIT_MS = 100  # a client retries its router this soon after losing it ...
RECONNECT_MAX_MS = 1000  # ... backing off to at most this period
# Zenoh's thread pools for this process (RON, read once, when the first session opens). Its
# default is ten threads (two per pool), and a message hops between them: on a VM each hop to
# a sleeping thread is a wake-up costing tens of microseconds of CPU. A companion moves ~100
# small messages a second, the router ~3,000; one application thread (receiving, routing, our
# callbacks) and one transmit thread carry that with a third (companion) to a half (router)
# fewer thread wake-ups. A ZENOH_RUNTIME set by the user wins.
RUNTIME_ENV = "ZENOH_RUNTIME"
RUNTIME_DEFAULT = (
    "(app: (worker_threads: 1), tx: (worker_threads: 1), "
    "rx: (handover: app), acc: (handover: app), net: (handover: app))"
)


# --- key expressions --------------------------------------------------------------------------


def tx_key(name: str, sender: int) -> str:
    return f"swarm/{name}/tx/{sender}"


def tx_subscription(name: str) -> str:
    return f"swarm/{name}/tx/*"


def rx_key(name: str, receiver: int, sender: int) -> str:
    return f"swarm/{name}/rx/{receiver}/{sender}"


def rx_subscription(name: str, receiver: int) -> str:
    return f"swarm/{name}/rx/{receiver}/*"


def status_key(name: str, vehicle: int) -> str:
    return f"swarm/{name}/status/{vehicle}"


def status_subscription(name: str) -> str:
    return f"swarm/{name}/status/*"


def net_stats_key(name: str) -> str:
    return f"swarm/{name}/net/stats"


def parse_vehicle_id(key: str) -> int | None:
    """The vehicle id that ends a key expression (``.../tx/3`` -> 3), None if it is no id."""
    last = key.rsplit("/", 1)[-1]
    if not (last.isascii() and last.isdigit()) or len(last) > 5:  # ids fit the wire's u16
        return None
    return int(last)


# --- sessions ---------------------------------------------------------------------------------


def zenoh_config(
    mode: Literal["client", "router"], endpoint: str, *, connect_timeout_s: float = 5.0
) -> zenoh.Config:
    """A Zenoh config: a client connecting to `endpoint`, or a router listening on it.

    Multicast scouting is off (explicit endpoints only, nothing leaks onto the LAN). Clients
    retry a lost router quickly, so a restarted router is found again within about a second.
    """
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    # Our messages are a few hundred bytes over TCP: shared memory would only add its watchdog
    # threads (20 wake-ups a second each, per process).
    conf.insert_json5("transport/shared_memory/enabled", "false")
    # Zenoh queues 2 batches per priority and drops after 1 ms when they are full; an express
    # message is a batch of its own, so a burst (the router fanning one message out to every
    # receiver) or a few ms without CPU would drop data. Room for 16 rides that out.
    conf.insert_json5("transport/link/tx/queue/size/data", str(TX_QUEUE_BATCHES))
    if mode == "router":
        conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
        # A router that cannot listen is useless: fail at open instead of retrying forever.
        conf.insert_json5("listen/exit_on_failure", "true")
    else:
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("connect/timeout_ms", str(max(1, round(1e3 * connect_timeout_s))))
        conf.insert_json5(
            "connect/retry",
            json.dumps(
                {
                    "period_init_ms": RECONNECT_INIT_MS,
                    "period_max_ms": RECONNECT_MAX_MS,
                    "period_increase_factor": 2,
                }
            ),
        )
    return conf


def check_endpoint(endpoint: str) -> str:
    """`endpoint` if it has Zenoh's ``<protocol>/<address>`` form, else a `ConfigError`."""
    proto, sep, address = endpoint.partition("/")
    if not (sep and proto.isascii() and proto.isalnum() and address):
        raise ConfigError(
            f"endpoint: expected <protocol>/<address> such as tcp/127.0.0.1:7447, got {endpoint!r}"
        )
    return endpoint


def open_session(
    mode: Literal["client", "router"], endpoint: str, *, connect_timeout_s: float = 5.0
) -> zenoh.Session:
    """Open a Zenoh session, translating Zenoh's errors into `TransportError` (a malformed
    endpoint is a `ConfigError`: the user's value, not the network)."""
    check_endpoint(endpoint)
    os.environ.setdefault(RUNTIME_ENV, RUNTIME_DEFAULT)  # before Zenoh starts its pools
    try:
        return zenoh.open(zenoh_config(mode, endpoint, connect_timeout_s=connect_timeout_s))
    except zenoh.ZError as exc:
        what = "connect to" if mode == "client" else "listen on"
        raise TransportError(f"zenoh {mode}: cannot {what} {endpoint} ({exc})") from exc


def enqueue_callback(
    fn: Callable[[zenoh.Sample], None],
) -> zenoh.handlers.Callback[zenoh.Sample]:
    """A subscriber callback run directly on Zenoh's network thread (``indirect=False``).

    Our callbacks only enqueue, so they may run there: it saves a thread hand-off per sample,
    and it leaves no Python callback thread behind that would keep the interpreter from exiting
    when a session was not closed (Zenoh's indirect callback threads are not daemons).
    """
    return zenoh.handlers.Callback(fn, indirect=False)


# --- what every transport offers --------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class TransportStats:
    """A transport's counters since it opened."""

    sent: int  # own messages published
    received: int  # raw samples that arrived (before validation)
    accepted: int  # passed validation (the run's "delivered")
    rejected: dict[str, int]  # by `companion.wire.REASONS`, plus "inbox_overflow"
    restarts: int = 0  # senders whose sequence started again
    status_sent: int = 0

    def as_messages(self) -> dict[str, Any]:
        """The ``messages`` block of a run's metrics (DESIGN.md §4)."""
        return {
            "sent": self.sent,
            "delivered": self.accepted,
            "dropped": self.rejected.get("inbox_overflow", 0),
            "rejected": {k: v for k, v in self.rejected.items() if k != "inbox_overflow"},
            "received": self.received,
            "restarts": self.restarts,
        }


class Transport(Protocol):
    """Publish the own message; read the newest accepted message of every other vehicle."""

    vehicle_id: int

    def publish(self, payload: ArrayLike, stamp: float) -> int:
        """Publish the own signal (leader: PARAMS, follower: ESTIMATE); returns its seq."""
        ...

    def publish_status(self, report: StatusReport, stamp: float) -> None: ...

    def drain(self, now: float) -> dict[int, Message]:
        """Newest accepted message per sender among those that arrived since the last drain."""
        ...

    def latest(self, now: float) -> dict[int, Message]:
        """Newest accepted message held per sender (since the transport opened)."""
        ...

    def stats(self) -> TransportStats: ...

    def close(self) -> None: ...


def own_kind(vehicle_id: int) -> Kind:
    """What a vehicle publishes: the leader its signal s, a follower its estimate ŝ_i."""
    return Kind.PARAMS if vehicle_id == 0 else Kind.ESTIMATE


class _Inbox:
    """Validation and latest-wins bookkeeping shared by both transports."""

    def __init__(self, vehicle_id: int, rules: Rules) -> None:
        self.validator = Validator(rules, receiver=vehicle_id)
        self.held: dict[int, Message] = {}
        self.fresh: dict[int, Message] = {}

    def offer(self, key_sender: int | None, data: bytes, arrival: float) -> None:
        # A key that names no vehicle cannot match any header: -1 makes it a sender_mismatch.
        msg = self.validator.check(data, arrival, -1 if key_sender is None else key_sender)
        if msg is not None:
            # The validator only accepts increasing seqs, so the newest accepted one wins.
            self.held[msg.sender] = msg
            self.fresh[msg.sender] = msg

    def take_fresh(self) -> dict[int, Message]:
        out, self.fresh = self.fresh, {}
        return out


class _Sequencer:
    """Per-kind sequence numbers and the encoding of the own messages."""

    def __init__(self, vehicle_id: int) -> None:
        self.vehicle_id = vehicle_id
        self.kind = own_kind(vehicle_id)
        self.seq = 0
        self.status_seq = 0

    def data(self, payload: ArrayLike, stamp: float) -> bytes:
        data = encode(self.kind, self.vehicle_id, self.seq + 1, stamp, payload)
        self.seq += 1  # only once encoded: a refused payload leaves no gap
        return data

    def status(self, report: StatusReport, stamp: float) -> bytes:
        data = encode(Kind.STATUS, self.vehicle_id, self.status_seq + 1, stamp, report.to_vector())
        self.status_seq += 1
        return data


# --- Zenoh ------------------------------------------------------------------------------------


class ZenohTransport:
    """A companion's Zenoh client session: publishes on ``tx/<id>``, receives per `NetMode`.

    `clock` stamps arrivals (the swarm's shared clock, default `time.time`). `drain`/`latest`
    validate what arrived since the last call; their `now` is unused (the arrival times are
    already known) and kept for the `Transport` protocol.
    """

    def __init__(
        self,
        name: str,
        vehicle_id: int,
        rules: Rules,
        *,
        endpoint: str,
        mode: NetMode = "emulated",
        clock: Clock = time.time,
        connect_timeout_s: float = 5.0,
        inbox_size: int = INBOX_SIZE,
    ) -> None:
        if not 0 <= vehicle_id < rules.n_vehicles:
            raise ValueError(f"vehicle_id: expected 0..{rules.n_vehicles - 1}, got {vehicle_id}")
        if mode not in ("emulated", "direct"):
            raise ValueError(f"mode: expected 'emulated' or 'direct', got {mode!r}")
        self.name = name
        self.vehicle_id = vehicle_id
        self.mode: NetMode = mode
        self.endpoint = endpoint
        self._clock = clock
        self._inbox = _Inbox(vehicle_id, rules)
        self._out = _Sequencer(vehicle_id)
        self._queue: deque[tuple[str, bytes, float]] = deque(maxlen=inbox_size)
        self._arrived = 0  # written only by the callback thread
        self._oversized = 0  # idem
        self._popped = 0
        self._sent = 0
        self._status_sent = 0
        self._lock = threading.Lock()  # the node may publish and drain from different threads
        self._closed = False
        self._session = open_session("client", endpoint, connect_timeout_s=connect_timeout_s)
        try:
            self._pub = self._session.declare_publisher(tx_key(name, vehicle_id), express=True)
            self._status_pub = self._session.declare_publisher(
                status_key(name, vehicle_id), express=True
            )
            listen = (
                rx_subscription(name, vehicle_id) if mode == "emulated" else tx_subscription(name)
            )
            # REMOTE: in direct mode tx/* would echo our own publications back to us.
            self._sub = self._session.declare_subscriber(
                listen, enqueue_callback(self._on_sample), allowed_origin=zenoh.Locality.REMOTE
            )
        except zenoh.ZError as exc:
            self._session.close()
            raise TransportError(f"zenoh: cannot declare the swarm keys ({exc})") from exc

    @classmethod
    def from_config(
        cls,
        cfg: ScenarioConfig,
        vehicle_id: int,
        payload_len: int,
        *,
        endpoint: str | None = None,
        clock: Clock = time.time,
        connect_timeout_s: float = 5.0,
    ) -> ZenohTransport:
        """Vehicle `vehicle_id`'s transport in a scenario; `payload_len` from its layout
        (`companion.reference.signal_size`)."""
        net = cfg.network
        return cls(
            cfg.swarm.name,
            vehicle_id,
            Rules.for_data(net, cfg.n_followers + 1, payload_len),
            endpoint=endpoint or net.router_endpoint,
            mode=net.mode,
            clock=clock,
            connect_timeout_s=connect_timeout_s,
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Zenoh's thread: enqueue only. Oversized payloads are counted, not copied, so a flood
        # of huge messages cannot fill the memory.
        self._arrived += 1
        if len(sample.payload) > MAX_MESSAGE_BYTES:
            self._oversized += 1
            return
        self._queue.append((str(sample.key_expr), sample.payload.to_bytes(), self._clock()))

    def _process(self) -> None:
        q = self._queue
        while q:
            key, data, arrival = q.popleft()
            self._popped += 1
            self._inbox.offer(parse_vehicle_id(key), data, arrival)

    def _rejected(self) -> dict[str, int]:
        counts = self._inbox.validator.counts()
        if self._oversized:
            counts["oversized"] = counts.get("oversized", 0) + self._oversized
        # What the bounded queue dropped: counted by the callback, never popped.
        overflow = self._arrived - self._oversized - self._popped - len(self._queue)
        if overflow > 0:
            counts["inbox_overflow"] = overflow
        return counts

    def drain(self, now: float) -> dict[int, Message]:
        with self._lock:
            self._process()
            return self._inbox.take_fresh()

    def latest(self, now: float) -> dict[int, Message]:
        with self._lock:
            self._process()
            return dict(self._inbox.held)

    def publish(self, payload: ArrayLike, stamp: float) -> int:
        with self._lock:
            if self._closed:
                raise TransportError("publish on a closed transport")
            data = self._out.data(payload, stamp)
            self._put(self._pub, data)
            self._sent += 1
            return self._out.seq

    def publish_status(self, report: StatusReport, stamp: float) -> None:
        with self._lock:
            if self._closed:
                raise TransportError("publish_status on a closed transport")
            self._put(self._status_pub, self._out.status(report, stamp))
            self._status_sent += 1

    @staticmethod
    def _put(pub: zenoh.Publisher, data: bytes) -> None:
        try:
            pub.put(data)
        except zenoh.ZError as exc:
            raise TransportError(f"zenoh put on {pub.key_expr} failed ({exc})") from exc

    def stats(self) -> TransportStats:
        with self._lock:
            self._process()
            return TransportStats(
                self._sent,
                self._arrived,
                self._inbox.validator.accepted,
                self._rejected(),
                self._inbox.validator.restarts,
                self._status_sent,
            )

    def close(self) -> None:
        """Undeclare everything and close the session; idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            for entity in (self._sub, self._pub, self._status_pub):
                try:
                    entity.undeclare()
                except zenoh.ZError as exc:  # gone already with a dead router: nothing to undo
                    log.debug("undeclare: %s", exc)
            self._session.close()

    @property
    def session(self) -> zenoh.Session:
        """The Zenoh session, for other subscriptions of this process (`SwarmMonitor`)."""
        return self._session

    def __enter__(self) -> ZenohTransport:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


@dataclass(frozen=True, slots=True)
class StatusSample:
    """A companion's newest accepted status, as the launcher holds it."""

    report: StatusReport
    stamp: float  # s, the companion's clock when it published


class SwarmMonitor:
    """A view over Zenoh of the companions' statuses and the router's statistics.

    The launcher watches every vehicle on a session of its own (`endpoint`). A companion borrows
    its transport's `session` and watches only what it reads: the leader every status and the
    statistics, a follower only the leader's status. Every status otherwise reaches every
    companion, N^2 deliveries a period, and the statistics (a JSON document of every edge, tens
    of kilobytes with 24 followers) once a second."""

    def __init__(
        self,
        name: str,
        n_vehicles: int,
        *,
        endpoint: str | None = None,
        session: zenoh.Session | None = None,
        vehicles: Sequence[int] | None = None,
        net_stats: bool = True,
        clock: Clock = time.time,
        skew_tolerance_s: float = 0.05,
        connect_timeout_s: float = 5.0,
    ) -> None:
        if (endpoint is None) == (session is None):
            raise ValueError("SwarmMonitor: give either an endpoint or a session")
        if vehicles is not None and not all(0 <= v < n_vehicles for v in vehicles):
            raise ValueError(f"vehicles: expected ids in 0..{n_vehicles - 1}, got {vehicles!r}")
        self.name = name
        self._clock = clock
        self._inbox = _Inbox(-1, Rules.for_status(n_vehicles, skew_tolerance_s))
        self._status_q: deque[tuple[str, bytes, float]] = deque(maxlen=INBOX_SIZE)
        self._stats_q: deque[bytes] = deque(maxlen=1)  # latest wins
        self._lock = threading.Lock()
        self._net_stats: dict[str, Any] | None = None
        self.bad_net_stats = 0
        self._closed = False
        self._owns_session = session is None
        if session is None:
            assert endpoint is not None
            session = open_session("client", endpoint, connect_timeout_s=connect_timeout_s)
        self._session = session
        keys = (
            [status_subscription(name)]
            if vehicles is None
            else [status_key(name, v) for v in sorted(set(vehicles))]
        )
        self._subs: list[zenoh.Subscriber[None]] = []
        try:
            for key in keys:
                self._subs.append(
                    session.declare_subscriber(key, enqueue_callback(self._on_status))
                )
            if net_stats:
                self._subs.append(
                    session.declare_subscriber(
                        net_stats_key(name), enqueue_callback(self._on_stats)
                    )
                )
        except zenoh.ZError as exc:
            self._release()
            raise TransportError(f"zenoh: cannot subscribe to the swarm status ({exc})") from exc

    def _on_status(self, sample: zenoh.Sample) -> None:
        if len(sample.payload) <= MAX_MESSAGE_BYTES:
            self._status_q.append((str(sample.key_expr), sample.payload.to_bytes(), self._clock()))

    def _on_stats(self, sample: zenoh.Sample) -> None:
        self._stats_q.append(sample.payload.to_bytes())

    def _process(self) -> None:
        q = self._status_q
        while q:
            key, data, arrival = q.popleft()
            self._inbox.offer(parse_vehicle_id(key), data, arrival)

    def statuses(self) -> dict[int, StatusSample]:
        """Newest accepted status per vehicle."""
        with self._lock:
            self._process()
            return {
                v: StatusSample(StatusReport.from_vector(m.payload), m.stamp)
                for v, m in self._inbox.held.items()
            }

    def net_stats(self) -> dict[str, Any] | None:
        """The router's newest statistics (None before the first)."""
        with self._lock:
            while self._stats_q:
                raw = self._stats_q.popleft()
                try:
                    value = json.loads(raw)
                except (UnicodeDecodeError, json.JSONDecodeError):
                    self.bad_net_stats += 1
                    continue
                if isinstance(value, dict):
                    self._net_stats = value
                else:
                    self.bad_net_stats += 1
            return self._net_stats

    def rejected(self) -> dict[str, int]:
        """Status messages refused, by reason."""
        with self._lock:
            self._process()
            return self._inbox.validator.counts()

    def close(self) -> None:
        """Undeclare the subscriptions, and close the session if it is the monitor's own."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._release()

    def _release(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except zenoh.ZError as exc:
                log.debug("undeclare: %s", exc)
        if self._owns_session:
            self._session.close()


# --- in memory --------------------------------------------------------------------------------

# (sender, receiver, send time) -> arrival times; empty when the message is lost.
DeliveryFn = Callable[[int, int, float], Sequence[float]]


def deliver_now(sender: int, receiver: int, t: float) -> tuple[float, ...]:
    """Every message reaches every other vehicle at once (the direct mode on a perfect net)."""
    return (t,)


class LoopbackNetwork:
    """An in-memory swarm network: the bytes of `ZenohTransport`, a function for the delays.

    ``deliver(sender, receiver, t)`` decides when (and whether, and how often) a message sent at
    t reaches a receiver; receivers take what arrived by their `drain(now)`. The default delivers
    everything immediately to everyone else.
    """

    def __init__(
        self,
        n_vehicles: int,
        *,
        deliver: DeliveryFn = deliver_now,
        skew_tolerance_s: float = 0.05,
    ) -> None:
        if n_vehicles < 1:
            raise ValueError(f"n_vehicles: expected >= 1, got {n_vehicles}")
        self.n_vehicles = n_vehicles
        self._deliver = deliver
        self._members: dict[int, LoopbackTransport] = {}
        self._status = _Inbox(-1, Rules.for_status(n_vehicles, skew_tolerance_s))

    def attach(self, vehicle_id: int, rules: Rules) -> LoopbackTransport:
        """A transport for `vehicle_id` on this network."""
        if not 0 <= vehicle_id < self.n_vehicles:
            raise ValueError(f"vehicle_id: expected 0..{self.n_vehicles - 1}, got {vehicle_id}")
        if vehicle_id in self._members:
            raise ValueError(f"vehicle {vehicle_id} is already attached")
        member = LoopbackTransport(self, vehicle_id, rules)
        self._members[vehicle_id] = member
        return member

    def send(self, sender: int, data: bytes, t: float) -> None:
        for receiver, member in self._members.items():
            if receiver != sender:
                for arrival in self._deliver(sender, receiver, t):
                    member.enqueue(sender, data, float(arrival))

    def inject(self, receiver: int, key_sender: int | None, data: bytes, at: float) -> None:
        """Raw bytes arriving at `receiver` as if from `key_sender` (tests: malformed input)."""
        self._members[receiver].enqueue(key_sender, data, at)

    def post_status(self, sender: int, data: bytes, t: float) -> None:
        self._status.offer(sender, data, t)

    def statuses(self) -> dict[int, StatusSample]:
        return {
            v: StatusSample(StatusReport.from_vector(m.payload), m.stamp)
            for v, m in self._status.held.items()
        }

    def detach(self, vehicle_id: int) -> None:
        self._members.pop(vehicle_id, None)


class LoopbackTransport:
    """`Transport` over a `LoopbackNetwork` (create it with `LoopbackNetwork.attach`)."""

    def __init__(self, network: LoopbackNetwork, vehicle_id: int, rules: Rules) -> None:
        self.vehicle_id = vehicle_id
        self._net = network
        self._inbox = _Inbox(vehicle_id, rules)
        self._out = _Sequencer(vehicle_id)
        self._pending: list[tuple[float, int, int | None, bytes]] = []
        self._order = itertools.count()  # FIFO among equal arrival times
        self._sent = 0
        self._status_sent = 0
        self._received = 0
        self._closed = False

    def enqueue(self, key_sender: int | None, data: bytes, at: float) -> None:
        heapq.heappush(self._pending, (at, next(self._order), key_sender, data))

    def _process(self, now: float) -> None:
        pending = self._pending
        while pending and pending[0][0] <= now:
            at, _, key_sender, data = heapq.heappop(pending)
            self._received += 1
            self._inbox.offer(key_sender, data, at)

    def drain(self, now: float) -> dict[int, Message]:
        self._process(now)
        return self._inbox.take_fresh()

    def latest(self, now: float) -> dict[int, Message]:
        self._process(now)
        return dict(self._inbox.held)

    def publish(self, payload: ArrayLike, stamp: float) -> int:
        if self._closed:
            raise TransportError("publish on a closed transport")
        self._net.send(self.vehicle_id, self._out.data(payload, stamp), stamp)
        self._sent += 1
        return self._out.seq

    def publish_status(self, report: StatusReport, stamp: float) -> None:
        if self._closed:
            raise TransportError("publish_status on a closed transport")
        self._net.post_status(self.vehicle_id, self._out.status(report, stamp), stamp)
        self._status_sent += 1

    def stats(self) -> TransportStats:
        v = self._inbox.validator
        return TransportStats(
            self._sent, self._received, v.accepted, v.counts(), v.restarts, self._status_sent
        )

    def close(self) -> None:
        self._closed = True
        self._net.detach(self.vehicle_id)
