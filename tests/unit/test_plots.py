"""Tests of sitl.plots and sitl.report: every figure and the GIF come out of a small run folder,
and a missing or broken folder is one clear error with exit code 2."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from test_runlog import box, small_config, synthetic_log

from companion.config import parse
from sitl.plots import FIGURES, GIF_MAX_FRAMES, GIF_NAME, plot_cli, plot_run
from sitl.report import render_report
from sitl.runlog import ReplanRecord, RunRecorder, write_run


def _two_plans() -> list[ReplanRecord]:
    return [
        ReplanRecord(
            0.0,
            0,
            1.0,
            (box(-1, 6, -1.5, 1.5), box(4, 11, -1.5, 1.5)),
            np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]]),
        ),
        ReplanRecord.failed(3.0, 1, "no path"),
        ReplanRecord(6.0, 2, 0.8, (box(5, 11, -1.5, 1.5),), np.array([[6.0, 0.0], [10.0, 0.0]])),
    ]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = small_config()
    log = synthetic_log(
        cfg,
        replans=_two_plans(),
        size=lambda t: 1.0 - 0.04 * min(t, 5.0),
        estimator_error=lambda t: 0.3 * np.exp(-t),
    )
    out = tmp_path_factory.mktemp("run")
    write_run(out, log, cfg)
    return out


def test_plot_cli_writes_every_figure_and_the_gif(
    run_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert plot_cli(run_dir) == 0
    paths = [Path(p) for p in capsys.readouterr().out.split()]
    names = [p.name for p in paths]
    assert names == [name for name, _ in FIGURES] + [GIF_NAME]
    for p in paths[:-1]:
        with Image.open(p) as im:
            assert im.format == "PNG"
            w, h = im.size
            assert w >= 600 and h >= 300, (p.name, im.size)
            # Not a blank canvas: a drawn figure has many distinct colours.
            assert len(im.convert("RGB").getcolors(maxcolors=1 << 16) or range(1 << 16)) > 50
    with Image.open(paths[-1]) as gif:
        assert gif.format == "GIF" and 1 < gif.n_frames <= GIF_MAX_FRAMES
    assert paths[-1].stat().st_size < 5_000_000
    report = (run_dir / "report.md").read_text()
    for name in names:
        assert f"]({name})" in report


def test_plot_cli_on_a_bad_folder_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert plot_cli(tmp_path / "missing") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a folder" in err
    (tmp_path / "empty").mkdir()
    assert plot_cli(tmp_path / "empty") == 2
    assert "timeseries.npz: missing" in capsys.readouterr().err


def test_a_3d_run_is_drawn_from_the_top(tmp_path: Path) -> None:
    cfg = parse(
        {
            "swarm": {
                "name": "cube",
                "dim": 3,
                "start": [0.0, 0.0, -2.0],
                "goal": [6.0, 0.0, -2.0],
                "dt_s": 0.2,
            },
            "obstacles": [
                {"sphere": [3.0, 1.5, -2.0, 0.5]},
                {"box": [4.0, -2.5, -3.0, 5.0, -1.5, -1.0]},
            ],
            "formation": {"angles_deg": [90.0, 90.0], "azimuth_deg": [90.0, 270.0]},
            "network": {"modes": [{"edges": [[1, 2]], "leader_access": [1]}]},
        }
    )
    c = np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])
    rec = RunRecorder("cube", 3, 2, directions=c)
    for k in range(31):
        p_r = np.array([0.2 * k, 0.0, -2.0])
        pos = np.vstack([p_r, p_r + c])
        rec.append(
            0.2 * k, pos, np.zeros((3, 3)), p_r, 1.0, np.tile(p_r, (2, 1)), [1.0, 1.0], p_r + c, 0
        )
    A = np.vstack([np.eye(3), -np.eye(3)])
    rec.add_replan(
        ReplanRecord(
            0.0,
            0,
            1.0,
            ((A, np.array([7, 1.5, 0, 1, 1.5, 4.0])),),
            np.array([[0.0, 0.0, -2.0], [6.0, 0.0, -2.0]]),
        )
    )
    write_run(tmp_path, rec.build(), cfg)
    paths = plot_run(tmp_path, gif=False)
    assert len(paths) == len(FIGURES) and all(p.stat().st_size > 10_000 for p in paths)


def test_report_states_the_outcome_and_metrics() -> None:
    table = {"swarm": {"name": "demo", "dim": 2}, "formation": {"angles_deg": [0, 90]}}
    ok = render_report(
        table,
        {
            "reached_goal": True,
            "collisions": 0,
            "corridor_violations": 0,
            "time_to_goal_s": 31.25,
            "messages": {"sent": 5, "delivered": 4, "dropped": 1, "rejected": {}},
        },
        ["fig2_trajectories.png"],
    )
    assert "**SUCCESS**" in ok and "| 31.25 | s |" in ok and "1 dropped" in ok
    assert "![fig2_trajectories](fig2_trajectories.png)" in ok
    bad = render_report(
        table,
        {"reached_goal": False, "collisions": 2, "corridor_violations": 0, "time_to_goal_s": None},
    )
    assert "**FAILED**" in bad and "2 collision episode(s)" in bad and "| n/a |" in bad
    assert "sitl plot" in bad  # no figures yet: says how to draw them
