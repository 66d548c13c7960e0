"""`sitl up`: the whole swarm on loopback — router, SITL fleet, one companion per vehicle.

`run_up` starts, as subprocesses in their own sessions (a Ctrl-C reaches only this launcher,
which then stops the others in order):

1. the network emulator ``sitl router`` (the Zenoh router, `sitl.router`), and waits until it
   listens;
2. the SITL fleet ``sitl serve`` (`sitl.serve`, PX4-like MAVLink endpoints), and waits until it
   serves (these two, the simulated world, run ahead of the companions in the scheduler when
   permitted: `WORLD_NICE`);
3. one ``companion run --vehicle i`` per vehicle (`companion.node`), vehicle i on
   ``udpin://127.0.0.1:<sitl.mavlink_base_port + i>`` and the router's endpoint.

Every process reads the same resolved scenario (``scenario.toml`` in the run folder, checked to
load back to the same config) and writes into the run folder: ``logs/<process>.log``,
``vehicles/vehicle-<i>.*`` (time series, events, replans, .tlog, summary), ``sitl/`` (ground
truth, SITL tlogs, events, stats) and ``router/router_stats.json``.

While the mission runs the launcher shows, on stderr, per vehicle: role, lifecycle state,
formation error ||p_i - (p_r + c_i d_r)||, estimator error ||p_hat_r,i - p_r||, messages in/out,
and a progress bar of the leader toward the goal. The companions land and exit at the end of
the mission (or on a failsafe); then the launcher stops the SITL and the router (SIGINT, then
SIGKILL after a timeout), merges the per-vehicle series with the ground truth into one
`sitl.runlog.RunLog` on the ``swarm.dt_s`` grid (t = 0 at the swarm start time), writes the run
folder with the same code as the batch run (`write_run`: metrics.json, report.md; `plot_run`:
Figures 2-7 and the GIF) and prints the metrics summary. Exit code 0 only if the leader reached
the goal with no collision and no corridor violation (metrics ``success``). Every wait has a
timeout.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import time
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from companion.config import ScenarioConfig, parse, to_table
from companion.errors import CompanionError, ConfigError, TransportError
from companion.formation import formation_directions
from companion.lifecycle import Phase
from companion.mavlink_url import default_vehicle_url
from companion.node import SERIES_COLUMNS, series_path
from companion.sched import check_slice
from companion.topology import Schedule
from sitl.runlog import ReplanRecord, RunLog, RunRecorder, new_run_dir, write_run

__all__ = ["PROCESS_NAMES", "read_series", "run_up", "to_toml"]

log = logging.getLogger(__name__)

PROCESS_NAMES = ("router", "sitl")
ROUTER_READY_S = 30.0  # every wait has a timeout (DESIGN.md section 5)
SITL_READY_S = 30.0
STARTUP_S = 180.0  # connect + arm + take off + offboard for every vehicle
LANDING_S = 90.0  # after the mission: land, disarm, exit
STOP_GRACE_S = 20.0  # a process asked to stop gets this long before SIGKILL
COMPANION_STOP_S = 75.0  # companions land before they exit on SIGINT
POLL_S = 0.25
# The simulated world (vehicles and network) must keep real time even when the software under
# test saturates the CPU (25 companions on two cores): behind it, every vehicle lags its reference,
# heartbeats time out and the injected delays grow. So the SITL and the router run ahead of the
# companions in the scheduler, when we may (root: a negative nice value), and an overloaded
# machine shows up where it belongs, in the companions' timing.
# The companions stay at normal priority here, though `companion run --rt-priority` exists: under
# SCHED_FIFO the 24-follower benchmark missed 1.3 % of its deadlines instead of 4.7 % (medians),
# but the control loops then ran ahead of the world, and when the host lent the VM less CPU the
# SITL starved (heartbeats stopped for 3 s and every companion failed: 2 of 12 8-follower runs);
# with the world under SCHED_FIFO above them, the router once delivered seconds late.
WORLD_NICE = -10
PROGRESS_PERIOD_S = 1.0
MAX_GAP_S = 0.5  # a series gap longer than this is missing data (NaN), not interpolated
EDGE_S = 0.1  # a grid time this close to a series' first or last sample takes it (2 ticks at 20 Hz)

_COL = {name: k for k, name in enumerate(SERIES_COLUMNS)}
_PHASE_BY_CODE = {p.code: p for p in Phase}


# --- the resolved scenario as TOML ------------------------------------------------------------


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"TOML cannot hold {v!r} here")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string (JSON escapes are TOML escapes)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"no TOML form for {type(v).__name__}")


def to_toml(table: Mapping[str, Any]) -> str:
    """A config table (`companion.config.to_table`) as TOML: sections as tables, lists of tables
    (obstacles) as arrays of tables, anything nested deeper inline."""
    lines: list[str] = []
    for name, value in table.items():
        if isinstance(value, Mapping):
            lines.append(f"[{name}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in value.items())
            lines.append("")
        elif isinstance(value, list) and value and all(isinstance(x, Mapping) for x in value):
            for item in value:
                lines.append(f"[[{name}]]")
                lines.extend(f"{k} = {_toml_value(v)}" for k, v in item.items())
                lines.append("")
        else:
            lines.insert(0, f"{name} = {_toml_value(value)}")
    return "\n".join(lines)


def write_scenario(cfg: ScenarioConfig, path: Path) -> Path:
    """Write the resolved scenario every process reads; refuse if it would not load back equal."""
    text = "# The resolved scenario of this run (written by sitl up).\n" + to_toml(to_table(cfg))
    again = parse(tomllib.loads(text))
    if again != cfg:
        raise ConfigError(f"{path}: the resolved scenario does not load back to the same config")
    path.write_text(text, encoding="utf-8")
    return path


# --- ports -------------------------------------------------------------------------------------


def _endpoint_host_port(endpoint: str) -> tuple[str, int]:
    proto, _, rest = endpoint.partition("/")
    host, _, port = rest.rpartition(":")
    if proto != "tcp" or not host or not port.isdigit():
        raise ConfigError(
            f"network.router_endpoint: sitl up needs a tcp/<host>:<port> endpoint, got {endpoint!r}"
        )
    return host, int(port)


def _check_free(kind: int, host: str, port: int, what: str) -> None:
    with socket.socket(socket.AF_INET, kind) as s:
        if kind == socket.SOCK_STREAM:
            # As servers do: a port in TIME_WAIT after the previous run is free to listen on.
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            raise ConfigError(f"{what}: port {port} on {host} is in use ({exc.strerror})") from None


def check_ports(cfg: ScenarioConfig) -> None:
    """Fail early, with the key to change, when a port `sitl up` needs is taken."""
    host, port = _endpoint_host_port(cfg.network.router_endpoint)
    _check_free(socket.SOCK_STREAM, host, port, "network.router_endpoint")
    s = cfg.sitl
    for i in range(cfg.n_followers + 1):
        _check_free(
            socket.SOCK_DGRAM, "127.0.0.1", s.mavlink_base_port + i, "sitl.mavlink_base_port"
        )
        if s.mavlink_bind_base_port:
            _check_free(
                socket.SOCK_DGRAM, "127.0.0.1", s.mavlink_bind_base_port + i,
                "sitl.mavlink_bind_base_port",
            )  # fmt: skip


def _tcp_open(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex((host, port)) == 0


# --- processes ---------------------------------------------------------------------------------


@dataclass
class Proc:
    """One child process and its log file."""

    name: str
    argv: list[str]
    log_path: Path
    popen: subprocess.Popen[bytes] | None = None
    log_file: IO[bytes] | None = None
    exit_code: int | None = None
    stopped: bool = False  # we asked it to stop

    def start(self, env: Mapping[str, str]) -> None:
        self.log_file = self.log_path.open("ab")
        self.popen = subprocess.Popen(
            self.argv,
            stdin=subprocess.DEVNULL,
            stdout=self.log_file,
            stderr=subprocess.STDOUT,
            env=dict(env),
            start_new_session=True,  # Ctrl-C reaches the launcher only; it stops us in order
        )

    def poll(self) -> int | None:
        if self.popen is None:
            return self.exit_code
        if self.exit_code is None:
            self.exit_code = self.popen.poll()
        return self.exit_code

    @property
    def alive(self) -> bool:
        return self.popen is not None and self.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive:
            assert self.popen is not None
            with contextlib.suppress(ProcessLookupError):
                self.popen.send_signal(sig)

    def wait(self, timeout: float) -> int | None:
        if self.popen is None:
            return self.exit_code
        try:
            self.exit_code = self.popen.wait(timeout=max(timeout, 0.0))
        except subprocess.TimeoutExpired:
            return None
        return self.exit_code

    def stop(self, timeout: float = STOP_GRACE_S) -> int | None:
        """SIGINT, then SIGKILL after `timeout`; returns the exit code."""
        if self.alive:
            self.stopped = True
            self.signal(signal.SIGINT)
            if self.wait(timeout) is None:
                log.warning("%s did not stop within %.0f s: killing it", self.name, timeout)
                self.signal(signal.SIGKILL)
                self.wait(5.0)
        self.close()
        return self.exit_code

    def close(self) -> None:
        if self.log_file is not None:
            self.log_file.close()
            self.log_file = None

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""

    def last_lines(self, n: int = 5) -> str:
        lines = [ln for ln in self.log_text().splitlines() if ln.strip()]
        return "\n".join("    " + ln for ln in lines[-n:])


def _renice(proc: Proc, nice: int) -> None:
    """Best effort: the process's scheduling priority (its main thread, and the threads it starts
    later inherit it); without the privilege it keeps the normal one."""
    if proc.popen is None:
        return
    pid = proc.popen.pid
    try:
        os.setpriority(os.PRIO_PROCESS, pid, nice)
    except OSError as exc:  # PermissionError for a user without CAP_SYS_NICE
        log.info("%s keeps its normal scheduling priority (%s)", proc.name, exc.strerror or exc)
        return
    # With autogroups (kernel.sched_autogroup_enabled) the CPU is shared between sessions first,
    # and every process here has a session of its own: the session's nice value is what counts.
    group = Path(f"/proc/{pid}/autogroup")
    if group.exists():
        try:
            group.write_text(f"{nice}\n", encoding="ascii")
        except OSError as exc:
            log.info("%s keeps its session's priority (%s)", proc.name, exc.strerror or exc)


def _wait_ready(proc: Proc, ready: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if ready():
            return
        if not proc.alive:
            raise CompanionError(
                f"{proc.name} exited ({proc.exit_code}) before {what}; its log "
                f"{proc.log_path} ends with:\n{proc.last_lines()}"
            )
        time.sleep(0.1)
    raise CompanionError(f"{proc.name}: not {what} after {timeout_s:g} s (see {proc.log_path})")


@dataclass
class Swarm:
    """The processes of one `sitl up` run."""

    cfg: ScenarioConfig
    run_dir: Path
    scenario: Path
    backend: str
    mavsdk_vehicles: frozenset[int]
    log_level: str = "INFO"
    slice_ms: float = 0.0  # the companions' --slice-ms (0: the kernel's slices)
    router: Proc | None = None
    sitl: Proc | None = None
    companions: list[Proc] = field(default_factory=list)

    def _python(self, module: str, *args: str) -> list[str]:
        return [sys.executable, "-m", module, "--log-level", self.log_level, *args]

    def _env(self) -> dict[str, str]:
        env = dict(os.environ)
        env["PYTHONUNBUFFERED"] = "1"
        env["MAVLINK20"] = "1"
        # One BLAS thread per process: 5-25 processes share two cores.
        for key in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env.setdefault(key, "1")
        return env

    def start_router(self) -> None:
        logs = self.run_dir / "logs"
        self.router = Proc(
            "router",
            self._python(
                "sitl.cli", "router", str(self.scenario), "--out", str(self.run_dir / "router")
            ),
            logs / "router.log",
        )
        self.router.start(self._env())
        _renice(self.router, WORLD_NICE)
        host, port = _endpoint_host_port(self.cfg.network.router_endpoint)
        _wait_ready(self.router, lambda: _tcp_open(host, port), ROUTER_READY_S, "listening")

    def start_sitl(self) -> None:
        logs = self.run_dir / "logs"
        self.sitl = Proc(
            "sitl",
            self._python(
                "sitl.cli", "serve", str(self.scenario), "--out", str(self.run_dir / "sitl")
            ),
            logs / "sitl.log",
        )
        self.sitl.start(self._env())
        sitl = self.sitl
        _renice(sitl, WORLD_NICE)
        _wait_ready(sitl, lambda: "sitl serve:" in sitl.log_text(), SITL_READY_S, "serving")

    def start_companions(self) -> None:
        logs = self.run_dir / "logs"
        base = self.cfg.sitl.mavlink_base_port
        for i in range(self.cfg.n_followers + 1):
            backend = "mavsdk" if i in self.mavsdk_vehicles else self.backend
            url = default_vehicle_url(base, i).replace("0.0.0.0", "127.0.0.1")
            proc = Proc(
                f"companion-{i}",
                self._python(
                    "companion.cli", "run", str(self.scenario), "--vehicle", str(i),
                    "--mavlink", url, "--zenoh", self.cfg.network.router_endpoint,
                    "--backend", backend, "--out", str(self.run_dir / "vehicles"),
                    *(("--slice-ms", f"{self.slice_ms:g}") if self.slice_ms else ()),
                ),
                logs / f"companion-{i}.log",
            )  # fmt: skip
            proc.start(self._env())
            self.companions.append(proc)

    @property
    def all(self) -> list[Proc]:
        return [p for p in (self.router, self.sitl, *self.companions) if p is not None]

    def stop_companions(self, timeout: float = COMPANION_STOP_S) -> None:
        """SIGINT to every companion (each lands and exits), SIGKILL the ones that hang."""
        for p in self.companions:
            if p.alive:
                p.stopped = True
                p.signal(signal.SIGINT)
        deadline = time.monotonic() + timeout
        for p in self.companions:
            p.wait(deadline - time.monotonic())
        for p in self.companions:
            p.stop(5.0)

    def stop_all(self) -> None:
        self.stop_companions()
        for p in (self.sitl, self.router):
            if p is not None:
                p.stop()


# --- live progress -----------------------------------------------------------------------------


def read_series(path: Path) -> NDArray[np.float64]:
    """A companion's time series (rows of `companion.node.SERIES_COLUMNS`); a partial last row
    (a process killed mid-write) is dropped. Empty (0, columns) when the file is missing."""
    ncol = len(SERIES_COLUMNS)
    try:
        raw = path.read_bytes()
    except OSError:
        return np.zeros((0, ncol))
    rows = len(raw) // (8 * ncol)
    return np.frombuffer(raw[: rows * 8 * ncol], dtype="<f8").reshape(rows, ncol).copy()


def _last_row(path: Path) -> NDArray[np.float64] | None:
    ncol = len(SERIES_COLUMNS)
    size_row = 8 * ncol
    try:
        with path.open("rb") as fh:
            fh.seek(0, os.SEEK_END)
            size = fh.tell() // size_row * size_row
            if size == 0:
                return None
            fh.seek(size - size_row)
            return np.frombuffer(fh.read(size_row), dtype="<f8").copy()
    except OSError:
        return None


class Progress:
    """The live view on stderr: one line per vehicle and a bar to the goal."""

    def __init__(self, cfg: ScenarioConfig, run_dir: Path, stream: Any = None) -> None:
        self.cfg = cfg
        self.vehicles_dir = run_dir / "vehicles"
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.c = formation_directions(
            cfg.formation.angles_deg, cfg.swarm.dim, cfg.formation.azimuth_deg
        )
        self.start = np.asarray(cfg.swarm.start, dtype=np.float64)
        self.goal = np.asarray(cfg.swarm.goal, dtype=np.float64)
        self._drawn = 0
        self._last = -math.inf
        self._last_plain = -math.inf

    def rows(self, statuses: Mapping[int, Any], procs: Sequence[Proc]) -> tuple[list[str], float]:
        dim = self.cfg.swarm.dim
        last = [_last_row(series_path(self.vehicles_dir, i, "f64")) for i in range(len(procs))]
        lead = last[0] if last else None
        p_r = lead[_COL["rx"] : _COL["rz"] + 1][:dim] if lead is not None else None
        d_r = lead[_COL["d"]] if lead is not None else math.nan
        lines = [f"{'id':>3} {'role':<8} {'state':<13} {'form.err':>8} {'est.err':>8} "
                 f"{'in':>6} {'out':>6}"]  # fmt: skip
        for i, proc in enumerate(procs):
            st = statuses.get(i)
            if st is not None:
                phase = _PHASE_BY_CODE.get(st.report.phase)
                state = phase.value if phase is not None else "?"
                msg_in, msg_out = st.report.accepted, st.report.sent
            else:
                state, msg_in, msg_out = "starting", 0, 0
            if not proc.alive and proc.popen is not None:
                state = f"exit {proc.exit_code}"
            ferr = eerr = math.nan
            row = last[i]
            if i > 0 and row is not None and p_r is not None:
                p = row[_COL["px"] : _COL["pz"] + 1][:dim]
                ferr = float(np.linalg.norm(p - (p_r + self.c[i - 1] * d_r)))
                eerr = float(np.linalg.norm(row[_COL["rx"] : _COL["rz"] + 1][:dim] - p_r))
            role = "leader" if i == 0 else "follower"
            lines.append(
                f"{i:>3} {role:<8} {state:<13} {_fmt(ferr):>8} {_fmt(eerr):>8} "
                f"{msg_in:>6} {msg_out:>6}"
            )
        frac = 0.0
        if lead is not None:
            total = float(np.linalg.norm(self.goal - self.start))
            here = lead[_COL["px"] : _COL["pz"] + 1][:dim]
            if total > 0 and np.all(np.isfinite(here)):
                frac = float(np.clip(1.0 - np.linalg.norm(self.goal - here) / total, 0.0, 1.0))
        return lines, frac

    def show(self, statuses: Mapping[int, Any], procs: Sequence[Proc], elapsed_s: float) -> None:
        now = time.monotonic()
        if now - self._last < PROGRESS_PERIOD_S:
            return
        self._last = now
        lines, frac = self.rows(statuses, procs)
        width = 30
        bar = "#" * int(round(frac * width)) + "." * (width - int(round(frac * width)))
        lines.append(f"goal [{bar}] {100 * frac:5.1f}%  t = {elapsed_s:6.1f} s")
        if self.tty:
            out = (f"\x1b[{self._drawn}F" if self._drawn else "") + "".join(
                f"\x1b[2K{ln}\n" for ln in lines
            )
            self._drawn = len(lines)
            self.stream.write(out)
        elif now - self._last_plain >= 10.0:  # logs and pipes: a block every 10 s
            self._last_plain = now
            self.stream.write("\n".join(lines) + "\n")
        self.stream.flush()


def _fmt(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{x:.3f}"


# --- collecting the run --------------------------------------------------------------------------


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    try:
        text = path.read_text(encoding="utf-8")
    except OSError:
        return out
    for line in text.splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by a killed process
        if isinstance(rec, dict):
            out.append(rec)
    return out


def resample(
    t_src: NDArray[np.float64], values: NDArray[np.float64], t: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Linear interpolation of samples (K,) or (K, m) at times t (T,); NaN where the source has
    no finite sample within MAX_GAP_S on both sides, or within EDGE_S on one side at the ends of
    the data (missing data is never invented)."""
    v = values.reshape(len(t_src), -1)
    out = np.full((len(t), v.shape[1]), np.nan)
    for j in range(v.shape[1]):
        ok = np.isfinite(v[:, j]) & np.isfinite(t_src)
        if ok.sum() < 1:
            continue
        ts, vs = t_src[ok], v[ok, j]
        order = np.argsort(ts, kind="stable")
        ts, vs = ts[order], vs[order]
        k = np.searchsorted(ts, t)
        before = np.where(k > 0, t - ts[np.maximum(k - 1, 0)], np.inf)
        after = np.where(k < len(ts), ts[np.minimum(k, len(ts) - 1)] - t, np.inf)
        # Inside the data: both neighbours close; at its ends: one within EDGE_S (the first
        # formation tick comes a few ms after t = 0), where np.interp holds the end value.
        edge = np.minimum(before, after) <= EDGE_S
        near = ((before <= MAX_GAP_S) & (after <= MAX_GAP_S)) | edge
        out[:, j] = np.where(near, np.interp(t, ts, vs), np.nan)
    return out.reshape((len(t), *values.shape[1:]))


def _truth(sitl_dir: Path, n_vehicles: int) -> list[dict[str, NDArray[Any]]] | None:
    """Ground truth per vehicle with a wall-clock column, else None (see `collect`)."""
    try:
        from sitl.serve import read_truth  # noqa: PLC0415
    except ImportError:
        return None
    out = []
    for i in range(n_vehicles):
        try:
            cols = read_truth(sitl_dir, i)
        except (OSError, IndexError, ValueError):
            return None
        wall = next((k for k in ("wall", "t_wall", "wall_s") if k in cols), None)
        if wall is None:
            return None
        cols["_wall"] = cols[wall]
        out.append(cols)
    return out


def collect(cfg: ScenarioConfig, run_dir: Path) -> RunLog:
    """Merge the per-vehicle series, ground truth, replans, events and counters into a RunLog.

    t = 0 is the swarm start time; samples every ``swarm.dt_s`` until the leader declared the
    mission over (or, without that, its last tick of formation flight). Executed positions and
    velocities are the SITL's ground truth when its files carry a wall-clock column; otherwise
    each companion's telemetry (LOCAL_POSITION_NED, identical to the truth in a noise-free SITL).
    Raises `CompanionError` when the swarm never started (nothing to measure)."""
    n = cfg.n_followers
    vdir = run_dir / "vehicles"
    series = [read_series(series_path(vdir, i, "f64")) for i in range(n + 1)]
    summaries = [_read_json(series_path(vdir, i, "json")) or {} for i in range(n + 1)]
    lead_sum = summaries[0]
    t0 = lead_sum.get("start_time")
    if not isinstance(t0, int | float):
        starts = [
            e
            for e in _read_jsonl(series_path(vdir, 0, "events.jsonl"))
            if e.get("kind") == "start_time"
        ]
        t0 = float(starts[0]["detail"]) if starts else None
    if t0 is None:
        raise CompanionError(
            f"the swarm never started (no start time from the leader); see {run_dir / 'logs'}"
        )
    t0 = float(t0)
    lead = series[0]
    mission = lead_sum.get("mission") or {}
    t_end = mission.get("t_over")
    if not isinstance(t_end, int | float):
        # No declared end (stopped, timed out, failed): up to the leader's last formation tick.
        flying = np.isin(lead[:, _COL["phase"]], [Phase.FLYING.code, Phase.HOLD.code])
        t_end = float(lead[flying, 0].max()) if flying.any() else t0
    dt = cfg.swarm.dt_s
    t = np.arange(0.0, max(float(t_end) - t0, 0.0) + 0.5 * dt, dt)
    t_abs = t0 + t

    def col(k: int, names: Sequence[str]) -> NDArray[np.float64]:
        s = series[k]
        if len(s) == 0:
            return np.full((len(t), len(names)), np.nan)
        return resample(s[:, 0], s[:, [_COL[c] for c in names]], t_abs)

    truth = _truth(run_dir / "sitl", n + 1)
    pos = np.full((len(t), n + 1, 3), np.nan)
    vel = np.full((len(t), n + 1, 3), np.nan)
    for i in range(n + 1):
        if truth is not None:
            c = truth[i]
            pos[:, i] = resample(c["_wall"], np.stack([c["x"], c["y"], c["z"]], 1), t_abs)
            vel[:, i] = resample(c["_wall"], np.stack([c["vx"], c["vy"], c["vz"]], 1), t_abs)
        else:
            pos[:, i] = col(i, ("px", "py", "pz"))
            vel[:, i] = col(i, ("vx", "vy", "vz"))
    p_r = col(0, ("rx", "ry", "rz"))
    d_r = col(0, ("d",))[:, 0]
    p_hat = np.stack([col(i, ("rx", "ry", "rz")) for i in range(1, n + 1)], axis=1)
    d_hat = np.stack([col(i, ("d",))[:, 0] for i in range(1, n + 1)], axis=1)
    ref_hat = np.stack([col(i, ("ix", "iy", "iz")) for i in range(1, n + 1)], axis=1)

    router = _read_json(run_dir / "router" / "router_stats.json") or {}
    epoch = router.get("epoch")
    mode = np.full(len(t), -1, dtype=np.int64)
    if isinstance(epoch, int | float):
        schedule = Schedule.from_config(cfg.network, n, np.random.default_rng(cfg.swarm.seed))
        mode = schedule.mode_indices_at(t_abs - float(epoch)).astype(np.int64)

    rec = RunRecorder.for_config(cfg, capacity=len(t) + 1)
    rec.formation_start_s = 0.0
    for k in range(len(t)):
        rec.append(
            float(t[k]), pos[k], vel[k], p_r[k], float(d_r[k]), p_hat[k], d_hat[k], ref_hat[k],
            int(mode[k]),
        )  # fmt: skip
    for r in _read_jsonl(series_path(vdir, 0, "replans.jsonl")):
        try:
            r = {**r, "t": float(r["t"]) - t0}
            rec.add_replan(ReplanRecord.from_json(r))
        except (KeyError, TypeError, ValueError) as exc:
            log.warning("skipping a replan record: %s", exc)
    for i in range(n + 1):
        for e in _read_jsonl(series_path(vdir, i, "events.jsonl")):
            with contextlib.suppress(KeyError, TypeError, ValueError):
                rec.add_event(
                    float(e["t"]) - t0, int(e["vehicle"]), str(e["kind"]), str(e.get("detail", ""))
                )
    if truth is not None and len(truth[0]["t"]):
        # SITL events carry simulation time: map it with the truth's wall-clock column.
        sim_to_wall = float(np.median(truth[0]["_wall"] - truth[0]["t"]))
        for e in _read_jsonl(run_dir / "sitl" / "events.jsonl"):
            if e.get("kind") in ("collision", "crash", "vehicle_contact", "failsafe_hold",
                                 "failsafe_action"):  # fmt: skip
                with contextlib.suppress(KeyError, TypeError, ValueError):
                    t_run = float(e["t"]) + sim_to_wall - t0
                    detail = str(e.get("detail", ""))
                    rec.add_event(t_run, int(e["vehicle"]), "sitl_" + str(e["kind"]), detail)
    rec.set_messages(_messages(summaries, router))
    rec.deadline_misses = int(
        sum(int((s.get("loop") or {}).get("deadline_misses", 0)) for s in summaries)
    )
    run = rec.build()
    run.events.sort(key=lambda e: e.t)
    return run


def _messages(summaries: Sequence[Mapping[str, Any]], router: Mapping[str, Any]) -> dict[str, Any]:
    """The run's message counters with the batch run's meaning (per directed link): sent = link
    messages the topology allowed (the router's offered minus those gated as inactive), dropped =
    lost on the way (the router's drops other than gating), delivered = accepted by the
    receivers, rejected = refused by the receivers' validators, by reason. Without router
    statistics (direct mode) sent is what the companions published."""
    published = accepted = 0
    rejected: dict[str, int] = {}
    for s in summaries:
        m = s.get("messages") or {}
        published += int(m.get("sent", 0))
        accepted += int(m.get("delivered", 0))
        for k, v in (m.get("rejected") or {}).items():
            rejected[k] = rejected.get(k, 0) + int(v)
    dropped_by = {str(k): int(v) for k, v in (router.get("dropped") or {}).items()}
    gated = dropped_by.pop("inactive", 0)
    offered = int(router.get("offered", 0) or 0)
    return {
        "sent": offered - gated if router else published,
        "delivered": accepted,
        "dropped": sum(dropped_by.values()),
        "rejected": rejected,
        "dropped_by_reason": dropped_by,
        "published": published,
        "gated_inactive": gated,
        "router_delivered": int(router.get("delivered", 0) or 0),
    }


# --- the command -------------------------------------------------------------------------------


def _summary_line(m: Mapping[str, Any]) -> str:
    def fmt(key: str, spec: str = ".3f") -> str:
        v = m.get(key)
        return "n/a" if v is None else format(v, spec)

    return (
        f"goal {'reached' if m.get('reached_goal') else 'NOT reached'} "
        f"(t = {fmt('time_to_goal_s', '.1f')} s), collisions {m.get('collisions')}, "
        f"corridor violations {m.get('corridor_violations')}, min clearance "
        f"{fmt('min_obstacle_clearance_m')} m, size [{fmt('formation_size_min_m')}, "
        f"{fmt('formation_size_max_m')}] m, formation error rms {fmt('formation_error_rms_m')} m, "
        f"estimator error final {fmt('estimator_error_final_m')} m, "
        f"deadline misses {m.get('deadline_misses')}"
    )


def _monitor(cfg: ScenarioConfig) -> Any:
    from companion.transport import SwarmMonitor  # noqa: PLC0415 - zenoh

    try:
        return SwarmMonitor(
            cfg.swarm.name,
            cfg.n_followers + 1,
            endpoint=cfg.network.router_endpoint,
            skew_tolerance_s=cfg.network.skew_tolerance_s,
        )
    except TransportError as exc:
        log.warning("no live status (%s)", exc)
        return None


def _fly(swarm: Swarm, progress: Progress) -> None:
    """Wait for the mission to end: every companion exits by itself (it lands at the end or on a
    failsafe); a global timeout stops them."""
    cfg = swarm.cfg
    monitor = _monitor(cfg)
    begin = time.monotonic()
    deadline = begin + STARTUP_S + cfg.swarm.t_end_s + LANDING_S
    statuses: Mapping[int, Any] = {}
    announced: set[str] = set()
    try:
        while any(p.alive for p in swarm.companions):
            if monitor is not None:
                with contextlib.suppress(CompanionError, ValueError):
                    statuses = monitor.statuses()
            progress.show(statuses, swarm.companions, time.monotonic() - begin)
            for p in (swarm.router, swarm.sitl):
                if p is not None and not p.alive and p.name not in announced:
                    announced.add(p.name)
                    log.error(
                        "%s exited (%s); the companions fly on their failsafes", p.name, p.exit_code
                    )
            if time.monotonic() > deadline:
                log.error(
                    "mission not over after %.0f s: stopping the companions", deadline - begin
                )
                swarm.stop_companions()
                break
            time.sleep(POLL_S)
        progress.show(statuses, swarm.companions, time.monotonic() - begin)
    finally:
        if monitor is not None:
            monitor.close()


def run_up(
    cfg: ScenarioConfig,
    *,
    config_path: Path | None,
    out_dir: Path | None,
    backend: str,
    mavsdk_vehicles: set[int] | frozenset[int],
    plots: bool,
    slice_ms: float = 0.0,
) -> int:
    """`sitl up CONFIG`: the whole swarm on loopback; 0 only if the mission succeeded safely.
    ``slice_ms`` is passed to every companion (`companion run --slice-ms`)."""
    n = cfg.n_followers
    bad = sorted(v for v in mavsdk_vehicles if not 0 <= v <= n)
    if bad:
        raise ConfigError(f"--mavsdk-vehicles: expected vehicle ids in 0..{n}, got {bad}")
    if backend not in ("pymavlink", "mavsdk"):
        raise ConfigError(f"--backend: expected pymavlink or mavsdk, got {backend!r}")
    try:
        check_slice(1e-3 * slice_ms)
    except ValueError as exc:
        raise ConfigError(f"--slice-ms: {exc}") from None
    check_ports(cfg)
    run_dir = new_run_dir(cfg, out_dir)
    print(run_dir, flush=True)
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    scenario = write_scenario(cfg, run_dir / "scenario.toml")
    level = logging.getLevelName(logging.getLogger().getEffectiveLevel())
    swarm = Swarm(
        cfg, run_dir, scenario, backend, frozenset(mavsdk_vehicles),
        log_level=level if level in ("DEBUG", "INFO", "WARNING", "ERROR") else "INFO",
        slice_ms=slice_ms,
    )  # fmt: skip
    progress = Progress(cfg, run_dir)
    interrupted = False
    try:
        swarm.start_router()
        swarm.start_sitl()
        swarm.start_companions()
        log.info("%d companions started; logs in %s", n + 1, run_dir / "logs")
        pids = {p.name: p.popen.pid for p in swarm.all if p.popen is not None}
        (run_dir / "pids.json").write_text(json.dumps(pids, indent=2) + "\n", encoding="utf-8")
        _fly(swarm, progress)
    except KeyboardInterrupt:
        interrupted = True
        print("\ninterrupted: landing the vehicles and stopping the swarm", file=sys.stderr)
    finally:
        try:
            swarm.stop_all()
        except KeyboardInterrupt:
            for p in swarm.all:
                p.signal(signal.SIGKILL)
    codes = {p.name: p.exit_code for p in swarm.all}
    log.info("exit codes: %s", codes)
    for p in swarm.companions:
        if p.exit_code not in (0, None) and not p.stopped:
            log.warning("%s exited %s; its log ends with:\n%s", p.name, p.exit_code, p.last_lines())
    try:
        run = collect(cfg, run_dir)
    except CompanionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 130 if interrupted else 1
    metrics = write_run(run_dir, run, cfg, config_path)
    (run_dir / "processes.json").write_text(json.dumps(codes, indent=2) + "\n", encoding="utf-8")
    if plots:
        from sitl.plots import plot_run  # noqa: PLC0415 - matplotlib only when drawing

        plot_run(run_dir)
    print(run_dir, flush=True)
    print(_summary_line(metrics), file=sys.stderr)
    if interrupted:
        return 130
    return 0 if metrics.get("success") else 1
