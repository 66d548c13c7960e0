"""The swarm transport (companion.transport): in memory, then real Zenoh on 127.0.0.1.

The loopback tests need no network. The Zenoh tests open a plain Zenoh router session on a free
port (the deployment path of ``network.mode = "direct"``, and a stand-in for `sitl.router` when
a test publishes on ``rx`` keys itself); every wait is bounded.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
import zenoh

from companion.errors import TransportError
from companion.transport import (
    LoopbackNetwork,
    SwarmMonitor,
    ZenohTransport,
    net_stats_key,
    open_session,
    parse_vehicle_id,
    rx_key,
    rx_subscription,
    status_key,
    tx_key,
    tx_subscription,
)
from companion.wire import Kind, Rules, StatusReport, encode
from sitl.ports import free_endpoint

N = 4  # followers
LEN = 9
RULES = Rules(N + 1, LEN, max_age_s=0.15, skew_tolerance_s=0.05)
RULES_SLOW_HOST = Rules(N + 1, LEN, max_age_s=2.0, skew_tolerance_s=0.05)
WAIT_S = 5.0


def wait_for(cond: Callable[[], Any], timeout: float = WAIT_S, period: float = 0.01) -> Any:
    """Poll `cond` until it is truthy; fail after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"condition not met within {timeout} s")
        time.sleep(period)


# --- key expressions ---------------------------------------------------------------------------


def test_key_expressions() -> None:
    assert tx_key("paper", 3) == "swarm/paper/tx/3"
    assert tx_subscription("paper") == "swarm/paper/tx/*"
    assert rx_key("paper", 2, 0) == "swarm/paper/rx/2/0"
    assert rx_subscription("paper", 2) == "swarm/paper/rx/2/*"
    assert status_key("paper", 1) == "swarm/paper/status/1"
    assert net_stats_key("paper") == "swarm/paper/net/stats"
    assert parse_vehicle_id("swarm/paper/rx/2/0") == 0
    assert parse_vehicle_id("swarm/paper/tx/17") == 17
    for bad in (
        "swarm/paper/tx/x",
        "swarm/paper/tx/-1",
        "swarm/paper/tx/",
        "swarm/paper/tx/1e3",
        "swarm/paper/tx/123456",
        "swarm/paper/tx/٣",
    ):
        assert parse_vehicle_id(bad) is None


def test_endpoints_are_checked_before_zenoh_sees_them() -> None:
    from companion.errors import ConfigError
    from companion.transport import check_endpoint

    assert check_endpoint("tcp/127.0.0.1:7447") == "tcp/127.0.0.1:7447"
    for bad in ("127.0.0.1:7447", "tcp/", "/x", "t c p/x", ""):
        with pytest.raises(ConfigError, match="protocol"):
            check_endpoint(bad)
    with pytest.raises(ConfigError):
        ZenohTransport("t", 1, RULES, endpoint="localhost")


# --- in memory ---------------------------------------------------------------------------------


def test_loopback_delivers_latest_wins_and_validates() -> None:
    net = LoopbackNetwork(N + 1)
    leader, f1, f2 = (net.attach(i, RULES) for i in range(3))
    assert leader.publish(np.full(LEN, 1.0), 10.0) == 1
    assert leader.publish(np.full(LEN, 2.0), 10.02) == 2
    f2.publish(np.full(LEN, 5.0), 10.02)
    got = f1.drain(10.03)
    assert set(got) == {0, 2}
    assert got[0].seq == 2 and got[0].payload[0] == 2.0  # the newest of two wins
    assert got[0].kind is Kind.PARAMS and got[2].kind is Kind.ESTIMATE
    assert f1.drain(10.04) == {}  # nothing new
    assert set(f1.latest(10.04)) == {0, 2}  # still held
    assert set(leader.latest(10.04)) == {2}  # no echo of its own message
    s = f1.stats()
    assert (s.received, s.accepted, s.rejected) == (3, 3, {})
    assert leader.stats().sent == 2


def test_loopback_delivery_function_delays_and_drops() -> None:
    def deliver(sender: int, receiver: int, t: float) -> tuple[float, ...]:
        if receiver == 2:
            return ()  # a dead link
        return (t + 0.05, t + 0.08)  # late, and duplicated

    net = LoopbackNetwork(N + 1, deliver=deliver)
    leader, f1, f2 = (net.attach(i, RULES) for i in range(3))
    leader.publish(np.zeros(LEN), 1.0)
    assert f1.drain(1.04) == {}  # not there yet
    assert f1.drain(1.06)[0].stamp == 1.0
    assert f1.drain(2.0) == {}  # the duplicate arrives and is rejected
    assert f1.stats().rejected == {"duplicate": 1}
    assert f2.drain(2.0) == {} and f2.stats().received == 0


def test_loopback_rejects_injected_garbage_by_reason() -> None:
    net = LoopbackNetwork(N + 1)
    f1 = net.attach(1, RULES)
    t = 5.0
    good = encode(Kind.PARAMS, 0, 1, t, np.zeros(LEN))
    cases = [
        (0, b"\x00" * 40),
        (0, encode(Kind.PARAMS, 0, 2, t, np.zeros(LEN + 3))),
        (0, good[:-8] + np.float64(np.nan).tobytes()),
        (3, encode(Kind.ESTIMATE, 2, 1, t, np.zeros(LEN))),  # spoofed sender
        (0, good),
        (0, good),  # replay
        (None, encode(Kind.ESTIMATE, 2, 2, t, np.zeros(LEN))),  # key names no vehicle
        (0, b"x" * (2 << 20)),  # 2 MiB
    ]
    for key, data in cases:
        net.inject(1, key, data, t)
    got = f1.drain(t)
    assert set(got) == {0} and got[0].seq == 1
    assert f1.stats().rejected == {
        "bad_magic": 1,
        "bad_length": 1,
        "non_finite": 1,
        "sender_mismatch": 2,
        "duplicate": 1,
        "oversized": 1,
    }


def test_loopback_status_board() -> None:
    net = LoopbackNetwork(N + 1)
    f3 = net.attach(3, RULES)
    f3.publish_status(StatusReport(phase=2, sent=4, x_m=1.0), 7.0)
    f3.publish_status(StatusReport(phase=3, sent=5, x_m=1.5), 7.5)
    board = net.statuses()
    assert set(board) == {3}
    assert board[3].report.phase == 3 and board[3].stamp == 7.5
    assert f3.stats().status_sent == 2


def test_loopback_misuse() -> None:
    net = LoopbackNetwork(N + 1)
    f1 = net.attach(1, RULES)
    with pytest.raises(ValueError, match="already attached"):
        net.attach(1, RULES)
    with pytest.raises(ValueError, match="vehicle_id"):
        net.attach(N + 1, RULES)
    with pytest.raises(ValueError, match="finite"):
        f1.publish(np.full(LEN, np.nan), 0.0)
    f1.close()
    with pytest.raises(TransportError, match="closed"):
        f1.publish(np.zeros(LEN), 0.0)


# --- Zenoh -------------------------------------------------------------------------------------


@pytest.fixture
def zrouter() -> Iterator[str]:
    """A plain Zenoh router on a free port (no impairments); yields its endpoint."""
    endpoint = free_endpoint()
    session = open_session("router", endpoint)
    try:
        yield endpoint
    finally:
        session.close()


@pytest.fixture
def injector(zrouter: str) -> Iterator[zenoh.Session]:
    """A raw client session that publishes arbitrary bytes on arbitrary keys."""
    session = open_session("client", zrouter)
    try:
        yield session
    finally:
        session.close()


def transports(
    endpoint: str, mode: str, ids: range = range(N + 1), rules: Rules = RULES
) -> list[ZenohTransport]:
    return [ZenohTransport("t", i, rules, endpoint=endpoint, mode=mode) for i in ids]  # type: ignore[arg-type]


def close_all(items: list[ZenohTransport]) -> None:
    for t in items:
        t.close()


@pytest.mark.integration
def test_direct_mode_through_a_zenoh_router(zrouter: str) -> None:
    vs = transports(zrouter, "direct")
    try:
        time.sleep(0.3)  # subscriptions reach the router
        for v in vs:
            v.publish(np.full(LEN, float(v.vehicle_id)), time.time())
        for v in vs:
            got = wait_for(lambda v=v: len(v.latest(time.time())) == N and v.latest(time.time()))
            assert set(got) == set(range(N + 1)) - {v.vehicle_id}  # everyone but itself
            assert all(m.payload[0] == m.sender for m in got.values())
        s = vs[1].stats()
        assert s.sent == 1 and s.accepted == N and s.rejected == {}
    finally:
        close_all(vs)


@pytest.mark.integration
def test_emulated_mode_receives_only_its_rx_keys(zrouter: str, injector: zenoh.Session) -> None:
    vs = transports(zrouter, "emulated", range(1, 3))
    try:
        time.sleep(0.3)
        vs[0].publish(np.zeros(LEN), time.time())  # tx/1: nobody routes it here
        data = encode(Kind.PARAMS, 0, 1, time.time(), np.arange(LEN, dtype=float))
        injector.put(rx_key("t", 1, 0), data)  # what the router would deliver to 1
        got = wait_for(lambda: vs[0].drain(time.time()))
        assert set(got) == {0} and got[0].payload[3] == 3.0
        time.sleep(0.1)
        assert vs[1].latest(time.time()) == {}  # rx/2 got nothing
        assert vs[1].stats().received == 0
    finally:
        close_all(vs)


@pytest.mark.integration
def test_malformed_publishes_are_counted_and_never_delivered(
    zrouter: str, injector: zenoh.Session
) -> None:
    # Messages may age 2 s here: a host stall between the puts and their validation must not
    # turn the good ones stale (the stale and future ones are 10 s off).
    (f1,) = transports(zrouter, "emulated", range(1, 2), RULES_SLOW_HOST)
    try:
        time.sleep(0.3)
        now = time.time()
        good = encode(Kind.PARAMS, 0, 1, now, np.zeros(LEN))
        rng = np.random.default_rng(0)
        bad: list[tuple[str, bytes]] = [
            (rx_key("t", 1, 0), rng.bytes(int(n))) for n in (0, 5, 40, 300)
        ]
        bad += [
            (rx_key("t", 1, 0), encode(Kind.PARAMS, 0, 9, now, np.zeros(LEN - 1))),
            (rx_key("t", 1, 0), good[:-8] + np.float64(np.inf).tobytes()),
            (rx_key("t", 1, 2), encode(Kind.ESTIMATE, 3, 1, now, np.zeros(LEN))),  # spoofed
            (rx_key("t", 1, 1), encode(Kind.ESTIMATE, 1, 1, now, np.zeros(LEN))),  # own id
            (rx_key("t", 1, 0), b"\x00" * (1 << 20)),  # 1 MiB
            (rx_key("t", 1, 0), encode(Kind.PARAMS, 0, 8, now + 10.0, np.zeros(LEN))),  # future
            (rx_key("t", 1, 0), encode(Kind.PARAMS, 0, 7, now - 10.0, np.zeros(LEN))),  # stale
        ]
        injector.put(rx_key("t", 1, 0), good)
        for key, data in bad:
            injector.put(key, data)
        injector.put(rx_key("t", 1, 0), good)  # replay
        stats = wait_for(lambda: (s := f1.stats()).received == len(bad) + 2 and s)
        assert stats.accepted == 1
        assert stats.rejected == {
            "truncated": 2,  # 0 and 5 random bytes are shorter than the header
            "bad_magic": 2,
            "bad_length": 1,
            "non_finite": 1,
            "sender_mismatch": 1,
            "own_id": 1,
            "oversized": 1,
            "future": 1,
            "stale": 1,
            "duplicate": 1,
        }
        held = f1.latest(time.time())
        assert set(held) == {0} and held[0].seq == 1
        assert f1.drain(time.time())[0].seq == 1  # not drained yet, so still fresh
        # The transport keeps working after all that.
        injector.put(rx_key("t", 1, 0), encode(Kind.PARAMS, 0, 2, time.time(), np.ones(LEN)))
        assert wait_for(lambda: f1.drain(time.time()))[0].seq == 2
    finally:
        f1.close()


@pytest.mark.integration
def test_status_and_net_stats_reach_the_monitor(zrouter: str, injector: zenoh.Session) -> None:
    vs = transports(zrouter, "emulated", range(0, 3))
    monitor = SwarmMonitor("t", N + 1, endpoint=zrouter)
    try:
        time.sleep(0.3)
        for v in vs:
            v.publish_status(
                StatusReport(phase=v.vehicle_id + 1, x_m=float(v.vehicle_id)), time.time()
            )
        board = wait_for(lambda: len(monitor.statuses()) == 3 and monitor.statuses())
        assert {k: s.report.phase for k, s in board.items()} == {0: 1, 1: 2, 2: 3}
        assert board[2].report.x_m == 2.0
        assert monitor.net_stats() is None
        injector.put(net_stats_key("t"), b"{not json")
        injector.put(net_stats_key("t"), json.dumps({"epoch": 12.5, "delivered": 3}))
        assert wait_for(monitor.net_stats)["epoch"] == 12.5
        assert monitor.bad_net_stats in (0, 1)  # latest wins: the bad one may be overwritten
        injector.put(status_key("t", 1), b"garbage-status-message-of-some-length")
        wait_for(lambda: monitor.rejected())
        assert monitor.rejected() == {"bad_magic": 1}
    finally:
        monitor.close()
        close_all(vs)


@pytest.mark.integration
def test_a_monitor_on_a_borrowed_session_sees_only_what_it_watches(
    zrouter: str, injector: zenoh.Session
) -> None:
    """A follower's view: the leader's status only, no statistics, on its transport's session
    (which closing the monitor leaves open)."""
    vs = transports(zrouter, "emulated", range(0, 3))
    monitor = SwarmMonitor("t", N + 1, session=vs[1].session, vehicles=(0,), net_stats=False)
    try:
        time.sleep(0.3)
        for v in vs:
            v.publish_status(StatusReport(phase=v.vehicle_id + 1), time.time())
        injector.put(net_stats_key("t"), json.dumps({"epoch": 1.0}))
        board = wait_for(monitor.statuses)
        time.sleep(0.3)  # the others' statuses, had they been watched, would be in by now
        assert set(monitor.statuses()) == {0} and board[0].report.phase == 1
        assert monitor.net_stats() is None
        monitor.close()
        vs[1].publish_status(StatusReport(phase=7), time.time())  # the session still works
    finally:
        monitor.close()
        close_all(vs)


@pytest.mark.integration
def test_a_monitor_needs_exactly_one_of_endpoint_and_session(zrouter: str) -> None:
    with pytest.raises(ValueError, match="either an endpoint or a session"):
        SwarmMonitor("t", N + 1)
    with pytest.raises(ValueError, match="vehicles"):
        SwarmMonitor("t", N + 1, endpoint=zrouter, vehicles=(N + 1,))


@pytest.mark.integration
def test_bounded_inbox_counts_what_it_drops(zrouter: str, injector: zenoh.Session) -> None:
    f1 = ZenohTransport("t", 1, RULES, endpoint=zrouter, inbox_size=8)
    try:
        time.sleep(0.3)
        now = time.time()
        for k in range(1, 101):
            injector.put(rx_key("t", 1, 0), encode(Kind.PARAMS, 0, k, now, np.zeros(LEN)))
        wait_for(lambda: f1._arrived == 100)  # noqa: SLF001 - the callback's own counter
        stats = f1.stats()
        assert stats.accepted == 8 and stats.rejected == {"inbox_overflow": 92}
        assert f1.latest(time.time())[0].seq == 100  # the newest survive
    finally:
        f1.close()


@pytest.mark.integration
def test_open_fails_cleanly_without_a_router() -> None:
    endpoint = free_endpoint()  # nobody listens here
    t0 = time.monotonic()
    with pytest.raises(TransportError, match=endpoint):
        ZenohTransport("t", 1, RULES, endpoint=endpoint, connect_timeout_s=0.3)
    assert time.monotonic() - t0 < 3.0


@pytest.mark.integration
def test_close_is_idempotent_and_final(zrouter: str) -> None:
    f1 = ZenohTransport("t", 1, RULES, endpoint=zrouter)
    f1.close()
    f1.close()
    with pytest.raises(TransportError, match="closed"):
        f1.publish(np.zeros(LEN), time.time())
    with pytest.raises(TransportError, match="closed"):
        f1.publish_status(StatusReport(phase=0), time.time())


@pytest.mark.integration
def test_from_config(paper_config, zrouter: str) -> None:
    t = ZenohTransport.from_config(paper_config, 2, LEN, endpoint=zrouter)
    try:
        assert t.mode == "emulated" and t.endpoint == zrouter and t.vehicle_id == 2
    finally:
        t.close()
    with pytest.raises(ValueError, match="vehicle_id"):
        ZenohTransport.from_config(paper_config, 5, LEN, endpoint=zrouter)
    assert tx_subscription("x") != rx_subscription("x", 0)  # the two receive paths differ
    assert Kind.STATUS not in RULES.kinds
