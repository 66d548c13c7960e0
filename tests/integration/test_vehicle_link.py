"""Loopback tests of the companion's vehicle link (companion.link_pymavlink, companion.link_mavsdk).

Two kinds of peer on 127.0.0.1:

- `FakeAutopilot`, a small scripted MAVLink vehicle defined here, that behaves like PX4 or like
  ArduPilot in the ways that matter to the link (DESIGN.md §4 "Real autopilots differ from our
  SITL"): nothing streamed until SET_MESSAGE_INTERVAL, a boot phase before STANDBY, ArduPilot's
  EKF becoming ready late, GUIDED = custom mode 4 with takeoff in GUIDED, lost / IN_PROGRESS acks,
  refusals with STATUSTEXT reasons, garbage bytes on the wire.
- the built-in SITL (`sitl/mavlink_server.py`), flown through a whole mission with both backends.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import threading
import tty
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as mav2  # noqa: E402

from companion import config, frames  # noqa: E402
from companion.errors import LinkError  # noqa: E402
from companion.link_pymavlink import PymavlinkLink  # noqa: E402
from companion.vehicle_link import (  # noqa: E402
    Autopilot,
    HeartbeatAttempts,
    LandedState,
    SystemStatus,
    open_link,
)
from sitl.ports import free_udp_port

pytestmark = pytest.mark.integration

PX4, ARDUPILOT = mav2.MAV_AUTOPILOT_PX4, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA
OFFBOARD = 6 << 16
LOITER = (4 << 16) | (3 << 24)
TAKEOFF = (4 << 16) | (2 << 24)
LAND = (4 << 16) | (6 << 24)
POSCTL = 3 << 16
GUIDED, AP_LAND, STABILIZE = 4, 9, 0


@dataclass
class FakeAutopilot(asyncio.DatagramProtocol):
    """A kinematic MAVLink vehicle: flies straight at its target at `speed` m/s."""

    companion_port: int
    autopilot: int = PX4
    sysid: int = 1
    boot_s: float = 0.3  # system_status BOOT, then STANDBY
    ekf_ready_s: float = 0.0  # ArduPilot: EKF_STATUS_REPORT lacks position flags before this
    speed: float = 8.0
    drop_acks: dict[int, int] = field(default_factory=dict)  # command -> acks to swallow
    in_progress: set[int] = field(default_factory=set)  # commands acked IN_PROGRESS first
    deny: dict[int, str] = field(default_factory=dict)  # command -> STATUSTEXT reason, DENIED
    garbage_every: int = 0  # send this many garbage datagrams with each heartbeat

    def __post_init__(self) -> None:
        self.mav = mav2.MAVLink(None, srcSystem=self.sysid, srcComponent=1)
        self.transport: asyncio.DatagramTransport | None = None
        self.t = 0.0
        self.sent = 0  # datagrams sent to the companion
        self.armed = False
        self.mode = POSCTL if self.autopilot == PX4 else STABILIZE
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.target: np.ndarray | None = None
        self.target_vel: np.ndarray | None = None
        self.landing = False
        self.intervals: dict[int, float] = {}
        self.last_sent: dict[int, float] = {}
        self.commands: list[tuple[int, int, tuple[float, ...]]] = []  # (cmd, confirmation, params)
        self.command_times: list[float] = []
        self.setpoints: list[tuple[float, int, np.ndarray, np.ndarray]] = []
        self.params: dict[str, float] = {"MIS_TAKEOFF_ALT": 2.5}
        self.companion_heartbeats = 0
        self.commander = (0, 0)
        self.sources: set[tuple[int, int]] = set()
        self._task: asyncio.Task[None] | None = None

    # -- wire ------------------------------------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]  # the selector transport is one

    def send(self, msg: Any) -> None:
        self.write(msg.pack(self.mav))
        self.sent += 1

    def write(self, data: bytes) -> None:
        assert self.transport is not None
        self.transport.sendto(data, ("127.0.0.1", self.companion_port))

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        for msg in self.mav.parse_buffer(data) or []:
            self.sources.add((msg.get_srcSystem(), msg.get_srcComponent()))
            self.on_message(msg)

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        await loop.create_datagram_endpoint(lambda: self, local_addr=("127.0.0.1", 0))
        self._task = asyncio.create_task(self._run())

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self.transport is not None:
            self.transport.close()

    # -- behaviour --------------------------------------------------------------------------------
    @property
    def status(self) -> int:
        if self.t < self.boot_s:
            return mav2.MAV_STATE_BOOT
        return mav2.MAV_STATE_ACTIVE if self.armed else mav2.MAV_STATE_STANDBY

    def ack(self, cmd: int, result: int) -> None:
        # Addressed to whoever sent the command, as PX4 does: other GCSs ignore it.
        self.send(self.mav.command_ack_encode(cmd, result, 0, 0, *self.commander))

    def text(self, severity: int, text: str) -> None:
        self.send(self.mav.statustext_encode(severity, text.encode()))

    def ekf_ok(self) -> bool:
        return self.t >= self.ekf_ready_s

    def on_message(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self.companion_heartbeats += 1
        elif kind == "COMMAND_LONG":
            self.on_command(msg)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            p = np.array([msg.x, msg.y, msg.z])
            v = np.array([msg.vx, msg.vy, msg.vz])
            self.setpoints.append((self.t, msg.type_mask, p, v))
            if self.in_offboard():
                self.target = None if msg.type_mask & 0b111 else p
                self.target_vel = None if msg.type_mask & 0b111000 else v
        elif kind == "PARAM_SET":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            self.params[name] = msg.param_value
            self.send(
                self.mav.param_value_encode(
                    name.encode(), msg.param_value, msg.param_type, len(self.params), 0
                )
            )

    def in_offboard(self) -> bool:
        return self.mode == (OFFBOARD if self.autopilot == PX4 else GUIDED)

    def stream_alive(self) -> bool:
        return bool(self.setpoints) and self.t - self.setpoints[-1][0] < 0.5

    def on_command(self, msg: Any) -> None:
        self.commander = (msg.get_srcSystem(), msg.get_srcComponent())
        cmd = msg.command
        params = (
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            msg.param5,
            msg.param6,
            msg.param7,
        )
        self.commands.append((cmd, msg.confirmation, params))
        self.command_times.append(self.t)
        if self.drop_acks.get(cmd, 0) > 0:
            self.drop_acks[cmd] -= 1
            return
        if cmd in self.deny:
            self.text(mav2.MAV_SEVERITY_CRITICAL, self.deny[cmd])
            self.ack(cmd, mav2.MAV_RESULT_DENIED)
            return
        if cmd in self.in_progress:
            self.ack(cmd, mav2.MAV_RESULT_IN_PROGRESS)
            asyncio.get_running_loop().call_later(0.3, self.finish_command, cmd, params)
            return
        self.finish_command(cmd, params)

    def finish_command(self, cmd: int, params: tuple[float, ...]) -> None:
        ok, bad = mav2.MAV_RESULT_ACCEPTED, mav2.MAV_RESULT_DENIED
        if cmd == mav2.MAV_CMD_SET_MESSAGE_INTERVAL:
            self.intervals[int(params[0])] = params[1] * 1e-6
            self.ack(cmd, ok)
        elif cmd == mav2.MAV_CMD_COMPONENT_ARM_DISARM:
            if params[0] == 1.0 and self.autopilot == ARDUPILOT and not self.ekf_ok():
                self.text(mav2.MAV_SEVERITY_CRITICAL, "PreArm: EKF3 waiting for GPS config data")
                self.ack(cmd, mav2.MAV_RESULT_FAILED)
                return
            self.armed = params[0] == 1.0
            self.ack(cmd, ok)
        elif cmd == mav2.MAV_CMD_DO_SET_MODE:
            if self.autopilot == PX4:
                mode = (int(params[1]) << 16) | (int(params[2]) << 24)
                if mode == OFFBOARD and not self.stream_alive():
                    self.text(
                        mav2.MAV_SEVERITY_CRITICAL,
                        "Switching to Offboard is currently not available",
                    )
                    self.ack(cmd, bad)
                    return
            else:
                mode = int(params[1])
            self.mode = mode
            if mode in (LAND, AP_LAND):
                self.target, self.landing = np.array([self.pos[0], self.pos[1], 0.0]), True
            if mode == LOITER:
                self.target, self.target_vel = self.pos.copy(), None
            self.ack(cmd, ok)
        elif cmd == mav2.MAV_CMD_NAV_TAKEOFF:
            if not self.armed or (self.autopilot == ARDUPILOT and self.mode != GUIDED):
                self.text(mav2.MAV_SEVERITY_CRITICAL, "Takeoff denied: not armed or not in GUIDED")
                self.ack(cmd, bad)
                return
            if self.autopilot == PX4:
                alt = (
                    params[6] - 488.0
                    if math.isfinite(params[6])
                    else self.params["MIS_TAKEOFF_ALT"]
                )
                self.mode = TAKEOFF
            else:
                alt = params[6]  # ArduCopter: relative to home
            self.target = np.array([self.pos[0], self.pos[1], -alt])
            self.ack(cmd, ok)
        elif cmd == mav2.MAV_CMD_NAV_LAND:
            self.mode, self.landing = LAND, True
            self.target = np.array([self.pos[0], self.pos[1], 0.0])
            self.ack(cmd, ok)
        else:
            self.ack(cmd, mav2.MAV_RESULT_UNSUPPORTED)

    def physics(self, dt: float) -> None:
        if self.autopilot == PX4 and self.mode == OFFBOARD and not self.stream_alive():
            self.mode, self.target, self.target_vel = LOITER, self.pos.copy(), None  # PX4 failsafe
        if not self.armed:
            self.vel = np.zeros(3)
            return
        if self.target is not None:
            err = self.target - self.pos
            dist = float(np.linalg.norm(err))
            self.vel = err / dist * min(self.speed, dist / dt) if dist > 1e-9 else np.zeros(3)
        elif self.target_vel is not None:
            self.vel = self.target_vel.copy()
        self.pos = self.pos + self.vel * dt
        if (
            self.mode == TAKEOFF
            and self.target is not None
            and np.linalg.norm(self.target - self.pos) < 1e-3
        ):
            self.mode = LOITER
        if self.landing and self.pos[2] >= -1e-3:
            self.pos[2], self.armed, self.landing = 0.0, False, False

    def landed_state(self) -> int:
        if not self.armed:
            return mav2.MAV_LANDED_STATE_ON_GROUND
        return mav2.MAV_LANDED_STATE_LANDING if self.landing else mav2.MAV_LANDED_STATE_IN_AIR

    def due(self, msg_id: int) -> bool:
        period = self.intervals.get(msg_id)
        if period is None or period <= 0:
            return False  # nothing streams unless asked (ArduPilot's default, roughly)
        if self.t - self.last_sent.get(msg_id, -math.inf) >= period - 1e-9:
            self.last_sent[msg_id] = self.t
            return True
        return False

    async def _run(self) -> None:
        dt = 0.01
        next_heartbeat = 0.0
        while True:
            self.physics(dt)
            if self.t >= next_heartbeat:
                next_heartbeat += 0.25  # 4 Hz keeps the tests quick
                base = 1 | (128 if self.armed else 0)
                self.send(
                    self.mav.heartbeat_encode(
                        mav2.MAV_TYPE_QUADROTOR, self.autopilot, base, self.mode, self.status
                    )
                )
                for _ in range(self.garbage_every):
                    self.write(b"\xfd\x09garbage-not-mavlink" + os.urandom(12))
            if self.status != mav2.MAV_STATE_BOOT:
                ms = int(self.t * 1e3)
                if self.due(mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED) and self.ekf_ok():
                    self.send(self.mav.local_position_ned_encode(ms, *self.pos, *self.vel))
                if self.due(mav2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION):
                    self.send(
                        self.mav.attitude_quaternion_encode(ms, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
                    )
                if self.due(mav2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE):
                    self.send(
                        self.mav.extended_sys_state_encode(
                            mav2.MAV_VTOL_STATE_UNDEFINED, self.landed_state()
                        )
                    )
                if self.due(mav2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
                    lat, lon = (
                        int(47.397742e7 + self.pos[0] * 89.9),
                        int(8.545594e7 + self.pos[1] * 133.0),
                    )
                    alt = int((488.0 - self.pos[2]) * 1e3)
                    self.send(
                        self.mav.global_position_int_encode(
                            ms, lat, lon, alt, int(-self.pos[2] * 1e3), 0, 0, 0, 0
                        )
                    )
                if self.autopilot == ARDUPILOT and self.due(mav2.MAVLINK_MSG_ID_EKF_STATUS_REPORT):
                    flags = 0b111 | (0b110000 if self.ekf_ok() else 0)
                    self.send(self.mav.ekf_status_report_encode(flags, 0.1, 0.1, 0.1, 0.1, 0.1))
            await asyncio.sleep(dt)
            self.t += dt


@contextlib.asynccontextmanager
async def fake_vehicle(**kwargs: Any) -> AsyncIterator[tuple[FakeAutopilot, str]]:
    port = free_udp_port()
    fake = FakeAutopilot(companion_port=port, **kwargs)
    await fake.start()
    try:
        yield fake, f"udpin://127.0.0.1:{port}"
    finally:
        await fake.stop()


class SerialFakeAutopilot(FakeAutopilot):
    """The same vehicle on a serial line: the master end of a pseudo-terminal, whose slave end
    (`device`, raw mode, like a USB CDC port) the companion opens as a serial port."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing: bytes in, bytes out
        self.device = os.ttyname(slave)
        self._slave = slave  # kept open so the line stays up between the companion's opens

    def write(self, data: bytes) -> None:
        with contextlib.suppress(BlockingIOError):  # nobody reading: the line drops it, as a UART
            os.write(self.master, data)

    async def start(self) -> None:
        os.set_blocking(self.master, False)
        loop = asyncio.get_running_loop()
        loop.add_reader(self.master, self._read)
        self._task = asyncio.create_task(self._run())

    def _read(self) -> None:
        with contextlib.suppress(BlockingIOError):
            self.datagram_received(os.read(self.master, 4096), ("serial", 0))

    async def stop(self) -> None:
        asyncio.get_running_loop().remove_reader(self.master)
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        os.close(self.master)
        os.close(self._slave)


def run(coro: Any, timeout_s: float = 30.0) -> Any:
    async def bounded() -> Any:
        return await asyncio.wait_for(coro, timeout_s)

    return asyncio.run(bounded())


async def fly_mission(link: Any, alt_m: float, goal: np.ndarray, hold: bool = False) -> Any:
    """The companion lifecycle: connect, estimate, arm, takeoff, offboard, fly, land, disarm;
    with `hold`, also hold at the goal and resume offboard (the stale-leader failsafe path).

    Returns the telemetry snapshot taken at the goal.
    """
    await link.connect(timeout_s=5.0, retries=1)
    await link.wait_position_estimate(timeout_s=10.0)
    await link.arm(timeout_s=10.0)
    await link.takeoff(alt_m, timeout_s=20.0)
    await link.start_offboard()
    for _ in range(300):  # 20 Hz, as the companion's control loop streams
        link.set_setpoint(pos=goal, yaw=0.0)
        at_goal = link.telemetry()
        if np.linalg.norm(at_goal.position_ned - goal) < 0.1:
            break
        await asyncio.sleep(0.05)
    assert np.linalg.norm(at_goal.position_ned - goal) < 0.1
    if hold:
        await link.hold()
        assert link.telemetry().flight_mode == "AUTO.LOITER"
        await asyncio.sleep(0.5)
        await link.start_offboard()  # resumes holding where it is
        assert link.telemetry().flight_mode == "OFFBOARD"
    await link.land(timeout_s=30.0)
    await link.disarm()
    return at_goal


# --- pymavlink backend against the fake vehicle --------------------------------------------


def test_px4_mission_over_udp() -> None:
    async def main() -> tuple[FakeAutopilot, Any]:
        async with fake_vehicle(autopilot=PX4) as (fake, url):
            link = PymavlinkLink(url, system_id=1)
            try:
                await fly_mission(link, 2.0, np.array([1.0, -0.5, -2.0]))
                return fake, link.telemetry()
            finally:
                await link.close()

    fake, tel = run(main())
    assert tel.autopilot is Autopilot.PX4 and tel.system_id == 1
    # The fake disarms on touchdown, so its last EXTENDED_SYS_STATE may still say LANDING.
    assert not tel.armed and tel.position_ned[2] > -0.05
    # Telemetry was requested explicitly, at the rates the link asked for.
    assert fake.intervals[mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == pytest.approx(0.02)
    assert mav2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE in fake.intervals
    assert fake.intervals[mav2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION] == pytest.approx(0.1)
    # Default streams the companion does not use are switched off (interval -1).
    assert fake.intervals[mav2.MAVLINK_MSG_ID_ATTITUDE] < 0
    assert fake.intervals[mav2.MAVLINK_MSG_ID_ALTITUDE] < 0
    # Takeoff altitude went as AMSL (home 488 m + 2 m), as PX4 reads param7.
    takeoff = [p for c, _, p in fake.commands if c == mav2.MAV_CMD_NAV_TAKEOFF]
    assert takeoff and takeoff[0][6] == pytest.approx(490.0, abs=0.01)
    assert fake.params["MIS_TAKEOFF_ALT"] == pytest.approx(2.0)  # else PX4 climbs to its minimum
    # OFFBOARD was requested only after > 1 s of setpoints at >= 2 Hz.
    t_switch = next(
        t
        for t, (c, _, p) in zip(fake.command_times, fake.commands, strict=True)
        if c == 176 and p[1] == 6
    )
    before = [t for t, *_ in fake.setpoints if t < t_switch]
    assert before and t_switch - before[0] > 1.0
    assert len(before) / (t_switch - before[0]) >= 2.0
    # Position-only setpoints: velocity and acceleration ignored, yaw used.
    masks = {m for _, m, *_ in fake.setpoints}
    assert 0b100111111000 in masks  # 2552
    assert fake.companion_heartbeats >= 3
    assert all(src == (255, 191) for src in fake.sources)


@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
def test_px4_mission_over_a_serial_line(backend: str) -> None:
    """`serial://DEVICE:BAUD`, as on a companion computer wired to the flight controller's
    TELEM port: here a pseudo-terminal (pyserial under pymavlink, MAVSDK's own serial port)."""

    async def main() -> tuple[FakeAutopilot, Any]:
        fake = SerialFakeAutopilot(companion_port=0, autopilot=PX4)
        await fake.start()
        link = open_link(backend, f"serial://{fake.device}:921600", system_id=1)
        try:
            await fly_mission(link, 2.0, np.array([1.0, -0.5, -2.0]))
            return fake, link.telemetry()
        finally:
            await link.close()
            await fake.stop()

    fake, tel = run(main(), timeout_s=45.0)
    assert tel.autopilot is Autopilot.PX4 and not tel.armed
    assert mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED in fake.intervals  # asked for, not assumed
    assert fake.setpoints and not fake.armed  # flown in OFFBOARD, landed, disarmed
    assert fake.companion_heartbeats >= 3


def test_udp_link_reads_on_the_loop_when_asked() -> None:
    """Over UDP no reader thread wakes per datagram: `telemetry()` reads what arrived since."""

    async def main() -> tuple[list[str], int, int]:
        async with fake_vehicle(autopilot=PX4) as (fake, url):
            link = PymavlinkLink(url, system_id=1)
            try:
                await link.connect(5.0, 0)
                readers = [t.name for t in threading.enumerate() if t.name.startswith("mavlink-rx")]
                before, sent = link.telemetry().messages_received, fake.sent
                await asyncio.sleep(0.5)  # 50 Hz position stream, nobody reading
                read = link.telemetry().messages_received - before
                return readers, read, fake.sent - sent
            finally:
                await link.close()

    readers, read, sent = run(main())
    assert readers == []
    assert sent >= 2  # several datagrams waited on the socket (~25 unless the host stalled) ...
    assert read == sent  # ... and one call read them all


def test_ardupilot_guided_takeoff_waits_for_the_ekf() -> None:
    async def main() -> tuple[FakeAutopilot, Any]:
        async with fake_vehicle(autopilot=ARDUPILOT, ekf_ready_s=1.5) as (fake, url):
            link = PymavlinkLink(url)
            try:
                await link.connect(timeout_s=5.0)
                loop = asyncio.get_running_loop()
                t0 = loop.time()
                await link.wait_position_estimate(timeout_s=10.0)
                assert fake.t >= 1.5 - 0.3  # not before the EKF has a position
                await link.arm(timeout_s=10.0)
                assert link.telemetry().flight_mode == "GUIDED"  # armed in GUIDED
                await link.takeoff(2.0)
                await link.start_offboard()
                link.set_setpoint(
                    pos=[1.0, 1.0, -2.0], vel=[0.0, 0.0, 0.0], acc=[0.0, 0.0, 0.0], yaw=0.0
                )
                await asyncio.sleep(1.0)
                await link.hold()
                await link.land()
                await link.disarm()
                assert loop.time() - t0 < 20
                return fake, link.telemetry()
            finally:
                await link.close()

    fake, tel = run(main())
    assert tel.autopilot is Autopilot.ARDUPILOT and tel.flight_mode == "LAND"
    assert not tel.armed
    takeoff = [p for c, _, p in fake.commands if c == mav2.MAV_CMD_NAV_TAKEOFF]
    assert takeoff[0][6] == pytest.approx(2.0)  # ArduCopter: relative altitude
    modes = [int(p[1]) for c, _, p in fake.commands if c == mav2.MAV_CMD_DO_SET_MODE]
    assert modes[0] == GUIDED and modes[-1] == AP_LAND
    assert mav2.MAVLINK_MSG_ID_EKF_STATUS_REPORT in fake.intervals
    masks = [m for _, m, *_ in fake.setpoints]
    assert 0b100000000000 in masks  # pos+vel+acc on all axes, with yaw: only yaw rate ignored
    # hold(): a position-only target (never times out in GUIDED, unlike velocity ones).
    assert masks[-1] & 0b111 == 0 and masks[-1] & 0b111111000 == 0b111111000


def test_missing_acks_are_retried_and_in_progress_waited_out() -> None:
    async def main() -> FakeAutopilot:
        drop = {mav2.MAV_CMD_COMPONENT_ARM_DISARM: 2}
        async with fake_vehicle(drop_acks=drop, in_progress={mav2.MAV_CMD_NAV_TAKEOFF}) as (
            fake,
            url,
        ):
            link = PymavlinkLink(url, command_timeout_s=0.3)
            try:
                await link.connect(timeout_s=5.0)
                await link.wait_position_estimate(timeout_s=5.0)
                await link.arm()
                await link.takeoff(1.0)
                return fake
            finally:
                await link.close()

    fake = run(main())
    arms = [conf for c, conf, _ in fake.commands if c == mav2.MAV_CMD_COMPONENT_ARM_DISARM]
    assert arms == [0, 1, 2]  # resent twice, confirmation counting up
    takeoffs = [c for c, *_ in fake.commands if c == mav2.MAV_CMD_NAV_TAKEOFF]
    assert len(takeoffs) == 1  # IN_PROGRESS is not a reason to resend


def test_refusal_reports_the_autopilots_reason() -> None:
    async def main() -> None:
        deny = {mav2.MAV_CMD_COMPONENT_ARM_DISARM: "Arming denied: Geofence violation"}
        async with fake_vehicle(deny=deny) as (_, url):
            link = PymavlinkLink(url)
            try:
                await link.connect(timeout_s=5.0)
                await link.wait_position_estimate(timeout_s=5.0)
                await link.arm()
            finally:
                await link.close()

    with pytest.raises(LinkError) as info:
        run(main())
    message = str(info.value)
    assert "arm refused" in message and "MAV_RESULT_DENIED" in message
    assert "Arming denied: Geofence violation" in message
    assert "udpin://127.0.0.1:" in message


def test_no_ack_at_all_is_a_link_error() -> None:
    async def main() -> None:
        async with fake_vehicle(drop_acks={mav2.MAV_CMD_COMPONENT_ARM_DISARM: 99}) as (_, url):
            link = PymavlinkLink(url, command_timeout_s=0.2, command_retries=2)
            try:
                await link.connect(timeout_s=5.0)
                await link.wait_position_estimate(timeout_s=5.0)
                await link.arm()
            finally:
                await link.close()

    with pytest.raises(LinkError, match=r"arm: no COMMAND_ACK from system 1 .* after 3 attempt"):
        run(main())


def test_mode_is_set_only_once_the_vehicle_is_ready() -> None:
    async def main() -> tuple[FakeAutopilot, float]:
        async with fake_vehicle(boot_s=1.0) as (fake, url):
            link = PymavlinkLink(url)
            try:
                await link.connect(timeout_s=5.0)
                assert link.telemetry().system_status is SystemStatus.BOOT
                await link.set_mode("AUTO.LOITER")
                first = next(
                    k for k, (c, *_) in enumerate(fake.commands) if c == mav2.MAV_CMD_DO_SET_MODE
                )
                return fake, float(first)
            finally:
                await link.close()

    fake, _ = run(main())
    assert fake.mode == LOITER
    assert fake.t >= 1.0  # the mode change waited for STANDBY


def test_offboard_stream_keeps_px4_in_offboard_and_stops_on_hold() -> None:
    async def main() -> tuple[FakeAutopilot, int, int]:
        async with fake_vehicle() as (fake, url):
            link = PymavlinkLink(url, stream_hz=10.0)
            try:
                await link.connect(timeout_s=5.0)
                await link.wait_position_estimate(timeout_s=5.0)
                await link.arm()
                await link.takeoff(1.0)
                await link.start_offboard()
                link.set_setpoint(vel=[0.5, 0.0, 0.0])
                n0 = len(fake.setpoints)
                await asyncio.sleep(1.5)  # no new set_setpoint: the link keeps the stream alive
                during = len(fake.setpoints) - n0
                assert fake.mode == OFFBOARD
                await link.hold()  # streams on until the vehicle confirms the mode change
                n1 = len(fake.setpoints)
                await asyncio.sleep(0.5)
                return fake, during, len(fake.setpoints) - n1
            finally:
                await link.close()

    fake, during, after = run(main())
    # Re-sent 1.5 stream periods after the last send (a 10 Hz control loop would come first):
    # ~6.7 Hz for 1.5 s, well above PX4's 2 Hz.
    assert 8 <= during <= 12
    assert after == 0
    assert fake.mode == LOITER
    assert fake.setpoints[-1][1] == 0b110111000111  # velocity only: 3527


def test_malformed_input_is_dropped_and_counted() -> None:
    async def main() -> Any:
        async with fake_vehicle(garbage_every=2) as (_, url):
            link = PymavlinkLink(url)
            try:
                await link.connect(timeout_s=5.0)
                await link.wait_position_estimate(timeout_s=5.0)
                await asyncio.sleep(1.0)
                return link.telemetry()
            finally:
                await link.close()

    tel = run(main())
    assert tel.malformed > 0
    assert tel.has_position and tel.heartbeat_age_s < 1.0  # still decoding the good frames


def test_tlog_records_both_directions(tmp_path: Path) -> None:
    from pymavlink import mavutil

    path = tmp_path / "vehicle1.tlog"

    async def main() -> None:
        async with fake_vehicle() as (_, url):
            link = open_link("pymavlink", url, tlog_path=str(path))
            try:
                await link.connect(timeout_s=5.0)
                await link.wait_position_estimate(timeout_s=5.0)
            finally:
                await link.close()

    run(main())
    log = mavutil.mavlink_connection(str(path))
    kinds: dict[tuple[str, int], int] = {}
    try:
        while (msg := log.recv_match()) is not None:
            key = (msg.get_type(), msg.get_srcSystem())
            kinds[key] = kinds.get(key, 0) + 1
    finally:
        log.close()
    assert kinds.get(("HEARTBEAT", 1), 0) >= 1  # from the vehicle
    assert kinds.get(("HEARTBEAT", 255), 0) >= 1  # from us
    assert kinds.get(("COMMAND_LONG", 255), 0) >= 1
    assert kinds.get(("LOCAL_POSITION_NED", 1), 0) >= 1


def test_no_heartbeat_is_a_link_error_naming_the_url(caplog: pytest.LogCaptureFixture) -> None:
    port = free_udp_port()
    url = f"udpin://127.0.0.1:{port}"

    async def main() -> float:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        link = PymavlinkLink(url)
        try:
            with pytest.raises(LinkError) as info:
                await link.connect(timeout_s=0.6, retries=1)
            assert url in str(info.value)
            assert "2 attempt(s) of 0.6 s" in str(info.value)
        finally:
            await link.close()
        return loop.time() - t0

    with caplog.at_level(logging.INFO, logger="companion.link_pymavlink"):
        elapsed = run(main())
    assert 1.1 <= elapsed < 3.0
    countdown = [r.getMessage() for r in caplog.records if "s left" in r.getMessage()]
    assert countdown and url in countdown[0] and "attempt 1/2" in countdown[0]


@pytest.mark.parametrize(("timeout_s", "retries"), [(0.0, 1), (-1.0, 1), (math.nan, 1), (1.0, -1)])
def test_connect_refuses_a_bad_timeout_or_retry_count(timeout_s: float, retries: int) -> None:
    with pytest.raises(ValueError, match="timeout_s > 0 and retries >= 0"):
        HeartbeatAttempts("udpin://127.0.0.1:1", None, timeout_s, retries)


def test_heartbeat_attempts_count_from_one_and_name_the_system() -> None:
    tries = HeartbeatAttempts("udpin://127.0.0.1:1", 7, 2.5, 2)
    assert list(tries) == [1, 2, 3]
    assert str(tries.failed()) == (
        "no heartbeat from system 7 on udpin://127.0.0.1:1 after 3 attempt(s) of 2.5 s"
    )


def test_other_systems_on_the_link_are_ignored() -> None:
    async def main() -> int:
        async with fake_vehicle(sysid=7) as (_, url):
            link = PymavlinkLink(url, system_id=3)
            try:
                with pytest.raises(LinkError, match="no heartbeat from system 3"):
                    await link.connect(timeout_s=0.8, retries=0)
                return link.telemetry().system_id
            finally:
                await link.close()

    assert run(main()) == 0


def test_setpoint_validation() -> None:
    async def main() -> None:
        async with fake_vehicle() as (_, url):
            link = PymavlinkLink(url)
            try:
                with pytest.raises(LinkError, match="not connected"):
                    link.set_setpoint(pos=[0.0, 0.0, -1.0])
                await link.connect(timeout_s=5.0)
                with pytest.raises(ValueError, match="3 values"):
                    link.set_setpoint(pos=[0.0, 1.0])
                with pytest.raises(ValueError, match="finite"):
                    link.set_setpoint(vel=[0.0, math.nan, 0.0])
                with pytest.raises(ValueError, match="at least one"):
                    link.set_setpoint(yaw=0.5)
                with pytest.raises(LinkError, match="not armed"):
                    await link.takeoff(2.0)
            finally:
                await link.close()

    run(main())


# --- MAVSDK backend against the fake vehicle ---------------------------------------------------


def test_mavsdk_px4_mission_over_udp() -> None:
    async def main() -> tuple[FakeAutopilot, Any]:
        async with fake_vehicle(autopilot=PX4) as (fake, url):
            link = open_link("mavsdk", url, system_id=1)
            try:
                await fly_mission(link, 2.0, np.array([1.0, -0.5, -2.0]))
                return fake, link.telemetry()
            finally:
                await link.close()

    fake, tel = run(main(), timeout_s=45.0)
    assert tel.autopilot is Autopilot.PX4 and not tel.armed
    assert tel.position_ned[2] > -0.05 and tel.landed_state is not LandedState.IN_AIR
    assert fake.params["MIS_TAKEOFF_ALT"] == pytest.approx(2.0)  # MAVSDK's takeoff altitude
    assert mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED in fake.intervals  # asked for, not assumed
    offboard = [p for c, _, p in fake.commands if c == mav2.MAV_CMD_DO_SET_MODE and p[1] == 6]
    assert offboard


def test_mavsdk_no_heartbeat_is_a_link_error_naming_the_url() -> None:
    url = f"udpin://127.0.0.1:{free_udp_port()}"

    async def main() -> None:
        link = open_link("mavsdk", url)
        try:
            await link.connect(timeout_s=0.5, retries=1)
        finally:
            await link.close()

    with pytest.raises(LinkError) as info:
        run(main())
    assert url in str(info.value) and "2 attempt(s)" in str(info.value)


def test_mavsdk_refusal_reports_the_autopilots_reason() -> None:
    async def main() -> None:
        deny = {mav2.MAV_CMD_COMPONENT_ARM_DISARM: "Arming denied: Resolve system health failures"}
        async with fake_vehicle(deny=deny) as (_, url):
            link = open_link("mavsdk", url)
            try:
                await link.connect(timeout_s=5.0)
                await link.wait_position_estimate(timeout_s=5.0)
                await link.arm()
            finally:
                await link.close()

    with pytest.raises(LinkError, match="arm refused .*Resolve system health failures"):
        run(main())


# --- both backends against the built-in SITL -------------------------------------------------

PAPER = Path(__file__).resolve().parents[2] / "configs" / "paper.toml"


def two_vehicle_scenario() -> config.ScenarioConfig:
    """The paper's scenario cut down to a leader and one follower (2 SITL vehicles, less CPU)."""
    table = config.to_table(config.load(PAPER))
    table["formation"]["angles_deg"] = [90.0]
    table["network"]["modes"] = [{"edges": [], "leader_access": [1]}]
    return config.parse(table)


@pytest.mark.slow
def test_sitl_mission_with_both_backends(tmp_path: Path) -> None:
    from sitl.serve import SitlServer

    cfg = two_vehicle_scenario()
    ports = [free_udp_port() for _ in range(2)]
    goal = np.array([1.0, -0.5, -cfg.swarm.altitude_m])  # local NED of each vehicle
    server = SitlServer(cfg, speed=1.0, remote_ports=ports, bind_ports=[0, 0]).start()

    async def main() -> list[Any]:
        links = [
            open_link(
                "pymavlink",
                f"udpin://127.0.0.1:{ports[0]}",
                system_id=1,
                tlog_path=str(tmp_path / "v0.tlog"),
            ),
            open_link("mavsdk", f"udpin://127.0.0.1:{ports[1]}", system_id=2),
        ]
        try:
            return list(
                await asyncio.gather(
                    *(fly_mission(link, cfg.swarm.altitude_m, goal, hold=True) for link in links)
                )
            )
        finally:
            for link in links:
                await link.close()

    try:
        at_goal = run(main(), timeout_s=60.0)
        snapshot = server.snapshot()
        events = server.events()
        stats = [ep.stats for ep in server.endpoints]
        rejects = [dict(server.fleet.rejects(i)) for i in range(2)]
    finally:
        server.stop()

    home = frames.GeoOrigin.from_config(cfg.sitl)
    for i, tel in enumerate(at_goal):
        assert tel.system_id == i + 1 and tel.autopilot is Autopilot.PX4
        assert tel.flight_mode == "OFFBOARD"
        # GLOBAL_POSITION_INT agrees with LOCAL_POSITION_NED through the scenario's frames (to
        # 0.15 m: the two 30 Hz streams are sampled apart while flying, lat/lon are 1e-7 deg).
        frame = frames.vehicle_frame(cfg, i)
        assert frames.position_mismatch_m(tel.position_ned, tel.global_position, frame, home) < 0.15
        # Ground truth: landed at the goal, in the scenario frame, disarmed.
        landed = frame.to_scenario(goal)
        assert np.linalg.norm(snapshot.position[i, :2] - landed[:2]) < 0.2
        assert snapshot.position[i, 2] > -0.05
        assert not snapshot.armed[i] and not snapshot.crashed[i]
        kinds = [(e.kind, e.detail) for e in events if e.vehicle == i]
        assert ("arm", "AUTO.LOITER") in kinds or any(k == "arm" for k, _ in kinds)
        modes = [d for k, d in kinds if k == "mode"]
        assert any("-> AUTO.TAKEOFF" in d for d in modes)
        assert any("-> OFFBOARD" in d for d in modes)
        assert any("OFFBOARD -> AUTO.LOITER" in d for d in modes)
        assert any("AUTO.LOITER -> OFFBOARD" in d for d in modes)
        assert any("-> AUTO.LAND" in d for d in modes)
        assert kinds[-1][0] == "disarm"
        # Nothing we sent was malformed or refused.
        assert stats[i].malformed == 0 and stats[i].not_for_us == 0
        assert not any(k.startswith("setpoint_") for k in stats[i].rejected), stats[i].rejected
        assert rejects[i] == {}
    assert (tmp_path / "v0.tlog").stat().st_size > 10_000
