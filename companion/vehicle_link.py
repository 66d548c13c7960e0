"""The companion's MAVLink link to its autopilot: protocol, telemetry snapshot, flight-mode codecs.

A `VehicleLink` is what a companion node (asyncio) uses to fly one vehicle: connect (heartbeat
with a visible countdown), read telemetry, wait for a position estimate, arm, take off, switch to
offboard control (PX4 OFFBOARD / ArduPilot GUIDED), stream setpoints in the vehicle's local NED
frame, hold, land, disarm. Two backends implement it:

- `companion.link_pymavlink.PymavlinkLink` (default): PX4 and ArduPilot, any URL pymavlink opens.
- `companion.link_mavsdk.MavsdkLink`: PX4 through MAVSDK's Action/Offboard/Telemetry plugins.

`open_link(backend, url)` picks one. This module also holds the MAVLink conventions both share
(pure functions, unit-tested): PX4 custom-mode encoding, ArduCopter mode numbers, HEARTBEAT
decoding and the `SET_POSITION_TARGET_LOCAL_NED` type_mask (DESIGN.md §4 "PX4 behaviour" and
"Real autopilots differ from our SITL").

Positions, velocities and accelerations crossing this interface are vehicle-local NED (the
autopilot's ``LOCAL_POSITION_NED``, origin where it booted); `companion.frames` converts to and
from the scenario frame. Yaw is in radians from north, clockwise.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.arrays import frozen_array
from companion.errors import ConfigError, LinkError

if TYPE_CHECKING:
    from companion.clock import Clock

log = logging.getLogger(__name__)

__all__ = [
    "ARDUCOPTER_MODES",
    "Autopilot",
    "Backend",
    "LandedState",
    "MavResult",
    "PX4_MODES",
    "StatusText",
    "SystemStatus",
    "VehicleLink",
    "VehicleTelemetry",
    "HeartbeatAttempts",
    "ardupilot_mode_number",
    "flight_mode_name",
    "is_vehicle_heartbeat",
    "open_link",
    "position_target_type_mask",
    "px4_custom_mode",
    "px4_custom_mode_value",
    "px4_mode_name",
    "reasons_since",
    "wait_until",
]

Backend = Literal["pymavlink", "mavsdk"]


class Autopilot(enum.Enum):
    """Flight-stack flavour, from HEARTBEAT.autopilot."""

    PX4 = "px4"
    ARDUPILOT = "ardupilot"
    OTHER = "other"

    @classmethod
    def from_heartbeat(cls, autopilot: int) -> Autopilot:
        if autopilot == MAV_AUTOPILOT_PX4:
            return cls.PX4
        if autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
            return cls.ARDUPILOT
        return cls.OTHER


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE (EXTENDED_SYS_STATE.landed_state)."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class SystemStatus(enum.IntEnum):
    """MAV_STATE (HEARTBEAT.system_status)."""

    UNINIT = 0
    BOOT = 1
    CALIBRATING = 2
    STANDBY = 3
    ACTIVE = 4
    CRITICAL = 5
    EMERGENCY = 6
    POWEROFF = 7
    FLIGHT_TERMINATION = 8

    @classmethod
    def of(cls, value: int) -> SystemStatus:
        try:
            return cls(value)
        except ValueError:
            return cls.UNINIT


class MavResult(enum.IntEnum):
    """MAV_RESULT (COMMAND_ACK.result)."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5
    CANCELLED = 6

    @classmethod
    def name_of(cls, value: int) -> str:
        try:
            return f"MAV_RESULT_{cls(value).name}"
        except ValueError:
            return f"MAV_RESULT {value}"


# MAVLink constants used by the pure helpers (common.xml values; no pymavlink import here).
MAV_AUTOPILOT_GENERIC = 0
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
# MAV_TYPE values that are never a flying vehicle's autopilot.
_NOT_VEHICLE_TYPES = frozenset(
    {
        6,  # GCS
        18,  # ONBOARD_CONTROLLER
        26,  # GIMBAL
        27,  # ADSB
        30,  # CAMERA
        31,  # CHARGING_STATION
        32,  # FLARM
        33,  # SERVO
        34,  # ODID
        36,  # BATTERY
        37,  # PARACHUTE
        38,  # LOG
        39,  # OSD
        40,  # IMU
        41,  # GPS
        42,  # WINCH
    }
)

# --- PX4 custom_mode: main mode in bits 16..23, sub mode in bits 24..31 (px4_custom_mode.h) ---
PX4_MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (1, 0),
    "ALTCTL": (2, 0),
    "POSCTL": (3, 0),
    "AUTO.READY": (4, 1),
    "AUTO.TAKEOFF": (4, 2),
    "AUTO.LOITER": (4, 3),
    "AUTO.MISSION": (4, 4),
    "AUTO.RTL": (4, 5),
    "AUTO.LAND": (4, 6),
    "AUTO.FOLLOW_TARGET": (4, 8),
    "AUTO.PRECLAND": (4, 9),
    "ACRO": (5, 0),
    "OFFBOARD": (6, 0),
    "STABILIZED": (7, 0),
    "RATTITUDE": (8, 0),
    "TERMINATION": (9, 0),
}
_PX4_NAMES = {v: k for k, v in PX4_MODES.items()}

# --- ArduCopter custom modes (ArduCopter/mode.h) ---------------------------------------------
ARDUCOPTER_MODES: dict[str, int] = {
    "STABILIZE": 0,
    "ACRO": 1,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "CIRCLE": 7,
    "LAND": 9,
    "DRIFT": 11,
    "SPORT": 13,
    "FLIP": 14,
    "AUTOTUNE": 15,
    "POSHOLD": 16,
    "BRAKE": 17,
    "THROW": 18,
    "AVOID_ADSB": 19,
    "GUIDED_NOGPS": 20,
    "SMART_RTL": 21,
    "FLOWHOLD": 22,
    "FOLLOW": 23,
    "ZIGZAG": 24,
    "SYSTEMID": 25,
    "AUTOROTATE": 26,
    "AUTO_RTL": 27,
}
_ARDUCOPTER_NAMES = {v: k for k, v in ARDUCOPTER_MODES.items()}


def px4_custom_mode(name: str) -> tuple[int, int]:
    """(main_mode, sub_mode) of a PX4 mode name such as "OFFBOARD" or "AUTO.LOITER"."""
    try:
        return PX4_MODES[name.upper()]
    except KeyError:
        raise ValueError(
            f"unknown PX4 mode {name!r} (expected one of {', '.join(PX4_MODES)})"
        ) from None


def px4_mode_name(custom_mode: int) -> str:
    """Decode HEARTBEAT.custom_mode of a PX4 autopilot ("OFFBOARD", "AUTO.LAND", ...)."""
    main = (custom_mode >> 16) & 0xFF
    sub = (custom_mode >> 24) & 0xFF
    if (main, sub) in _PX4_NAMES:
        return _PX4_NAMES[(main, sub)]
    if (main, 0) in _PX4_NAMES and main != 4:
        return _PX4_NAMES[(main, 0)]
    return f"PX4({main}.{sub})"


def px4_custom_mode_value(name: str) -> int:
    """HEARTBEAT.custom_mode value a PX4 autopilot reports in mode `name`."""
    main, sub = px4_custom_mode(name)
    return (main << 16) | (sub << 24)


def ardupilot_mode_number(name: str) -> int:
    """ArduCopter custom mode number of a mode name ("GUIDED" -> 4)."""
    try:
        return ARDUCOPTER_MODES[name.upper()]
    except KeyError:
        raise ValueError(
            f"unknown ArduCopter mode {name!r} (expected one of {', '.join(ARDUCOPTER_MODES)})"
        ) from None


def flight_mode_name(autopilot: Autopilot, base_mode: int, custom_mode: int) -> str:
    """Human name of the flight mode a HEARTBEAT reports."""
    if not base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return f"BASE({base_mode})"
    if autopilot is Autopilot.PX4:
        return px4_mode_name(custom_mode)
    if autopilot is Autopilot.ARDUPILOT:
        return _ARDUCOPTER_NAMES.get(custom_mode, f"ARDUPILOT({custom_mode})")
    return f"CUSTOM({custom_mode})"


def is_vehicle_heartbeat(mav_type: int, autopilot: int) -> bool:
    """True for the heartbeat of a vehicle's autopilot (not a GCS, gimbal, companion, ...)."""
    return autopilot != MAV_AUTOPILOT_INVALID and mav_type not in _NOT_VEHICLE_TYPES


# --- SET_POSITION_TARGET_LOCAL_NED type_mask (POSITION_TARGET_TYPEMASK) -----------------------
_IGNORE_POS = 0b111  # bits 0..2
_IGNORE_VEL = 0b111 << 3  # bits 3..5
_IGNORE_ACC = 0b111 << 6  # bits 6..8
_IGNORE_YAW = 1 << 10
_IGNORE_YAW_RATE = 1 << 11
# ArduCopter GUIDED accepts these combinations only (mode_guided.cpp); all three axes together.
_ARDUPILOT_COMBOS = frozenset(
    {
        (True, False, False),
        (False, True, False),
        (False, False, True),
        (True, True, False),
        (False, True, True),
        (True, True, True),
    }
)


def position_target_type_mask(
    pos: bool, vel: bool, acc: bool, yaw: bool, yaw_rate: bool, autopilot: Autopilot
) -> int:
    """type_mask for SET_POSITION_TARGET_LOCAL_NED from which fields are given.

    Each of position, velocity, acceleration is used on all three axes or not at all (ArduPilot
    rejects per-axis masks). ArduCopter GUIDED does not take position + acceleration without
    velocity; that combination raises ValueError rather than being silently ignored by the
    autopilot. Yaw and yaw rate are exclusive.
    """
    if not (pos or vel or acc):
        raise ValueError("a setpoint needs at least one of position, velocity, acceleration")
    if yaw and yaw_rate:
        raise ValueError("give yaw or yaw rate, not both")
    if autopilot is Autopilot.ARDUPILOT and (pos, vel, acc) not in _ARDUPILOT_COMBOS:
        raise ValueError(
            "ArduPilot GUIDED takes position, velocity, acceleration, position+velocity, "
            "velocity+acceleration or all three; position+acceleration needs the velocity too"
        )
    mask = 0
    if not pos:
        mask |= _IGNORE_POS
    if not vel:
        mask |= _IGNORE_VEL
    if not acc:
        mask |= _IGNORE_ACC
    if not yaw:
        mask |= _IGNORE_YAW
    if not yaw_rate:
        mask |= _IGNORE_YAW_RATE
    return mask


def vector3(x: ArrayLike | None, name: str) -> NDArray[np.float64] | None:
    """A finite (3,) float vector, or None; ValueError naming `name` otherwise."""
    if x is None:
        return None
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (3,):
        raise ValueError(f"{name}: expected 3 values (local NED), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values, got {a.tolist()}")
    return a


def finite_or_none(x: float | None, name: str) -> float | None:
    if x is None:
        return None
    if not math.isfinite(x):
        raise ValueError(f"{name}: expected a finite number, got {x!r}")
    return float(x)


# --- telemetry ----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class StatusText:
    """One STATUSTEXT from the autopilot: receive time (link clock), MAV_SEVERITY, text."""

    t: float
    severity: int  # 0 EMERGENCY .. 7 DEBUG
    text: str


_NAN3 = (math.nan, math.nan, math.nan)


@dataclass(frozen=True, slots=True, eq=False)
class VehicleTelemetry:
    """What the link knows about its vehicle at time `t` (the link's clock).

    Vectors are NaN until the autopilot has sent them; ages are +inf then. Positions are local
    NED (LOCAL_POSITION_NED), attitude is body FRD -> NED as (w, x, y, z).
    """

    t: float
    system_id: int
    autopilot: Autopilot
    position_ned: NDArray[np.float64]  # (3,), m
    velocity_ned: NDArray[np.float64]  # (3,), m/s
    position_age_s: float
    attitude: NDArray[np.float64]  # (4,), w x y z
    angular_velocity_frd: NDArray[np.float64]  # (3,), rad/s
    armed: bool
    flight_mode: str
    custom_mode: int
    landed_state: LandedState
    system_status: SystemStatus
    heartbeat_age_s: float
    global_position: NDArray[np.float64]  # (3,), lat_deg, lon_deg, alt_m AMSL
    home: NDArray[np.float64]  # (3,), lat_deg, lon_deg, alt_m AMSL of the autopilot's home
    statustext: tuple[StatusText, ...]  # recent ones, oldest first
    messages_received: int
    malformed: int  # frames dropped as undecodable (bad CRC, garbage, unknown length)

    def __post_init__(self) -> None:
        for name, n in (
            ("position_ned", 3),
            ("velocity_ned", 3),
            ("attitude", 4),
            ("angular_velocity_frd", 3),
            ("global_position", 3),
            ("home", 3),
        ):
            object.__setattr__(self, name, frozen_array(getattr(self, name), (n,)))

    @property
    def has_position(self) -> bool:
        return bool(np.all(np.isfinite(self.position_ned)))

    @property
    def yaw(self) -> float:
        """Heading (rad, NED) from the attitude quaternion; NaN when unknown."""
        w, x, y, z = self.attitude
        return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))

    @property
    def in_air(self) -> bool:
        return self.landed_state in (LandedState.IN_AIR, LandedState.TAKEOFF, LandedState.LANDING)

    @classmethod
    def empty(cls, t: float = 0.0) -> VehicleTelemetry:
        """The snapshot before anything was heard."""
        return cls(
            t=t,
            system_id=0,
            autopilot=Autopilot.OTHER,
            position_ned=_NAN3,
            velocity_ned=_NAN3,
            position_age_s=math.inf,
            attitude=(math.nan,) * 4,
            angular_velocity_frd=_NAN3,
            armed=False,
            flight_mode="",
            custom_mode=0,
            landed_state=LandedState.UNDEFINED,
            system_status=SystemStatus.UNINIT,
            heartbeat_age_s=math.inf,
            global_position=_NAN3,
            home=_NAN3,
            statustext=(),
            messages_received=0,
            malformed=0,
        )


# --- helpers shared by the backends ----------------------------------------------------------

MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_NOTICE = 5


def reasons_since(texts: Iterable[StatusText], t: float) -> str:
    """The autopilot's STATUSTEXT lines (NOTICE or worse) since time t, joined for an error."""
    picked = [s.text for s in texts if s.t >= t and s.severity <= MAV_SEVERITY_NOTICE]
    return "; ".join(picked) if picked else "the vehicle gave no reason"


async def wait_until(
    changed: asyncio.Event,
    ready: Callable[[], bool],
    timeout_s: float,
    what: str,
    url: str,
    why_not: Callable[[], str | None] | None = None,
    check: Callable[[], None] | None = None,
    progress_every_s: float = 5.0,
) -> None:
    """Wait until `ready()`, re-checked whenever `changed` is set (new telemetry) and at least
    every 0.5 s; log progress every `progress_every_s`; LinkError naming `url` after timeout_s.

    `check()` may raise to abort the wait (a failed background task).
    """
    loop = asyncio.get_running_loop()
    start = loop.time()
    deadline = start + timeout_s
    next_note = start + progress_every_s
    while not ready():
        if check is not None:
            check()
        now = loop.time()
        if now >= deadline:
            reason = why_not() if why_not is not None else None
            detail = f" ({reason})" if reason else ""
            raise LinkError(f"{what}: not done after {timeout_s:g} s on {url}{detail}")
        if now >= next_note:
            reason = why_not() if why_not is not None else None
            log.info("%s: %.0f s left%s", what, deadline - now, f" ({reason})" if reason else "")
            next_note = now + progress_every_s
        changed.clear()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(changed.wait(), min(deadline - now, 0.5))


class HeartbeatAttempts:
    """The attempts of a `connect`: validated arguments, the same progress lines (on the
    backend's `logger`) and the same final error for every backend (each waits for the
    heartbeat its own way).

        tries = HeartbeatAttempts(url, want_sysid, timeout_s, retries, log)
        for attempt in tries:       # 1 .. retries + 1
            ...; tries.waiting(seconds_left, attempt); ...
            tries.missed(attempt)   # this attempt ran out
        raise tries.failed()
    """

    def __init__(
        self,
        url: str,
        want_sysid: int | None,
        timeout_s: float,
        retries: int,
        logger: logging.Logger = log,
    ) -> None:
        if not timeout_s > 0 or retries < 0:
            raise ValueError(
                f"connect: expected timeout_s > 0 and retries >= 0, got {timeout_s}, {retries}"
            )
        self.url, self.want_sysid, self.timeout_s = url, want_sysid, timeout_s
        self.attempts = retries + 1
        self._log = logger

    def __iter__(self) -> Iterator[int]:
        return iter(range(1, self.attempts + 1))

    def waiting(self, left_s: float, attempt: int) -> None:
        self._log.info(
            "waiting for a heartbeat on %s: %.0f s left (attempt %d/%d)",
            self.url,
            math.ceil(left_s),
            attempt,
            self.attempts,
        )

    def missed(self, attempt: int) -> None:
        self._log.warning(
            "no heartbeat on %s within %g s (attempt %d/%d)",
            self.url,
            self.timeout_s,
            attempt,
            self.attempts,
        )

    def failed(self) -> LinkError:
        who = f"system {self.want_sysid}" if self.want_sysid is not None else "a vehicle"
        return LinkError(
            f"no heartbeat from {who} on {self.url} "
            f"after {self.attempts} attempt(s) of {self.timeout_s:g} s"
        )


# --- the interface --------------------------------------------------------------------------


class VehicleLink(Protocol):
    """One vehicle's MAVLink link, as the companion node uses it (asyncio, one event loop).

    Coroutines raise `LinkError` (naming the URL and, on refusal, the autopilot's STATUSTEXT
    reasons) when the vehicle is silent or refuses; `set_setpoint` and `telemetry` never block.
    """

    url: str

    async def connect(self, timeout_s: float = 10.0, retries: int = 3) -> None:
        """Wait for the autopilot's HEARTBEAT (retries + 1 attempts of timeout_s, with a
        countdown in the log), then request the telemetry streams."""
        ...

    def telemetry(self) -> VehicleTelemetry:
        """The latest telemetry snapshot."""
        ...

    async def wait_position_estimate(self, timeout_s: float = 60.0) -> VehicleTelemetry:
        """Wait until the autopilot reports a fresh, valid local position estimate."""
        ...

    async def arm(self, timeout_s: float = 60.0) -> None:
        """Wait until the vehicle is armable, then arm it (ArduPilot: in GUIDED)."""
        ...

    async def takeoff(self, alt_m: float, timeout_s: float = 30.0) -> None:
        """Climb to `alt_m` above the local origin with the autopilot's takeoff mode; returns
        once there."""
        ...

    async def start_offboard(self) -> None:
        """Stream setpoints (> 1 s at >= 2 Hz, PX4's precondition), then switch to OFFBOARD
        (PX4) or GUIDED (ArduPilot). Holds the current position if no setpoint was given."""
        ...

    def set_setpoint(
        self,
        pos: ArrayLike | None = None,
        vel: ArrayLike | None = None,
        acc: ArrayLike | None = None,
        yaw: float | None = None,
        yaw_rate: float | None = None,
    ) -> None:
        """Send a local-NED position/velocity/acceleration target (what is given is used) and
        keep it streaming until the next one."""
        ...

    async def hold(self) -> None:
        """Stop where the vehicle is (PX4 AUTO.LOITER; ArduPilot GUIDED position target)."""
        ...

    async def land(self, timeout_s: float = 60.0) -> None:
        """Land where the vehicle is; returns once it is on the ground (or disarmed)."""
        ...

    async def disarm(self) -> None:
        """Disarm (a no-op when already disarmed)."""
        ...

    async def close(self) -> None:
        """Stop streaming, stop the reader, release the connection."""
        ...


def open_link(
    backend: Backend,
    url: str,
    *,
    system_id: int | None = None,
    clock: Clock | None = None,
    tlog_path: str | None = None,
) -> VehicleLink:
    """A vehicle link of `backend` ("pymavlink" or "mavsdk") for `url` (any accepted form).

    `system_id` (vehicle id + 1 in this stack) makes the link ignore other systems on a shared
    link; `tlog_path` records a pymavlink telemetry log (pymavlink backend only).
    """
    from companion.mavlink_url import parse_mavlink_url  # noqa: PLC0415 - cheap, but keep local

    parsed = parse_mavlink_url(url)
    if backend == "pymavlink":
        from companion.link_pymavlink import PymavlinkLink  # noqa: PLC0415 - imports pymavlink

        return PymavlinkLink(parsed, system_id=system_id, clock=clock, tlog_path=tlog_path)
    if backend == "mavsdk":
        if tlog_path is not None:
            raise ConfigError("--backend mavsdk cannot write a .tlog; use the pymavlink backend")
        from companion.link_mavsdk import MavsdkLink  # noqa: PLC0415 - loads libcmavsdk

        return MavsdkLink(parsed, system_id=system_id, clock=clock)
    raise ConfigError(f"vehicle link backend: expected 'pymavlink' or 'mavsdk', got {backend!r}")
