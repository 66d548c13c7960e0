"""Real-time scheduling of the control loop (`companion.sched`), on this machine's kernel."""

from __future__ import annotations

import logging
import os
import resource
import threading

import pytest

from companion import sched
from companion.cli import main as companion_main

linux_fifo = pytest.mark.skipif(not hasattr(os, "SCHED_FIFO"), reason="SCHED_FIFO is Linux's")
permitted = pytest.mark.skipif(
    not (hasattr(os, "SCHED_FIFO") and sched.realtime_permitted(10)),
    reason="needs root, CAP_SYS_NICE or an rtprio limit",
)


def _policy() -> tuple[int, int]:
    reset = getattr(os, "SCHED_RESET_ON_FORK", 0)
    return os.sched_getscheduler(0) & ~reset, os.sched_getparam(0).sched_priority


@pytest.mark.parametrize("bad", [0, 100, -1, True, 10.0, "10"])
def test_priority_outside_fifo_range_is_refused(bad: object) -> None:
    with pytest.raises(ValueError, match="real-time priority"):
        sched.check_rt_priority(bad)  # type: ignore[arg-type]


def test_cli_names_a_bad_priority_and_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        companion_main(["run", "configs/paper.toml", "--vehicle", "1", "--rt-priority", "0"])
    assert exc.value.code == 2
    assert "--rt-priority: expected an integer 1..99, got '0'" in capsys.readouterr().err


@linux_fifo
def test_none_leaves_the_thread_as_it_is() -> None:
    before = _policy()
    with sched.realtime(None) as state:
        assert state == "normal"
        assert _policy() == before


@permitted
def test_fifo_inside_the_block_and_restored_after() -> None:
    assert _policy() == (os.SCHED_OTHER, 0)
    with sched.realtime(12) as state:
        assert state == "SCHED_FIFO 12"
        assert _policy() == (os.SCHED_FIFO, 12)
    assert _policy() == (os.SCHED_OTHER, 0)


@permitted
def test_threads_it_starts_run_at_normal_priority() -> None:
    """The planner's and the link's workers start from the real-time thread: they must not
    inherit its policy (SCHED_RESET_ON_FORK), or a plan would preempt the ticks."""
    seen: list[tuple[int, int]] = []
    with sched.realtime(10):
        t = threading.Thread(target=lambda: seen.append(_policy()))
        t.start()
        t.join(timeout=10)
        assert _policy() == (os.SCHED_FIFO, 10)
    assert seen == [(os.SCHED_OTHER, 0)]


@linux_fifo
def test_a_refusal_is_one_warning_and_normal_priority(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    def refuse(*_args: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    before = _policy()
    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with caplog.at_level(logging.WARNING, "companion.sched"), sched.realtime(10) as state:
        assert state == "normal (SCHED_FIFO 10 refused: Operation not permitted)"
        assert _policy() == before
    assert [r.levelno for r in caplog.records] == [logging.WARNING]
    assert "needs root, CAP_SYS_NICE or rtprio" in caplog.text


@linux_fifo
def test_permission_follows_root_or_the_rtprio_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    monkeypatch.setattr(resource, "getrlimit", lambda _what: (0, 0))
    assert not sched.realtime_permitted(10)
    monkeypatch.setattr(resource, "getrlimit", lambda _what: (20, 20))
    assert sched.realtime_permitted(10) and not sched.realtime_permitted(21)
    monkeypatch.setattr(os, "geteuid", lambda: 0)
    assert sched.realtime_permitted(99)
