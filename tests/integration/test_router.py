"""The network emulator (sitl.router) over loopback with real Zenoh: delay and loss statistics,
exactly-once delivery, topology gating, malformed input, and a router restart.

Receivers here are raw Zenoh subscribers that stamp each sample's arrival in the callback and
keep the router's attached scheduled delivery time, so the measurements do not depend on the
transport under test elsewhere. Timing-sensitive tests run the router in its own process, as
`sitl router` does in a real run.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from bench import hoststall
from companion.config import ScenarioConfig, with_overrides
from companion.topology import Schedule
from companion.transport import (
    SwarmMonitor,
    ZenohTransport,
    enqueue_callback,
    open_session,
    rx_key,
    rx_subscription,
    tx_key,
)
from companion.wire import HEADER, Kind, Rules, encode
from sitl.launch import write_scenario
from sitl.ports import free_endpoint
from sitl.router import STATS_FILE, Router

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
N = 4
LEN = 9
WAIT_S = 10.0
FULL_MESH = [
    {
        "edges": [[a, b] for a in range(1, N + 1) for b in range(1, N + 1) if a != b],
        "leader_access": list(range(1, N + 1)),
    }
]


def wait_for(cond: Callable[[], Any], timeout: float = WAIT_S, period: float = 0.02) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"condition not met within {timeout} s")
        time.sleep(period)


STALL_MARGIN_S = 0.002  # a sample "meets" a host stall if its flight overlaps it +- this
MIN_UNDISTURBED = 0.5  # judge timing only if at least this share of samples met no stall
# Of those, the share that must be on time. Not all: the probe, asleep, gets the CPU when the
# busy router and test process wait for it, so some lateness goes unexplained by the stalls it
# sees (on the 2-vCPU VM this is developed on, 1-1.3 % of undisturbed samples in bad runs).
ON_TIME_SHARE = 0.97


@contextmanager
def host_watch() -> Iterator[dict[str, Any]]:
    """The benchmarks' host-stall probe (bench.hoststall: late wake-ups and stolen CPU) while
    the block runs; the yielded dict receives its record when the block ends."""
    record: dict[str, Any] = {}
    probe = hoststall.start()
    try:
        yield record
    finally:
        record.update(hoststall.stop(probe))


def undisturbed(host: dict[str, Any], begin: Any, end: Any, detail: Any) -> np.ndarray:
    """Which samples' flight [begin, end] (wall clock) met no host stall, (K,) bool. Timing
    checks judge the router on these alone: on a shared VM the host freezes our processes for
    tens of milliseconds several times a second, and every message in flight then arrives late
    whatever the router does. If too few samples are left, skip the timing checks, saying so
    (every other check of the test has run by then)."""
    quiet = ~hoststall.overlapping(begin, end, host["stalls"], STALL_MARGIN_S)
    if np.mean(quiet) < MIN_UNDISTURBED:
        pytest.skip(
            f"host overloaded: {100 * (1 - np.mean(quiet)):.0f} % of samples in flight during "
            f"host stalls ({hoststall.stalled_seconds(host):.2f} s stalled, "
            f"{host['steal_s']:.2f} s CPU stolen); timing not judged ({detail})"
        )
    return quiet


def scenario(paper: ScenarioConfig, name: str, **network: Any) -> ScenarioConfig:
    return with_overrides(paper, swarm={"name": name}, network=network)


@contextmanager
def router_process(
    cfg: ScenarioConfig, endpoint: str, tmp: Path
) -> Iterator[subprocess.Popen[str]]:
    """`sitl router CONFIG --listen ENDPOINT --out DIR` as a real process; SIGTERM at the end."""
    tmp.mkdir(parents=True, exist_ok=True)
    path = write_scenario(cfg, tmp / f"{cfg.swarm.name}.toml")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sitl.cli",
            "router",
            str(path),
            "--listen",
            endpoint,
            "--out",
            str(tmp / "router"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    try:
        wait_for(lambda: _listening(endpoint) or proc.poll() is not None, timeout=20.0)
        assert proc.poll() is None, proc.communicate()[1]
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()


def _listening(endpoint: str) -> bool:
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex((host, int(port))) == 0


@dataclass
class Sample:
    receiver: int
    sender: int
    seq: int
    stamp: float  # the sender's clock when it published
    scheduled: float  # the router's delivery time (attachment)
    arrival: float  # our clock in the callback


class Receivers:
    """Raw subscribers on rx/<i>/* for i in `ids`, one session each (like the companions)."""

    def __init__(self, name: str, endpoint: str, ids: range) -> None:
        self.raw: list[tuple[str, bytes, bytes | None, float]] = []
        self.sessions = [open_session("client", endpoint) for _ in ids]
        self.subs = [
            s.declare_subscriber(rx_subscription(name, i), enqueue_callback(self._on))
            for s, i in zip(self.sessions, ids, strict=True)
        ]

    def _on(self, sample: zenoh.Sample) -> None:
        att = sample.attachment
        self.raw.append(
            (str(sample.key_expr), sample.payload.to_bytes(), att and att.to_bytes(), time.time())
        )

    def samples(self) -> list[Sample]:
        out = []
        for key, data, att, arrival in list(self.raw):
            *_, receiver, sender = key.split("/")
            _, _, _, hdr_sender, seq, stamp, _ = HEADER.unpack_from(data)
            assert att is not None and int(sender) == hdr_sender
            (scheduled,) = struct.unpack("<d", att)
            out.append(Sample(int(receiver), int(sender), seq, stamp, scheduled, arrival))
        return out

    def settled(self, quiet_s: float = 0.4) -> list[Sample]:
        """The samples once nothing more arrived for `quiet_s` (bounded wait)."""
        deadline = time.monotonic() + WAIT_S
        count = -1
        while len(self.raw) != count and time.monotonic() < deadline:
            count = len(self.raw)
            time.sleep(quiet_s)
        return self.samples()

    def close(self) -> None:
        for s in self.sessions:
            s.close()


class Senders:
    """One session per vehicle publishing well-formed messages on tx/<id>."""

    def __init__(self, name: str, endpoint: str, n_vehicles: int) -> None:
        self.sessions = [open_session("client", endpoint) for _ in range(n_vehicles)]
        # BLOCK: a stalled test process must not drop what it claims to have sent.
        self.pubs = [
            s.declare_publisher(
                tx_key(name, v), express=True, congestion_control=zenoh.CongestionControl.BLOCK
            )
            for v, s in enumerate(self.sessions)
        ]
        self.seq = 0

    def run(self, rate_hz: float, duration_s: float) -> list[tuple[int, int, float]]:
        """Everyone publishes at rate_hz, staggered; returns (sender, seq, stamp) of each."""
        sent = []
        period = 1.0 / rate_hz
        t0 = time.time()
        for k in itertools.count():
            if time.time() - t0 >= duration_s:
                break
            self.seq += 1
            tick = t0 + k * period
            for v, pub in enumerate(self.pubs):
                due = tick + v * period / len(self.pubs)
                while (wait := due - time.time()) > 0:
                    time.sleep(wait)
                stamp = time.time()
                kind = Kind.PARAMS if v == 0 else Kind.ESTIMATE
                pub.put(encode(kind, v, self.seq, stamp, np.full(LEN, float(self.seq))))
                sent.append((v, self.seq, stamp))
        return sent

    def close(self) -> None:
        for s in self.sessions:
            s.close()


@contextmanager
def swarm(name: str, endpoint: str) -> Iterator[tuple[Senders, Receivers]]:
    senders = Senders(name, endpoint, N + 1)
    receivers = Receivers(name, endpoint, range(1, N + 1))
    checker = open_session("client", endpoint)
    try:
        # Routed both ways before anyone sends: every sender's publisher matches the router's
        # tx/* subscriber, and a publisher on rx/<i>/0 matches receiver i's subscription (which
        # the router knows, since it told this session). A fixed pause lost a first message once.
        probes = [checker.declare_publisher(rx_key(name, i, 0)) for i in range(1, N + 1)]
        wait_for(lambda: all(p.matching_status.matching for p in senders.pubs + probes))
        yield senders, receivers
    finally:
        checker.close()
        senders.close()
        receivers.close()


# --- statistics of delays and losses --------------------------------------------------------


def offered_count(sent: list[tuple[int, Any, Any]]) -> int:
    """Messages offered to edges: the leader's go to every follower, a follower's to the rest."""
    return sum(N if v == 0 else N - 1 for v, _, _ in sent)


def test_delays_within_bound_and_loss_rate_over_10000_samples(paper_config, tmp_path) -> None:
    d_bar, loss = 0.05, 0.10
    cfg = scenario(paper_config, "stat", modes=FULL_MESH, delay_max_s=d_bar, loss=loss)
    endpoint = free_endpoint()
    with (
        router_process(cfg, endpoint, tmp_path),
        swarm("stat", endpoint) as (tx, rx),
        host_watch() as host,
    ):
        sent = tx.run(rate_hz=125.0, duration_s=5.5)
        # 16 edges x 125 Hz x 5.5 s = 11,000 offered; a slow host sends fewer: top up (bounded)
        for _ in range(10):
            if offered_count(sent) >= 10_000:
                break
            sent += tx.run(rate_hz=125.0, duration_s=1.0)
        samples = rx.settled()
    offered = offered_count(sent)
    assert offered >= 10_000
    delivered = {(s.receiver, s.sender, s.seq) for s in samples}
    assert len(delivered) == len(samples)  # no duplication configured
    measured_loss = 1.0 - len(delivered) / offered
    assert abs(measured_loss - loss) <= 0.015, measured_loss

    stats = json.loads((tmp_path / "router" / STATS_FILE).read_text())
    assert stats["dropped"]["loss"] == offered - len(delivered)
    assert stats["delivered"] == len(delivered) and stats["offered"] == offered
    # The router's own decisions: every drawn delay in [0, d_bar], filling the interval.
    edges = stats["edges"].values()
    assert max(e["delay_max_ms"] for e in edges) <= 1e3 * d_bar
    hist = np.sum([e["delay_hist"] for e in edges], axis=0)
    assert np.all(np.abs(hist / hist.sum() - 0.1) < 0.02), hist  # uniform: 10 % per bin

    # What the receivers see: never early, never before it was sent ...
    stamp, arrival, scheduled = (np.array([getattr(s, k) for s in samples]) for k in
                                 ("stamp", "arrival", "scheduled"))  # fmt: skip
    delays, late = arrival - stamp, arrival - scheduled
    assert delays.min() >= 0.0 and (scheduled - stamp).min() >= 0.0 and late.min() >= -1e-4
    # ... and within d_bar + 2 ms, unless the host froze our processes while it was in flight.
    quiet = undisturbed(host, stamp, arrival, np.percentile(1e3 * late, [50, 99]).round(2))
    within = delays[quiet] <= d_bar + 0.002
    detail = (float(np.mean(quiet)), np.percentile(1e3 * late[quiet], [50, 99, 100]).round(2))
    assert np.median(late) <= 0.002 and np.mean(within) >= ON_TIME_SHARE, detail


def test_zero_delay_no_loss_exactly_once_in_order(paper_config, tmp_path) -> None:
    cfg = scenario(paper_config, "exact", modes=FULL_MESH, delay_max_s=0.0)
    endpoint = free_endpoint()
    with router_process(cfg, endpoint, tmp_path), swarm("exact", endpoint) as (tx, rx):
        sent = tx.run(rate_hz=200.0, duration_s=1.5)
        samples = rx.settled()
    per_sender = {v: [seq for s, seq, _ in sent if s == v] for v in range(N + 1)}
    for i in range(1, N + 1):
        for j in range(N + 1):
            got = [s.seq for s in samples if s.receiver == i and s.sender == j]
            assert got == ([] if i == j else per_sender[j]), (i, j)
    assert all(s.scheduled >= s.stamp for s in samples)


def test_fixed_delay_duplication_and_fifo_links(paper_config) -> None:
    d_bar = 0.05
    cfg = scenario(
        paper_config,
        "dup",
        modes=FULL_MESH,
        delay_max_s=d_bar,
        delay_model="fixed",
        duplicate=0.5,
        reorder=False,
    )
    endpoint = free_endpoint()
    router = Router(cfg, listen=endpoint)
    router.start()
    try:
        with swarm("dup", endpoint) as (tx, rx), host_watch() as host:
            sent = tx.run(rate_hz=100.0, duration_s=1.0)
            samples = rx.settled()
        stats = router.stats()
    finally:
        router.stop()
    offered = sum(N if v == 0 else N - 1 for v, _, _ in sent)
    assert stats["offered"] == offered and len(samples) == stats["delivered"]
    assert abs(stats["duplicated"] / offered - 0.5) < 0.1
    assert len(samples) == offered + stats["duplicated"]
    applied = np.array([s.scheduled - s.stamp for s in samples])
    assert applied.min() >= d_bar
    for i in range(1, N + 1):
        for j in range(N + 1):
            link = [s for s in samples if (s.receiver, s.sender) == (i, j)]
            assert [s.seq for s in link] == sorted(s.seq for s in link)  # FIFO: never reordered
    copies = {}
    for s in samples:
        copies[(s.receiver, s.sender, s.seq)] = copies.get((s.receiver, s.sender, s.seq), 0) + 1
    assert set(copies.values()) == {1, 2}
    # Fixed: d_bar plus one loopback hop (to the router), where the host did not freeze it.
    stamps, received = [s.stamp for s in samples], [s.scheduled - d_bar for s in samples]
    quiet = undisturbed(host, stamps, received, np.median(applied))
    assert np.median(applied[quiet]) - d_bar < 0.002, np.median(applied[quiet])


# --- gating by the topology schedule -------------------------------------------------------


def test_gating_follows_the_schedule_at_delivery_time(paper_config, tmp_path) -> None:
    """Paper modes (41)/(42), switching every 0.3 s: a receiver gets a sender's messages only
    while that edge (or mu for the leader) is active."""
    period, d_bar = 0.3, 0.03
    cfg = scenario(paper_config, "gate", switch_period_s=period, delay_max_s=d_bar)
    endpoint = free_endpoint()
    epoch = time.time() + 0.8
    router = Router(cfg, listen=endpoint, epoch=epoch)
    router.start()
    try:
        with swarm("gate", endpoint) as (tx, rx), host_watch() as host:
            time.sleep(max(0.0, epoch - time.time()))
            sent = tx.run(rate_hz=200.0, duration_s=3 * 3 * period)  # every mode three times
            samples = rx.settled()
        stats = router.stats()
    finally:
        router.stop()
    schedule = Schedule.from_config(cfg.network, N)
    assert samples
    on_time = np.zeros(len(samples), dtype=bool)
    for k, s in enumerate(samples):
        # The router's decision: the edge is active when the message is delivered.
        assert schedule.can_receive(s.scheduled - epoch, s.receiver, s.sender), s
        on_time[k] = schedule.can_receive(s.arrival - epoch - 0.002, s.receiver, s.sender)
    # Every edge of every mode delivered during each of its windows; no other pair ever did
    # (windows the senders covered entirely: under load they may start after the epoch).
    first, last = sent[0][2] - epoch, sent[-1][2] - epoch
    starts, ends, _ = schedule.pieces(last + period)
    covered = [(t0, t1) for t0, t1 in zip(starts, ends, strict=True) if first <= t0 and t1 <= last]
    assert len(covered) >= 6
    for t0, t1 in covered:
        # The mode at mid-window: at a boundary a rounded start may read the previous mode.
        m = schedule.mode_index_at(0.5 * (t0 + t1))
        receive = schedule.modes[m].receive
        for i in range(1, N + 1):
            for j in range(N + 1):
                n = sum(
                    1
                    for s in samples
                    if (s.receiver, s.sender) == (i, j) and t0 <= s.scheduled - epoch < t1
                )
                if n == 0 and receive[i, j]:
                    # Nothing to deliver if the sender sent nothing that could arrive in the
                    # window (a host stall of the sending process can outlast it).
                    sent_in = [t for v, _, t in sent if v == j and t0 <= t - epoch < t1 - d_bar]
                    assert not sent_in, (t0, m, i, j, len(sent_in))
                else:
                    assert (n > 0) == bool(receive[i, j]), (t0, m, i, j, n)
    assert stats["dropped"]["inactive"] > 0
    # And what we observe: it arrived while the edge was on (2 ms transit allowed), where the
    # host did not freeze the delivery.
    begin, end = [s.scheduled for s in samples], [s.arrival for s in samples]
    quiet = undisturbed(host, begin, end, np.mean(on_time))
    assert np.mean(on_time[quiet]) >= ON_TIME_SHARE, (np.mean(on_time[quiet]), np.mean(quiet))


def test_edges_absent_from_every_mode_drop_everything_as_inactive(paper_config) -> None:
    """An edge no mode contains is dropped "inactive" without a channel draw (the router's
    shortcut for sparse topologies); edges some mode contains still meet the loss model."""
    modes = [
        {"edges": [[1, 2], [2, 3]], "leader_access": [1]},
        {"edges": [[2, 3], [3, 4]], "leader_access": [2]},
    ]
    cfg = scenario(paper_config, "sparse", modes=modes, switch_period_s=0.2, loss=0.5)
    endpoint = free_endpoint()
    router = Router(cfg, listen=endpoint)
    router.start()
    try:
        with swarm("sparse", endpoint) as (tx, rx):
            sent = tx.run(rate_hz=100.0, duration_s=1.0)
            samples = rx.settled()
        stats = router.stats()
    finally:
        router.stop()
    per_sender = {v: sum(1 for s, _, _ in sent if s == v) for v in range(N + 1)}
    possible = {"1->2", "2->3", "3->4", "0->1", "0->2"}
    assert len(stats["edges"]) == N * N  # every ordered pair but follower self-loops
    for name, e in stats["edges"].items():
        sender = int(name.split("->")[0])
        assert e["offered"] == per_sender[sender], name
        if name in possible:
            assert e["dropped"].get("loss", 0) > 0, (name, e)  # ~50 % of ~100 messages
            assert e["offered"] == e["delivered"] + sum(e["dropped"].values()), (name, e)
        else:
            assert e["dropped"] == {"inactive": e["offered"]} and e["delivered"] == 0, (name, e)
    assert {f"{s.sender}->{s.receiver}" for s in samples} <= possible
    assert len(samples) == stats["delivered"] > 0


def test_stop_while_samples_keep_arriving(paper_config) -> None:
    """Routing runs on Zenoh's callback threads: stopping under a stream of samples (callbacks
    routing and publishing, deliveries pending in the heap) is clean and leaves nothing
    running."""
    cfg = scenario(paper_config, "halt", modes=FULL_MESH, delay_max_s=0.05)
    endpoint = free_endpoint()
    router = Router(cfg, listen=endpoint)
    router.start()
    try:
        with swarm("halt", endpoint) as (tx, _rx):
            tx.run(rate_hz=200.0, duration_s=0.3)
            assert router.running and router.stats()["delivered"] > 0
            done = []
            stopper = threading.Thread(target=lambda: done.append(router.stop()))
            stopper.start()
            tx.run(rate_hz=200.0, duration_s=0.3)  # still publishing while the router stops
            stopper.join(timeout=10.0)
            assert done == [None] and not router.running
            received = router.stats()["received"]
            tx.run(rate_hz=200.0, duration_s=0.1)
            assert router.stats()["received"] == received  # nothing is routed after stop()
    finally:
        router.stop()  # a no-op once stopped


# --- malformed input ------------------------------------------------------------------------


def test_malformed_publishes_are_counted_and_never_reach_the_estimator(
    paper_config, tmp_path
) -> None:
    # A generous age limit: a host stall must not turn the good message stale.
    cfg = scenario(paper_config, "bad", modes=FULL_MESH, delay_max_s=0.0, skew_tolerance_s=2.0)
    endpoint = free_endpoint()
    router = Router(cfg, listen=endpoint)
    router.start()
    rules = Rules.for_data(cfg.network, N + 1, LEN)
    f1 = ZenohTransport("bad", 1, rules, endpoint=endpoint)
    attacker = open_session("client", endpoint)
    try:
        time.sleep(0.5)
        now = time.time()
        good = encode(Kind.PARAMS, 0, 1, now, np.zeros(LEN))
        rng = np.random.default_rng(1)
        puts = [
            (tx_key("bad", 0), rng.bytes(64)),  # random bytes
            (tx_key("bad", 0), rng.bytes(3)),
            (tx_key("bad", 0), encode(Kind.PARAMS, 0, 2, now, np.zeros(LEN + 1))),  # length
            (tx_key("bad", 0), good[:-8] + np.float64(np.nan).tobytes()),  # NaN payload
            (tx_key("bad", 2), encode(Kind.ESTIMATE, 3, 1, now, np.zeros(LEN))),  # spoofed id
            (tx_key("bad", 2), encode(Kind.PARAMS, 2, 1, now, np.zeros(LEN))),  # follower's s
            (tx_key("bad", 0), good),
            (tx_key("bad", 0), good),  # replay
            (tx_key("bad", 0), b"\x00" * (1 << 20)),  # 1 MiB
            ("swarm/bad/tx/intruder", good),  # a key that names no vehicle
            ("swarm/bad/tx/99", encode(Kind.ESTIMATE, 99, 1, now, np.zeros(LEN))),
        ]
        for key, data in puts:
            attacker.put(key, data)
        wait_for(lambda: router.stats()["received"] == len(puts))
        got = wait_for(lambda: f1.stats().received >= 8 and f1.stats())
        time.sleep(0.2)
        got = f1.stats()
        assert got.accepted == 1
        assert got.rejected == {
            "bad_magic": 1,
            "truncated": 1,
            "bad_length": 1,
            "non_finite": 1,
            "sender_mismatch": 1,
            "wrong_kind": 1,
            "duplicate": 1,
        }
        assert router.stats()["refused"] == {"oversized": 1, "unknown_sender": 2}
        held = f1.latest(time.time())
        assert set(held) == {0} and held[0].seq == 1 and np.all(held[0].payload == 0.0)
        # Router and receiver keep running.
        attacker.put(tx_key("bad", 0), encode(Kind.PARAMS, 0, 5, time.time(), np.ones(LEN)))
        assert wait_for(lambda: f1.drain(time.time()).get(0, None) or None).seq in (1, 5)
        assert wait_for(lambda: f1.latest(time.time())[0].seq == 5)
        assert router.running
    finally:
        attacker.close()
        f1.close()
        router.stop()


# --- restart ------------------------------------------------------------------------------


def test_router_killed_and_restarted_clients_reconnect(paper_config, tmp_path) -> None:
    cfg = scenario(paper_config, "boot", modes=FULL_MESH, delay_max_s=0.0)
    endpoint = free_endpoint()
    rules = Rules.for_data(cfg.network, N + 1, LEN)

    def flows(leader: ZenohTransport, f1: ZenohTransport) -> bool:
        leader.publish(np.ones(LEN), time.time())
        return bool(f1.drain(time.time()))

    with router_process(cfg, endpoint, tmp_path) as first:
        leader = ZenohTransport("boot", 0, rules, endpoint=endpoint)
        f1 = ZenohTransport("boot", 1, rules, endpoint=endpoint)
        monitor = SwarmMonitor("boot", N + 1, endpoint=endpoint)
        try:
            wait_for(lambda: flows(leader, f1))
            assert wait_for(monitor.net_stats, timeout=5.0)["swarm"] == "boot"
            time.sleep(0.2)
            f1.drain(time.time())  # whatever was still on its way
            first.kill()  # SIGKILL: no goodbye to the clients
            first.wait(timeout=5)
            time.sleep(0.5)
            leader.publish(np.ones(LEN), time.time())  # into the void, must not raise
            assert not f1.drain(time.time())
            with router_process(cfg, endpoint, tmp_path / "second") as second:
                t0 = time.monotonic()
                wait_for(lambda: flows(leader, f1), timeout=10.0)
                log_reconnect = time.monotonic() - t0
                assert log_reconnect < 10.0
                assert wait_for(monitor.net_stats, timeout=5.0)["received"] >= 1
                second.send_signal(signal.SIGTERM)
                _, err = second.communicate(timeout=10)
                assert second.returncode == 0, err
        finally:
            monitor.close()
            f1.close()
            leader.close()
    stats = json.loads((tmp_path / "second" / "router" / STATS_FILE).read_text())
    assert stats["delivered"] >= 1 and stats["swarm"] == "boot"


# --- configuration errors -----------------------------------------------------------------


def test_bad_endpoints_and_traces_are_clear_errors(paper_config, tmp_path) -> None:
    from companion.errors import ConfigError, TransportError
    from sitl.router import load_delay_trace, run_router

    with pytest.raises(ConfigError, match="protocol"):
        run_router(paper_config, listen="127.0.0.1:7447", out_dir=None)
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(TransportError, match="cannot listen"):
            run_router(paper_config, listen=f"tcp/127.0.0.1:{port}", out_dir=tmp_path)
    assert not (tmp_path / STATS_FILE).exists()  # nothing ran, nothing written

    (tmp_path / "delays.txt").write_text("0.01\n0.02\n0.03\n")
    cfg = scenario(paper_config, "trace", delay_model="trace", delay_trace="delays.txt")
    np.testing.assert_allclose(load_delay_trace(cfg, tmp_path / "x.toml"), [0.01, 0.02, 0.03])
    with pytest.raises(ConfigError, match="cannot read"):
        load_delay_trace(cfg, ROOT / "nowhere" / "x.toml")
    (tmp_path / "delays.txt").write_text("# header\n\n")
    with pytest.raises(ConfigError, match="finite delays"):
        load_delay_trace(cfg, tmp_path / "x.toml")
    (tmp_path / "delays.txt").write_text("0.01 # ok\nabc\n")
    with pytest.raises(ConfigError, match="cannot read"):
        load_delay_trace(cfg, tmp_path / "x.toml")
    (tmp_path / "delays.txt").write_text("0.01\n-1\n")
    with pytest.raises(ConfigError, match="finite delays"):
        load_delay_trace(cfg, tmp_path / "x.toml")
    with pytest.raises(ConfigError, match="needs the trace"):
        Router(cfg)
