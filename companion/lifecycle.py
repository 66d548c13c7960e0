"""A companion's per-tick decisions: lifecycle state machine, failsafe timers, setpoint choice.

The pure half of `companion.node` (the imperative shell awaits the vehicle link and the
transport; everything it *decides* is decided here, from values, so it is unit-tested with a
`ManualClock` and plain numbers):

- **Lifecycle** (`Phase`): connect, wait for a position estimate, arm, take off, offboard
  (pre-stream then switch), wait for the swarm's start time, fly, hold, land, landed; or failed.
  The pre-flight phases run in order in the shell; `supervise` moves the in-air phases tick by
  tick:

  ==============  =========================================================  ===========
  from            when                                                       to
  ==============  =========================================================  ===========
  any in the air  vehicle heartbeat older than ``heartbeat_lost_s``           FAILED
  any in the air  SIGINT/SIGTERM (stop requested)                            LANDING
  WAIT_START      the start time published by the leader has come            FLYING
  WAIT_START      ready more than ``stale_s`` after that start time          LANDING
  WAIT_START      no start time after ``start_timeout_s``                    LANDING
  FLYING          the mission is over (leader: goal or T_end; followers:    LANDING
                  the leader said so)
  FLYING          no fresh leader information for ``stale_s`` (T_stale)       HOLD
  HOLD            fresh leader information again and ``resume``               FLYING
  HOLD            held for ``hold_max_s`` (T_hold_max), or the mission over   LANDING
  LANDING         the vehicle is on the ground                               LANDED
  ==============  =========================================================  ===========

  (DESIGN.md section 5: stale leader messages -> hold at the last safe reference, then land;
  heartbeat lost -> stop and report; SIGINT/SIGTERM -> land, flush logs, exit.)

- **Leader information.** A follower that never hears the leader directly (follower 4 of
  Section 5) still gets leader information through its neighbours, so the estimator's inputs are
  what counts: "no fresh leader information" is no fresh input (leader or neighbour) for T_stale,
  as in `sitl.batch`; the shell also counts the leader's own status going silent (the leader or
  the network died, while followers may still hear each other). For the leader the same timer
  runs on the followers' statuses: when none arrives for T_stale the network is gone and the
  followers are holding, so the leader holds too (then lands; it does not resume, its reference
  having run on).

- **Freshness** (DESIGN.md section 3): N_i(t) = senders whose latest accepted message is younger
  than the stale limit (d_bar, plus the clock-skew tolerance the wire validator allows);
  mu_i(t) = 1 when a fresh leader message is held (`fresh_mask`).

- **Estimator tick** (`estimator_tick`): kappa of eq. (18) from the fresh values, then the exact
  step of eq. (17) over the time since the last tick.

- **Setpoints** (Section 5 laws, `companion.tracker`): velocity setpoints from
  v_0 = sat(k_L (p_r - p_0), v_max,L) and v_i = sat(-k_track (p_i - p_hat_r,i) + v_rep, v_max,F)
  (control = "velocity"), or position + velocity + acceleration setpoints from the reference and its
  Bezier derivatives (control = "feedforward"), for which the autopilot's position loop closes the
  loop. Planar scenarios add an altitude hold on z = -altitude_m. Holding is a position setpoint.

- **Start and end of the mission**: the leader picks the swarm start time once every follower is
  ready (or a timeout passed) so that formation flight starts together (`choose_start_time`); it
  declares the mission complete when the final plan has ended and it has stayed within the goal
  tolerance for a settle time, or over when T_end has passed (`LeaderMission`).

Scenario frame NED everywhere here; the shell converts to each vehicle's local frame.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Collection
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.arrays import frozen_array
from companion.estimator import EstimatorGains, adopt_newest_plan, consensus_target, step
from companion.formation import (
    FilterSizeTransition,
    PolynomialSizeTransition,
    SizeTransition,
    transition_duration,
)
from companion.params import Layout, PlanParams
from companion.reference import EstimationMode, leader_signal, propagate_point, shift_position
from companion.tracker import follower_velocity, leader_velocity, saturate

if TYPE_CHECKING:
    from companion.config import ScenarioConfig

__all__ = [
    "AIRBORNE",
    "Failsafe",
    "LeaderMission",
    "MissionState",
    "Phase",
    "Setpoint",
    "Supervisor",
    "TickInputs",
    "Tracking",
    "align_start",
    "choose_start_time",
    "estimator_tick",
    "fresh_mask",
    "hold_setpoint",
    "initial_estimate",
    "lift",
    "role_of",
    "supervise",
    "tracking_setpoint",
]

HEARTBEAT_LOST_S = 3.0  # PX4 / QGC call a link lost after about three missed 1 Hz heartbeats
START_TIMEOUT_S = 180.0  # a follower in the air waits this long for the leader's start time
READY_TIMEOUT_S = 120.0  # the leader waits this long for every follower to be ready
START_LEAD_S = 2.0  # the start time is this far ahead, so every companion hears it first
GOAL_SETTLE_S = 1.0  # the leader stays within the goal tolerance this long before landing
ALTITUDE_GAIN = 1.0  # 1/s, altitude hold of planar scenarios (velocity control)
MAX_CLIMB_MPS = 0.5  # |v_z| of that altitude hold
MAX_FEEDFORWARD_MPS2 = 3.0  # acceleration feedforward of the velocity laws, clipped (noise)


class Phase(enum.Enum):
    """The visible lifecycle state of a companion (published on its status topic)."""

    CONNECTING = "connecting"
    WAIT_POSITION = "wait_position"
    ARMING = "arming"
    TAKEOFF = "takeoff"
    OFFBOARD = "offboard"
    WAIT_START = "wait_start"
    FLYING = "flying"
    HOLD = "hold"
    LANDING = "landing"
    LANDED = "landed"
    FAILED = "failed"

    @property
    def code(self) -> int:
        """A small integer for time series (order of the lifecycle)."""
        return _PHASE_CODES[self]


_PHASE_CODES = {p: k for k, p in enumerate(Phase)}
AIRBORNE = frozenset({Phase.OFFBOARD, Phase.WAIT_START, Phase.FLYING, Phase.HOLD})
_TERMINAL = frozenset({Phase.LANDED, Phase.FAILED})

Role = Literal["leader", "follower"]


def role_of(vehicle_id: int) -> Role:
    """Vehicle 0 leads, 1..N follow."""
    if vehicle_id < 0:
        raise ValueError(f"vehicle id: expected >= 0, got {vehicle_id}")
    return "leader" if vehicle_id == 0 else "follower"


# --- the state machine -----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Failsafe:
    """Timers of DESIGN.md section 5, s."""

    stale_s: float = 1.0  # T_stale: no fresh leader information this long -> hold
    hold_max_s: float = 5.0  # T_hold_max: held this long -> land
    resume: bool = True  # fresh information during a hold resumes formation flight
    heartbeat_lost_s: float = HEARTBEAT_LOST_S
    start_timeout_s: float = START_TIMEOUT_S

    def __post_init__(self) -> None:
        for name in ("stale_s", "hold_max_s", "heartbeat_lost_s", "start_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"Failsafe.{name}: expected a finite value > 0, got {v!r}")

    @classmethod
    def from_config(cls, cfg: ScenarioConfig) -> Failsafe:
        f = cfg.followers
        return cls(stale_s=f.stale_s, hold_max_s=f.hold_max_s, resume=f.resume)


@dataclass(frozen=True, slots=True)
class Supervisor:
    """Where the companion is in its lifecycle, since when (s, shared clock) and why."""

    phase: Phase
    since: float
    reason: str = ""

    def to(self, phase: Phase, t: float, reason: str) -> Supervisor:
        return Supervisor(phase, t, reason) if phase is not self.phase else self

    @property
    def terminal(self) -> bool:
        return self.phase in _TERMINAL


@dataclass(frozen=True, slots=True)
class TickInputs:
    """What one tick knows; ages in s (inf = never)."""

    t: float
    info_age_s: float = 0.0  # age of the newest leader information (the leader: 0)
    heartbeat_age_s: float = 0.0  # age of the vehicle's last HEARTBEAT
    start_time: float | None = None  # the swarm start time, once the leader has published it
    mission_over: bool = False
    stop_requested: bool = False
    landed: bool = False  # the vehicle reports it is on the ground or disarmed


def supervise(state: Supervisor, inputs: TickInputs, failsafe: Failsafe) -> Supervisor:
    """One tick of the lifecycle state machine (table in the module docstring)."""
    t, phase = inputs.t, state.phase
    if state.terminal:
        return state
    if phase is Phase.LANDING:
        return state.to(Phase.LANDED, t, "on the ground") if inputs.landed else state
    if phase not in AIRBORNE:
        return state  # the pre-flight phases are stepped by the shell
    if inputs.heartbeat_age_s > failsafe.heartbeat_lost_s:
        return state.to(Phase.FAILED, t, f"vehicle heartbeat lost ({inputs.heartbeat_age_s:.1f} s)")
    if inputs.stop_requested:
        return state.to(Phase.LANDING, t, "stop requested")
    if phase is Phase.OFFBOARD:
        return state
    if phase is Phase.WAIT_START:
        if inputs.start_time is not None and t >= inputs.start_time:
            if t - inputs.start_time > failsafe.stale_s:
                # Joining late would mean flying from the spawn point to a formation slot that
                # is far away by now, on an estimate that has not converged: stay out of it.
                return state.to(Phase.LANDING, t, "missed the swarm start time")
            return state.to(Phase.FLYING, t, "swarm start time")
        if inputs.start_time is None and t - state.since >= failsafe.start_timeout_s:
            return state.to(
                Phase.LANDING,
                t,
                f"no start time from the leader after {failsafe.start_timeout_s:g} s",
            )
        return state
    if inputs.mission_over:
        return state.to(Phase.LANDING, t, "mission over")
    stale = inputs.info_age_s > failsafe.stale_s
    if phase is Phase.FLYING:
        if stale:
            age = "never" if math.isinf(inputs.info_age_s) else f"{inputs.info_age_s:.2f} s"
            return state.to(Phase.HOLD, t, f"no fresh leader information ({age})")
        return state
    # HOLD
    if not stale and failsafe.resume:
        return state.to(Phase.FLYING, t, "fresh leader information again")
    if t - state.since >= failsafe.hold_max_s:
        return state.to(
            Phase.LANDING, t, f"held {failsafe.hold_max_s:g} s without leader information"
        )
    return state


# --- leader: start time and mission end --------------------------------------------------------


def choose_start_time(
    now: float,
    ready: Collection[int],
    n_followers: int,
    waiting_since: float,
    *,
    ready_timeout_s: float = READY_TIMEOUT_S,
    lead_s: float = START_LEAD_S,
) -> float | None:
    """The swarm start time the leader publishes, or None while it keeps waiting.

    ``ready`` holds the follower ids hovering in offboard control (status WAIT_START); the leader
    starts everyone together `lead_s` from now once all N are ready, or after `ready_timeout_s`
    with whoever is (late followers join the formation when they get there)."""
    missing = set(range(1, n_followers + 1)) - set(ready)
    if not missing or now - waiting_since >= ready_timeout_s:
        return now + lead_s
    return None


def align_start(t: float, epoch: float | None, period: float | None) -> float:
    """The first time >= t at which a periodic topology schedule whose t = 0 is `epoch` (the
    router's) begins a cycle, so that formation flight starts in mode 1 as in the batch run;
    `t` itself when either is unknown (no router, or a non-periodic schedule)."""
    if epoch is None or period is None or not (math.isfinite(epoch) and period > 0):
        return t
    return epoch + math.ceil((t - epoch) / period - 1e-9) * period


class MissionState(enum.Enum):
    PENDING = "pending"  # before the start time
    FLYING = "flying"
    COMPLETE = "complete"  # the leader reached the goal and settled there
    TIMEOUT = "timeout"  # T_end passed first


@dataclass(frozen=True, slots=True)
class LeaderMission:
    """The leader's view of the mission: started at `t_start`, over once complete or timed out."""

    t_start: float
    t_end_s: float  # mission length limit (swarm.t_end_s)
    goal: tuple[float, ...]  # dim values, scenario frame
    tolerance_m: float
    settle_s: float = GOAL_SETTLE_S
    state: MissionState = MissionState.PENDING
    at_goal_since: float | None = None
    t_over: float | None = None

    @property
    def over(self) -> bool:
        return self.state in (MissionState.COMPLETE, MissionState.TIMEOUT)

    def update(self, t: float, p0: ArrayLike, plan_final: bool, plan_t_end: float) -> LeaderMission:
        """Advance with the leader's position p0 (dim,) and whether its active plan is the last."""
        if self.over:
            return self
        if t < self.t_start:
            return self
        if t - self.t_start >= self.t_end_s:
            return replace(self, state=MissionState.TIMEOUT, t_over=t)
        p = np.asarray(p0, dtype=np.float64)[: len(self.goal)]
        near = bool(np.linalg.norm(p - np.asarray(self.goal)) <= self.tolerance_m)
        arrived = plan_final and t >= plan_t_end and near
        since = (self.at_goal_since if self.at_goal_since is not None else t) if arrived else None
        if since is not None and t - since >= self.settle_s:
            return replace(self, state=MissionState.COMPLETE, at_goal_since=since, t_over=t)
        return replace(self, state=MissionState.FLYING, at_goal_since=since)


# --- followers: freshness, leader information, estimator ---------------------------------------


def fresh_mask(now: float, stamps: ArrayLike, d_bar: float) -> NDArray[np.bool_]:
    """(N+1,) senders whose latest accepted message (sender stamp, s; NaN = none) is at most
    `d_bar` old at `now` (DESIGN.md section 3). Entry 0 = mu_i."""
    s = np.asarray(stamps, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.isfinite(s) & (now - s <= d_bar)


def estimator_tick(
    own: ArrayLike,
    dt: float,
    mask: ArrayLike,
    values: ArrayLike,
    gains: EstimatorGains,
    *,
    ages: ArrayLike | None = None,
    dim: int | None = None,
    plan_aware: bool = False,
) -> NDArray[np.float64]:
    """One follower's estimate after dt: kappa of (18) from the fresh values (N+1, n) (row 0 the
    leader's delayed signal, row j follower j's delayed estimate), then the exact step of (17).
    With no fresh input the estimate is held.

    ``plan_aware`` (params mode, ``estimator.plan_aware``; `sitl.batch` does the same): adopt a
    newer plan as soon as one is held and mix only values of the own plan
    (`companion.estimator.adopt_newest_plan`).

    ``ages`` (N+1,) s turns on the point-mode predictor (``estimator.predict``, `sitl.batch`
    does the same): each value is moved to the present with its carried derivatives
    (`companion.reference.propagate_point`) before it enters kappa, and the own estimate is moved
    over dt first; ``dim`` is then the point vector's dimension."""
    x = np.asarray(own, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    h = max(float(dt), 0.0)
    if plan_aware:
        m = np.asarray(mask, dtype=bool)
        adopted, kept = adopt_newest_plan(x[None], np.where(m, 0, -1)[None], v[None])
        x, mask = adopted[0], kept[0] >= 0
    if ages is not None:
        if dim is None:
            raise ValueError("estimator_tick: the predictor needs the point dimension dim")
        a = np.nan_to_num(np.asarray(ages, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        v = propagate_point(v, np.maximum(a, 0.0), dim)
        x = propagate_point(x, h, dim)
    kappa = consensus_target(x, mask, v)
    return step(x, kappa, h, gains)


def _hold_size(cfg: ScenarioConfig, d: float, t0: float) -> SizeTransition:
    f = cfg.formation
    if f.size_model == "filter":
        return FilterSizeTransition.hold(d, t0, f.tau_d_s)
    return PolynomialSizeTransition.hold(
        d, t0, transition_duration(f.d_min_m, f.d_nom_m, f.size_rate_mps)
    )


def initial_estimate(
    cfg: ScenarioConfig,
    layout: Layout,
    mode: EstimationMode,
    t_start: float,
    rng: np.random.Generator,
) -> NDArray[np.float64]:
    """A follower's estimate before it has heard anything: the leader at rest at its start with
    the nominal size (what the config says about t = t_start), its position part perturbed by
    `estimator.initial_error_m` in a random direction (Section 5: "the initial estimator states
    are also perturbed")."""
    dim = layout.dim
    start = np.asarray(cfg.swarm.start, dtype=np.float64)
    size = _hold_size(cfg, cfg.formation.d_nom_m, t_start)
    M, n = layout.segments, layout.degree
    T = cfg.planner.replan_period_s / M
    rest = PlanParams(0, t_start, np.full(M, T), np.broadcast_to(start, (M, n + 1, dim)), size)
    s = leader_signal(mode, rest.to_vector(), layout, t_start)
    direction = rng.normal(size=dim)
    direction /= max(float(np.linalg.norm(direction)), 1e-12)
    return shift_position(mode, s, layout, direction * cfg.estimator.initial_error_m)


# --- setpoints ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class Setpoint:
    """What to send the autopilot, scenario frame NED (None = not given); yaw rad from north."""

    pos: NDArray[np.float64] | None = None  # (3,), m
    vel: NDArray[np.float64] | None = None  # (3,), m/s
    acc: NDArray[np.float64] | None = None  # (3,), m/s^2
    yaw: float | None = 0.0

    def __post_init__(self) -> None:
        for name in ("pos", "vel", "acc"):
            v = getattr(self, name)
            if v is not None:
                a = frozen_array(v, (3,))
                if not np.all(np.isfinite(a)):
                    raise ValueError(f"Setpoint.{name}: expected finite values, got {a.tolist()}")
                object.__setattr__(self, name, a)
        if self.pos is None and self.vel is None and self.acc is None:
            raise ValueError("a setpoint needs a position, velocity or acceleration")


def lift(x: ArrayLike, z: float) -> NDArray[np.float64]:
    """A dim-D scenario vector as 3-D NED: planar vectors get z (e.g. -altitude_m, or 0 for a
    derivative); 3-D ones are returned as they are."""
    a = np.asarray(x, dtype=np.float64)
    if a.shape == (3,):
        return a.copy()
    if a.shape != (2,):
        raise ValueError(f"expected a 2- or 3-vector, got shape {a.shape}")
    return np.array([a[0], a[1], z])


@dataclass(frozen=True, slots=True)
class Tracking:
    """One vehicle's tracking law (Section 5): gain k, saturation v_max, setpoint kind."""

    gain: float
    max_speed_mps: float
    control: Literal["velocity", "feedforward"] = "velocity"
    leader: bool = False

    @classmethod
    def from_config(cls, cfg: ScenarioConfig, vehicle_id: int) -> Tracking:
        if vehicle_id == 0:
            lc = cfg.leader
            return cls(lc.gain, lc.max_speed_mps, lc.control, leader=True)
        fc = cfg.followers
        return cls(fc.gain, fc.max_speed_mps, fc.control, leader=False)


def _law_derivative(
    u: NDArray[np.float64], du: NDArray[np.float64], v_max: float
) -> NDArray[np.float64]:
    """d/dt sat(u, v_max) from u and du/dt: du inside the ball, its tangential part scaled by
    v_max/|u| on the boundary (where only the direction of u can change)."""
    n = float(np.linalg.norm(u))
    if n <= v_max or n == 0.0:
        return du
    unit = u / n
    return v_max * (du - float(unit @ du) * unit) / n


def tracking_setpoint(
    law: Tracking,
    p: ArrayLike,
    ref: ArrayLike,
    z_ref: float | None,
    repulsion: ArrayLike | None = None,
    velocity: ArrayLike | None = None,
) -> Setpoint:
    """The setpoint of one flying tick.

    ``p`` (3,) the vehicle's position; ``ref`` (R >= 3, dim) the reference it tracks and its
    derivatives (leader: p_r; follower: p_hat_r,i of eq. 21); ``z_ref`` the altitude of a planar
    scenario (None in 3-D); ``repulsion`` (dim,) the followers' v_rep.

    velocity: v = sat(k (ref - p) [+ v_rep], v_max), plus an altitude hold in planar scenarios.
    Given the vehicle's ``velocity`` (3,), the setpoint also carries dv/dt along the motion,
    d/dt sat(k (ref - p)) with d/dt (ref - p) = ref' - velocity, as acceleration feedforward:
    the autopilot's velocity loop then follows v(t) without its own lag, so the vehicle moves as
    the single integrator p' = v of Section 5 (v_rep is slow; its derivative is left out).
    feedforward: position ref, velocity ref' [+ v_rep], acceleration ref''."""
    pos = np.asarray(p, dtype=np.float64)
    r = np.asarray(ref, dtype=np.float64)
    dim = r.shape[1]
    z_flat = z_ref if z_ref is not None else 0.0
    if law.control == "feedforward":
        vel = r[1] if repulsion is None else r[1] + np.asarray(repulsion, dtype=np.float64)
        return Setpoint(pos=lift(r[0], z_flat), vel=lift(vel, 0.0), acc=lift(r[2], 0.0))
    k, v_max = law.gain, law.max_speed_mps
    if law.leader:
        v = leader_velocity(r[0], pos[:dim], k, v_max)
    else:
        v = follower_velocity(pos[:dim], r[0], k, v_max, repulsion)
    acc: NDArray[np.float64] | None = None
    vel_now = None if velocity is None else np.asarray(velocity, dtype=np.float64)
    if vel_now is not None and np.all(np.isfinite(vel_now)):
        u = k * (r[0] - pos[:dim])
        if repulsion is not None and not law.leader:
            u = u + np.asarray(repulsion, dtype=np.float64)
        a = _law_derivative(u, k * (r[1] - vel_now[:dim]), v_max)
        acc = saturate(a, MAX_FEEDFORWARD_MPS2)
    if dim == 3:
        return Setpoint(vel=v, acc=acc)
    e_z = z_flat - pos[2]
    vz = float(saturate([ALTITUDE_GAIN * e_z], MAX_CLIMB_MPS)[0])
    if acc is not None:
        az = (
            -ALTITUDE_GAIN * float(np.asarray(velocity)[2])
            if abs(ALTITUDE_GAIN * e_z) < MAX_CLIMB_MPS
            else 0.0
        )
        acc = np.array([acc[0], acc[1], az])
    return Setpoint(vel=np.array([v[0], v[1], vz]), acc=acc)


def hold_setpoint(point: ArrayLike, yaw: float | None = 0.0) -> Setpoint:
    """Hold at a position (3,) scenario frame: the last safe reference."""
    return Setpoint(pos=np.asarray(point, dtype=np.float64), yaw=yaw)
