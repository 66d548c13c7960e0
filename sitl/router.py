"""The network emulator: a Zenoh router that delays, drops and gates messages by topology.

The router process is itself the Zenoh router (mode ``router``, listening on
``network.router_endpoint``), so companions need no other broker. It subscribes to
``swarm/<name>/tx/*``; for every message of sender j and every possible receiver i (followers
1..N other than j; the leader receives nothing) it asks `sitl.impairments.decide` for the
delivery time(s) t + d, d in [0, d̄] (eq. 7), or a loss, then keeps only the deliveries whose edge
is active *at the delivery time* in the topology schedule (`companion.topology.Schedule`, modes
of eq. 41-42): eq. (18) mixes ŝ_j(t - d_ij) only for j in N_i(t), i.e. the edge counts when the
value is used, not when it was sent. The leader's messages are gated by mu_i the same way. (An
edge that no mode contains is dropped as inactive without asking `decide`: it could never
deliver, and on a sparse topology skipping it is most of the routing time saved.)
A sample is routed on the Zenoh thread that delivers it, and what is due at once (d̄ = 0) is
published right there; later deliveries wait in a heap drained by one timer thread (and by any
callback that finds one due). They are republished unchanged on ``swarm/<name>/rx/<i>/<j>``,
with the scheduled delivery time attached (8 bytes, float64 s) so a receiver can measure the
emulator's timing error. Receivers validate everything
(`companion.wire`); the router only refuses what it cannot route (a key that names no vehicle)
and what no receiver could accept (more than `MAX_MESSAGE_BYTES`), and counts both.

Time is the shared clock (`time.time()`); the schedule's t = 0 is ``epoch`` (the launcher passes
the swarm start time; default: when the router starts). Randomness is one seeded
`numpy.random.Generator`. Per-edge statistics (``offered``: the sender's messages the edge
received; ``delivered``, ``duplicated``, ``dropped`` by reason -- inactive, loss, burst_loss,
beyond_d_bar --, delay histogram over [0, d̄]) and the timing error (put time minus scheduled
time) go out as JSON on ``swarm/<name>/net/stats`` every ``stats_period_s`` and to
``router_stats.json`` in the run folder on exit.
"""

from __future__ import annotations

import copy
import gc
import heapq
import itertools
import json
import logging
import math
import signal
import struct
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray

from companion.config import ScenarioConfig
from companion.errors import ConfigError, TransportError
from companion.topology import Schedule
from companion.transport import (
    enqueue_callback,
    net_stats_key,
    open_session,
    parse_vehicle_id,
    rx_key,
    tx_subscription,
)
from companion.wire import MAX_MESSAGE_BYTES
from sitl.impairments import Impairments, LinkState, decide

__all__ = ["STATS_FILE", "Router", "load_delay_trace", "run_router"]

log = logging.getLogger(__name__)

STATS_FILE = "router_stats.json"
ATTACHMENT = struct.Struct("<d")  # the scheduled delivery time, s
HIST_BINS = 10  # delay histogram bins over [0, d̄]
TIMING_WINDOW = 20_000  # timing errors kept for the percentiles
SWITCH_INTERVAL_S = 1e-4  # the router process's GIL switch interval
SEED_STREAM = 5  # the router's generator is default_rng([swarm.seed, SEED_STREAM])
Clock = Callable[[], float]


def load_delay_trace(cfg: ScenarioConfig, config_path: Path | None = None) -> NDArray[np.float64]:
    """The delays (s) of ``network.delay_trace``: numbers separated by white space, one per line
    typically, ``#`` starts a comment. A relative path is taken from the config file's folder when
    known, else from the working directory."""
    name = cfg.network.delay_trace
    if name is None:
        raise ConfigError("network.delay_trace: expected a file name for delay_model 'trace'")
    path = Path(name)
    if not path.is_absolute() and config_path is not None:
        path = Path(config_path).parent / path
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
        tokens = [tok for line in lines for tok in line.split("#", 1)[0].split()]
        values = np.array([float(tok) for tok in tokens], dtype=np.float64)
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ConfigError(f"network.delay_trace: cannot read {path} ({exc})") from exc
    if values.size == 0 or not np.isfinite(values).all() or (values < 0).any():
        raise ConfigError(f"network.delay_trace: expected finite delays >= 0 in {path}")
    return values


DROP_REASONS = ("inactive", "loss", "burst_loss", "beyond_d_bar")


REASON_INDEX = {r: k for k, r in enumerate(DROP_REASONS)}
Grid = list[list[int]]


def _grid(n: int, value: float = 0) -> list[list[Any]]:
    return [[value] * n for _ in range(n)]


class _Counters:
    """Per-edge counters as nested lists indexed [receiver][sender]: the data path updates
    several per message, and a list element costs ~50 ns where a numpy element costs ~250 ns.
    A snapshot for the statistics copies ~700 short lists (~0.3 ms under the lock, once per
    statistics period)."""

    def __init__(self, n_vehicles: int) -> None:
        n = n_vehicles
        self.offered: Grid = _grid(n)  # messages offered to the edge
        self.delivered: Grid = _grid(n)  # copies republished (duplicates too)
        self.duplicated: Grid = _grid(n)  # extra copies made
        self.dropped: list[Grid] = [_grid(n) for _ in DROP_REASONS]
        self.delay_hist: list[list[list[int]]] = [
            [[0] * HIST_BINS for _ in range(n)] for _ in range(n)
        ]
        self.delay_sum: list[list[float]] = _grid(n, 0.0)  # s
        self.delay_max: list[list[float]] = _grid(n, 0.0)  # s
        self.received = 0  # samples on tx/*
        self.refused: Counter[str] = Counter()  # samples the router could not route
        self.timing: deque[float] = deque(maxlen=TIMING_WINDOW)  # put time - scheduled, s
        self.timing_max = 0.0
        self.pending = 0
        self.pending_peak = 0

    def copy(self) -> _Counters:
        c = copy.copy(self)
        for name in ("offered", "delivered", "duplicated", "delay_sum", "delay_max"):
            setattr(c, name, [row[:] for row in getattr(self, name)])
        c.dropped = [[row[:] for row in grid] for grid in self.dropped]
        c.delay_hist = [[h[:] for h in row] for row in self.delay_hist]
        c.refused = self.refused.copy()
        c.timing = self.timing.copy()
        return c


def _total(grid: Grid) -> int:
    return sum(map(sum, grid))


class Router:
    """The emulator as an object: `start()` opens the Zenoh router and the timer thread,
    `stop()` closes both; `stats()` is a JSON-ready snapshot at any time."""

    def __init__(
        self,
        cfg: ScenarioConfig,
        *,
        listen: str | None = None,
        epoch: float | None = None,
        seed: int | None = None,
        trace_s: NDArray[np.float64] | None = None,
        clock: Clock = time.time,
        stats_period_s: float = 1.0,
    ) -> None:
        net = cfg.network
        if net.delay_model == "trace" and trace_s is None:
            raise ConfigError("network.delay_trace: the trace delay model needs the trace's delays")
        self.cfg = cfg
        self.name = cfg.swarm.name
        self.n = cfg.n_followers
        self.endpoint = listen or net.router_endpoint
        self.model = Impairments.from_config(net, trace_s)
        self.schedule = Schedule.from_config(
            net, self.n, np.random.default_rng(cfg.swarm.seed)
        )  # the same schedule the batch simulator and the companions build
        base_seed = cfg.swarm.seed if seed is None else seed
        self._rng = np.random.default_rng([base_seed, SEED_STREAM])
        self._clock = clock
        self._epoch_arg = epoch
        self.epoch = math.nan
        self.stats_period_s = stats_period_s
        # receivers[j]: who may ever hear sender j (followers other than j).
        self._receivers = {
            j: [i for i in range(1, self.n + 1) if i != j] for j in range(self.n + 1)
        }
        self._gate: list[list[list[bool]]] = self.schedule.receive_stack.tolist()
        # An edge that no mode contains can never deliver: its messages are dropped "inactive"
        # without consulting the channel model (on a sparse topology most edges are such, and
        # the model's draws were most of the routing time). The others go through the model,
        # then the gate at delivery time.
        self._possible = {
            j: [i for i in rs if any(g[i][j] for g in self._gate)]
            for j, rs in self._receivers.items()
        }
        self._absent = {
            j: [i for i in rs if i not in self._possible[j]] for j, rs in self._receivers.items()
        }
        # links[j][i]: the state of the link j -> i (receivers of j only).
        self._links = [[LinkState()] * (self.n + 1) for _ in range(self.n + 1)]
        self._c = _Counters(self.n + 1)
        # (delivery time, FIFO order, publisher, payload)
        self._heap: list[tuple[float, int, zenoh.Publisher, bytes]] = []
        self._order = itertools.count()
        # One lock for the data path (routing, the heap, publishing, the counters): Zenoh's
        # callback threads route and publish what is due at once, the timer thread publishes
        # what comes due later, stats() copies the counters. Publishing under it keeps every
        # link's deliveries in heap order whichever thread puts them.
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)  # the timer thread waits on it
        self._wake_at = math.inf  # when the timer thread means to wake next (under _lock)
        self._stopping = False  # under _lock: callbacks and the timer thread stand down
        self._publishers: dict[tuple[int, int], zenoh.Publisher] = {}
        self._session: zenoh.Session | None = None
        self._sub: zenoh.Subscriber[None] | None = None
        self._thread: threading.Thread | None = None
        self._stats_thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._started_at = math.nan
        self._error: BaseException | None = None

    # --- lifecycle ----------------------------------------------------------------------------

    def start(self) -> None:
        """Listen and start forwarding; raises `TransportError` if the endpoint is unusable."""
        if self._session is not None:
            raise RuntimeError("router already started")
        self._session = open_session("router", self.endpoint)
        self._started_at = self._clock()
        self.epoch = self._started_at if self._epoch_arg is None else float(self._epoch_arg)
        # Declared up front: a publisher declared on first use delays that first delivery.
        for j, receivers in self._receivers.items():
            for i in receivers:
                # BLOCK: the emulator loses only what its model drops. With Zenoh's default
                # (DROP after 1 ms on a full queue) a CPU-starved host loses messages silently,
                # uncounted, which would falsify the loss statistics; blocking shows up instead
                # as lateness in `timing_error_ms`. A receiver that stops reading fills its TCP
                # buffers only after minutes, and Zenoh closes its link after its lease (10 s)
                # or wait_before_close (5 s), so it cannot hold the others back for long.
                self._publishers[(i, j)] = self._session.declare_publisher(
                    rx_key(self.name, i, j),
                    express=True,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
        self._sub = self._session.declare_subscriber(
            tx_subscription(self.name), enqueue_callback(self._on_sample)
        )
        self._thread = threading.Thread(target=self._run, name="router-timer", daemon=True)
        self._thread.start()
        self._stats_thread = threading.Thread(
            target=self._stats_loop, name="router-stats", daemon=True
        )
        self._stats_thread.start()
        log.info(
            "router for swarm %r listening on %s (d_bar %.3f s, loss %.3f, %s schedule)",
            self.name,
            self.endpoint,
            self.model.delay_max_s,
            self.model.expected_loss,
            self.schedule.kind,
        )

    def stop(self) -> None:
        """Stop routing and the timer thread (pending deliveries are dropped), close the
        session."""
        if self._session is None:
            return
        if self._sub is not None:
            self._sub.undeclare()  # no new callbacks; one still running finds _stopping set
            self._sub = None
        with self._lock:
            self._stopping = True
            self._wake.notify_all()
        self._stop.set()
        for thread in (self._thread, self._stats_thread):
            if thread is not None:
                thread.join(timeout=5.0)
        for pub in self._publishers.values():
            pub.undeclare()
        self._session.close()
        self._session = None
        if self._error is not None:
            raise TransportError(f"router data path failed: {self._error!r}") from self._error

    def __enter__(self) -> Router:
        self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        alive = self._thread is not None and self._thread.is_alive()
        return alive and self._error is None

    # --- data path ----------------------------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh's network thread, awake for this sample anyway: route it and publish what is
        due right here. Handing it to the timer thread instead cost a thread wake-up per
        message, which a busy host serves milliseconds late. Oversized payloads are not even
        copied."""
        payload = sample.payload
        data = payload.to_bytes() if len(payload) <= MAX_MESSAGE_BYTES else b""
        arrival = self._clock()
        key = str(sample.key_expr)
        try:
            with self._lock:
                if self._stopping:
                    return
                self._route(key, data, arrival)
                self._deliver_due(self._clock())
                # Wake the timer thread only if it would sleep past the new earliest delivery.
                if self._heap and self._heap[0][0] < self._wake_at:
                    self._wake.notify()
        except BaseException as exc:  # noqa: BLE001 - `running` turns False, stop() reports it
            self._fail(exc)

    def _run(self) -> None:
        """The timer thread: publish what comes due, sleep until the earliest pending delivery
        (or until a callback schedules an earlier one)."""
        try:
            with self._lock:
                while not self._stopping:
                    self._deliver_due(self._clock())
                    self._wake_at = self._heap[0][0] if self._heap else math.inf
                    timeout = min(self._wake_at - self._clock(), 1.0)  # 1 s: re-check stop
                    if timeout > 0:
                        self._wake.wait(timeout)
        except BaseException as exc:  # noqa: BLE001 - stop() reports why the router died
            self._fail(exc)

    def _fail(self, exc: BaseException) -> None:
        if self._error is None:
            self._error = exc
            log.error("router data path failed", exc_info=exc)

    def _route(self, key: str, data: bytes, arrival: float) -> None:
        """Schedule the deliveries of one message that arrived at `arrival` (s). Under _lock."""
        c = self._c
        c.received += 1
        sender = parse_vehicle_id(key)
        if sender is None or sender > self.n:
            c.refused["unknown_sender"] += 1
            return
        if not data:
            c.refused["oversized"] += 1
            return
        model, rng, links = self.model, self._rng, self._links[sender]
        offered, dropped = c.offered, c.dropped
        inactive = dropped[REASON_INDEX["inactive"]]
        for i in self._absent[sender]:
            offered[i][sender] += 1
            inactive[i][sender] += 1
        when: list[float] = []  # delivery times of the copies ...
        to: list[int] = []  # ... and their receivers
        for i in self._possible[sender]:
            offered[i][sender] += 1
            d = decide(model, links[i], arrival, rng)
            links[i] = d.state
            if d.reason is not None:
                dropped[REASON_INDEX[d.reason]][i][sender] += 1
                continue
            times = d.times
            when.extend(times)
            if len(times) == 1:
                to.append(i)
            else:
                to.extend([i] * len(times))
                c.duplicated[i][sender] += len(times) - 1
        if not when:
            return
        # Gate every copy by the schedule at its delivery time (one vectorised look-up).
        modes = self.schedule.mode_indices_at(np.array(when) - self.epoch).tolist()
        gate, pubs, heap, order = self._gate, self._publishers, self._heap, self._order
        delivered = c.delivered
        for t, i, m in zip(when, to, modes, strict=True):
            if not gate[m][i][sender]:
                inactive[i][sender] += 1
                continue
            delay = t - arrival
            delivered[i][sender] += 1
            c.delay_sum[i][sender] += delay
            if delay > c.delay_max[i][sender]:
                c.delay_max[i][sender] = delay
            c.delay_hist[i][sender][self._bin(delay)] += 1
            heapq.heappush(heap, (t, next(order), pubs[(i, sender)], data))
        c.pending = len(heap)
        if c.pending > c.pending_peak:
            c.pending_peak = c.pending

    def _bin(self, delay: float) -> int:
        d_bar = self.model.delay_max_s
        return 0 if d_bar <= 0 else min(HIST_BINS - 1, max(0, int(HIST_BINS * delay / d_bar)))

    def _deliver_due(self, now: float) -> None:
        """Publish every delivery due by `now` (and any that come due meanwhile). Under _lock."""
        heap, c, clock = self._heap, self._c, self._clock
        while heap and heap[0][0] <= now:
            t, _, pub, data = heapq.heappop(heap)
            pub.put(data, attachment=ATTACHMENT.pack(t))
            now = clock()
            c.timing.append(now - t)
            if now - t > c.timing_max:
                c.timing_max = now - t
        c.pending = len(heap)

    # --- statistics ---------------------------------------------------------------------------

    def stats(self) -> dict[str, Any]:
        """Everything the router counted, JSON-ready (times in ms). Edges are "sender->receiver"."""
        with self._lock:
            c = self._c.copy()  # list copies; the formatting happens outside the lock
        now = self._clock()
        timing = np.fromiter(c.timing, dtype=np.float64)
        offered, delivered, duplicated = c.offered, c.delivered, c.duplicated
        dropped, hist, delay_sum, delay_max = c.dropped, c.delay_hist, c.delay_sum, c.delay_max
        edges = {}
        for j in range(self.n + 1):
            for i in self._receivers[j]:
                n_del = delivered[i][j]
                edges[f"{j}->{i}"] = {
                    "offered": offered[i][j],
                    "delivered": n_del,
                    "duplicated": duplicated[i][j],
                    "dropped": {
                        r: dropped[k][i][j] for k, r in enumerate(DROP_REASONS) if dropped[k][i][j]
                    },
                    "delay_mean_ms": 1e3 * delay_sum[i][j] / n_del if n_del else None,
                    "delay_max_ms": 1e3 * delay_max[i][j],
                    "delay_hist": hist[i][j],
                }
        started = math.isfinite(self._started_at)
        return {
            "swarm": self.name,
            "endpoint": self.endpoint,
            "epoch": self.epoch if started else None,
            "uptime_s": now - self._started_at if started else 0.0,
            "mode_index": self.schedule.mode_index_at(now - self.epoch) if started else None,
            "received": c.received,
            "refused": dict(sorted(c.refused.items())),
            "offered": _total(offered),
            "delivered": _total(delivered),
            "duplicated": _total(duplicated),
            "dropped": {r: n for r, n in zip(DROP_REASONS, map(_total, dropped)) if n},
            "pending": c.pending,
            "pending_peak": c.pending_peak,
            "timing_error_ms": {
                "p50": 1e3 * float(np.percentile(timing, 50)) if timing.size else None,
                "p99": 1e3 * float(np.percentile(timing, 99)) if timing.size else None,
                "max": 1e3 * c.timing_max,
            },
            "delay_hist_edges_ms": (
                1e3 * np.linspace(0.0, self.model.delay_max_s, HIST_BINS + 1)
            ).tolist(),
            "edges": edges,
        }

    def _stats_loop(self) -> None:
        """The statistics thread: publish a snapshot on net/stats every period."""
        while not self._stop.wait(self.stats_period_s):
            session = self._session
            if session is None:
                return
            try:
                session.put(net_stats_key(self.name), json.dumps(self.stats()))
            except zenoh.ZError as exc:
                log.warning("cannot publish router statistics: %s", exc)

    def write_stats(self, out_dir: Path) -> Path:
        """Write `stats()` to ``<out_dir>/router_stats.json``; returns the path."""
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / STATS_FILE
        path.write_text(json.dumps(self.stats(), indent=2) + "\n", encoding="utf-8")
        return path


def run_router(
    cfg: ScenarioConfig,
    *,
    listen: str | None,
    out_dir: Path | None,
    epoch: float | None = None,
    config_path: Path | None = None,
) -> int:
    """`sitl router CONFIG`: run the emulator until SIGINT/SIGTERM, then write its statistics.

    Returns 0 after a clean stop. `epoch` is the shared-clock time of the schedule's t = 0
    (default: now); `config_path` anchors a relative ``network.delay_trace``.
    """
    trace = load_delay_trace(cfg, config_path) if cfg.network.delay_model == "trace" else None
    router = Router(cfg, listen=listen, epoch=epoch, trace_s=trace)
    done = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("router: %s, stopping", signal.Signals(signum).name)
        done.set()

    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
    # Hand the GIL over within 0.1 ms (default 5 ms): the timer thread must not wait for the
    # statistics thread's JSON formatting or a Zenoh callback to finish a time slice. 0.1 ms
    # rather than 0.5 cut the router's own delivery lateness p99 from 1.14 to 0.75 ms (medians
    # of 4 and 14 alternating `bench.router --quick` runs), at the same CPU.
    switch_interval = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    try:
        router.start()  # a TransportError here (endpoint unusable) leaves nothing to stop
        # Everything allocated so far (modules, Zenoh objects, the schedule, the counters) lives
        # as long as the process: out of the collector's sight, a full collection no longer
        # walks it while holding the GIL the data path needs.
        gc.freeze()
        print(f"router listening on {router.endpoint}", flush=True)
        try:
            while not done.wait(0.5):
                if not router.running:
                    break  # the timer thread died; stop() raises its error
        finally:
            try:
                router.stop()
            finally:
                s = router.stats()
                log.info(
                    "router: %d messages in, %d delivered, dropped %s, refused %s",
                    s["received"],
                    s["delivered"],
                    s["dropped"],
                    s["refused"],
                )
                if out_dir is not None:
                    print(f"router statistics: {router.write_stats(out_dir)}", flush=True)
    finally:
        sys.setswitchinterval(switch_interval)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
