"""Real-time scheduling of the control loop (`companion.sched`), on this machine's kernel."""

from __future__ import annotations

import asyncio
import ctypes
import errno
import logging
import os
import resource
import threading
from collections.abc import Callable
from typing import TypeVar

import pytest

from companion import sched
from companion.cli import main as companion_main
from companion.cli_common import load_config
from companion.errors import ConfigError
from companion.node import run_companion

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


# --- time slices ---------------------------------------------------------------------------------

custom_slices = pytest.mark.skipif(
    sched.current_slice_s() is None,
    reason="this kernel reports no time slices (custom slices need Linux 6.12+)",
)
linux_attr = pytest.mark.skipif(
    sched._syscall(0) is None, reason="sched_setattr is Linux's, on a known machine"
)


T = TypeVar("T")


def _in_a_thread(fn: Callable[[], T]) -> T:
    """Run `fn` on a thread of its own: a slice stays with the thread that asked for it, so the
    test runner's own thread keeps its slice."""
    out: list[T] = []
    errors: list[BaseException] = []

    def body() -> None:
        try:
            out.append(fn())
        except BaseException as exc:  # noqa: BLE001 - re-raised on the test's thread
            errors.append(exc)

    t = threading.Thread(target=body)
    t.start()
    t.join(timeout=10)
    if errors:
        raise errors[0]
    return out[0]


@pytest.mark.parametrize("bad", [5e-5, 0.2, -1e-3, True, "1", float("nan")])
def test_slice_outside_what_eevdf_accepts_is_refused(bad: object) -> None:
    with pytest.raises(ValueError, match="time slice"):
        sched.check_slice(bad)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("0.05", "--slice-ms: expected 0 (the kernel's default) or 0.1..100 ms, got 0.05 ms"),
        ("fast", "--slice-ms: expected a number of milliseconds, got 'fast'"),
    ],
)
def test_cli_names_a_bad_slice_and_exits_2(
    text: str, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        companion_main(["run", "configs/paper.toml", "--vehicle", "1", "--slice-ms", text])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


@custom_slices
def test_a_slice_is_reported_inherited_by_later_threads_and_undone_by_zero() -> None:
    def body() -> tuple[float | None, str, float | None, float | None, str, float | None]:
        before = sched.current_slice_s()
        state = sched.time_slice(2e-4)
        now = sched.current_slice_s()
        child: list[float | None] = []
        t = threading.Thread(target=lambda: child.append(sched.current_slice_s()))
        t.start()
        t.join(timeout=10)
        undone = sched.time_slice(0)
        return before, state, now, child[0], undone, sched.current_slice_s()

    mine = sched.current_slice_s()
    before, state, now, child, undone, after = _in_a_thread(body)
    assert state == "slice 0.2 ms"
    assert now == pytest.approx(2e-4) and child == pytest.approx(2e-4)
    assert undone == "default slice" and after == before
    assert sched.current_slice_s() == mine  # the runner's thread was never touched


@linux_attr
def test_a_kernel_that_ignores_slices_is_named(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sched, "current_slice_s", lambda: None)
    state = _in_a_thread(lambda: sched.time_slice(1e-4))
    assert state.startswith("default slice (Linux ")
    assert state.endswith("ignores custom slices (they need 6.12+))")


@linux_attr
def test_a_refused_slice_is_one_warning_and_the_default(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    real = sched._syscall

    class Refusing:
        def syscall(self, *_args: object) -> int:
            ctypes.set_errno(errno.EPERM)
            return -1

    def syscall(index: int) -> tuple[object, int] | None:
        found = real(index)
        return found if index == 1 or found is None else (Refusing(), found[1])

    monkeypatch.setattr(sched, "_syscall", syscall)
    with caplog.at_level(logging.WARNING, "companion.sched"):
        state = _in_a_thread(lambda: sched.time_slice(1e-4))
    assert state == "default slice (sched_setattr: Operation not permitted)"
    assert [r.levelno for r in caplog.records] == [logging.WARNING]


def test_run_companion_names_a_bad_slice_before_touching_the_vehicle() -> None:
    cfg = load_config("configs/paper.toml")
    with pytest.raises(ConfigError, match=r"--slice-ms: time slice: expected 0 .* got 500 ms"):
        asyncio.run(run_companion(cfg, 1, mavlink_url="udpin://127.0.0.1:1", slice_s=0.5))
