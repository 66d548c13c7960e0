"""Typed scenario configuration: one TOML file describes a whole run.

`load(path)` parses the file into frozen section dataclasses. Validation is declarative: every
field carries its type in the annotation and its range in `field(metadata=...)`, and one walker
checks them, so adding a key is one line. Errors name the key path, the value and what was expected:
``ConfigError: planner.zeta: expected > 1, got 0.9``.
"""

from __future__ import annotations

import math
import tomllib
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import MISSING, dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin, get_type_hints

import numpy as np
from numpy.typing import NDArray

from companion.errors import ConfigError

T = TypeVar("T")
Check = Callable[[Any], str | None]  # returns what was expected, or None when the value is fine


def positive(v: Any) -> str | None:
    return None if v > 0 else "> 0"


def non_negative(v: Any) -> str | None:
    return None if v >= 0 else ">= 0"


def greater_than(lo: float) -> Check:
    return lambda v: None if v > lo else f"> {lo:g}"


def in_range(lo: float, hi: float) -> Check:
    return lambda v: None if lo <= v <= hi else f"in [{lo:g}, {hi:g}]"


def length(n: int) -> Check:
    return lambda v: None if len(v) == n else f"{n} values"


def opt(default: Any, *checks: Check) -> Any:
    """A field with a default and range checks."""
    if isinstance(default, list):  # parsed lists become tuples: defaults must match them
        default = tuple(default)
    return field(default=default, metadata={"checks": checks})


def req(*checks: Check) -> Any:
    """A required field with range checks."""
    return field(metadata={"checks": checks})


# --- sections -------------------------------------------------------------------------------


@dataclass(frozen=True)
class SwarmConfig:
    """Who flies where: the scenario frame is NED; 2-D scenarios fly at z = -altitude_m."""

    name: str
    start: tuple[float, ...]  # leader start, scenario frame, m (dim values)
    goal: tuple[float, ...]  # global goal p_g, m (dim values)
    dim: int = opt(2, in_range(2, 3))
    altitude_m: float = opt(2.0, positive)
    seed: int = opt(0, non_negative)
    dt_s: float = opt(0.05, positive)  # sampling time of the control loops and the batch sim
    t_end_s: float = opt(70.0, positive)
    goal_tolerance_m: float = opt(0.1, positive)
    vehicle_radius_m: float = opt(0.1, non_negative)
    min_altitude_m: float = opt(0.5, non_negative)  # 3-D planning keeps the ground this far below


@dataclass(frozen=True)
class ObstacleConfig:
    """Exactly one shape per entry (scenario frame, m).

    circle = [x, y, r] (2-D; an infinite vertical cylinder in 3-D), sphere = [x, y, z, r],
    cylinder = [x, y, r] or [x, y, r, z_top, z_bottom] (vertical; NED z, so z_top < z_bottom),
    box = [x_min, y_min, x_max, y_max] (2-D) or [x_min, y_min, z_min, x_max, y_max, z_max].
    """

    circle: tuple[float, ...] | None = None
    sphere: tuple[float, ...] | None = None
    cylinder: tuple[float, ...] | None = None
    box: tuple[float, ...] | None = None


@dataclass(frozen=True)
class FormationConfig:
    """Followers' desired directions c_i (eq. 3 / Section 5) and the size bounds."""

    angles_deg: tuple[float, ...]  # theta_i, one per follower
    azimuth_deg: tuple[float, ...] | None = None  # phi_i (3-D only; eq. 3)
    d_nom_m: float = opt(1.0, positive)
    d_min_m: float = opt(0.45, positive)
    size_model: Literal["filter", "polynomial"] = "filter"
    tau_d_s: float = opt(0.6, positive)  # first-order filter time constant (Section 5)
    size_rate_mps: float = opt(0.5, positive)  # |d'| bound that sets the C4 transition duration
    initial_spread_m: float = opt(0.1, non_negative)


@dataclass(frozen=True)
class PlannerConfig:
    """Guidance path, waypoint optimisation (12), corridor (13)-(14) and the QP (16)."""

    degree: int = opt(5, in_range(4, 12))  # >= 4: C3 joints need 4 derivative rows per side
    segments: int = opt(3, in_range(1, 16))  # M
    replan_period_s: float = opt(2.0, positive)
    horizon_m: float = opt(6.0, positive)  # path length covered by one replan (local goal)
    box_inflation_m: float = opt(1.0, non_negative)
    zeta: float = opt(1.1, greater_than(1.0))
    jerk_cost: Literal["exact", "third_difference"] = "exact"
    jerk_weight: float = opt(1.0, positive)  # lambda_traj
    size_weight: float = opt(10.0, non_negative)  # lambda_form
    max_speed_mps: float | None = None  # planning speed; defaults to leader.max_speed_mps
    max_acc_mps2: float = opt(2.0, positive)
    max_jerk_mps3: float = opt(6.0, positive)
    grid_resolution_m: float = opt(0.1, positive)  # guidance-path search grid
    smooth_weight: float = opt(1.0, positive)  # lambda_s in (12)
    clearance_weight: float = opt(1.0, non_negative)  # lambda_c in (12)
    safe_distance_m: float = opt(0.6, positive)  # barrier Psi starts below this clearance
    # extra tightening that absorbs the QP tolerance (OSQP at 1e-3 leaves cells by <= ~9 mm)
    margin_m: float = opt(0.01, non_negative)
    max_retries: int = opt(3, in_range(0, 10))  # infeasible: lengthen durations this many times


@dataclass(frozen=True)
class LeaderConfig:
    """The leader's tracking law v_0 = sat(k_L (p_r - p_0), v_max,L) (Section 5)."""

    max_speed_mps: float = opt(0.9, positive)
    gain: float = opt(1.5, positive)
    control: Literal["velocity", "feedforward"] = "velocity"


@dataclass(frozen=True)
class FollowersConfig:
    """Followers' law v_i = sat(-k (p_i - p_hat_r,i) + v_rep, v_max,F) (Section 5)."""

    max_speed_mps: float = opt(1.1, positive)
    gain: float = opt(2.0, positive)
    repulsion_gain: float = opt(0.3, non_negative)
    repulsion_radius_m: float = opt(0.25, non_negative)
    control: Literal["velocity", "feedforward"] = "velocity"
    stale_s: float = opt(1.0, positive)  # no fresh leader info this long -> hold
    hold_max_s: float = opt(5.0, positive)  # then land
    resume: bool = True


@dataclass(frozen=True)
class EstimatorConfig:
    """Delayed nonlinear consensus (17)-(18) with phi(r) = -k tanh(r/eps) or -k r."""

    mode: Literal["point", "params"] = "point"
    phi: Literal["tanh", "linear"] = "tanh"
    gain: float = opt(3.0, positive)  # k_phi
    epsilon: float = opt(0.18, positive)
    initial_error_m: float = opt(0.3, non_negative)
    # point mode: delayed values enter kappa moved to the present with their carried derivatives
    # (companion.reference.propagate_point); false = the literal eq. (18)
    predict: bool = True
    plan_aware: bool = True  # params mode: adopt newer plans, mix estimates of one plan only


@dataclass(frozen=True)
class ModeConfig:
    """One topology mode: directed edges [sender, receiver] among followers (eq. 41) and the
    followers with direct leader access (eq. 42)."""

    edges: tuple[tuple[int, ...], ...]
    leader_access: tuple[int, ...]


@dataclass(frozen=True)
class NetworkConfig:
    """The communication graph G(t), delays (7) and the emulated network's impairments."""

    modes: tuple[ModeConfig, ...]
    delay_max_s: float = opt(0.1, non_negative)  # d_bar
    schedule: Literal["periodic", "random", "explicit"] = "periodic"
    switch_period_s: float = opt(1.2, positive)  # T_s (periodic)
    min_dwell_s: float = opt(0.5, positive)  # lambda_D (random)
    switches: tuple[tuple[float, ...], ...] = ()  # explicit: [[t_s, mode_index], ...]
    delay_model: Literal["uniform", "fixed", "trace"] = "uniform"
    delay_trace: str | None = None  # file of delays in s, one per line (delay_model = "trace")
    loss: float = opt(0.0, in_range(0.0, 1.0))  # Bernoulli loss probability
    burst_loss: tuple[float, ...] | None = None  # Gilbert-Elliott [p_gb, p_bg, loss_good, loss_bad]
    duplicate: float = opt(0.0, in_range(0.0, 1.0))
    reorder: bool = True  # independent per-message delays may reorder; False: FIFO links
    mode: Literal["emulated", "direct"] = "emulated"
    router_endpoint: str = "tcp/127.0.0.1:7447"
    publish_rate_hz: float = opt(20.0, positive)
    skew_tolerance_s: float = opt(0.05, non_negative)


@dataclass(frozen=True)
class SitlConfig:
    """The built-in quadrotor SITL (physics, autopilot, MAVLink endpoint)."""

    physics_rate_hz: float = opt(1000.0, positive)
    mavlink_base_port: int = opt(14540, in_range(1, 65535))
    gcs_port: int = opt(14550, in_range(1, 65535))
    home_lat_deg: float = opt(47.397742, in_range(-90, 90))
    home_lon_deg: float = opt(8.545594, in_range(-180, 180))
    home_alt_m: float = opt(488.0, in_range(-500, 9000))
    # PX4 SITL ports: vehicle i streams to mavlink_base_port + i from local port
    # mavlink_bind_base_port + i, and to gcs_port from gcs_bind_base_port + i; 0 = any free port.
    mavlink_bind_base_port: int = opt(14580, in_range(0, 65535))
    gcs_bind_base_port: int = opt(18570, in_range(0, 65535))
    # Airframe (defaults: PX4's x500 Gazebo model), sitl/dynamics.py.
    mass_kg: float = opt(2.0, positive)
    inertia_kg_m2: tuple[float, ...] = opt([0.02166667, 0.02166667, 0.04], length(3))
    arm_length_m: float = opt(0.246, positive)
    thrust_coeff: float = opt(8.54858e-6, positive)  # k_f, N / (rad/s)^2
    torque_coeff_m: float = opt(0.016, positive)  # k_m, yaw moment per newton of thrust
    motor_tau_s: float = opt(0.0125, positive)
    rotor_speed_max_rad_s: float = opt(1000.0, positive)
    drag_coeff_ns_m: float = opt(0.1, non_negative)  # linear drag, N / (m/s)
    # Flight controller (sitl/autopilot.py): loop rates and PX4 parameter defaults.
    rate_loop_hz: float = opt(250.0, positive)  # attitude + rate + mixer
    position_loop_hz: float = opt(100.0, positive)
    takeoff_alt_m: float = opt(2.5, positive)  # MIS_TAKEOFF_ALT
    offboard_loss_timeout_s: float = opt(1.0, positive)  # COM_OF_LOSS_T
    failsafe_hold_s: float = opt(5.0, non_negative)  # COM_FAIL_ACT_T: hold, then the action
    offboard_loss_action: Literal["land", "hold", "rtl"] = "land"  # COM_OBL_RC_ACT
    max_speed_xy_mps: float = opt(12.0, positive)  # MPC_XY_VEL_MAX
    max_speed_up_mps: float = opt(3.0, positive)  # MPC_Z_VEL_MAX_UP
    max_speed_down_mps: float = opt(1.5, positive)  # MPC_Z_VEL_MAX_DN
    position_valid_after_s: float = opt(1.0, non_negative)  # GPS/EKF ready after boot
    battery_duration_s: float = opt(1800.0, positive)  # hover endurance on a full battery
    # Disturbances (seeded from swarm.seed): mean wind, Ornstein-Uhlenbeck gusts, sensor noise.
    wind_mps: tuple[float, ...] = opt([0.0, 0.0, 0.0], length(3))  # NED
    gust_std_mps: float = opt(0.0, non_negative)
    gust_tau_s: float = opt(2.0, positive)
    noise_position_m: float = opt(0.0, non_negative)
    noise_velocity_mps: float = opt(0.0, non_negative)
    noise_attitude_rad: float = opt(0.0, non_negative)
    # Outputs of `sitl serve`: ground-truth samples and the optional HIL_STATE_QUATERNION stream.
    truth_rate_hz: float = opt(50.0, positive)
    hil_state_rate_hz: float = opt(0.0, non_negative)  # 0 = off


@dataclass(frozen=True)
class ScenarioConfig:
    """A whole scenario; `source` is the file it came from (None when built in code)."""

    swarm: SwarmConfig
    formation: FormationConfig
    network: NetworkConfig
    obstacles: tuple[ObstacleConfig, ...] = ()
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    leader: LeaderConfig = field(default_factory=LeaderConfig)
    followers: FollowersConfig = field(default_factory=FollowersConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    sitl: SitlConfig = field(default_factory=SitlConfig)

    @property
    def n_followers(self) -> int:
        return len(self.formation.angles_deg)

    @property
    def plan_speed_mps(self) -> float:
        return self.planner.max_speed_mps or self.leader.max_speed_mps


# --- the generic walker ---------------------------------------------------------------------


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return " or ".join(repr(a) for a in get_args(tp))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in get_args(tp))
    if origin is tuple:
        return f"a list of {_type_name(get_args(tp)[0])}"
    if tp is type(None):
        return "nothing"
    if is_dataclass(tp):
        return "a table"
    return {float: "a number", int: "an integer", str: "a string", bool: "true or false"}.get(
        tp, str(tp)
    )


def _convert(tp: Any, value: Any, path: str) -> Any:
    """Check `value` against the annotation `tp` and convert it (lists -> tuples, tables ->
    dataclasses)."""
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        arms = get_args(tp)
        if value is None and type(None) in arms:
            return None
        for arm in arms:
            if arm is type(None):
                continue
            try:
                return _convert(arm, value, path)
            except ConfigError:
                continue
        raise ConfigError(f"{path}: expected {_type_name(tp)}, got {value!r}")
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(f"{path}: expected {_type_name(tp)}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{path}: expected {_type_name(tp)}, got {value!r}")
        (item,) = [a for a in get_args(tp) if a is not Ellipsis]
        return tuple(_convert(item, v, f"{path}[{k}]") for k, v in enumerate(value))
    if is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path}: expected a table, got {value!r}")
        return _build(tp, value, path)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{path}: expected a finite number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if tp in (str, bool):
        if not isinstance(value, tp):
            raise ConfigError(f"{path}: expected {_type_name(tp)}, got {value!r}")
        return value
    raise TypeError(f"unsupported config annotation {tp!r} at {path}")  # a bug here, not in TOML


def _build(cls: type[T], table: Mapping[str, Any], path: str) -> T:
    hints = get_type_hints(cls)
    known = {f.name: f for f in fields(cls)}  # type: ignore[arg-type]
    for key in table:
        if key not in known:
            where = f"{path}.{key}" if path else key
            raise ConfigError(f"{where}: unknown key (expected one of {', '.join(sorted(known))})")
    kwargs: dict[str, Any] = {}
    for name, f in known.items():
        where = f"{path}.{name}" if path else name
        if name not in table:
            if f.default is MISSING and f.default_factory is MISSING:
                raise ConfigError(f"{where}: missing (expected {_type_name(hints[name])})")
            continue
        value = _convert(hints[name], table[name], where)
        for check in f.metadata.get("checks", ()):
            expected = check(value)
            if expected is not None:
                raise ConfigError(f"{where}: expected {expected}, got {table[name]!r}")
        kwargs[name] = value
    return cls(**kwargs)


# --- cross-field checks -----------------------------------------------------------------------


def _check_scenario(cfg: ScenarioConfig) -> None:
    dim, n = cfg.swarm.dim, cfg.n_followers
    for key in ("start", "goal"):
        if len(getattr(cfg.swarm, key)) != dim:
            raise ConfigError(
                f"swarm.{key}: expected {dim} values (swarm.dim), "
                f"got {list(getattr(cfg.swarm, key))}"
            )
    f = cfg.formation
    if n < 1:
        raise ConfigError("formation.angles_deg: expected at least one follower, got []")
    if f.d_min_m > f.d_nom_m:
        raise ConfigError(
            f"formation.d_min_m: expected <= d_nom_m ({f.d_nom_m:g}), got {f.d_min_m:g}"
        )
    if dim == 3 and f.azimuth_deg is not None and len(f.azimuth_deg) != n:
        raise ConfigError(
            f"formation.azimuth_deg: expected {n} values (one per follower), "
            f"got {list(f.azimuth_deg)}"
        )
    if dim == 2 and f.azimuth_deg is not None:
        raise ConfigError(
            "formation.azimuth_deg: expected nothing in a 2-D scenario (swarm.dim = 2)"
        )
    for k, ob in enumerate(cfg.obstacles):
        _check_obstacle(ob, dim, f"obstacles[{k}]")
    _check_network(cfg.network, n)
    _check_endpoints_free(cfg)


_SHAPE_LENGTHS = {
    2: {"circle": (3,), "box": (4,)},
    3: {"circle": (3,), "sphere": (4,), "cylinder": (3, 5), "box": (6,)},
}


def _check_obstacle(ob: ObstacleConfig, dim: int, path: str) -> None:
    given = [k for k in ("circle", "sphere", "cylinder", "box") if getattr(ob, k) is not None]
    allowed = _SHAPE_LENGTHS[dim]
    if len(given) != 1:
        raise ConfigError(
            f"{path}: expected exactly one of {', '.join(allowed)}, got {given or 'none'}"
        )
    (kind,) = given
    values = getattr(ob, kind)
    if kind not in allowed:
        raise ConfigError(f"{path}.{kind}: expected one of {', '.join(allowed)} in {dim}-D")
    if len(values) not in allowed[kind]:
        counts = " or ".join(str(c) for c in allowed[kind])
        raise ConfigError(f"{path}.{kind}: expected {counts} values, got {list(values)}")
    if kind in ("circle", "sphere", "cylinder"):
        r = values[dim if kind == "sphere" else 2]
        if not r > 0:
            raise ConfigError(f"{path}.{kind}: expected radius > 0, got {r!r}")
        if kind == "cylinder" and len(values) == 5 and not values[3] < values[4]:
            raise ConfigError(
                f"{path}.cylinder: expected z_top < z_bottom (NED), "
                f"got {values[3]!r}, {values[4]!r}"
            )
    else:
        half = len(values) // 2
        if not all(lo < hi for lo, hi in zip(values[:half], values[half:])):
            raise ConfigError(f"{path}.box: expected min < max on every axis, got {list(values)}")


def _check_network(net: NetworkConfig, n: int) -> None:
    if not net.modes:
        raise ConfigError("network.modes: expected at least one mode, got []")
    for m, mode in enumerate(net.modes):
        for e, edge in enumerate(mode.edges):
            where = f"network.modes[{m}].edges[{e}]"
            if len(edge) != 2:
                raise ConfigError(f"{where}: expected [sender, receiver], got {list(edge)}")
            if not all(1 <= v <= n for v in edge) or edge[0] == edge[1]:
                raise ConfigError(
                    f"{where}: expected two different follower ids in 1..{n}, got {list(edge)}"
                )
        for a, v in enumerate(mode.leader_access):
            if not 1 <= v <= n:
                raise ConfigError(
                    f"network.modes[{m}].leader_access[{a}]: "
                    f"expected a follower id in 1..{n}, got {v}"
                )
    if net.schedule == "explicit":
        if not net.switches:
            raise ConfigError(
                "network.switches: expected [[t_s, mode], ...] for schedule 'explicit'"
            )
        last = -math.inf
        for k, sw in enumerate(net.switches):
            if len(sw) != 2 or not sw[0] > last or int(sw[1]) != sw[1]:
                raise ConfigError(
                    f"network.switches[{k}]: expected [time after the previous, mode index], "
                    f"got {list(sw)}"
                )
            if not 0 <= sw[1] < len(net.modes):
                raise ConfigError(
                    f"network.switches[{k}]: expected a mode index in 0..{len(net.modes) - 1}, "
                    f"got {sw[1]:g}"
                )
            last = sw[0]
    if net.delay_model == "trace" and not net.delay_trace:
        raise ConfigError("network.delay_trace: expected a file name for delay_model 'trace'")
    if net.burst_loss is not None and (
        len(net.burst_loss) != 4 or not all(0 <= p <= 1 for p in net.burst_loss)
    ):
        raise ConfigError(
            "network.burst_loss: expected [p_good_to_bad, p_bad_to_good, loss_good, loss_bad] "
            f"probabilities, got {list(net.burst_loss)}"
        )


def _check_endpoints_free(cfg: ScenarioConfig) -> None:
    """Start and goal must not lie inside an obstacle (inflated by the vehicle radius)."""
    from companion.obstacles import obstacles_from_config  # noqa: PLC0415 - avoids an import cycle

    obstacles = obstacles_from_config(cfg)
    for key in ("start", "goal"):
        p = scenario_point(cfg, getattr(cfg.swarm, key))
        for k, ob in enumerate(obstacles):
            if ob.signed_distance(p[None, :])[0] <= cfg.swarm.vehicle_radius_m:
                raise ConfigError(
                    f"swarm.{key}: expected a point outside every obstacle, got "
                    f"{list(getattr(cfg.swarm, key))} inside obstacles[{k}]"
                )


# --- public API -------------------------------------------------------------------------------


def parse(table: Mapping[str, Any], source: str = "<table>") -> ScenarioConfig:
    """Validate a TOML-shaped mapping into a `ScenarioConfig`."""
    data = dict(table)
    if "obstacles" in data and not isinstance(data["obstacles"], list):
        raise ConfigError(
            f"obstacles: expected an array of tables [[obstacles]], got {data['obstacles']!r}"
        )
    cfg = _build(ScenarioConfig, data, "")
    _check_scenario(cfg)
    return cfg


def load(path: str | Path) -> ScenarioConfig:
    """Read and validate a scenario file; every problem is a one-line `ConfigError`."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read the config file ({exc.strerror})") from exc
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from exc
    try:
        return parse(table, str(p))
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from None


def to_table(cfg: Any) -> Any:
    """The resolved config as plain TOML-ready values (for the run folder)."""
    if is_dataclass(cfg):
        return {
            f.name: to_table(getattr(cfg, f.name))
            for f in fields(cfg)
            if getattr(cfg, f.name) is not None
        }
    if isinstance(cfg, tuple):
        return [to_table(v) for v in cfg]
    return cfg


def with_overrides(cfg: ScenarioConfig, **sections: Mapping[str, Any]) -> ScenarioConfig:
    """A copy with some section fields replaced, re-validated (tests and sweeps)."""
    table = to_table(cfg)
    for name, values in sections.items():
        table[name] = {**table.get(name, {}), **values}
    return parse(table)


# --- derived geometry shared by every process ------------------------------------------------


def scenario_point(cfg: ScenarioConfig, xy: Any) -> NDArray[np.float64]:
    """A dim-D scenario point as a 3-D NED position (2-D scenarios fly at z = -altitude_m)."""
    p = np.asarray(xy, dtype=np.float64)
    if cfg.swarm.dim == 2:
        return np.array([p[0], p[1], -cfg.swarm.altitude_m])
    return p.copy()


def spawn_positions(cfg: ScenarioConfig) -> NDArray[np.float64]:
    """Where each vehicle starts, (N+1, 3) NED scenario frame, vehicle 0 = leader.

    Followers start in their formation slots p_0 + c_i d_nom (eq. 4) plus a seeded random offset
    of at most `formation.initial_spread_m` (Section 5: "small random perturbations"), all at the
    scenario altitude in 2-D.
    """
    from companion.formation import formation_directions  # noqa: PLC0415 - formation imports config types

    f = cfg.formation
    c = formation_directions(f.angles_deg, cfg.swarm.dim, f.azimuth_deg)
    start = np.asarray(cfg.swarm.start, dtype=np.float64)
    rng = np.random.default_rng(cfg.swarm.seed)
    jitter = rng.uniform(-1.0, 1.0, size=c.shape) * f.initial_spread_m / math.sqrt(cfg.swarm.dim)
    followers = start + c * f.d_nom_m + jitter
    points = np.vstack([start[None, :], followers])
    return np.array([scenario_point(cfg, p) for p in points])


__all__ = [
    "ConfigError",
    "EstimatorConfig",
    "FollowersConfig",
    "FormationConfig",
    "LeaderConfig",
    "ModeConfig",
    "NetworkConfig",
    "ObstacleConfig",
    "PlannerConfig",
    "ScenarioConfig",
    "SitlConfig",
    "SwarmConfig",
    "load",
    "parse",
    "replace",
    "scenario_point",
    "spawn_positions",
    "to_table",
    "with_overrides",
]
