"""Batch simulation: the whole scenario in one process, lock-step on a simulated clock (Section 5).

Per tick of ``swarm.dt_s`` (the paper's sampling time Delta t):

1. the leader replans every ``planner.replan_period_s`` from its current reference state
   [p_r, p_r', p_r''] with `companion.planner.Planner` (eq. 12-16) and publishes s (a failed
   replan keeps the last plan; a plan ending at the global goal is kept to the end, the world
   being static);
2. every follower reconstructs p_hat_r, d_hat_r and its reference p_hat_r,i from its estimate
   (eq. 21, `companion.reference`);
3. trackers: v_0 = sat(k_L (p_r - p_0), v_max,L), v_i = sat(-k (p_i - p_hat_r,i) + v_rep, v_max,F)
   (`companion.tracker`); a follower that has heard nobody for ``followers.stale_s`` holds its
   position, and after ``followers.hold_max_s`` more it lands (stops; DESIGN.md section 5);
4. the network on the dt grid: the leader publishes its signal (s, or its reference point in
   ``point`` mode) and each follower its estimate; a (sender, receiver) link allowed by the
   topology mode at send time (`companion.topology.Schedule`) delivers after a delay of a uniform
   integer number of steps in [0, D], D = ceil(d_bar / dt) (Section 5), unless lost (Bernoulli
   ``loss``, optional Gilbert-Elliott ``burst_loss``). Receivers keep the newest message per
   sender (older arrivals are rejected as reordered, duplicates as duplicates) and count a sender
   as a neighbour while its message is at most D steps old (DESIGN.md: N_i(t) = fresh senders);
5. the estimators (17)-(18) advance by dt (`companion.estimator`);
6. the plant moves: single integrators p' = v (Section 5), or any `Plant` (the seam where the
   SITL quadrotor dynamics plug in).

`simulate(cfg, rng)` is the pure core: no I/O and no clocks other than the planner's own timing
statistics (ReplanRecord.total_ms), same seed -> same time series. `run_batch` is the shell: it
writes the run folder (`sitl.runlog.write_run`, metrics, figures) with a progress bar.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from companion.config import ScenarioConfig, spawn_positions
from companion.errors import ConfigError, PlanningError
from companion.estimator import (
    EstimatorGains,
    adopt_newest_plan,
    consensus_target_from_history,
    step,
)
from companion.formation import formation_directions
from companion.obstacles import obstacles_from_config
from companion.params import PlanParams
from companion.planner import Plan, Planner
from companion.reference import (
    leader_signal,
    point_propagator,
    point_vector,
    reconstruct,
    shift_position,
)
from companion.topology import Schedule
from companion.tracker import (
    RepulsionField,
    follower_velocity,
    leader_velocity,
    obstacle_repulsion,
)
from sitl.runlog import ReplanRecord, RunLog, RunRecorder

__all__ = [
    "EmulatedNetwork",
    "KinematicState",
    "Plant",
    "SingleIntegrator",
    "delay_steps",
    "random_rooted_modes",
    "run_batch",
    "run_batch_cli",
    "scaled_config",
    "simulate",
]

S = TypeVar("S")
Progress = Callable[[int, int], None]  # (ticks done, ticks total)


# --- the plant seam ------------------------------------------------------------------------


class Plant(Protocol[S]):
    """Vehicle motion for the batch simulator: V vehicles, scenario frame, dim coordinates.

    ``step`` receives each vehicle's velocity setpoint (what the Section 5 laws output and what a
    companion sends its autopilot as a velocity target) and returns the state dt later."""

    def initial(self, positions: NDArray[np.float64]) -> S: ...

    def positions(self, state: S) -> NDArray[np.float64]: ...

    def velocities(self, state: S) -> NDArray[np.float64]: ...

    def step(self, state: S, velocity_setpoints: NDArray[np.float64], dt: float) -> S: ...


@dataclass(frozen=True, slots=True, eq=False)
class KinematicState:
    positions: NDArray[np.float64]  # (V, dim), m
    velocities: NDArray[np.float64]  # (V, dim), m/s, applied over the last step


@dataclass(frozen=True, slots=True)
class SingleIntegrator:
    """p' = v with v the setpoint, exactly (Section 5's vehicles)."""

    def initial(self, positions: NDArray[np.float64]) -> KinematicState:
        p = np.array(positions, dtype=np.float64)
        return KinematicState(p, np.zeros_like(p))

    def positions(self, state: KinematicState) -> NDArray[np.float64]:
        return state.positions

    def velocities(self, state: KinematicState) -> NDArray[np.float64]:
        return state.velocities

    def step(
        self, state: KinematicState, velocity_setpoints: NDArray[np.float64], dt: float
    ) -> KinematicState:
        v = np.array(velocity_setpoints, dtype=np.float64)
        return KinematicState(state.positions + v * dt, v)


# --- the emulated network ------------------------------------------------------------------


def delay_steps(delay_max_s: float, dt: float) -> int:
    """D = ceil(d_bar / dt) (Section 5), robust to 0.1 / 0.05 = 2.0000000000000004."""
    return max(0, math.ceil(round(delay_max_s / dt, 9)))


@dataclass
class EmulatedNetwork:
    """Links between N+1 senders and N follower receivers on the simulation's tick grid.

    State: per receiver i and sender j the send tick of the newest accepted message (-1: none),
    arrivals pending for the next D ticks, and the Gilbert-Elliott state of each link. One
    `tick` per simulation step returns the ages (in ticks) of what each receiver holds.
    """

    n_followers: int
    depth: int  # D + 1: delays 0..D ticks
    loss: float = 0.0
    burst_loss: tuple[float, ...] | None = None  # [p_good_to_bad, p_bad_to_good, loss_g, loss_b]
    duplicate: float = 0.0
    fixed_delay: bool = False  # every message takes D ticks ("fixed" delay model)
    trace_steps: NDArray[np.int64] | None = None  # delays in ticks, used cyclically ("trace")
    counters: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = self.n_followers
        self.held = np.full((n, n + 1), -1, dtype=np.int64)
        self.pending = np.full((self.depth, n, n + 1), -1, dtype=np.int64)
        self.bad = np.zeros((n, n + 1), dtype=bool)
        self._trace_pos = 0
        self.counters = {"sent": 0, "delivered": 0, "dropped": 0, "rejected": {}}
        rows, cols = np.indices((n, n + 1))
        self._rows, self._cols = rows, cols

    def _reject(self, reason: str, count: int) -> None:
        if count:
            rej = self.counters["rejected"]
            rej[reason] = rej.get(reason, 0) + int(count)

    def _delays(self, shape: tuple[int, ...], rng: np.random.Generator) -> NDArray[np.int64]:
        if self.fixed_delay:
            return np.full(shape, self.depth - 1, dtype=np.int64)
        if self.trace_steps is not None:
            count = int(np.prod(shape))
            idx = (self._trace_pos + np.arange(count)) % len(self.trace_steps)
            self._trace_pos = (self._trace_pos + count) % len(self.trace_steps)
            return self.trace_steps[idx].reshape(shape)
        return rng.integers(0, self.depth, size=shape)

    def tick(
        self, k: int, allowed: NDArray[np.bool_], rng: np.random.Generator
    ) -> NDArray[np.int64]:
        """Send at tick k on the ``allowed`` links (N, N+1), deliver what arrives at k, and return
        the age in ticks of each receiver's newest message from each sender (-1: none fresh)."""
        delays = self._delays(allowed.shape, rng)
        send = allowed
        if self.loss > 0 or self.burst_loss is not None or self.trace_steps is not None:
            lost = rng.random(allowed.shape) < self.loss
            if self.burst_loss is not None:
                p_gb, p_bg, loss_g, loss_b = self.burst_loss
                u = rng.random(allowed.shape)
                self.bad = np.where(self.bad, u >= p_bg, u < p_gb)
                lost |= rng.random(allowed.shape) < np.where(self.bad, loss_b, loss_g)
            # Trace delays beyond d_bar would arrive stale: count them as dropped.
            lost |= delays >= self.depth
            send = allowed & ~lost
        c = self.counters
        n_allowed, n_sent = int(allowed.sum()), int(send.sum())
        c["sent"] += n_allowed
        c["dropped"] += n_allowed - n_sent
        c["delivered"] += n_sent
        if self.duplicate > 0:
            self._reject(
                "duplicate", int((send & (rng.random(allowed.shape) < self.duplicate)).sum())
            )
        slot = (k + delays[send]) % self.depth
        self.pending[slot, self._rows[send], self._cols[send]] = k
        here = self.pending[k % self.depth]
        arrived = here >= 0
        self._reject("reordered", int((arrived & (here < self.held)).sum()))
        np.maximum(self.held, here, out=self.held)
        here.fill(-1)
        age = k - self.held
        return np.where((self.held >= 0) & (age < self.depth), age, -1)


# --- the simulation core -------------------------------------------------------------------


def _schedule(cfg: ScenarioConfig) -> Schedule:
    # Random schedules are seeded from the scenario seed, so every process that builds the
    # schedule from the same config (router, companions, this simulator) sees the same one.
    return Schedule.from_config(cfg.network, cfg.n_followers, np.random.default_rng(cfg.swarm.seed))


def _network(cfg: ScenarioConfig, delay_trace_s: NDArray[np.float64] | None) -> EmulatedNetwork:
    net, dt = cfg.network, cfg.swarm.dt_s
    d = delay_steps(net.delay_max_s, dt)
    trace = None
    if net.delay_model == "trace":
        if delay_trace_s is None or len(delay_trace_s) == 0:
            raise ConfigError(
                "network.delay_trace: the trace delay model needs the trace's delays "
                "(run_batch reads the file)"
            )
        trace = np.ceil(np.round(np.asarray(delay_trace_s) / dt, 9)).astype(np.int64)
        trace = np.maximum(trace, 0)
    return EmulatedNetwork(
        cfg.n_followers,
        d + 1,
        net.loss,
        net.burst_loss,
        net.duplicate,
        fixed_delay=net.delay_model == "fixed",
        trace_steps=trace,
    )


@dataclass
class _Leader:
    """The leader's planning state: the active plan, its vector s and its reference table."""

    planner: Planner
    dt: float
    window: int  # ticks per reference table (one replan period)
    replan: int = 0
    final: bool = False
    plan: Plan = field(init=False)
    s: NDArray[np.float64] = field(init=False)
    table: _ReferenceTable = field(init=False)

    def adopt(self, plan: Plan) -> None:
        self.plan, self.s, self.final = plan, plan.params.to_vector(), plan.final
        self.table = _ReferenceTable(plan.params, self.dt, self.window)


class _ReferenceTable:
    """The true leader reference p_r^(0..2), d_r^(0..2) of one plan, evaluated for a window of
    ticks at once (vectorised over time; the same values as `reference_derivatives`)."""

    def __init__(self, params: PlanParams, dt: float, window: int) -> None:
        self.traj, self.size, self.dt, self.window = params.trajectory(), params.size, dt, window
        self.k0, self.p, self.d = 0, np.zeros((0, 3, 1)), np.zeros((0, 3))

    def at(self, k: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        j = k - self.k0
        if not 0 <= j < len(self.d):
            self.k0, j = k, 0
            times = (k + np.arange(self.window)) * self.dt
            self.p = np.stack([self.traj.eval(times, r) for r in range(3)], axis=1)
            self.d = np.stack([np.asarray(self.size.eval(times, r)) for r in range(3)], axis=1)
            self.p[times > self.traj.t_end, 1:] = 0.0  # past its end the plan holds its end point
        return self.p[j], self.d[j]


def _first_plan(planner: Planner, cfg: ScenarioConfig) -> Plan:
    dim = cfg.swarm.dim
    start = np.zeros((3, dim))
    start[0] = cfg.swarm.start
    return planner.plan(0.0, start, None, 0)


def simulate(
    cfg: ScenarioConfig,
    rng: np.random.Generator,
    *,
    planner: Planner | None = None,
    plant: Plant[Any] | None = None,
    progress: Progress | None = None,
    delay_trace_s: NDArray[np.float64] | None = None,
) -> RunLog:
    """Fly the scenario for ``swarm.t_end_s`` and return its `RunLog` (deterministic in rng).

    ``rng`` draws the estimators' initial errors and the network's delays and losses. A
    ``planner`` may be passed in to reuse its roadmap across runs (it is deterministic);
    ``plant`` defaults to `SingleIntegrator`. Raises `PlanningError` if even the first plan
    fails."""
    sw, est_cfg, fol, lead = cfg.swarm, cfg.estimator, cfg.followers, cfg.leader
    dt, dim, n = sw.dt_s, sw.dim, cfg.n_followers
    ticks = int(round(sw.t_end_s / dt))
    planner = planner if planner is not None else Planner(cfg)
    plant = plant if plant is not None else SingleIntegrator()
    layout = planner.layout
    mode = est_cfg.mode
    gains = EstimatorGains.from_config(est_cfg)
    c = formation_directions(cfg.formation.angles_deg, dim, cfg.formation.azimuth_deg)
    repulsion = RepulsionField.of(obstacles_from_config(cfg))
    schedule = _schedule(cfg)
    stack = schedule.receive_stack[:, 1:, :]  # (M, N, N+1): receivers are followers
    network = _network(cfg, delay_trace_s)
    modes = schedule.mode_indices_at(np.arange(ticks + 1) * dt)
    depth = network.depth
    replan_every = max(1, int(round(cfg.planner.replan_period_s / dt)))
    lead_ff = lead.control == "feedforward"
    fol_ff = fol.control == "feedforward"
    stale_ticks = int(math.ceil(fol.stale_s / dt))
    use_predictor = mode == "point" and est_cfg.predict
    # propagate_point is linear: one matrix per age, history[d] @ ahead_T[d] moves it (d+1) dt.
    ahead_T = np.stack([point_propagator((d + 1) * dt, dim).T for d in range(depth)])
    land_ticks = stale_ticks + int(math.ceil(fol.hold_max_s / dt))

    recorder = RunRecorder.for_config(cfg, capacity=ticks + 1)
    recorder.formation_start_s = 0.0
    first = _first_plan(planner, cfg)
    leader = _Leader(planner, dt, replan_every + 1)
    leader.adopt(first)
    recorder.add_replan(ReplanRecord.from_plan(0.0, first))

    # Initial estimates: the true signal with the position part moved by initial_error_m in a
    # random direction per follower (Section 5: "initial estimator states are also perturbed").
    sig0 = leader_signal(mode, leader.s, layout, 0.0)
    direction = rng.normal(size=(n, dim))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    est = shift_position(mode, np.tile(sig0, (n, 1)), layout, direction * est_cfg.initial_error_m)

    spawn = spawn_positions(cfg)[:, :dim]
    state = plant.initial(spawn)
    ring = np.zeros((depth, n + 1, sig0.size))  # ring[k % depth] = what was published at tick k
    silent = np.zeros(n, dtype=np.int64)  # ticks since each follower last heard anybody
    hold_at = np.full((n, dim), np.nan)
    landed = np.zeros(n, dtype=bool)
    prev_mode = -1
    vel3 = np.zeros((n + 1, 3))
    goal = np.asarray(sw.goal, dtype=np.float64)
    goal_logged = False
    for k in range(ticks + 1):
        t = k * dt
        if k and k % replan_every == 0:
            start = leader.table.at(k)[0]  # [p_r, p_r', p_r''] now: C2 across replans
            try:
                plan = planner.plan(t, start, leader.plan.params.size, leader.replan + 1)
            except PlanningError as exc:
                recorder.add_replan(ReplanRecord.failed(t, leader.replan + 1, str(exc), dim=dim))
                recorder.add_event(t, 0, "replan_failed", str(exc))
            else:
                leader.replan += 1
                leader.adopt(plan)
                recorder.add_replan(ReplanRecord.from_plan(t, plan))
        m = int(modes[k])
        if m != prev_mode:
            recorder.add_event(t, -1, "mode", f"topology mode {m + 1}")
            prev_mode = m

        p_true, d_true = leader.table.at(k)
        p_hat, d_hat, ref = reconstruct(mode, est, t, layout, c)
        pos = plant.positions(state)
        v0 = leader_velocity(
            p_true[0], pos[0], lead.gain, lead.max_speed_mps, p_true[1] if lead_ff else None
        )
        rep = obstacle_repulsion(pos[1:], repulsion, fol.repulsion_radius_m, fol.repulsion_gain)
        target = ref[:, 0]
        holding = silent >= stale_ticks
        if holding.any():
            # Failsafe: hold where the silence was noticed (the last reference flown safely).
            newly = holding & np.isnan(hold_at[:, 0])
            hold_at[newly] = pos[1:][newly]
            target = np.where(holding[:, None], hold_at, target)
        vi = follower_velocity(
            pos[1:], target, fol.gain, fol.max_speed_mps, rep, ref[:, 1] if fol_ff else None
        )
        vi[landed] = 0.0
        v = np.vstack([v0[None, :], vi])
        # Velocities go in as 3-D: RunRecorder fills a planar value's z with -altitude, which is
        # right for positions only.
        vel3[:, :dim] = v
        recorder.append(
            t, pos, vel3, p_true[0], float(d_true[0]), p_hat[:, 0], d_hat[:, 0], target, m
        )
        if not goal_logged and np.linalg.norm(pos[0] - goal) <= sw.goal_tolerance_m:
            recorder.add_event(
                t, 0, "goal_reached", f"within {sw.goal_tolerance_m:g} m of the goal"
            )
            goal_logged = True
        if progress is not None:
            progress(k, ticks)
        if k == ticks:
            break

        # Network: publish, send on the links the current mode allows, deliver.
        # The leader's signal: s itself, or its reference point (leader_signal, without
        # evaluating the plan twice).
        ring[k % depth, 0] = leader.s if mode == "params" else point_vector(p_true, d_true)
        ring[k % depth, 1:] = est
        ages = network.tick(k, stack[m], rng)
        history = ring[(k - np.arange(depth)) % depth]  # history[d] = published d ticks ago
        if use_predictor:
            # Move every value to t + dt (its age plus this step), and the own estimate too.
            history = history @ ahead_T
            est = est @ ahead_T[0]
        if mode == "params" and est_cfg.plan_aware:
            est, ages = adopt_newest_plan(est, ages, history)
        kappa = consensus_target_from_history(est, ages, history)
        est = step(est, kappa, dt, gains)

        heard = (ages >= 0).any(axis=1)
        if fol.resume:
            for i in np.flatnonzero(heard & holding & ~landed):
                recorder.add_event(t, int(i) + 1, "resume", "fresh data again")
                hold_at[i] = np.nan
            silent = np.where(heard, 0, silent + 1)
        else:
            # Without resume a follower in hold stays there (and lands after hold_max_s).
            silent = np.where(heard & ~holding, 0, silent + 1)
        for i in np.flatnonzero((silent == stale_ticks) & ~landed):
            recorder.add_event(
                t + dt, int(i) + 1, "failsafe_hold", f"no data for {fol.stale_s:g} s"
            )
        for i in np.flatnonzero((silent == land_ticks) & ~landed):
            recorder.add_event(t + dt, int(i) + 1, "land", f"held {fol.hold_max_s:g} s")
            landed[i] = True
        state = plant.step(state, v, dt)

    recorder.set_messages(network.counters)
    return recorder.build()


# --- scale scenarios ---------------------------------------------------------------------


def random_rooted_modes(
    n_followers: int, n_modes: int, rng: np.random.Generator, extra_edges: int | None = None
) -> list[dict[str, list[Any]]]:
    """Config tables of ``n_modes`` random topology modes, each containing a directed spanning
    tree rooted at one of its (one to three) followers with leader access, plus random extra
    edges: any schedule over them satisfies Assumption 1 with lambda -> 0."""
    n = n_followers
    extra = n // 4 if extra_edges is None else extra_edges
    modes = []
    for _ in range(n_modes):
        order = rng.permutation(np.arange(1, n + 1))
        # Each follower after the first hears a random earlier one: a tree rooted at order[0].
        parents = [int(order[rng.integers(k)]) for k in range(1, n)]
        edges = [[p, int(c)] for p, c in zip(parents, order[1:], strict=True)]
        pairs = rng.integers(1, n + 1, size=(extra, 2))
        edges += [[int(a), int(b)] for a, b in pairs if a != b]
        access = {int(order[0])} | {int(v) for v in rng.integers(1, n + 1, size=rng.integers(0, 3))}
        modes.append({"edges": edges, "leader_access": sorted(access)})
    return modes


def scaled_config(
    cfg: ScenarioConfig, n_followers: int, *, seed: int = 0, n_modes: int = 4
) -> ScenarioConfig:
    """The scenario of ``cfg`` flown by ``n_followers`` followers evenly spaced on the ring, with a
    random switching schedule (minimum dwell = the config's T_s) over random rooted modes."""
    from companion.config import with_overrides  # noqa: PLC0415

    rng = np.random.default_rng(seed)
    angles = [360.0 * i / n_followers for i in range(n_followers)]
    radius = min(cfg.swarm.vehicle_radius_m, 0.25 * math.pi * cfg.formation.d_min_m / n_followers)
    return with_overrides(
        cfg,
        swarm={"name": f"{cfg.swarm.name}-{n_followers}", "vehicle_radius_m": radius},
        formation={"angles_deg": angles},
        network={
            "modes": random_rooted_modes(n_followers, n_modes, rng),
            "schedule": "random",
            "min_dwell_s": cfg.network.switch_period_s,
        },
    )


# --- the shell -----------------------------------------------------------------------------


def _read_trace(cfg: ScenarioConfig, config_path: Path | None) -> NDArray[np.float64] | None:
    net = cfg.network
    if net.delay_model != "trace" or net.delay_trace is None:
        return None
    path = Path(net.delay_trace)
    if not path.is_absolute() and config_path is not None:
        path = Path(config_path).parent / path
    try:
        values = np.loadtxt(path, dtype=np.float64, ndmin=1)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"network.delay_trace: cannot read {path} ({exc})") from exc
    if values.size == 0 or not np.all(np.isfinite(values)) or (values < 0).any():
        raise ConfigError(f"network.delay_trace: expected finite delays >= 0 in {path}")
    return values


def run_batch(
    cfg: ScenarioConfig,
    *,
    config_path: Path | None = None,
    out_dir: Path | None = None,
    plots: bool = True,
    show_progress: bool = True,
) -> tuple[Path, dict[str, Any]]:
    """Simulate, then write the run folder; returns (run folder, metrics)."""
    from sitl.runlog import new_run_dir, write_run  # noqa: PLC0415 - shell-only imports

    trace = _read_trace(cfg, config_path)
    ticks = int(round(cfg.swarm.t_end_s / cfg.swarm.dt_s))
    bar: Any = None
    progress: Progress | None = None
    if show_progress:
        from tqdm import tqdm  # noqa: PLC0415

        # delay=1: the bar only appears for runs longer than a second.
        bar = tqdm(
            total=ticks,
            unit="tick",
            desc=f"batch {cfg.swarm.name}",
            delay=1.0,
            file=sys.stderr,
            leave=False,
        )
        stride = max(1, ticks // 200)

        def progress(k: int, total: int) -> None:
            if k % stride == 0 or k == total:
                bar.update(k - bar.n)  # update() honours delay=; refresh() would not

    try:
        log = simulate(
            cfg, np.random.default_rng(cfg.swarm.seed), progress=progress, delay_trace_s=trace
        )
    finally:
        if bar is not None:
            bar.close()
    run_dir = new_run_dir(cfg, out_dir)
    metrics = write_run(run_dir, log, cfg, config_path)
    if plots:
        from sitl.plots import plot_run  # noqa: PLC0415 - matplotlib only when drawing

        plot_run(run_dir)
    return run_dir, metrics


def run_batch_cli(
    cfg: ScenarioConfig, *, config_path: Path | None, out_dir: Path | None, plots: bool
) -> int:
    """`sitl batch CONFIG`: run, print the run folder and a one-line outcome; 0 on success."""
    run_dir, m = run_batch(cfg, config_path=config_path, out_dir=out_dir, plots=plots)
    print(run_dir)

    def fmt(key: str, spec: str = ".3f") -> str:
        v = m.get(key)
        return "n/a" if v is None else format(v, spec)

    print(
        f"goal {'reached' if m['reached_goal'] else 'NOT reached'} "
        f"(t = {fmt('time_to_goal_s', '.1f')} s), collisions {m['collisions']}, "
        f"corridor violations {m['corridor_violations']}, min clearance "
        f"{fmt('min_obstacle_clearance_m')} m, size [{fmt('formation_size_min_m')}, "
        f"{fmt('formation_size_max_m')}] m, "
        f"estimator error final {fmt('estimator_error_final_m')} m",
        file=sys.stderr,
    )
    return 0 if m.get("success") else 1
