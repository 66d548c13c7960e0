"""A run's short human-readable report (`report.md`): scenario, outcome, metrics, figures.

`render_report` is pure (resolved config table, metrics, figure file names -> Markdown);
`write_report` reads a run folder and writes `report.md` beside the data it describes.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

REPORT_NAME = "report.md"
FIGURE_PATTERNS = ("fig*.png", "*.gif")

# (metrics key, label, unit, number format), in reading order.
METRIC_ROWS: tuple[tuple[str, str, str, str], ...] = (
    ("reached_goal", "leader reached the goal", "", ""),
    ("time_to_goal_s", "time to goal (from formation start)", "s", ".2f"),
    ("goal_distance_final_m", "final distance to the goal", "m", ".3f"),
    ("collisions", "collisions (contact episodes)", "", "d"),
    ("min_obstacle_clearance_m", "min obstacle clearance (vehicle centre)", "m", ".3f"),
    ("min_inter_vehicle_distance_m", "min inter-vehicle distance", "m", ".3f"),
    ("corridor_violations", "corridor violations (samples)", "", "d"),
    ("corridor_first_violation_s", "first corridor violation at", "s", ".2f"),
    ("corridor_worst_depth_m", "worst depth outside the corridor", "m", ".4f"),
    ("formation_size_min_m", "formation size d_r min", "m", ".3f"),
    ("formation_size_max_m", "formation size d_r max", "m", ".3f"),
    ("formation_error_rms_m", "formation error RMS (after transient)", "m", ".3f"),
    ("formation_error_max_m", "formation error max (after transient)", "m", ".3f"),
    ("formation_error_final_m", "formation error final", "m", ".3f"),
    ("leader_error_max_m", "leader tracking error max (after transient)", "m", ".3f"),
    ("estimator_error_max_m", "estimator error max (after transient)", "m", ".4f"),
    ("estimator_error_final_m", "estimator error final", "m", ".4f"),
    ("replans", "replans adopted", "", "d"),
    ("replans_failed", "replans failed", "", "d"),
    ("planner_ms_max", "planner time max", "ms", ".1f"),
    ("mode_switches", "topology mode switches", "", "d"),
    ("deadline_misses", "deadline misses", "", "d"),
    ("delivery_ratio", "message delivery ratio", "", ".3f"),
)


def _fmt(value: Any, spec: str) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if spec and isinstance(value, int | float):
        return format(int(value) if spec == "d" else float(value), spec)
    return str(value)


def _outcome(metrics: Mapping[str, Any]) -> str:
    problems = []
    if not metrics.get("reached_goal"):
        problems.append("the leader did not reach the goal")
    if metrics.get("collisions"):
        problems.append(f"{metrics['collisions']} collision episode(s)")
    if metrics.get("corridor_violations"):
        first = metrics.get("corridor_first_violation_s")
        when = f", the first at t = {first:.2f} s" if isinstance(first, int | float) else ""
        problems.append(f"{metrics['corridor_violations']} corridor-violation sample(s){when}")
    if not problems:
        return (
            "**SUCCESS**: the leader reached the goal with no collision and no corridor violation."
        )
    return "**FAILED**: " + "; ".join(problems) + "."


def _scenario_lines(table: Mapping[str, Any]) -> list[str]:
    swarm = table.get("swarm", {})
    form = table.get("formation", {})
    net = table.get("network", {})
    est = table.get("estimator", {})
    modes = net.get("modes", [])
    return [
        f"- swarm `{swarm.get('name', '?')}`: {swarm.get('dim', '?')}-D, 1 leader + "
        f"{len(form.get('angles_deg', []))} followers, start {swarm.get('start')} -> goal "
        f"{swarm.get('goal')} (tolerance {swarm.get('goal_tolerance_m')} m), "
        f"T_end = {swarm.get('t_end_s')} s, dt = {swarm.get('dt_s')} s, seed {swarm.get('seed')}",
        f"- {len(table.get('obstacles', []))} obstacles; formation d_nom = "
        f"{form.get('d_nom_m')} m, "
        f"d_min = {form.get('d_min_m')} m, size model `{form.get('size_model')}`",
        f"- estimator `{est.get('mode')}` with phi `{est.get('phi')}` (k = {est.get('gain')}, "
        f"eps = {est.get('epsilon')})",
        f"- network: {len(modes)} topology modes, `{net.get('schedule')}` schedule "
        f"(T_s = {net.get('switch_period_s')} s), delays <= {net.get('delay_max_s')} s "
        f"(`{net.get('delay_model')}`), loss {net.get('loss')}",
    ]


def render_report(
    table: Mapping[str, Any], metrics: Mapping[str, Any], figures: Sequence[str] = ()
) -> str:
    """The Markdown report of a run from its resolved config, metrics and figure file names."""
    name = table.get("swarm", {}).get("name", "run")
    lines = [f"# Run report: {name}", "", "## Scenario", "", *_scenario_lines(table), ""]
    lines += ["## Outcome", "", _outcome(metrics), ""]
    lines += ["## Metrics", "", "| metric | value | unit |", "|---|---:|---|"]
    for key, label, unit, spec in METRIC_ROWS:
        if key in metrics:
            lines.append(f"| {label} (`{key}`) | {_fmt(metrics[key], spec)} | {unit} |")
    msgs = metrics.get("messages")
    if isinstance(msgs, Mapping):
        rejected = msgs.get("rejected", {}) or {}
        reasons = ", ".join(f"{k}: {v}" for k, v in sorted(rejected.items())) or "none"
        lines += [
            "",
            f"Messages: {msgs.get('sent', 0)} sent, {msgs.get('delivered', 0)} delivered, "
            f"{msgs.get('dropped', 0)} dropped; rejected: {reasons}.",
        ]
    episodes = metrics.get("collision_episodes") or []
    if episodes:
        lines += ["", "Contact episodes:", ""]
        for e in episodes[:20]:
            who = (
                f"vehicle {e['vehicle']} / obstacle {e['obstacle']}"
                if e.get("kind") == "obstacle"
                else f"vehicles {e.get('vehicles')}"
            )
            lines.append(f"- {who}: {e['t_start_s']:.2f}-{e['t_end_s']:.2f} s")
    lines += ["", "## Figures", ""]
    if figures:
        lines += [f"![{Path(f).stem}]({f})" for f in figures]
    else:
        lines.append("No figures yet: draw them with `sitl plot <this folder>`.")
    lines.append("")
    return "\n".join(lines)


def write_report(run_dir: Path) -> Path:
    """Write `report.md` into a run folder from its config.json, metrics.json and figures."""
    from sitl.runlog import FILES, RunFolderError  # noqa: PLC0415 - runlog imports this module

    run_dir = Path(run_dir)
    data = {}
    for key in ("config", "metrics"):
        path = run_dir / FILES[key]
        try:
            data[key] = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise RunFolderError(f"{path}: missing (is this a run folder?)") from None
        except (OSError, json.JSONDecodeError) as exc:
            raise RunFolderError(f"{path}: unreadable ({exc})") from exc
    figures = sorted({p.name for pat in FIGURE_PATTERNS for p in run_dir.glob(pat)})
    out = run_dir / REPORT_NAME
    out.write_text(render_report(data["config"], data["metrics"], figures), encoding="utf-8")
    return out


__all__ = ["METRIC_ROWS", "REPORT_NAME", "render_report", "write_report"]
