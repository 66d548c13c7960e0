"""Lifecycle state machine, failsafe timers, start/end of the mission and setpoint choice."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.clock import ManualClock
from companion.config import load
from companion.estimator import EstimatorGains
from companion.lifecycle import (
    Failsafe,
    LeaderMission,
    MissionState,
    Phase,
    Setpoint,
    Supervisor,
    TickInputs,
    Tracking,
    align_start,
    choose_start_time,
    estimator_tick,
    fresh_mask,
    hold_setpoint,
    initial_estimate,
    lift,
    role_of,
    supervise,
    tracking_setpoint,
)
from companion.params import Layout, reference_derivatives
from companion.reference import reference_from_point

PAPER = Path(__file__).resolve().parents[2] / "configs" / "paper.toml"
FS = Failsafe(stale_s=1.0, hold_max_s=5.0, resume=True)


def test_roles() -> None:
    assert role_of(0) == "leader"
    assert role_of(3) == "follower"
    with pytest.raises(ValueError):
        role_of(-1)


def test_failsafe_from_config_and_validation() -> None:
    cfg = load(PAPER)
    fs = Failsafe.from_config(cfg)
    assert (fs.stale_s, fs.hold_max_s, fs.resume) == (
        cfg.followers.stale_s,
        cfg.followers.hold_max_s,
        cfg.followers.resume,
    )
    with pytest.raises(ValueError, match="stale_s"):
        Failsafe(stale_s=0.0)
    with pytest.raises(ValueError, match="hold_max_s"):
        Failsafe(hold_max_s=math.inf)


def test_wait_start_until_the_start_time() -> None:
    clock = ManualClock(100.0)
    s = Supervisor(Phase.WAIT_START, clock.now())
    s = supervise(s, TickInputs(clock.now(), start_time=None), FS)
    assert s.phase is Phase.WAIT_START
    s = supervise(s, TickInputs(clock.now(), start_time=102.0), FS)
    assert s.phase is Phase.WAIT_START
    clock.advance(2.0)
    s = supervise(s, TickInputs(clock.now(), start_time=102.0), FS)
    assert s.phase is Phase.FLYING and s.since == 102.0


def test_a_follower_that_misses_the_start_does_not_join() -> None:
    s = Supervisor(Phase.WAIT_START, 200.0)
    late = supervise(s, TickInputs(200.0, start_time=200.0 - FS.stale_s - 0.01), FS)
    assert late.phase is Phase.LANDING and "missed" in late.reason
    on_time = supervise(s, TickInputs(200.0, start_time=200.0 - FS.stale_s + 0.01), FS)
    assert on_time.phase is Phase.FLYING


def test_wait_start_times_out_into_landing() -> None:
    fs = Failsafe(start_timeout_s=10.0)
    clock = ManualClock(0.0)
    s = Supervisor(Phase.WAIT_START, 0.0)
    clock.advance(9.99)
    assert supervise(s, TickInputs(clock.now()), fs).phase is Phase.WAIT_START
    clock.advance(0.01)
    s = supervise(s, TickInputs(clock.now()), fs)
    assert s.phase is Phase.LANDING and "no start time" in s.reason


def _fly(ages: list[float], fs: Failsafe, dt: float = 0.05) -> list[Supervisor]:
    """Run the machine from FLYING at t = 0 with one info age per tick."""
    clock = ManualClock(0.0)
    s = Supervisor(Phase.FLYING, 0.0)
    out = []
    for age in ages:
        s = supervise(s, TickInputs(clock.now(), info_age_s=age), fs)
        out.append(s)
        clock.advance(dt)
    return out


def test_stale_information_holds_then_lands_after_hold_max() -> None:
    dt = 0.05
    ages = [k * dt for k in range(200)]  # leader information stops at t = 0
    states = _fly(ages, FS, dt)
    phases = [s.phase for s in states]
    first_hold = phases.index(Phase.HOLD)
    # Hold on the first tick whose information is older than T_stale (1.0 s).
    assert ages[first_hold] > FS.stale_s >= ages[first_hold - 1]
    first_land = phases.index(Phase.LANDING)
    held = states[first_land].since - states[first_hold].since
    # Landing on the first tick at or after T_hold_max (the clock sums 0.05 s steps in floats).
    assert FS.hold_max_s <= held <= FS.hold_max_s + dt + 1e-9
    assert all(p is Phase.HOLD for p in phases[first_hold:first_land])
    assert all(p is Phase.LANDING for p in phases[first_land:])


def test_fresh_information_resumes_only_when_configured() -> None:
    ages = [0.0] * 5 + [1.5] * 10 + [0.02] * 5
    resumed = [s.phase for s in _fly(ages, FS)]
    assert resumed[4] is Phase.FLYING and resumed[5] is Phase.HOLD
    assert resumed[-1] is Phase.FLYING
    stuck = [s.phase for s in _fly(ages, Failsafe(resume=False))]
    assert stuck[-1] is Phase.HOLD


def test_mission_over_lands_from_flight_and_from_hold() -> None:
    for phase in (Phase.FLYING, Phase.HOLD):
        s = supervise(Supervisor(phase, 0.0), TickInputs(1.0, mission_over=True), FS)
        assert s.phase is Phase.LANDING and s.since == 1.0


def test_heartbeat_lost_fails_and_stop_request_lands() -> None:
    for phase in (Phase.OFFBOARD, Phase.WAIT_START, Phase.FLYING, Phase.HOLD):
        lost = supervise(Supervisor(phase, 0.0), TickInputs(5.0, heartbeat_age_s=3.5), FS)
        assert lost.phase is Phase.FAILED and "heartbeat" in lost.reason
        stop = supervise(Supervisor(phase, 0.0), TickInputs(5.0, stop_requested=True), FS)
        assert stop.phase is Phase.LANDING and stop.reason == "stop requested"


def test_landing_ends_on_the_ground_and_terminal_states_stay() -> None:
    s = Supervisor(Phase.LANDING, 0.0)
    assert supervise(s, TickInputs(1.0, landed=False), FS) is s
    landed = supervise(s, TickInputs(2.0, landed=True), FS)
    assert landed.phase is Phase.LANDED and landed.terminal
    again = supervise(landed, TickInputs(3.0, heartbeat_age_s=100.0, stop_requested=True), FS)
    assert again is landed
    # Pre-flight phases are the shell's: supervise leaves them alone.
    pre = Supervisor(Phase.ARMING, 0.0)
    assert supervise(pre, TickInputs(1.0, stop_requested=True), FS) is pre


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.0, 3.0), min_size=1, max_size=300), st.booleans())
def test_never_flies_on_stale_information(ages: list[float], resume: bool) -> None:
    fs = Failsafe(stale_s=1.0, hold_max_s=2.0, resume=resume)
    dt = 0.05
    hold_started: float | None = None
    for k, (age, s) in enumerate(zip(ages, _fly(ages, fs, dt), strict=True)):
        t = k * dt
        if s.phase is Phase.FLYING:
            assert age <= fs.stale_s
        if s.phase is Phase.HOLD:
            hold_started = s.since if hold_started is None else hold_started
            # Never held longer than T_hold_max.
            assert t - s.since < fs.hold_max_s + 1e-9
        assert s.phase in (Phase.FLYING, Phase.HOLD, Phase.LANDING)


def test_start_time_waits_for_every_follower_or_the_timeout() -> None:
    clock = ManualClock(50.0)
    since = clock.now()
    assert choose_start_time(clock.now(), {1, 2}, 3, since, ready_timeout_s=30.0) is None
    clock.advance(1.0)
    t = choose_start_time(clock.now(), {1, 2, 3}, 3, since, ready_timeout_s=30.0, lead_s=2.0)
    assert t == pytest.approx(53.0)
    clock.advance(30.0)
    late = choose_start_time(clock.now(), {2}, 3, since, ready_timeout_s=30.0, lead_s=2.0)
    assert late == pytest.approx(clock.now() + 2.0)


def test_start_aligned_with_the_topology_cycle() -> None:
    assert align_start(100.0, None, 3.6) == 100.0
    assert align_start(100.0, 90.0, None) == 100.0
    assert align_start(100.0, 90.0, 3.6) == pytest.approx(90.0 + 3 * 3.6)  # 100.8
    assert align_start(100.0, 90.0, 5.0) == pytest.approx(100.0)
    assert align_start(90.0 + 7.2, 90.0, 3.6) == pytest.approx(97.2)  # already on a cycle start
    assert align_start(80.0, 90.0, 3.6) == pytest.approx(82.8)  # epochs after t work too


def test_leader_mission_settles_at_the_goal_before_completing() -> None:
    m = LeaderMission(t_start=10.0, t_end_s=70.0, goal=(13.0, 0.0), tolerance_m=0.1, settle_s=1.0)
    m = m.update(9.0, [0.0, 0.0], False, 30.0)
    assert m.state is MissionState.PENDING
    m = m.update(12.0, [5.0, 0.0], False, 30.0)
    assert m.state is MissionState.FLYING and not m.over
    # At the goal but the final plan has not ended: not yet.
    m = m.update(29.0, [13.0, 0.05], True, 30.0)
    assert m.at_goal_since is None
    m = m.update(30.0, [13.0, 0.05], True, 30.0)
    assert m.at_goal_since == 30.0
    m = m.update(30.5, [13.2, 0.0], True, 30.0)  # drifted out: the settle timer restarts
    assert m.at_goal_since is None
    m = m.update(31.0, [13.0, 0.0], True, 30.0)
    m = m.update(31.9, [13.0, 0.0], True, 30.0)
    assert not m.over
    m = m.update(32.0, [13.0, 0.0], True, 30.0)
    assert m.state is MissionState.COMPLETE and m.t_over == 32.0
    assert m.update(40.0, [0.0, 0.0], True, 30.0) is m


def test_leader_mission_times_out() -> None:
    m = LeaderMission(t_start=0.0, t_end_s=5.0, goal=(1.0, 0.0), tolerance_m=0.1)
    m = m.update(4.9, [0.0, 0.0], False, 10.0)
    assert m.state is MissionState.FLYING
    m = m.update(5.0, [0.0, 0.0], False, 10.0)
    assert m.state is MissionState.TIMEOUT and m.over


def test_fresh_mask() -> None:
    stamps = [9.95, np.nan, 9.85, 9.9, 10.0]
    mask = fresh_mask(10.0, stamps, 0.1)
    np.testing.assert_array_equal(mask, [True, False, False, True, True])
    assert not fresh_mask(10.0, [np.inf, -np.inf], 1.0).any()


def test_estimator_tick_closed_form_and_hold() -> None:
    gains = EstimatorGains("linear", 2.0, 1.0)
    own = np.array([1.0, -1.0])
    values = np.array([[3.0, 1.0], [0.0, 0.0], [-1.0, 5.0]])
    # Only the leader fresh: kappa = the leader's value, r decays as e^{-k dt}.
    out = estimator_tick(own, 0.1, [True, False, False], values, gains)
    np.testing.assert_allclose(out, values[0] + (own - values[0]) * math.exp(-0.2), rtol=1e-14)
    # Leader and follower 2: kappa is their average (eq. 6 with unit weights).
    both = estimator_tick(own, 0.1, [True, False, True], values, gains)
    kappa = 0.5 * (values[0] + values[2])
    np.testing.assert_allclose(both, kappa + (own - kappa) * math.exp(-0.2), rtol=1e-14)
    # Nobody fresh: the estimate is held.
    np.testing.assert_array_equal(estimator_tick(own, 0.1, [False] * 3, values, gains), own)


@pytest.mark.parametrize("mode", ["point", "params"])
def test_initial_estimate_is_the_leader_at_rest_perturbed(mode: str) -> None:
    cfg = load(PAPER)
    layout = Layout(cfg.planner.segments, cfg.planner.degree, 2, cfg.formation.size_model)
    t0 = 1.7e9
    s = initial_estimate(cfg, layout, mode, t0, np.random.default_rng(3))  # type: ignore[arg-type]
    if mode == "point":
        p, d = reference_from_point(s, 2)
    else:
        p, d = reference_derivatives(s, layout, t0 + 0.5)
    offset = p[0] - np.asarray(cfg.swarm.start)
    assert np.linalg.norm(offset) == pytest.approx(cfg.estimator.initial_error_m, rel=1e-9)
    np.testing.assert_allclose(p[1:], 0.0, atol=1e-9)
    assert d[0] == pytest.approx(cfg.formation.d_nom_m)
    np.testing.assert_allclose(d[1:], 0.0, atol=1e-12)
    again = initial_estimate(cfg, layout, mode, t0, np.random.default_rng(3))  # type: ignore[arg-type]
    np.testing.assert_array_equal(s, again)


def test_velocity_setpoints_follow_the_section5_laws() -> None:
    leader = Tracking(1.5, 0.9, "velocity", leader=True)
    ref = np.zeros((5, 2))
    ref[0] = [0.2, 0.0]
    sp = tracking_setpoint(leader, [0.0, 0.0, -2.0], ref, z_ref=-2.0)
    assert sp.pos is None and sp.acc is None and sp.vel is not None
    np.testing.assert_allclose(sp.vel, [0.3, 0.0, 0.0], atol=1e-15)  # k_L (p_r - p_0)
    ref[0] = [10.0, 0.0]
    far = tracking_setpoint(leader, [0.0, 0.0, -2.0], ref, z_ref=-2.0)
    assert far.vel is not None
    np.testing.assert_allclose(far.vel[:2], [0.9, 0.0])  # saturated at v_max,L
    # Below the flight level (z = -1.5 is 1.5 m up; -2.0 is higher): climb, i.e. v_z < 0 in NED.
    low = tracking_setpoint(leader, [10.0, 0.0, -1.5], ref, z_ref=-2.0)
    assert low.vel is not None and low.vel[2] == pytest.approx(-0.5)
    follower = Tracking(2.0, 1.1, "velocity")
    ref[0] = [1.0, 0.1]
    f = tracking_setpoint(follower, [1.0, 0.0, -2.0], ref, -2.0, repulsion=[0.0, -0.05])
    assert f.vel is not None
    np.testing.assert_allclose(f.vel, [0.0, 2.0 * 0.1 - 0.05, 0.0], atol=1e-15)


def test_feedforward_and_3d_setpoints() -> None:
    law = Tracking(2.0, 1.1, "feedforward")
    ref = np.array([[1.0, 2.0], [0.3, -0.1], [0.01, 0.02], [0.0, 0.0], [0.0, 0.0]])
    sp = tracking_setpoint(law, [0.0, 0.0, -2.0], ref, z_ref=-2.0)
    assert sp.pos is not None and sp.vel is not None and sp.acc is not None
    np.testing.assert_allclose(sp.pos, [1.0, 2.0, -2.0])
    np.testing.assert_allclose(sp.vel, [0.3, -0.1, 0.0])
    np.testing.assert_allclose(sp.acc, [0.01, 0.02, 0.0])
    ref3 = np.zeros((5, 3))
    ref3[0] = [0.0, 0.0, -3.0]
    v3 = tracking_setpoint(Tracking(2.0, 1.1), [0.0, 0.0, -2.9], ref3, None)
    assert v3.vel is not None
    np.testing.assert_allclose(v3.vel, [0.0, 0.0, -0.2], atol=1e-12)


def test_setpoint_validation_and_helpers() -> None:
    with pytest.raises(ValueError, match="finite"):
        Setpoint(pos=[0.0, np.nan, 0.0])
    with pytest.raises(ValueError, match="needs"):
        Setpoint()
    h = hold_setpoint([1.0, 2.0, -2.0])
    assert h.vel is None and h.pos is not None and h.pos.flags.writeable is False
    np.testing.assert_array_equal(lift([1.0, 2.0], -2.0), [1.0, 2.0, -2.0])
    np.testing.assert_array_equal(lift([1.0, 2.0, 3.0], -2.0), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError):
        lift([1.0], 0.0)


def test_estimator_tick_predictor_removes_the_delay_lag() -> None:
    # A leader moving at constant velocity (point mode, dim 2): [p, v, a, d, d', d''].
    def point(t: float) -> np.ndarray:
        return np.array([1.0 + 0.5 * t, -0.2 * t, 0.5, -0.2, 0.0, 0.0, 0.8, 0.0, 0.0])

    gains = EstimatorGains("tanh", 3.0, 0.18)
    t, dt, age = 10.0, 0.05, 0.08
    values = np.zeros((3, 9))
    values[0] = point(t - age)
    mask = [True, False, False]
    ages = [age, np.nan, np.nan]
    out = estimator_tick(point(t - dt), dt, mask, values, gains, ages=ages, dim=2)
    np.testing.assert_allclose(out, point(t), atol=1e-12)
    # Without the predictor the estimate lags behind the moving leader.
    lag = estimator_tick(point(t - dt), dt, mask, values, gains)
    assert np.linalg.norm(lag[:2] - point(t)[:2]) > 0.02
    with pytest.raises(ValueError, match="dim"):
        estimator_tick(point(t), dt, mask, values, gains, ages=ages)


def _command_at(
    law: Tracking, h: float, r0: np.ndarray, r1: np.ndarray, p0: np.ndarray, v: np.ndarray
) -> Setpoint:
    """The velocity-law setpoint h seconds on, reference and vehicle moving at constant speed."""
    vz = 0.05
    ref = np.zeros((5, 2))
    ref[0], ref[1] = r0 + h * r1, r1
    pos = np.array([*(p0 + h * v), -2.0 + 0.1 + h * vz])
    return tracking_setpoint(law, pos, ref, -2.0, velocity=[*v, vz])


def test_velocity_law_acceleration_feedforward_is_its_time_derivative() -> None:
    law = Tracking(2.0, 1.1, "velocity")
    rng = np.random.default_rng(0)
    h = 1e-6
    for _ in range(20):
        # Inside and on the saturation ball: the feedforward is d/dt of the commanded velocity.
        r0, r1 = rng.normal(size=2), rng.normal(size=2) * 0.5
        p0, v = rng.normal(size=2) * 0.3, rng.normal(size=2) * 0.5
        sp = _command_at(law, 0.0, r0, r1, p0, v)
        plus, minus = _command_at(law, h, r0, r1, p0, v), _command_at(law, -h, r0, r1, p0, v)
        assert sp.acc is not None and plus.vel is not None and minus.vel is not None
        fd = (plus.vel - minus.vel) / (2 * h)
        np.testing.assert_allclose(sp.acc, np.clip(fd, -3, 3), atol=1e-5)
    # No usable velocity: no feedforward.
    ref = np.zeros((5, 2))
    assert tracking_setpoint(law, [0.0, 0.0, -2.0], ref, -2.0, velocity=[np.nan] * 3).acc is None


def test_estimator_tick_plan_aware_adopts_the_newer_plan() -> None:
    from companion.estimator import EstimatorGains
    from companion.lifecycle import estimator_tick

    gains = EstimatorGains("linear", 3.0)
    own = np.array([4.0, 0.0, 0.0])  # replan counter first
    values = np.array([[5.0, 1.0, 1.0], [4.0, -3.0, -3.0]])  # leader (plan 5), follower (plan 4)
    mask = np.array([True, True])
    out = estimator_tick(own, 0.05, mask, values, gains, plan_aware=True)
    np.testing.assert_allclose(out, values[0])  # adopted, and the plan-4 value did not mix in
    blended = estimator_tick(own, 0.05, mask, values, gains)
    assert blended[0] < 5.0  # the literal eq. (17) blends the two plans
