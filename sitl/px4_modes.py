"""PX4 conventions the SITL reproduces: flight modes, custom_mode encoding, parameters.

PX4 puts its flight mode in HEARTBEAT.custom_mode as ``main_mode << 16 | sub_mode << 24``
(``px4_custom_mode.h``): OFFBOARD = 6 << 16 = 393216, AUTO.LOITER = 4 << 16 | 3 << 24 =
50593792. base_mode carries MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, SAFETY_ARMED when armed and
the flags PX4's ``get_mavlink_mode_state`` sets for each mode family.

The parameter table lists the PX4 parameters this SITL implements, with PX4's names, types,
units, defaults and ranges (a few defaults come from the scenario's ``[sitl]`` section).
INT32 parameters travel byte-wise in PARAM_VALUE (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE),
as PX4 does; that encoding lives in the MAVLink server, here values are plain numbers.

Pure: no I/O.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from companion.config import SitlConfig

__all__ = [
    "FlightMode",
    "LandedState",
    "MavResult",
    "ParamDef",
    "ParamType",
    "Severity",
    "param_table",
]

# MAV_MODE_FLAG bits (common.xml).
MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MODE_FLAG_AUTO_ENABLED = 4
MODE_FLAG_GUIDED_ENABLED = 8
MODE_FLAG_STABILIZE_ENABLED = 16
MODE_FLAG_MANUAL_INPUT_ENABLED = 64
MODE_FLAG_SAFETY_ARMED = 128
_AUTO_FLAGS = MODE_FLAG_AUTO_ENABLED | MODE_FLAG_STABILIZE_ENABLED | MODE_FLAG_GUIDED_ENABLED

# PX4 main modes (px4_custom_mode.h).
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = (
    1,
    2,
    3,
    4,
    5,
    6,
    7,
)


class FlightMode(enum.Enum):
    """A PX4 navigation state as (main mode, sub mode); the name is PX4's display name."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    AUTO_READY = (4, 1)
    AUTO_TAKEOFF = (4, 2)
    AUTO_LOITER = (4, 3)
    AUTO_MISSION = (4, 4)
    AUTO_RTL = (4, 5)
    AUTO_LAND = (4, 6)
    AUTO_FOLLOW_TARGET = (4, 8)
    AUTO_PRECLAND = (4, 9)
    ACRO = (5, 0)
    OFFBOARD = (6, 0)
    STABILIZED = (7, 0)

    @property
    def main_mode(self) -> int:
        return self.value[0]

    @property
    def sub_mode(self) -> int:
        return self.value[1]

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode: main mode in bits 16-23, sub mode in bits 24-31."""
        return (self.main_mode << 16) | (self.sub_mode << 24)

    @property
    def label(self) -> str:
        """PX4's name, e.g. "AUTO.LOITER"."""
        return self.name.replace("AUTO_", "AUTO.")

    def base_mode(self, armed: bool) -> int:
        """HEARTBEAT.base_mode as PX4 fills it for this mode."""
        flags = MODE_FLAG_CUSTOM_MODE_ENABLED | (MODE_FLAG_SAFETY_ARMED if armed else 0)
        main = self.main_mode
        if main in (MAIN_AUTO, MAIN_OFFBOARD):
            flags |= _AUTO_FLAGS
        elif main == MAIN_POSCTL:
            flags |= (
                MODE_FLAG_MANUAL_INPUT_ENABLED
                | MODE_FLAG_STABILIZE_ENABLED
                | MODE_FLAG_GUIDED_ENABLED
            )
        elif main in (MAIN_ALTCTL, MAIN_STABILIZED, MAIN_MANUAL):
            flags |= MODE_FLAG_MANUAL_INPUT_ENABLED | MODE_FLAG_STABILIZE_ENABLED
        elif main == MAIN_ACRO:
            flags |= MODE_FLAG_MANUAL_INPUT_ENABLED
        return flags

    @classmethod
    def from_custom(cls, main_mode: int, sub_mode: int) -> FlightMode | None:
        """The mode DO_SET_MODE asks for with a custom main/sub mode; None if unknown.

        As PX4's commander: AUTO with sub mode 0 means AUTO.MISSION; POSCTL's sub modes
        (orbit, slow) are not modelled and map to None.
        """
        if main_mode == MAIN_AUTO and sub_mode == 0:
            return cls.AUTO_MISSION
        if main_mode != MAIN_AUTO:
            sub_mode = 0 if main_mode != MAIN_POSCTL else sub_mode
        for mode in cls:
            if mode.value == (main_mode, sub_mode):
                return mode
        return None

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> FlightMode | None:
        """Decode HEARTBEAT.custom_mode."""
        return cls.from_custom((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)


class MavResult(enum.IntEnum):
    """MAV_RESULT of COMMAND_ACK."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE of EXTENDED_SYS_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Severity(enum.IntEnum):
    """MAV_SEVERITY of STATUSTEXT."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


class ParamType(enum.IntEnum):
    """MAV_PARAM_TYPE of the parameters PX4 uses."""

    INT32 = 6
    REAL32 = 9


@dataclass(frozen=True, slots=True)
class ParamDef:
    """One parameter: PX4 name (<= 16 chars), type, default and inclusive range."""

    name: str
    kind: ParamType
    default: float
    minimum: float
    maximum: float
    read_only: bool = False

    def __post_init__(self) -> None:
        if not 0 < len(self.name) <= 16:
            raise ValueError(f"parameter name must have 1..16 characters, got {self.name!r}")
        if not self.minimum <= self.default <= self.maximum:
            raise ValueError(
                f"{self.name}: default {self.default} outside [{self.minimum}, {self.maximum}]"
            )

    def check(self, value: float) -> str | None:
        """Why `value` cannot be set (None if it can)."""
        if self.read_only:
            return "read-only"
        if not math.isfinite(value):
            return "not a finite number"
        if self.kind is ParamType.INT32 and value != int(value):
            return "not an integer"
        if not self.minimum <= value <= self.maximum:
            return f"outside [{self.minimum:g}, {self.maximum:g}]"
        return None


# COM_OBL_RC_ACT values (PX4): what follows the hold after the offboard stream is lost.
OBL_ACTIONS = {"land": 4, "hold": 5, "rtl": 3}


def param_table(sitl: SitlConfig, hover_throttle: float, sys_id: int) -> tuple[ParamDef, ...]:
    """The parameters of one vehicle, defaults from `[sitl]` where the scenario sets them."""
    f, i = ParamType.REAL32, ParamType.INT32
    return (
        ParamDef("MIS_TAKEOFF_ALT", f, sitl.takeoff_alt_m, 0.0, 80.0),
        ParamDef("COM_OF_LOSS_T", f, sitl.offboard_loss_timeout_s, 0.0, 60.0),
        # 0 position, 1 altitude, 2 manual (no RC here: these land), 3 RTL, 4 land, 5 hold,
        # 6 terminate, 7 disarm.
        ParamDef("COM_OBL_RC_ACT", i, OBL_ACTIONS[sitl.offboard_loss_action], 0, 7),
        ParamDef("COM_FAIL_ACT_T", f, min(sitl.failsafe_hold_s, 25.0), 0.0, 25.0),
        ParamDef("COM_DISARM_LAND", f, 2.0, -1.0, 20.0),
        ParamDef("COM_DISARM_PRFLT", f, 10.0, -1.0, 20.0),
        ParamDef("COM_SPOOLUP_TIME", f, 1.0, 0.0, 5.0),
        # Data-link loss (GCS heartbeats): 0 disabled, 1 hold, 2 RTL, 3 land, 5 terminate, 6 disarm.
        ParamDef("NAV_DLL_ACT", i, 0, 0, 6),
        ParamDef("COM_DL_LOSS_T", i, 10, 5, 300),
        ParamDef("NAV_MC_ALT_RAD", f, 0.8, 0.05, 200.0),
        ParamDef("MPC_XY_VEL_MAX", f, sitl.max_speed_xy_mps, 0.0, 20.0),
        ParamDef("MPC_XY_CRUISE", f, min(5.0, sitl.max_speed_xy_mps), 0.0, 20.0),
        ParamDef("MPC_Z_VEL_MAX_UP", f, sitl.max_speed_up_mps, 0.5, 8.0),
        ParamDef("MPC_Z_VEL_MAX_DN", f, sitl.max_speed_down_mps, 0.5, 4.0),
        ParamDef("MPC_TKO_SPEED", f, min(1.5, sitl.max_speed_up_mps), 0.5, 5.0),
        ParamDef("MPC_LAND_SPEED", f, min(0.7, sitl.max_speed_down_mps), 0.3, 4.0),
        ParamDef("MPC_ACC_HOR_MAX", f, 5.0, 2.0, 15.0),
        ParamDef("MPC_ACC_UP_MAX", f, 4.0, 1.0, 15.0),
        ParamDef("MPC_ACC_DOWN_MAX", f, 3.0, 1.0, 15.0),
        ParamDef("MPC_TILTMAX_AIR", f, 45.0, 20.0, 89.0),
        ParamDef("MPC_THR_HOVER", f, round(hover_throttle, 4), 0.1, 0.8),
        ParamDef("MPC_THR_MIN", f, 0.12, 0.05, 0.5),
        ParamDef("MPC_THR_MAX", f, 1.0, 0.5, 1.0),
        ParamDef("MPC_XY_P", f, 0.95, 0.0, 2.0),
        ParamDef("MPC_Z_P", f, 1.0, 0.0, 2.0),
        ParamDef("MPC_XY_VEL_P_ACC", f, 1.8, 1.2, 5.0),
        ParamDef("MPC_XY_VEL_I_ACC", f, 0.4, 0.0, 60.0),
        ParamDef("MPC_Z_VEL_P_ACC", f, 4.0, 2.0, 15.0),
        ParamDef("MPC_Z_VEL_I_ACC", f, 2.0, 0.2, 3.0),
        ParamDef("MC_ROLL_P", f, 6.5, 0.0, 12.0),
        ParamDef("MC_PITCH_P", f, 6.5, 0.0, 12.0),
        ParamDef("MC_YAW_P", f, 2.8, 0.0, 5.0),
        ParamDef("MC_ROLLRATE_MAX", f, 220.0, 0.0, 1800.0),
        ParamDef("MC_PITCHRATE_MAX", f, 220.0, 0.0, 1800.0),
        ParamDef("MC_YAWRATE_MAX", f, 200.0, 0.0, 1800.0),
        ParamDef("RTL_RETURN_ALT", f, 30.0, 0.0, 150.0),
        ParamDef("RTL_DESCEND_ALT", f, 10.0, 2.0, 100.0),
        ParamDef("BAT_LOW_THR", f, 0.15, 0.12, 0.5),
        ParamDef("BAT_CRIT_THR", f, 0.07, 0.05, 0.5),
        ParamDef("MAV_SYS_ID", i, sys_id, 1, 250, read_only=True),
        ParamDef("MAV_TYPE", i, 2, 0, 22, read_only=True),  # quadrotor
        ParamDef("SYS_AUTOSTART", i, 4001, 0, 9999999, read_only=True),  # x500
    )
