"""Run folders: one flight's time series, replans, events and message counts, on disk and back.

A run (batch or `sitl up`) is recorded as a `RunLog` in the scenario frame (NED; 3-D positions even
for planar scenarios, which fly at z = -altitude_m). The quantities are the paper's: executed
positions p_i, the leader's planned reference p_r(t) and size d_r(t) (eq. 15-16), the ideal
follower references p_r,i = p_r + c_i d_r (eq. 4/40), each follower's reconstructed leader
reference p_hat_r,i and size d_hat (eq. 21) and the reference it actually flies, p_hat_r + c_i
d_hat. `RunRecorder` appends one sample per control tick into preallocated buffers that grow by
doubling, so recording costs a few microseconds per tick. `write_run` / `read_run` store and load
a run folder:

    config.json       the resolved scenario (companion.config.to_table)
    config.toml       a copy of the source TOML (when there is one)
    timeseries.npz    every array of the RunLog plus its scalars (no pickles)
    replans.json      one record per replanning attempt: corridor cells, path, d_k, status
    events.jsonl      one JSON event per line (mode changes, failsafes, ...)
    messages.json     sent / delivered / dropped / rejected-by-reason counts
    metrics.json      sitl.metrics.compute_metrics (DESIGN.md section 4)
    report.md         sitl.report (figures are linked once `sitl plot` has drawn them)

Missing data (a vehicle whose telemetry did not arrive for a tick) is NaN; metrics skip it.
Pure data plus file I/O: no plotting, no clocks except the timestamp in `new_run_dir`.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.arrays import frozen_array
from companion.errors import ConfigError

FORMAT_VERSION = 1
REPLAN_OK = "ok"  # ReplanRecord.status of a plan that was adopted (its corridor became active)

ARRAY_FIELDS = (
    "t",
    "positions",
    "velocities",
    "p_r",
    "d_r",
    "p_hat",
    "d_hat",
    "ref_followers",
    "ref_hat",
    "mode",
)
FILES = {
    "config": "config.json",
    "source": "config.toml",
    "timeseries": "timeseries.npz",
    "replans": "replans.json",
    "events": "events.jsonl",
    "messages": "messages.json",
    "metrics": "metrics.json",
    "report": "report.md",
}


class RunFolderError(ConfigError):
    """A run folder is missing, incomplete or unreadable (a bad RUN_DIR argument: exit code 2)."""


# --- records ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class ReplanRecord:
    """One replanning attempt of the leader at time t (paper Section 3.1-3.2).

    `polytopes` are the untightened corridor cells {x : A x <= b} of eq. (13) (A (m, dim)), `path`
    the optimised waypoints of eq. (12) (L+1, dim), `d_k` the planned formation size of eq. (16).
    `status` is REPLAN_OK ("ok") when the plan was adopted; anything else (e.g. "infeasible: OSQP
    status ...") is a failed attempt: the previous plan and its corridor stay active.
    """

    t: float  # s, shared clock
    replan: int  # replan index k
    d_k: float  # m (NaN for a failed attempt without a plan)
    polytopes: tuple[tuple[NDArray[np.float64], NDArray[np.float64]], ...]
    path: NDArray[np.float64]  # (L+1, dim), m
    status: str = REPLAN_OK
    total_ms: float = math.nan  # planner wall time

    def __post_init__(self) -> None:
        cells = []
        for P in self.polytopes:
            A, b = (P.A, P.b) if hasattr(P, "A") else P
            A = frozen_array(A, (None, None))
            cells.append((A, frozen_array(b, (A.shape[0],))))
        object.__setattr__(self, "polytopes", tuple(cells))
        path = np.asarray(self.path, dtype=np.float64)
        if path.size == 0:
            path = path.reshape(0, path.shape[-1] if path.ndim == 2 else 2)
        if path.ndim != 2 or path.shape[1] not in (2, 3):
            raise ValueError(f"path: expected (L+1, 2|3) waypoints, got shape {path.shape}")
        object.__setattr__(self, "path", frozen_array(path))
        object.__setattr__(self, "t", float(self.t))
        object.__setattr__(self, "replan", int(self.replan))
        object.__setattr__(self, "d_k", float(self.d_k))
        object.__setattr__(self, "total_ms", float(self.total_ms))
        if not isinstance(self.status, str) or not self.status:
            raise ValueError(f"status must be a non-empty string, got {self.status!r}")
        if self.adopted and not self.polytopes:
            raise ValueError("an adopted replan needs its corridor polytopes")

    @property
    def adopted(self) -> bool:
        """Whether this plan took effect (its corridor is the active one until the next)."""
        return self.status == REPLAN_OK

    @classmethod
    def from_plan(cls, t: float, plan: Any) -> ReplanRecord:
        """The record of an adopted `companion.planner.Plan` (uses params, corridor, path,
        d_k, stats)."""
        return cls(
            t=t,
            replan=plan.params.replan,
            d_k=plan.d_k,
            polytopes=tuple((P.A, P.b) for P in plan.corridor.polytopes),
            path=plan.path,
            status=REPLAN_OK,
            total_ms=float(plan.stats.total_ms),
        )

    @classmethod
    def failed(
        cls, t: float, replan: int, reason: str, total_ms: float = math.nan, dim: int = 2
    ) -> ReplanRecord:
        """The record of an attempt that raised `PlanningError` (`reason` = its message)."""
        return cls(t, replan, math.nan, (), np.zeros((0, dim)), f"failed: {reason}", total_ms)

    def to_json(self) -> dict[str, Any]:
        return {
            "t": self.t,
            "replan": self.replan,
            "d_k": _finite_or_none(self.d_k),
            "status": self.status,
            "total_ms": _finite_or_none(self.total_ms),
            "path": self.path.tolist(),
            "polytopes": [{"A": A.tolist(), "b": b.tolist()} for A, b in self.polytopes],
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> ReplanRecord:
        return cls(
            t=d["t"],
            replan=d["replan"],
            d_k=math.nan if d["d_k"] is None else d["d_k"],
            polytopes=tuple((np.asarray(P["A"]), np.asarray(P["b"])) for P in d["polytopes"]),
            path=np.asarray(d["path"], dtype=np.float64),
            status=d["status"],
            total_ms=math.nan if d.get("total_ms") is None else d["total_ms"],
        )


@dataclass(frozen=True, slots=True)
class Event:
    """Something that happened at time t to one vehicle (-1 = the swarm or the network)."""

    t: float  # s
    vehicle: int  # 0 = leader, 1..N followers, -1 = none in particular
    kind: str  # short machine-readable tag: "mode", "failsafe_hold", "land", "replan_failed", ...
    detail: str = ""

    def to_json(self) -> dict[str, Any]:
        return {"t": self.t, "vehicle": self.vehicle, "kind": self.kind, "detail": self.detail}


def empty_messages() -> dict[str, Any]:
    return {"sent": 0, "delivered": 0, "dropped": 0, "rejected": {}}


def _normalise_messages(m: Mapping[str, Any]) -> dict[str, Any]:
    out = empty_messages()
    for key in ("sent", "delivered", "dropped"):
        out[key] = int(m.get(key, 0))
    out["rejected"] = {str(k): int(v) for k, v in dict(m.get("rejected", {})).items()}
    for k, v in m.items():  # keep any extra counters a transport reports (e.g. "duplicated")
        if k not in out:
            out[k] = v
    return out


# --- the run log -------------------------------------------------------------------------------


@dataclass(eq=False)
class RunLog:
    """All time series of one run, T samples, N followers, scenario frame (NED), SI units.

    `mode` is the topology mode index into `cfg.network.modes` (0-based; -1 = unknown).
    NaN marks a missing sample.
    """

    name: str
    dim: int
    t: NDArray[np.float64]  # (T,), s, strictly increasing
    positions: NDArray[np.float64]  # (T, N+1, 3), executed p_i, vehicle 0 = leader
    velocities: NDArray[np.float64]  # (T, N+1, 3)
    p_r: NDArray[np.float64]  # (T, 3), leader's planned reference p_r(t)
    d_r: NDArray[np.float64]  # (T,), planned formation size d_r(t)
    p_hat: NDArray[np.float64]  # (T, N, 3), followers' reconstructed p_hat_r,i
    d_hat: NDArray[np.float64]  # (T, N), followers' reconstructed d_hat_r,i
    ref_followers: NDArray[np.float64]  # (T, N, 3), ideal p_r,i = p_r + c_i d_r
    ref_hat: NDArray[np.float64]  # (T, N, 3), implemented p_hat_r + c_i d_hat
    mode: NDArray[np.int64]  # (T,)
    formation_start_s: float = 0.0  # when formation flight began (transients count from here)
    replans: list[ReplanRecord] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)
    messages: dict[str, Any] = field(default_factory=empty_messages)
    deadline_misses: int = 0

    def __post_init__(self) -> None:
        if self.dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {self.dim}")
        self.t = np.asarray(self.t, dtype=np.float64)
        T = self.t.shape[0] if self.t.ndim == 1 else -1
        if T < 1:
            raise ValueError(f"t must be a non-empty (T,) array, got shape {np.shape(self.t)}")
        if np.any(~np.isfinite(self.t)) or np.any(np.diff(self.t) <= 0):
            raise ValueError("t must be finite and strictly increasing")
        self.positions = np.asarray(self.positions, dtype=np.float64)
        if self.positions.ndim != 3 or self.positions.shape[0] != T or self.positions.shape[2] != 3:
            raise ValueError(f"positions: expected (T={T}, N+1, 3), got {self.positions.shape}")
        n = self.positions.shape[1] - 1
        if n < 1:
            raise ValueError("positions: expected a leader and at least one follower")
        shapes = {
            "velocities": (T, n + 1, 3),
            "p_r": (T, 3),
            "d_r": (T,),
            "p_hat": (T, n, 3),
            "d_hat": (T, n),
            "ref_followers": (T, n, 3),
            "ref_hat": (T, n, 3),
        }
        for key, shape in shapes.items():
            a = np.asarray(getattr(self, key), dtype=np.float64)
            if a.shape != shape:
                raise ValueError(f"{key}: expected shape {shape}, got {a.shape}")
            setattr(self, key, a)
        mode = np.asarray(self.mode)
        if mode.shape != (T,):
            raise ValueError(f"mode: expected shape ({T},), got {mode.shape}")
        self.mode = mode.astype(np.int64)
        self.formation_start_s = float(self.formation_start_s)
        self.replans = sorted(self.replans, key=lambda r: r.t)
        self.events = list(self.events)
        self.messages = _normalise_messages(self.messages)
        self.deadline_misses = int(self.deadline_misses)

    @property
    def n_followers(self) -> int:
        return self.positions.shape[1] - 1

    @property
    def n_samples(self) -> int:
        return self.t.shape[0]

    def active_replans(self) -> NDArray[np.int64]:
        """Index into `replans` of the adopted plan active at each sample, (T,); -1 before any.

        A plan is active from its record's time until the next adopted one (eq. 8: chi_free(t, k)
        for t in [t_k, t_{k+1})); failed attempts do not change the active plan.
        """
        adopted = [k for k, r in enumerate(self.replans) if r.adopted]
        if not adopted:
            return np.full(self.n_samples, -1, dtype=np.int64)
        times = np.array([self.replans[k].t for k in adopted])
        pos = np.searchsorted(times, self.t, side="right") - 1
        lookup = np.array(adopted, dtype=np.int64)
        return np.where(pos >= 0, lookup[np.maximum(pos, 0)], -1)


# --- recording ---------------------------------------------------------------------------------


class RunRecorder:
    """Appends one sample per tick into growing numpy buffers and builds the `RunLog`.

    Positions may be given with 3 columns, or with `dim` = 2 columns for a planar scenario, in
    which case z = -altitude_m is filled in. `ref_followers` may be omitted when `directions`
    (c_i, (N, dim)) are known: it is then p_r + c_i d_r (eq. 40).
    """

    def __init__(
        self,
        name: str,
        dim: int,
        n_followers: int,
        *,
        directions: ArrayLike | None = None,
        altitude_m: float | None = None,
        capacity: int = 1024,
    ) -> None:
        if dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {dim}")
        if n_followers < 1:
            raise ValueError(f"n_followers must be >= 1, got {n_followers}")
        self.name, self.dim, self.n = name, dim, n_followers
        self._z = math.nan if altitude_m is None else -float(altitude_m)
        self._c: NDArray[np.float64] | None = None
        if directions is not None:
            c = np.asarray(directions, dtype=np.float64)
            if c.shape != (n_followers, dim):
                raise ValueError(f"directions: expected ({n_followers}, {dim}), got {c.shape}")
            self._c = np.zeros((n_followers, 3))
            self._c[:, :dim] = c
        self._k = 0
        self._alloc(max(int(capacity), 16))
        self.formation_start_s: float | None = None
        self.replans: list[ReplanRecord] = []
        self.events: list[Event] = []
        self.messages: dict[str, Any] = empty_messages()
        self.deadline_misses = 0

    @classmethod
    def for_config(cls, cfg: Any, capacity: int | None = None) -> RunRecorder:
        """A recorder sized for `cfg.swarm.t_end_s / dt_s` samples with the formation's c_i."""
        from companion.formation import formation_directions  # noqa: PLC0415 - optional dep

        s, f = cfg.swarm, cfg.formation
        c = formation_directions(f.angles_deg, s.dim, f.azimuth_deg)
        cap = capacity if capacity is not None else int(math.ceil(s.t_end_s / s.dt_s)) + 2
        return cls(
            s.name, s.dim, cfg.n_followers, directions=c, altitude_m=s.altitude_m, capacity=cap
        )

    def _alloc(self, cap: int) -> None:
        n = self.n
        shapes = {
            "t": (cap,),
            "positions": (cap, n + 1, 3),
            "velocities": (cap, n + 1, 3),
            "p_r": (cap, 3),
            "d_r": (cap,),
            "p_hat": (cap, n, 3),
            "d_hat": (cap, n),
            "ref_followers": (cap, n, 3),
            "ref_hat": (cap, n, 3),
        }
        old = getattr(self, "_buf", None)
        buf = {k: np.full(s, np.nan) for k, s in shapes.items()}
        buf["mode"] = np.full(cap, -1, dtype=np.int64)
        if old is not None:
            for k, a in old.items():
                buf[k][: self._k] = a[: self._k]
        self._buf = buf
        self._cap = cap

    def __len__(self) -> int:
        return self._k

    def _put(self, key: str, k: int, x: ArrayLike, z: float | None = None) -> None:
        """Store a 3-D value; planar ones get z = `z` (default: the flight level -altitude_m,
        right for positions — velocities pass z = 0)."""
        buf = self._buf[key]
        a = np.asarray(x)
        if a.shape[-1] == 3:
            buf[k] = a
        elif a.shape[-1] == 2 and self.dim == 2:
            z = self._z if z is None else z
            if math.isnan(z):
                raise ValueError(f"{key}: 2-D values need the recorder's altitude_m")
            buf[k, ..., :2] = a
            buf[k, ..., 2] = z
        else:
            raise ValueError(f"{key}: expected 3 (or dim = 2) columns, got shape {a.shape}")

    def append(
        self,
        t: float,
        positions: ArrayLike,
        velocities: ArrayLike,
        p_r: ArrayLike,
        d_r: float,
        p_hat: ArrayLike,
        d_hat: ArrayLike,
        ref_hat: ArrayLike,
        mode: int,
        ref_followers: ArrayLike | None = None,
    ) -> None:
        """Record one tick: positions/velocities (N+1, 3|dim), p_r (3|dim,), d_r, p_hat
        (N, 3|dim), d_hat (N,), ref_hat (N, 3|dim), topology mode index, ref_followers
        (N, 3|dim) or None (computed from the directions)."""
        k = self._k
        if k and not t > self._buf["t"][k - 1]:
            raise ValueError(f"t must increase: {t} after {self._buf['t'][k - 1]}")
        if k == self._cap:
            self._alloc(2 * self._cap)
        b = self._buf
        b["t"][k] = t
        self._put("positions", k, positions)
        self._put("velocities", k, velocities, z=0.0)
        self._put("p_r", k, p_r)
        b["d_r"][k] = d_r
        self._put("p_hat", k, p_hat)
        b["d_hat"][k] = d_hat
        self._put("ref_hat", k, ref_hat)
        b["mode"][k] = mode
        if ref_followers is not None:
            self._put("ref_followers", k, ref_followers)
        elif self._c is not None:
            b["ref_followers"][k] = b["p_r"][k] + self._c * d_r
        else:
            raise ValueError("ref_followers is needed when the recorder has no directions")
        self._k = k + 1

    def add_replan(self, record: ReplanRecord) -> None:
        self.replans.append(record)

    def add_event(self, t: float, vehicle: int, kind: str, detail: str = "") -> None:
        self.events.append(Event(float(t), int(vehicle), kind, detail))

    def set_messages(self, messages: Mapping[str, Any]) -> None:
        """Message counters: sent, delivered, dropped, rejected {reason: count}, extras kept."""
        self.messages = _normalise_messages(messages)

    def build(self) -> RunLog:
        """The `RunLog` of everything recorded so far (copies; the recorder may go on)."""
        if self._k == 0:
            raise ValueError("no samples recorded")
        k = self._k
        arrays = {key: a[:k].copy() for key, a in self._buf.items()}
        start = self.formation_start_s
        return RunLog(
            name=self.name,
            dim=self.dim,
            formation_start_s=float(arrays["t"][0]) if start is None else start,
            replans=list(self.replans),
            events=list(self.events),
            messages=dict(self.messages),
            deadline_misses=self.deadline_misses,
            **arrays,
        )


# --- run folders ---------------------------------------------------------------------------------


def new_run_dir(cfg: Any, out: Path | None = None, *, root: Path = Path("runs")) -> Path:
    """Create and return the run folder: `out` when given, else `root/<YYYYmmdd-HHMMSS>-<name>/`.

    Two runs started in the same second get `-2`, `-3`, ... suffixes rather than sharing a folder.
    """
    if out is not None:
        out = Path(out)
        if out.exists() and not out.is_dir():
            raise RunFolderError(f"{out}: expected a folder for the run, got an existing file")
        out.mkdir(parents=True, exist_ok=True)
        return out
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = f"{stamp}-{cfg.swarm.name}"
    root.mkdir(parents=True, exist_ok=True)
    for k in range(1, 1000):
        candidate = root / (base if k == 1 else f"{base}-{k}")
        try:
            candidate.mkdir()
        except FileExistsError:
            continue
        return candidate
    raise RunFolderError(f"{root}: too many runs named {base}")


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _dump_json(path: Path, data: Any) -> None:
    # allow_nan=False: metrics and records already use null for undefined values; a NaN here is
    # a bug we want to see rather than a file other JSON readers reject.
    path.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n", encoding="utf-8")


def write_run(
    run_dir: Path,
    log: RunLog,
    cfg: Any,
    source_config_path: Path | None = None,
    *,
    metrics: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write the run folder (see the module docstring) and return the metrics written.

    `metrics` defaults to `sitl.metrics.compute_metrics(log, cfg)`.
    """
    from companion.config import to_table  # noqa: PLC0415 - config is the lead's, keep load light
    from sitl.metrics import compute_metrics  # noqa: PLC0415 - metrics imports this module's types
    from sitl.report import write_report  # noqa: PLC0415

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    _dump_json(run_dir / FILES["config"], to_table(cfg))
    if source_config_path is not None:
        src = Path(source_config_path)
        if src.resolve() != (run_dir / FILES["source"]).resolve():
            shutil.copyfile(src, run_dir / FILES["source"])
    np.savez_compressed(
        run_dir / FILES["timeseries"],
        **{key: getattr(log, key) for key in ARRAY_FIELDS},
        name=np.array(log.name),
        dim=np.array(log.dim),
        formation_start_s=np.array(log.formation_start_s),
        deadline_misses=np.array(log.deadline_misses),
        format_version=np.array(FORMAT_VERSION),
    )
    _dump_json(run_dir / FILES["replans"], [r.to_json() for r in log.replans])
    with (run_dir / FILES["events"]).open("w", encoding="utf-8") as fh:
        for ev in log.events:
            fh.write(json.dumps(ev.to_json(), allow_nan=False) + "\n")
    _dump_json(run_dir / FILES["messages"], log.messages)
    result = compute_metrics(log, cfg) if metrics is None else metrics
    _dump_json(run_dir / FILES["metrics"], result)
    write_report(run_dir)
    return result


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RunFolderError(f"{path}: missing (is this a run folder?)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise RunFolderError(f"{path}: unreadable ({exc})") from exc


def read_run(run_dir: Path) -> RunLog:
    """Load the `RunLog` of a run folder written by `write_run`."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunFolderError(f"{run_dir}: not a folder")
    ts = run_dir / FILES["timeseries"]
    try:
        with np.load(ts, allow_pickle=False) as npz:
            data = {key: npz[key] for key in npz.files}
    except FileNotFoundError:
        raise RunFolderError(f"{ts}: missing (is this a run folder?)") from None
    except (OSError, ValueError) as exc:
        raise RunFolderError(f"{ts}: unreadable ({exc})") from exc
    missing = [k for k in (*ARRAY_FIELDS, "name", "dim") if k not in data]
    if missing:
        raise RunFolderError(f"{ts}: missing arrays {', '.join(missing)}")
    version = int(data.get("format_version", FORMAT_VERSION))
    if version > FORMAT_VERSION:
        raise RunFolderError(f"{ts}: format version {version} is newer than this reader")
    try:
        replans = [ReplanRecord.from_json(r) for r in _read_json(run_dir / FILES["replans"])]
        events_path = run_dir / FILES["events"]
        events = []
        if events_path.exists():
            for line in events_path.read_text(encoding="utf-8").splitlines():
                if line.strip():
                    e = json.loads(line)
                    events.append(Event(e["t"], e["vehicle"], e["kind"], e.get("detail", "")))
        messages = _read_json(run_dir / FILES["messages"])
        return RunLog(
            name=str(data["name"]),
            dim=int(data["dim"]),
            formation_start_s=float(data.get("formation_start_s", data["t"][0])),
            deadline_misses=int(data.get("deadline_misses", 0)),
            replans=replans,
            events=events,
            messages=messages,
            **{key: data[key] for key in ARRAY_FIELDS},
        )
    except RunFolderError:
        raise
    except (KeyError, TypeError, ValueError, json.JSONDecodeError) as exc:
        raise RunFolderError(f"{run_dir}: inconsistent run data ({exc})") from exc


def read_config_table(run_dir: Path) -> dict[str, Any]:
    """The resolved config of a run folder as plain data (config.json)."""
    table = _read_json(Path(run_dir) / FILES["config"])
    if not isinstance(table, dict):
        raise RunFolderError(f"{Path(run_dir) / FILES['config']}: expected a table")
    return table


def read_run_config(run_dir: Path) -> Any:
    """The run's `ScenarioConfig`, re-validated from config.json."""
    from companion.config import parse  # noqa: PLC0415

    try:
        return parse(read_config_table(run_dir))
    except ConfigError as exc:
        if isinstance(exc, RunFolderError):
            raise
        raise RunFolderError(f"{Path(run_dir) / FILES['config']}: {exc}") from exc


__all__ = [
    "ARRAY_FIELDS",
    "FILES",
    "FORMAT_VERSION",
    "REPLAN_OK",
    "Event",
    "ReplanRecord",
    "RunFolderError",
    "RunLog",
    "RunRecorder",
    "empty_messages",
    "new_run_dir",
    "read_config_table",
    "read_run",
    "read_run_config",
    "write_run",
]
