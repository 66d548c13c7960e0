"""The paper's figures of a run folder (Figures 2-7 of Section 5) and an animated GIF of the flight.

- Fig. 2 `fig2_trajectories.png`: leader and follower trajectories with the obstacles and the safe
  flight corridor cells of every adopted replan (eq. 13), formation outlines along the way;
- Fig. 3 `fig3_reference_tracking.png`: planned p_r(t) against executed p_0(t) (eq. 9);
- Fig. 4 `fig4_formation_size.png`: d_r(t) with d_nom and d_min, the planned d_k of each replan
  (eq. 16) and the followers' reconstructed d_hat;
- Fig. 5 `fig5_estimator_errors.png`: ||p_hat_r,i - p_r|| per follower, log scale (Theorem 1);
- Fig. 6 `fig6_topology.png`: the topology mode m(t) (eq. 41-42), whole flight and a close-up;
- Fig. 7 `fig7_snapshots.png`: a 2x2 grid of formation snapshots with the active corridor and the
  links of the active topology (sender -> receiver; dashed from the leader);
- `flight.gif`: the whole flight, downsampled to at most `GIF_MAX_FRAMES` frames.

Planar views are the scenario's (x, y) = NED (north, east), x to the right as in the paper; 3-D
scenarios are drawn from the top. Matplotlib is used through `Figure` and the Agg canvas only
(no pyplot, no global backend state), so plotting works headless and in threads.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib as mpl
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle as CirclePatch
from matplotlib.patches import FancyArrowPatch, Patch, Rectangle
from numpy.typing import NDArray

from companion.errors import CompanionError
from companion.formation import formation_directions
from companion.obstacles import Box, Circle, Cylinder, Obstacle, Sphere, obstacles_from_config
from companion.topology import TopologyMode
from sitl.metrics import TRANSIENT_S
from sitl.runlog import RunFolderError, RunLog, read_run, read_run_config
from sitl.world import cell_outline_xy

GIF_MAX_FRAMES = 100
GIF_FPS = 10
GIF_FLIGHT_S_PER_FRAME = 0.3
GIF_DPI = 100
FIGURE_DPI = 150
MAX_LEGEND_FOLLOWERS = 10  # larger swarms get one legend entry for all followers
ERROR_FLOOR_M = 1e-9  # estimator errors below this are drawn at it (log scale)

STYLE: dict[str, Any] = {
    "font.family": "serif",
    "font.serif": ["DejaVu Serif"],
    "mathtext.fontset": "dejavuserif",
    "font.size": 9,
    "axes.titlesize": 9.5,
    "axes.labelsize": 9,
    "legend.fontsize": 7.5,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "axes.grid": True,
    "grid.alpha": 0.25,
    "grid.linewidth": 0.5,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "lines.linewidth": 1.3,
    "legend.frameon": True,
    "legend.framealpha": 0.9,
    "legend.edgecolor": "0.8",
    "savefig.dpi": FIGURE_DPI,
}
LEADER_COLOR = "black"
OBSTACLE_FACE, OBSTACLE_EDGE = "0.62", "0.35"
CELL_FACE, CELL_EDGE = "#4a90d9", "#2b6cb0"
PLANNED_COLOR = "#d62728"


# --- scene helpers -----------------------------------------------------------------------------


class PlotScene:
    """What every figure needs: the run log, the config-derived geometry (obstacles, formation
    ring order, topology modes), follower colours, plot limits and cached corridor outlines."""

    def __init__(self, log: RunLog, cfg: Any) -> None:
        self.log, self.cfg = log, cfg
        self.dim = cfg.swarm.dim
        self.n = log.n_followers
        self.obstacles: tuple[Obstacle, ...] = obstacles_from_config(cfg)
        f = cfg.formation
        c = formation_directions(f.angles_deg, self.dim, f.azimuth_deg)
        # Ring order of the followers around the leader, for drawing the formation outline.
        self.ring = np.argsort(np.arctan2(c[:, 1], c[:, 0]))
        self.modes = [TopologyMode.from_config(m, cfg.n_followers) for m in cfg.network.modes]
        if self.n <= MAX_LEGEND_FOLLOWERS:
            self.colors = [mpl.colormaps["tab10"](k) for k in range(self.n)]
        else:
            self.colors = [mpl.colormaps["viridis"](k / max(self.n - 1, 1)) for k in range(self.n)]
        # Follower markers and trails shrink in big swarms so that neighbours stay distinct.
        self.scale = min(1.0, max(0.3, float(np.sqrt(MAX_LEGEND_FOLLOWERS / self.n))))
        self.active = log.active_replans()
        self.start = np.asarray(cfg.swarm.start[:2], dtype=np.float64)
        self.goal = np.asarray(cfg.swarm.goal[:2], dtype=np.float64)
        self.limits = self._limits()
        self._outlines: dict[int, list[NDArray[np.float64]]] = {}

    def _limits(self) -> tuple[tuple[float, float], tuple[float, float]]:
        pts = [self.log.positions[:, :, :2].reshape(-1, 2), self.start[None], self.goal[None]]
        for ob in self.obstacles:
            lo, hi = _obstacle_extent(ob)
            pts.append(np.array([lo, hi]))
        xy = np.vstack(pts)
        xy = xy[np.all(np.isfinite(xy), axis=1)]
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        pad = 0.04 * max(float(np.max(hi - lo)), 1.0) + 0.25
        return (lo[0] - pad, hi[0] + pad), (lo[1] - pad, hi[1] + pad)

    def outlines(self, replan_index: int) -> list[NDArray[np.float64]]:
        """xy outlines of one replan's corridor cells (cached; unbounded cells are clipped)."""
        if replan_index not in self._outlines:
            (x0, x1), (y0, y1) = self.limits
            span = max(x1 - x0, y1 - y0)
            lo, hi = [x0 - span, y0 - span], [x1 + span, y1 + span]
            out = []
            for A, b in self.log.replans[replan_index].polytopes:
                bounds = (lo, hi) if A.shape[1] == 2 else ([*lo, -1e4], [*hi, 1e4])
                poly = cell_outline_xy((A, b), bounds)
                if len(poly) >= 3:
                    out.append(poly)
            self._outlines[replan_index] = out
        return self._outlines[replan_index]

    def follower_label(self, i: int) -> str | None:
        """Legend label of follower i (0-based): one entry each, or one for all in a big swarm."""
        if self.n <= MAX_LEGEND_FOLLOWERS:
            return f"follower {i + 1}"
        return f"followers 1-{self.n}" if i == 0 else None

    def adopted(self) -> list[int]:
        return [k for k, r in enumerate(self.log.replans) if r.adopted]

    def sample_at(self, t: float) -> int:
        return int(np.clip(np.searchsorted(self.log.t, t), 0, self.log.n_samples - 1))

    def flight_end(self) -> float:
        """When the interesting part ends: shortly after the leader reaches the goal, else T."""
        log = self.log
        dist = np.linalg.norm(
            log.positions[:, 0, : self.dim] - np.asarray(self.cfg.swarm.goal), axis=1
        )
        reached = np.nonzero(dist <= self.cfg.swarm.goal_tolerance_m)[0]
        if reached.size:
            return float(min(log.t[-1], log.t[reached[0]] + 2.0))
        return float(log.t[-1])


def _obstacle_extent(ob: Obstacle) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    if isinstance(ob, Circle | Cylinder):
        return ob.center - ob.radius, ob.center + ob.radius
    if isinstance(ob, Sphere):
        return ob.center[:2] - ob.radius, ob.center[:2] + ob.radius
    if isinstance(ob, Box):
        return ob.lo[:2], ob.hi[:2]
    raise TypeError(f"cannot draw obstacle {ob!r}")


def _draw_obstacles(ax: Axes, scene: PlotScene, label: bool = True) -> None:
    for k, ob in enumerate(scene.obstacles):
        kw: dict[str, Any] = {
            "facecolor": OBSTACLE_FACE,
            "edgecolor": OBSTACLE_EDGE,
            "linewidth": 0.8,
            "zorder": 3,
            "label": "obstacles" if (label and k == 0) else None,
        }
        if isinstance(ob, Circle | Cylinder | Sphere):
            ax.add_patch(CirclePatch((ob.center[0], ob.center[1]), ob.radius, **kw))
        elif isinstance(ob, Box):
            lo, hi = ob.lo[:2], ob.hi[:2]
            ax.add_patch(Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], **kw))


def _draw_cells(ax: Axes, outlines: Sequence[NDArray[np.float64]], alpha: float) -> PolyCollection:
    coll = PolyCollection(
        list(outlines),
        facecolors=mpl.colors.to_rgba(CELL_FACE, alpha),
        edgecolors=mpl.colors.to_rgba(CELL_EDGE, min(1.0, 4 * alpha + 0.15)),
        linewidths=0.6,
        zorder=1,
    )
    ax.add_collection(coll)
    return coll


def _plane_axes(ax: Axes, scene: PlotScene, limits: Any = None) -> None:
    (x0, x1), (y0, y1) = limits if limits is not None else scene.limits
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal", adjustable="box")
    view = " (top view)" if scene.dim == 3 else ""
    ax.set_xlabel(f"x (north) [m]{view}")
    ax.set_ylabel("y (east) [m]")


def _endpoints(ax: Axes, scene: PlotScene, label: bool = True) -> None:
    ax.plot(
        *scene.start,
        marker="s",
        ms=5,
        color="0.2",
        ls="none",
        zorder=6,
        label="start" if label else None,
    )
    ax.plot(
        *scene.goal,
        marker="*",
        ms=10,
        color="#e6a100",
        mec="0.2",
        mew=0.6,
        ls="none",
        zorder=6,
        label="goal $p_g$" if label else None,
    )


def _ring(scene: PlotScene, k: int) -> NDArray[np.float64]:
    p = scene.log.positions[k, 1:, :2][scene.ring]
    return np.vstack([p, p[:1]])


def _links(scene: PlotScene, k: int) -> list[tuple[int, int]]:
    """(sender, receiver) pairs of the topology active at sample k (sender 0 = leader)."""
    m = int(scene.log.mode[k])
    if not 0 <= m < len(scene.modes):
        return []
    recv = scene.modes[m].receive
    return [(int(j), int(i)) for i, j in zip(*np.nonzero(recv), strict=True)]


def _new_figure(w: float, h: float) -> Figure:
    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=FIGURE_DPI)
    return path


def _time_axis(ax: Axes, scene: PlotScene) -> None:
    ax.set_xlabel("t [s]")
    t0, t1 = scene.log.t[0], scene.log.t[-1]
    ax.set_xlim(t0, t1 if t1 > t0 else t0 + 1.0)  # a one-sample run still gets a time axis


# --- the figures -------------------------------------------------------------------------------


def fig_trajectories(scene: PlotScene, path: Path) -> Path:
    """Fig. 2: trajectories with obstacles, corridor cells and formation outlines."""
    log = scene.log
    (x0, x1), (y0, y1) = scene.limits
    fig = _new_figure(7.2, max(2.6, 7.2 * (y1 - y0) / (x1 - x0) + 0.9))
    ax = fig.add_subplot()
    end = scene.sample_at(scene.flight_end())
    # Replans after arrival repeat the last corridor: draw each distinct cell once.
    cells, seen = [], set()
    for r in scene.adopted():
        if scene.log.replans[r].t > log.t[end]:
            break
        for poly in scene.outlines(r):
            key = tuple(np.round(poly, 6).ravel())
            if key not in seen:
                seen.add(key)
                cells.append(poly)
    if cells:
        _draw_cells(ax, cells, alpha=0.035)
    _draw_obstacles(ax, scene)
    flying = np.nonzero(log.t >= log.formation_start_s)[0]
    if flying.size and end > flying[0]:
        for k in np.linspace(flying[0], end, 7).round().astype(int):
            ax.plot(*_ring(scene, k).T, color="0.45", lw=0.6, ls="--", zorder=4)
            ax.plot(*log.positions[k, 0, :2], marker="o", ms=3, color=LEADER_COLOR, zorder=5)
    for i in range(scene.n):
        ax.plot(
            *log.positions[: end + 1, i + 1, :2].T,
            color=scene.colors[i],
            lw=1.0,
            zorder=4,
            label=scene.follower_label(i),
        )
    ax.plot(
        *log.positions[: end + 1, 0, :2].T,
        color=LEADER_COLOR,
        lw=1.8,
        zorder=5,
        label="leader $p_0$",
    )
    _endpoints(ax, scene)
    _plane_axes(ax, scene)
    handles, labels = ax.get_legend_handles_labels()
    if cells:
        handles.append(
            Patch(facecolor=mpl.colors.to_rgba(CELL_FACE, 0.15), edgecolor=CELL_EDGE, lw=0.6)
        )
        labels.append("corridor cells")
    handles.append(Line2D([], [], color="0.45", lw=0.6, ls="--"))
    labels.append("formation outline")
    fig.legend(handles, labels, loc="outside upper center", ncol=min(len(labels), 6))
    return _save(fig, path)


def fig_reference_tracking(scene: PlotScene, path: Path) -> Path:
    """Fig. 3: planned p_r against executed p_0 per axis and in the plane."""
    log = scene.log
    axes_n = 3 if scene.dim == 3 else 2
    fig = _new_figure(7.2, 3.6 if axes_n == 2 else 4.6)
    grid = fig.add_gridspec(axes_n, 2, width_ratios=[1.0, 1.35])
    names = ["x (north)", "y (east)", "z (down)"]
    first = None
    for a in range(axes_n):
        ax = fig.add_subplot(grid[a, 0], sharex=first)
        first = first or ax
        ax.plot(log.t, log.p_r[:, a], color=PLANNED_COLOR, ls="--", lw=1.4, label="planned $p_r$")
        ax.plot(log.t, log.positions[:, 0, a], color=LEADER_COLOR, lw=1.0, label="executed $p_0$")
        ax.set_ylabel(f"{names[a]} [m]")
        _time_axis(ax, scene)
        if a < axes_n - 1:
            ax.tick_params(labelbottom=False)
            ax.set_xlabel("")
        if a == 0:
            ax.legend(loc="best")
    ax = fig.add_subplot(grid[:, 1])
    _draw_obstacles(ax, scene, label=False)
    ax.plot(*log.p_r[:, :2].T, color=PLANNED_COLOR, ls="--", lw=1.4, label="planned $p_r$")
    ax.plot(*log.positions[:, 0, :2].T, color=LEADER_COLOR, lw=1.0, label="executed $p_0$")
    _endpoints(ax, scene, label=False)
    _plane_axes(ax, scene)
    err = np.linalg.norm(log.positions[:, 0] - log.p_r, axis=1)
    settled = log.t >= log.formation_start_s + TRANSIENT_S
    if settled.any() and np.isfinite(err[settled]).any():
        ax.set_title(f"max $\\|p_0 - p_r\\|$ after transient: {np.nanmax(err[settled]):.3f} m")
    return _save(fig, path)


def fig_formation_size(scene: PlotScene, path: Path) -> Path:
    """Fig. 4: d_r(t), the bounds d_nom / d_min, the planned d_k and the reconstructed d_hat."""
    log, f = scene.log, scene.cfg.formation
    fig = _new_figure(6.4, 2.9)
    ax = fig.add_subplot()
    for i in range(scene.n):
        ax.plot(
            log.t,
            log.d_hat[:, i],
            color=scene.colors[i],
            lw=0.7,
            alpha=0.6,
            label=r"$\hat d_{r,i}$ (followers)" if i == 0 else None,
        )
    ax.plot(log.t, log.d_r, color=LEADER_COLOR, lw=1.6, label="$d_r(t)$")
    adopted = [log.replans[k] for k in scene.adopted()]
    if adopted:
        ax.plot(
            [r.t for r in adopted],
            [r.d_k for r in adopted],
            ls="none",
            marker="o",
            ms=3.5,
            mfc="white",
            mec=PLANNED_COLOR,
            mew=1.0,
            label="$d_k$ (planned, per replan)",
        )
    ax.axhline(f.d_nom_m, color="0.35", ls="--", lw=0.9, label=f"$d_{{nom}}$ = {f.d_nom_m:g} m")
    ax.axhline(
        f.d_min_m, color=PLANNED_COLOR, ls=":", lw=1.1, label=f"$d_{{min}}$ = {f.d_min_m:g} m"
    )
    lo = min(f.d_min_m, np.nanmin(log.d_r) if np.isfinite(log.d_r).any() else f.d_min_m)
    hi = max(f.d_nom_m, np.nanmax(log.d_r) if np.isfinite(log.d_r).any() else f.d_nom_m)
    pad = 0.12 * (hi - lo + 1e-3)
    ax.set_ylim(lo - pad, hi + 2.2 * pad)
    ax.set_ylabel("formation size [m]")
    _time_axis(ax, scene)
    fig.legend(*ax.get_legend_handles_labels(), loc="outside upper center", ncol=5)
    return _save(fig, path)


def fig_estimator_errors(scene: PlotScene, path: Path) -> Path:
    """Fig. 5: ||p_hat_r,i - p_r|| per follower on a log scale."""
    log = scene.log
    err = np.linalg.norm(log.p_hat - log.p_r[:, None, :], axis=2)
    finite = err[np.isfinite(err)]
    positive = finite[finite > 0]
    # A log axis cannot show zeros, and errors below a nanometre are round-off, not estimation:
    # draw anything smaller at the floor and say so, so that the flight part stays readable.
    floor = max(ERROR_FLOOR_M, float(positive.min()) / 10) if positive.size else ERROR_FLOOR_M
    fig = _new_figure(6.4, 3.0)
    ax = fig.add_subplot()
    for i in range(scene.n):
        ax.plot(
            log.t,
            np.maximum(err[:, i], floor),
            color=scene.colors[i],
            lw=1.0,
            label=scene.follower_label(i),
        )
    if finite.size and finite.min() < floor:
        ax.set_title(
            f"values below {floor:.0e} m drawn at {floor:.0e} m",
            loc="right",
            fontsize=7,
            color="0.35",
        )
    ax.set_yscale("log")
    t_settle = log.formation_start_s + TRANSIENT_S
    if log.t[0] <= t_settle <= log.t[-1]:
        ax.axvline(t_settle, color="0.4", ls=":", lw=0.9, label="end of transient")
    ax.set_ylabel(r"$\|\hat p_{r,i}(t) - p_r(t)\|$ [m]")
    _time_axis(ax, scene)
    fig.legend(
        *ax.get_legend_handles_labels(), loc="outside upper center", ncol=min(scene.n + 1, 6)
    )
    return _save(fig, path)


def fig_topology(scene: PlotScene, path: Path) -> Path:
    """Fig. 6: the topology mode over the whole flight and over the first switching cycles."""
    log = scene.log
    m = np.where(log.mode >= 0, log.mode + 1, np.nan).astype(float)
    n_modes = len(scene.modes)
    fig = _new_figure(6.4, 3.4)
    top, bottom = fig.subplots(2, 1, height_ratios=[1.0, 1.0])
    cycle = scene.cfg.network.switch_period_s * n_modes
    zoom_end = min(log.t[-1], log.t[0] + 3 * cycle)
    for ax, (t0, t1) in ((top, (log.t[0], log.t[-1])), (bottom, (log.t[0], zoom_end))):
        ax.step(log.t, m, where="post", color="#1f4e9c", lw=1.1)
        ax.set_yticks(range(1, n_modes + 1))
        ax.set_ylim(0.5, n_modes + 0.5)
        ax.set_xlim(t0, t1 if t1 > t0 else t0 + 1.0)
        ax.set_ylabel("mode $m(t)$")
        ax.set_xlabel("t [s]")
    top.set_title(f"{scene.cfg.network.schedule} schedule, {n_modes} modes")
    bottom.set_title(f"close-up: first {zoom_end - log.t[0]:.1f} s")
    access = [
        ", ".join(str(int(i)) for i in np.nonzero(md.leader_access)[0] + 1) or "-"
        for md in scene.modes
    ]
    bottom.set_yticks(
        range(1, n_modes + 1), [f"{k + 1} ($\\mu$: {a})" for k, a in enumerate(access)]
    )
    return _save(fig, path)


def _snapshot_times(scene: PlotScene) -> list[int]:
    """Four sample indices: evenly over the flight, one moved to the narrowest formation."""
    log = scene.log
    start = int(np.searchsorted(log.t, log.formation_start_s))
    end = scene.sample_at(scene.flight_end())
    if end <= start:
        start = 0
    ks = list(np.linspace(start, end, 4).round().astype(int))
    d = np.where(np.isfinite(log.d_r[start : end + 1]), log.d_r[start : end + 1], np.inf)
    if np.isfinite(d).any():
        narrow = start + int(np.argmin(d))
        near = int(np.argmin([abs(k - narrow) for k in ks[1:3]])) + 1
        ks[near] = narrow
    return sorted(ks)


def _draw_links(ax: Axes, scene: PlotScene, k: int) -> None:
    p = scene.log.positions[k, :, :2]
    for sender, receiver in _links(scene, k):
        a, b = p[sender], p[receiver]
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            continue
        leader = sender == 0
        ax.add_patch(
            FancyArrowPatch(
                a,
                b,
                arrowstyle="-|>",
                mutation_scale=7,
                shrinkA=4,
                shrinkB=4,
                zorder=6,
                color="#2e7d32" if leader else "0.25",
                lw=0.9 if leader else 0.7,
                linestyle=(0, (3, 2)) if leader else "-",
            )
        )


def fig_snapshots(scene: PlotScene, path: Path) -> Path:
    """Fig. 7: four snapshots of the formation with the active corridor and topology links."""
    log = scene.log
    fig = _new_figure(7.2, 6.6)
    axes = fig.subplots(2, 2).ravel()
    (_, _), (y0, y1) = scene.limits
    # Every panel shows the scene's full y range and a square window along x around the leader.
    half = max(2.5, 0.5 * (y1 - y0))
    cy = 0.5 * (y0 + y1)
    for ax, k in zip(axes, _snapshot_times(scene), strict=True):
        r = int(scene.active[k])
        if r >= 0:
            _draw_cells(ax, scene.outlines(r), alpha=0.10)
        _draw_obstacles(ax, scene, label=False)
        for i in range(scene.n):
            ax.plot(
                *log.positions[: k + 1, i + 1, :2].T,
                color=scene.colors[i],
                lw=0.6 * scene.scale,
                alpha=0.5,
            )
            ax.plot(
                *log.ref_followers[k, i, :2],
                marker="o",
                ms=6 * scene.scale,
                mfc="none",
                mec=scene.colors[i],
                mew=0.8,
                ls="none",
                zorder=6,
            )
            ax.plot(
                *log.positions[k, i + 1, :2],
                marker="o",
                ms=5 * scene.scale,
                color=scene.colors[i],
                ls="none",
                zorder=7,
            )
        ax.plot(*log.positions[: k + 1, 0, :2].T, color=LEADER_COLOR, lw=0.9, alpha=0.6)
        ax.plot(*log.positions[k, 0, :2], marker="^", ms=7, color=LEADER_COLOR, ls="none", zorder=7)
        ax.plot(
            *log.p_r[k, :2], marker="+", ms=8, color=PLANNED_COLOR, mew=1.2, ls="none", zorder=8
        )
        _draw_links(ax, scene, k)
        _endpoints(ax, scene, label=False)
        cx = log.positions[k, 0, 0]
        if not np.isfinite(cx):
            cx = float(np.mean(scene.limits[0]))
        _plane_axes(ax, scene, ((cx - half, cx + half), (cy - half, cy + half)))
        mode = int(log.mode[k])
        ax.set_title(
            f"t = {log.t[k]:.1f} s, mode {mode + 1 if mode >= 0 else '?'}, "
            f"$d_r$ = {log.d_r[k]:.2f} m"
        )
    handles = [
        Line2D([], [], marker="^", color=LEADER_COLOR, ls="none", label="leader $p_0$"),
        Line2D([], [], marker="+", color=PLANNED_COLOR, mew=1.2, ls="none", label="planned $p_r$"),
        Line2D([], [], marker="o", color="0.4", ls="none", label="followers $p_i$"),
        Line2D([], [], marker="o", mfc="none", mec="0.4", ls="none", label="slots $p_{r,i}$"),
        Line2D([], [], color="0.25", lw=0.7, label="follower link"),
        Line2D([], [], color="#2e7d32", lw=0.9, ls=(0, (3, 2)), label="leader access"),
        Patch(
            facecolor=mpl.colors.to_rgba(CELL_FACE, 0.2),
            edgecolor=CELL_EDGE,
            lw=0.6,
            label="active corridor",
        ),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncol=4)
    return _save(fig, path)


def flight_gif(scene: PlotScene, path: Path, max_frames: int = GIF_MAX_FRAMES) -> Path:
    """The whole flight as an animated GIF written by Pillow, downsampled to <= max_frames.

    Rendered with blitting: the static scene (axes, obstacles, start and goal) is drawn once and
    each frame only redraws the moving artists onto a copy of it, which keeps a 100-frame GIF to
    about a second of rendering.
    """
    from PIL import Image  # noqa: PLC0415 - only the animation needs Pillow directly

    log = scene.log
    end = scene.sample_at(scene.flight_end())
    # One frame per GIF_FLIGHT_S_PER_FRAME of flight (about 3x real time), at most max_frames.
    wanted = int(np.ceil((log.t[end] - log.t[0]) / GIF_FLIGHT_S_PER_FRAME)) + 1
    frames = np.unique(np.linspace(0, end, max(2, min(max_frames, wanted, end + 1))).round())
    frames = frames.astype(int)
    (x0, x1), (y0, y1) = scene.limits
    fig = Figure(
        figsize=(6.4, max(2.4, 6.4 * (y1 - y0) / (x1 - x0) + 0.5)),
        dpi=GIF_DPI,
        layout="constrained",
    )
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    _draw_obstacles(ax, scene, label=False)
    _endpoints(ax, scene, label=False)
    _plane_axes(ax, scene)
    ax.set_title(" ")  # reserve the title's room in the layout; the text itself is animated
    cells = _draw_cells(ax, [], alpha=0.10)
    links = LineCollection([], colors="0.3", linewidths=0.6, zorder=5)
    ax.add_collection(links)
    trails = [ax.plot([], [], color=c, lw=0.8 * scene.scale, alpha=0.7)[0] for c in scene.colors]
    dots = [
        ax.plot([], [], marker="o", ms=4 * scene.scale, color=c, ls="none", zorder=7)[0]
        for c in scene.colors
    ]
    lead_trail = ax.plot([], [], color=LEADER_COLOR, lw=1.2)[0]
    lead_dot = ax.plot([], [], marker="^", ms=6, color=LEADER_COLOR, ls="none", zorder=8)[0]
    title = ax.text(0.5, 1.02, "", transform=ax.transAxes, ha="center", va="bottom")
    moving = [cells, links, *trails, lead_trail, *dots, lead_dot, title]
    for artist in moving:
        artist.set_animated(True)
    canvas.draw()
    fig.set_layout_engine("none")  # freeze the layout: the background must not move
    background = canvas.copy_from_bbox(fig.bbox)
    images = []
    shown_replan = -2
    for k in frames:
        r = int(scene.active[k])
        if r != shown_replan:
            cells.set_verts(scene.outlines(r) if r >= 0 else [])
            shown_replan = r
        p = log.positions[k, :, :2]
        links.set_segments([np.array([p[s], p[q]]) for s, q in _links(scene, k)])
        for i in range(scene.n):
            trails[i].set_data(*log.positions[: k + 1, i + 1, :2].T)
            dots[i].set_data([p[i + 1, 0]], [p[i + 1, 1]])
        lead_trail.set_data(*log.positions[: k + 1, 0, :2].T)
        lead_dot.set_data([p[0, 0]], [p[0, 1]])
        mode = int(log.mode[k])
        # Plain text (no mathtext): parsing TeX every frame would dominate the rendering time.
        title.set_text(
            f"t = {log.t[k]:5.1f} s   mode {mode + 1 if mode >= 0 else '?'}   "
            f"size d_r = {log.d_r[k]:.2f} m"
        )
        canvas.restore_region(background)
        for artist in moving:
            ax.draw_artist(artist)
        rgb = np.asarray(canvas.buffer_rgba())[:, :, :3]
        images.append(Image.fromarray(rgb).quantize(colors=96, method=Image.Quantize.FASTOCTREE))
    images[0].save(
        path,
        save_all=True,
        append_images=images[1:],
        duration=int(1000 / GIF_FPS),
        loop=0,
        optimize=False,
    )
    return path


FIGURES = (
    ("fig2_trajectories.png", fig_trajectories),
    ("fig3_reference_tracking.png", fig_reference_tracking),
    ("fig4_formation_size.png", fig_formation_size),
    ("fig5_estimator_errors.png", fig_estimator_errors),
    ("fig6_topology.png", fig_topology),
    ("fig7_snapshots.png", fig_snapshots),
)
GIF_NAME = "flight.gif"


def plot_run(run_dir: Path, *, gif: bool = True) -> list[Path]:
    """Draw Figures 2-7 (and the GIF) of a run folder into it; refresh its report. Paths written."""
    from sitl.report import write_report  # noqa: PLC0415 - report is optional for plotting

    run_dir = Path(run_dir)
    log = read_run(run_dir)
    cfg = read_run_config(run_dir)
    if log.n_followers != cfg.n_followers or log.dim != cfg.swarm.dim:
        raise RunFolderError(
            f"{run_dir}: the time series ({log.dim}-D, {log.n_followers} followers) do not match "
            f"config.json ({cfg.swarm.dim}-D, {cfg.n_followers} followers)"
        )
    scene = PlotScene(log, cfg)
    written = []
    with mpl.rc_context(STYLE):
        for name, draw in FIGURES:
            written.append(draw(scene, run_dir / name))
        if gif:
            written.append(flight_gif(scene, run_dir / GIF_NAME))
    write_report(run_dir)
    return written


def plot_cli(run_dir: Path) -> int:
    """`sitl plot RUN_DIR`: draw the figures, print their paths; a bad folder is exit code 2."""
    try:
        paths = plot_run(Path(run_dir))
    except CompanionError as exc:
        print(f"sitl plot: error: {exc}", file=sys.stderr)
        return 2
    for p in paths:
        print(p)
    return 0


__all__ = [
    "FIGURES",
    "GIF_NAME",
    "PlotScene",
    "STYLE",
    "fig_estimator_errors",
    "fig_formation_size",
    "fig_reference_tracking",
    "fig_snapshots",
    "fig_topology",
    "fig_trajectories",
    "flight_gif",
    "plot_cli",
    "plot_run",
]
