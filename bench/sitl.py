"""Benchmark of the built-in SITL (issue 4).

1. Physics + flight controller: real-time factor (simulated seconds per wall second) of a
   fleet of 1, 10 and 100 vehicles at 1 kHz physics (rate loop 250 Hz, position loop 100 Hz),
   every vehicle airborne in OFFBOARD following a moving position setpoint sent at 20 Hz.
   Targets: >= 20x, >= 4x, >= 2x.
2. MAVLink: messages per second one endpoint sustains, decoding and handling a mixed input
   stream (setpoints, heartbeats, commands, parameter reads, TIMESYNC) and encoding and
   sending its answers and telemetry streams over a real UDP socket. Target >= 20,000.

The last line of output is one JSON object with rtf_1, rtf_10, rtf_100, mavlink_msgs_per_s
(and the parts). Usage: python -m bench.sitl [--seconds 5] [--quick]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.cli_common import limit_math_threads  # noqa: E402
from companion.config import load, with_overrides  # noqa: E402
from sitl.autopilot import Fleet  # noqa: E402
from sitl.mavlink_server import DEFAULT_ONBOARD_RATES_HZ, Link, VehicleEndpoint  # noqa: E402

POS_MASK = 0b100111111000


def _fleet(n: int) -> Fleet:
    cfg = with_overrides(
        load(ROOT / "configs" / "paper.toml"), sitl={"position_valid_after_s": 0.0}
    )
    side = math.ceil(math.sqrt(n))
    grid = np.array([[3.0 * (k // side), 3.0 * (k % side), 0.0] for k in range(n)])
    fleet = Fleet(cfg.sitl, grid)
    for store in fleet.params:
        store.set("COM_SPOOLUP_TIME", 0.0)
    return fleet


def bench_fleet(n: int, seconds: float) -> float:
    """Real-time factor of n vehicles flying offboard for `seconds` of simulated time."""
    f = _fleet(n)
    nan7 = (math.nan,) * 7
    for i in range(n):
        f.command(i, 400, (1.0, *nan7[1:]))
        f.command(i, 22, nan7)
    f.run_for(4.0)  # take off (not timed)
    hover = [0.0, 0.0, -2.5, 0, 0, 0, 0, 0, 0, 0.0, 0.0]
    for _ in range(25):
        for i in range(n):
            f.set_position_target(i, POS_MASK, 1, hover)
        f.run_for(0.05)
    for i in range(n):
        f.command(i, 176, (1.0, 6.0, 0.0, *nan7[3:]))
    steps_per_sp = round(0.05 / f.dt)
    n_chunks = round(seconds / 0.05)
    t0 = time.perf_counter()
    for k in range(n_chunks):
        a = 0.5 * k * 0.05
        sp = [math.cos(a), math.sin(a), -2.5, 0, 0, 0, 0, 0, 0, 0.0, 0.0]
        for i in range(n):
            f.set_position_target(i, POS_MASK, 1, sp)
        f.step(steps_per_sp)
    wall = time.perf_counter() - t0
    assert all(c.mode.label == "OFFBOARD" for c in f.commanders), "benchmark fleet left OFFBOARD"
    return n_chunks * 0.05 / wall


def _input_mix(n: int) -> list[bytes]:
    mav = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
    rng = np.random.default_rng(0)
    out = []
    for k in range(n):
        r = rng.random()
        if r < 0.6:
            msg = mav.set_position_target_local_ned_encode(
                k,
                1,
                1,
                1,
                POS_MASK,
                *[float(v) for v in rng.normal(0, 1, 3)],
                0,
                0,
                0,
                0,
                0,
                0,
                0.0,
                0.0,
            )
        elif r < 0.7:
            msg = mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        elif r < 0.8:
            msg = mav.command_long_encode(
                1, 1, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 0, 30, 0, 0, 0, 0, 0, 0
            )
        elif r < 0.9:
            msg = mav.param_request_read_encode(1, 1, b"MPC_XY_VEL_MAX", -1)
        else:
            msg = mav.timesync_encode(0, k)
        out.append(bytes(msg.pack(mav)))
        mav.seq = (mav.seq + 1) & 0xFF
    return out


def bench_mavlink(seconds: float) -> dict[str, float]:
    """Messages per second through one endpoint: input handled plus output sent over UDP."""
    fleet = _fleet(1)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    rates = {k: 0.0 for k in DEFAULT_ONBOARD_RATES_HZ}
    link = Link("offboard", sock, sink.getsockname(), 1, rates)
    ep = VehicleEndpoint(fleet, 0, [link])
    frames = _input_mix(20_000)

    def drain() -> None:
        while True:
            try:
                sink.recv(65535)
            except BlockingIOError:
                return

    # Input: decode + handle (+ the answers it sends).
    rx0, tx0 = ep.stats.rx_messages, ep.stats.tx_messages
    t0 = time.perf_counter()
    k = 0
    while time.perf_counter() - t0 < seconds / 2:
        for frame in frames[k % len(frames) : k % len(frames) + 500]:
            ep.receive(link, frame)
        k += 500
        drain()
    t_in = time.perf_counter() - t0
    rx = ep.stats.rx_messages - rx0
    tx_answers = ep.stats.tx_messages - tx0
    # Output: the telemetry streams at 500 Hz each.
    for msg_id in (0, 1, 245, 30, 31, 32, 33, 141, 147):
        link.set_rate(msg_id, 500.0, fleet.t)
    tx1 = ep.stats.tx_messages
    t0 = time.perf_counter()
    sim_t = fleet.t
    while time.perf_counter() - t0 < seconds / 2:
        for _ in range(50):
            sim_t += 0.002
            ep.service(sim_t)
        drain()
    t_out = time.perf_counter() - t0
    tx = ep.stats.tx_messages - tx1
    ep.close()
    sink.close()
    return {
        "mavlink_rx_msgs_per_s": rx / t_in,
        "mavlink_tx_msgs_per_s": tx / t_out,
        "mavlink_msgs_per_s": (rx + tx_answers + tx) / (t_in + t_out),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per fleet size")
    ap.add_argument("--quick", action="store_true", help="short runs (CI smoke)")
    args = ap.parse_args()
    limit_math_threads()  # as the CLIs do: the figures are those of a real process
    seconds = 1.0 if args.quick else args.seconds
    results: dict[str, float] = {}
    for n in (1, 10, 100):
        rtf = bench_fleet(n, seconds)
        results[f"rtf_{n}"] = rtf
        print(
            f"fleet of {n:3d}: {rtf:6.1f}x real time ({rtf * 1000:,.0f} physics steps/s at 1 kHz)",
            flush=True,
        )
    mav = bench_mavlink(2.0 if args.quick else 4.0)
    print(
        f"MAVLink endpoint: {mav['mavlink_rx_msgs_per_s']:,.0f} msgs/s in, "
        f"{mav['mavlink_tx_msgs_per_s']:,.0f} msgs/s out, "
        f"{mav['mavlink_msgs_per_s']:,.0f} msgs/s mixed",
        flush=True,
    )
    results.update(mav)
    print(json.dumps({k: round(v, 2) for k, v in results.items()}))


if __name__ == "__main__":
    main()
