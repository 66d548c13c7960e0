"""Fuzz the MAVLink endpoint of a hovering vehicle with 100,000 frames.

Mix (seeded): random bytes; frames with a valid CRC but random message ids, header ids and
payloads (MAVLink 2 and 1); corrupted and truncated frames; structure-aware frames aimed at
the vehicle (target 1/1) whose fields are NaN, +-Inf or absurd. The endpoint must keep
serving, the vehicle (in AUTO.LOITER) must keep hovering within 5 cm, and the rejects must be
counted. Valid frames that would legitimately change the flight (a finite DO_SET_MODE, NAV_LAND,
...) are not generated on purpose; random ones are astronomically unlikely to be both aimed
at system 1 and such a command.
"""

from __future__ import annotations

import math
import os
import socket
import struct
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.config import load  # noqa: E402
from sitl.autopilot import Fleet  # noqa: E402
from sitl.serve import SitlServer  # noqa: E402

pytestmark = [pytest.mark.integration, pytest.mark.slow]

PAPER = os.path.join(os.path.dirname(__file__), "..", "..", "configs", "paper.toml")
N_FRAMES = 100_000
WEIRD = (math.nan, math.inf, -math.inf, 1e38, -1e38, 3.4e38)


def _crc(data: bytes, extra: int) -> int:
    crc = mavlink.x25crc(data)
    crc.accumulate([extra])
    return int(crc.crc)


def _frame_v2(rng: np.random.Generator, msg_id: int, payload: bytes) -> bytes:
    sys_id, comp_id, seq = (int(v) for v in rng.integers(0, 256, 3))
    hdr = struct.pack(
        "<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq, sys_id, comp_id, msg_id & 0xFFFF, msg_id >> 16
    )
    crc = _crc(hdr[1:] + payload, mavlink.mavlink_map[msg_id].crc_extra)
    return hdr + payload + struct.pack("<H", crc)


def _frame_v1(rng: np.random.Generator, msg_id: int, payload: bytes) -> bytes:
    sys_id, comp_id, seq = (int(v) for v in rng.integers(0, 256, 3))
    hdr = struct.pack("<BBBBBB", 0xFE, len(payload), seq, sys_id, comp_id, msg_id)
    crc = _crc(hdr[1:] + payload, mavlink.mavlink_map[msg_id].crc_extra)
    return hdr + payload + struct.pack("<H", crc)


def _weird(rng: np.random.Generator) -> float:
    return float(WEIRD[int(rng.integers(len(WEIRD)))])


def _targeted(rng: np.random.Generator, mav: mavlink.MAVLink) -> bytes:
    """A structure-aware frame for system 1 that a correct autopilot must refuse."""
    kind = int(rng.integers(6))
    if kind == 0:
        values = [float(v) for v in rng.normal(0, 5, 11)]
        for k in rng.choice(11, size=int(rng.integers(1, 4)), replace=False):
            values[int(k)] = _weird(rng)
        mask = int(rng.choice([0b100111111000, 0b100111000111, 0b100000000000, 0, 0b110111111111]))
        frame = int(rng.choice([1, 7, 8, 9]))
        # Make sure a used field is weird (a masked-out NaN is legal and then accepted).
        values[0] = values[3] = values[6] = _weird(rng)
        msg = mav.set_position_target_local_ned_encode(0, 1, 1, frame, mask, *values)
    elif kind == 1:
        q = [_weird(rng) if rng.random() < 0.5 else float(v) for v in rng.normal(size=4)]
        thrust = _weird(rng) if rng.random() < 0.5 else float(rng.uniform(1.5, 10))
        if all(math.isfinite(v) for v in q) and math.isfinite(thrust) and thrust <= 1:
            thrust = math.nan
        rates = [_weird(rng) for _ in range(3)]
        msg = mav.set_attitude_target_encode(
            0, 1, 1, int(rng.choice([0, 7, 128])), q, *rates, thrust
        )
    elif kind == 2:
        command = int(rng.choice([400, 176, 511, 512, 520, 510, 31000, 42424]))
        params = [_weird(rng) for _ in range(7)]
        msg = mav.command_long_encode(1, 1, command, int(rng.integers(0, 3)), *params)
    elif kind == 3:
        command = int(rng.choice([400, 176]))
        params = [_weird(rng) for _ in range(4)]
        msg = mav.command_int_encode(1, 1, 0, command, 0, 0, *params, 0, 0, _weird(rng))
    elif kind == 4:
        name = rng.choice(
            [b"MPC_XY_VEL_MAX", b"COM_OF_LOSS_T", b"MIS_TAKEOFF_ALT", b"NOPE_NOT_HERE"]
        )
        msg = mav.param_set_encode(1, 1, bytes(name), _weird(rng), mavlink.MAV_PARAM_TYPE_REAL32)
    else:
        msg = mav.param_request_read_encode(
            1, 1, bytes(rng.integers(0, 256, 16, dtype=np.uint8)), -1
        )
    return bytes(msg.pack(mav))


def fuzz_frames(seed: int, n: int) -> list[bytes]:
    rng = np.random.default_rng(seed)
    mav = mavlink.MAVLink(None, srcSystem=77, srcComponent=190)
    ids = sorted(mavlink.mavlink_map)
    ids_v1 = [i for i in ids if i < 256]
    frames: list[bytes] = []
    for _ in range(n):
        r = rng.random()
        if r < 0.2:
            frames.append(rng.bytes(int(rng.integers(1, 300))))
        elif r < 0.5:
            msg_id = int(ids[int(rng.integers(len(ids)))])
            size = mavlink.mavlink_map[msg_id].unpacker.size
            frames.append(_frame_v2(rng, msg_id, rng.bytes(int(rng.integers(1, size + 1)))))
        elif r < 0.55:
            msg_id = int(ids_v1[int(rng.integers(len(ids_v1)))])
            size = mavlink.mavlink_map[msg_id].unpacker.size
            frames.append(_frame_v1(rng, msg_id, rng.bytes(size)))
        elif r < 0.65:
            good = bytearray(_targeted(rng, mav))
            good[int(rng.integers(len(good)))] ^= int(
                rng.integers(1, 256)
            )  # CRC or length now wrong
            frames.append(bytes(good))
        elif r < 0.7:
            good = _targeted(rng, mav)
            frames.append(good[: int(rng.integers(1, len(good)))])
        else:
            frames.append(_targeted(rng, mav))
        mav.seq = (mav.seq + 1) & 0xFF
    return frames


def test_fuzz_keeps_the_endpoint_up_and_the_vehicle_hovering() -> None:
    frames = fuzz_frames(seed=1, n=N_FRAMES)
    cfg = load(PAPER)
    fleet = Fleet(cfg.sitl, [[0.0, 0.0, 0.0]])
    listen = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listen.bind(("127.0.0.1", 0))
    listen.settimeout(0.5)
    server = SitlServer(
        cfg, fleet=fleet, remote_ports=[listen.getsockname()[1]], bind_ports=[0]
    ).start()
    fuzzer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        # Take off and hover in AUTO.LOITER.
        time.sleep(1.2)
        assert server.call(lambda f: f.command(0, 400, (1, 0, 0, 0, 0, 0, 0))).result == 0
        assert (
            server.call(
                lambda f: f.command(0, 22, (0, 0, 0, math.nan, math.nan, math.nan, math.nan))
            ).result
            == 0
        )
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            snap = server.snapshot()
            if (
                snap.modes[0] == "AUTO.LOITER"
                and abs(snap.position[0, 2] + 2.5) < 0.01
                and np.linalg.norm(snap.velocity[0]) < 0.01
            ):
                break
            time.sleep(0.2)
        else:
            raise AssertionError("vehicle did not settle into a hover")
        p0 = server.snapshot().position[0]
        stats = server.endpoints[0].stats
        rx0 = stats.rx_datagrams
        target = ("127.0.0.1", server.ports[0])
        worst = 0.0
        for k, frame in enumerate(frames):
            fuzzer.sendto(frame, target)
            if k % 200 == 199:
                # Pace to what the endpoint has drained so the kernel buffer never overflows.
                wait_until = time.monotonic() + 5
                while stats.rx_datagrams - rx0 < k - 400 and time.monotonic() < wait_until:
                    time.sleep(0.001)
            if k % 2000 == 0:
                worst = max(worst, float(np.linalg.norm(server.snapshot().position[0] - p0)))
        deadline = time.monotonic() + 10
        while stats.rx_datagrams - rx0 < N_FRAMES and time.monotonic() < deadline:
            time.sleep(0.01)
        snap = server.snapshot()
        worst = max(worst, float(np.linalg.norm(snap.position[0] - p0)))

        assert stats.rx_datagrams - rx0 == N_FRAMES  # every frame reached the endpoint
        assert worst < 0.05  # kept hovering
        assert snap.modes[0] == "AUTO.LOITER" and snap.armed[0] and not snap.crashed[0]
        # Rejects counted by kind.
        assert stats.malformed > 10_000
        assert stats.truncated > 0 and stats.unknown_message >= 0
        assert stats.rejected["setpoint_non_finite"] > 1000
        assert stats.rejected["command_denied"] > 100
        assert stats.rejected["param_rejected"] > 100
        assert sum(fleet.rejects(0).values()) > 1000
        # Still serving: a heartbeat arrives at the listener, and a parameter request is answered.
        mav = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
        # Nobody read the listener during the fuzz: empty its full buffer so the answer fits.
        listen.setblocking(False)
        while True:
            try:
                listen.recv(65535)
            except BlockingIOError:
                break
        listen.settimeout(0.5)
        fuzzer.sendto(mav.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1).pack(mav), target)
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        seen = set()
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline and not {"HEARTBEAT", "PARAM_VALUE"} <= seen:
            try:
                data = listen.recv(65535)
            except TimeoutError:
                continue
            for m in parser.parse_buffer(data) or []:
                seen.add(m.get_type())
        assert {"HEARTBEAT", "PARAM_VALUE"} <= seen
    finally:
        fuzzer.close()
        server.stop()
        listen.close()
