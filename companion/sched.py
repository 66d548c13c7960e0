"""Real-time scheduling for the control loop (Linux SCHED_FIFO), best effort.

A tick is a short burst (~1-2 ms of CPU every period); what ruins its timing is waiting for a core
behind ordinary work. On two cores shared by 25 companions, the SITL and the router (the
24-follower `bench.swarm`), the followers missed 4.7 % of their deadlines at normal priority and
1.3 % under SCHED_FIFO (medians of 11 and 12 runs). So, like an autopilot's own control threads,
a companion's control loop may run under SCHED_FIFO: `companion run --rt-priority N`. It is
opt-in because the loop then runs ahead of every normal process on its computer: where that
computer also simulates the world, the SITL starved when the host lent the VM less CPU
(`sitl.launch`, which therefore leaves its companions at normal priority); on a companion
computer, run the MAVLink router or anything else the flight depends on at least as high.

Only the thread that enters it is real-time, and only while it flies: it enters with
``SCHED_RESET_ON_FORK``, so that every thread it starts (the planner's and the link's workers,
through the loop's default executor) and any child process begins at normal priority; a plan of
tens of milliseconds never preempts a tick. A runaway real-time loop cannot lock the machine up:
the kernel's RT throttling (``kernel.sched_rt_runtime_us``, 95 % by default) always leaves the
rest to normal work.

Without any privilege, a companion may also ask the kernel for short time slices
(`time_slice`, ``companion run --slice-ms``). Linux 6.12+ (EEVDF) gives a task that wants short
slices earlier virtual deadlines, so when it wakes it preempts a task that wants long ones
instead of queueing behind it; its share of the CPU is unchanged (that is what nice values set).
That is the case of one control loop beside heavy work on its computer (vision, mapping): under
three busy loops on two cores, a 5 ms sleep loop's wake-up lateness p99 fell from 2.6-3.1 ms to
0.23-0.43 ms with 0.1 ms slices (`bench/wakeup.py`, medians of 5 and 7 rounds). It is opt-in
because it does not help 25 companions sharing two cores with the SITL: they preempt one another
and the world instead. In the 24-follower `bench.swarm` (``--slice-ms 0.1`` against the default,
seven alternating pairs on a noisy host), the median CPU per companion rose from 4.2 % to 4.8 %
and the median deadline misses from 0.44 % to 3.9 % (worse in five pairs of seven). Older kernels
accept the request and ignore it, which the summary then says.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import logging
import os
import platform
import resource
from collections.abc import Iterator

__all__ = [
    "DEFAULT_SLICE",
    "RT_PRIORITY_MAX",
    "RT_PRIORITY_MIN",
    "SLICE_MAX_S",
    "SLICE_MIN_S",
    "check_rt_priority",
    "check_slice",
    "current_slice_s",
    "realtime",
    "realtime_permitted",
    "time_slice",
]

log = logging.getLogger(__name__)

RT_PRIORITY_MIN, RT_PRIORITY_MAX = 1, 99  # SCHED_FIFO's range on Linux
SLICE_MIN_S, SLICE_MAX_S = 1e-4, 0.1  # the custom slices EEVDF accepts (it clamps to them)
DEFAULT_SLICE = "default slice"  # what `time_slice` reports for the kernel's own slices


def check_rt_priority(priority: int) -> int:
    """`priority` if it is a SCHED_FIFO priority, else ValueError naming the range."""
    if isinstance(priority, bool) or not isinstance(priority, int):
        raise ValueError(f"real-time priority: expected an integer, got {priority!r}")
    if not RT_PRIORITY_MIN <= priority <= RT_PRIORITY_MAX:
        raise ValueError(
            f"real-time priority: expected {RT_PRIORITY_MIN}..{RT_PRIORITY_MAX}, got {priority}"
        )
    return priority


def _supported() -> bool:
    return hasattr(os, "sched_setscheduler") and hasattr(os, "SCHED_FIFO")


def realtime_permitted(priority: int) -> bool:
    """Whether this user may run a thread at SCHED_FIFO `priority`: root, or an RLIMIT_RTPRIO
    of at least it (``/etc/security/limits.conf`` ``rtprio``)."""
    check_rt_priority(priority)
    if not _supported():
        return False
    if os.geteuid() == 0:
        return True
    soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return soft == resource.RLIM_INFINITY or soft >= priority


@contextlib.contextmanager
def realtime(priority: int | None) -> Iterator[str]:
    """Run the calling thread under SCHED_FIFO `priority` inside the block (None: unchanged).

    Yields what the thread runs at, for the logs and the summary: ``"SCHED_FIFO 10"``,
    ``"normal"``, or ``"normal (<why not real-time>)"`` when the system refused (one warning).
    The thread's previous policy is restored on the way out."""
    if priority is None:
        yield "normal"
        return
    check_rt_priority(priority)
    if not _supported():
        why = "SCHED_FIFO is not available on this system"
        log.warning("control loop at normal priority: %s", why)
        yield f"normal ({why})"
        return
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except OSError as exc:  # EPERM: no CAP_SYS_NICE and RLIMIT_RTPRIO below the priority
        why = f"SCHED_FIFO {priority} refused: {exc.strerror or exc}"
        log.warning("control loop at normal priority: %s (needs root, CAP_SYS_NICE or rtprio)", why)
        yield f"normal ({why})"
        return
    log.info("control loop at SCHED_FIFO priority %d", priority)
    try:
        yield f"SCHED_FIFO {priority}"
    finally:
        os.sched_setscheduler(0, before[0], before[1])


# --- time slices (sched_setattr's sched_runtime for a normal thread, Linux 6.12+) --------------

# sched_setattr / sched_getattr by machine; no wrapper in os, and glibc has none before 2.41.
_SYSCALLS = {
    "x86_64": (314, 315),
    "aarch64": (274, 275),
    "riscv64": (274, 275),
    "armv7l": (380, 381),
    "i686": (351, 352),
}
_NORMAL_POLICIES = {
    getattr(os, name) for name in ("SCHED_OTHER", "SCHED_BATCH") if hasattr(os, name)
}


class _SchedAttr(ctypes.Structure):
    """`struct sched_attr` (SCHED_ATTR_SIZE_VER1, 56 bytes)."""

    _fields_ = [
        ("size", ctypes.c_uint32),
        ("sched_policy", ctypes.c_uint32),
        ("sched_flags", ctypes.c_uint64),
        ("sched_nice", ctypes.c_int32),
        ("sched_priority", ctypes.c_uint32),
        ("sched_runtime", ctypes.c_uint64),
        ("sched_deadline", ctypes.c_uint64),
        ("sched_period", ctypes.c_uint64),
        ("sched_util_min", ctypes.c_uint32),
        ("sched_util_max", ctypes.c_uint32),
    ]


def check_slice(seconds: float) -> float:
    """`seconds` if it is 0 (the kernel's default slice) or a slice EEVDF accepts, else
    ValueError naming the range."""
    if isinstance(seconds, bool) or not isinstance(seconds, int | float):
        raise ValueError(f"time slice: expected a number of seconds, got {seconds!r}")
    if seconds != 0 and not SLICE_MIN_S <= seconds <= SLICE_MAX_S:
        raise ValueError(
            f"time slice: expected 0 (the kernel's default) or {1e3 * SLICE_MIN_S:g}.."
            f"{1e3 * SLICE_MAX_S:g} ms, got {1e3 * seconds:g} ms"
        )
    return float(seconds)


@functools.cache
def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)


def _syscall(index: int) -> tuple[ctypes.CDLL, int] | None:
    """libc and the number of sched_setattr (index 0) or sched_getattr (1) on this machine."""
    numbers = _SYSCALLS.get(platform.machine())
    if numbers is None or platform.system() != "Linux":
        return None
    return _libc(), numbers[index]


def _get_attr() -> _SchedAttr:
    call = _syscall(1)
    if call is None:
        raise OSError(f"sched_getattr is not known on {platform.system()} {platform.machine()}")
    libc, number = call
    attr = _SchedAttr()
    if libc.syscall(number, 0, ctypes.byref(attr), ctypes.sizeof(attr), 0) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"sched_getattr: {os.strerror(err)}")
    return attr


def current_slice_s() -> float | None:
    """The calling thread's time slice in seconds as the kernel reports it (its custom slice, or
    the default one); None where it reports none (kernels before 6.12, threads not at a normal
    policy)."""
    try:
        attr = _get_attr()
    except OSError:
        return None
    if attr.sched_policy not in _NORMAL_POLICIES or attr.sched_runtime == 0:
        return None
    return attr.sched_runtime * 1e-9


def time_slice(seconds: float) -> str:
    """Ask the kernel to run the calling thread, and every thread and process it starts
    afterwards, in time slices of `seconds` (0: the kernel's default). Best effort: the nice
    value and policy stay as they are.

    Returns what the thread runs in, for the logs and the summary: ``"slice 0.1 ms"``,
    ``"default slice"``, or ``"default slice (<why not>)"`` when the system refused (one warning)
    or its kernel ignores custom slices (one info line)."""
    check_slice(seconds)
    try:
        attr = _get_attr()
        if attr.sched_policy not in _NORMAL_POLICIES:
            return f"{DEFAULT_SLICE} (not a normal-policy thread)"
        attr.size = ctypes.sizeof(attr)
        attr.sched_flags = 0
        attr.sched_runtime = round(seconds * 1e9)
        libc, number = _syscall(0)  # type: ignore[misc]  # _get_attr found the machine's numbers
        if libc.syscall(number, 0, ctypes.byref(attr), 0) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"sched_setattr: {os.strerror(err)}")
    except OSError as exc:
        why = str(exc.strerror or exc) if exc.errno else str(exc)
        log.warning("time slice left at the kernel's default: %s", why)
        return f"{DEFAULT_SLICE} ({why})"
    if seconds == 0:
        return DEFAULT_SLICE
    got = current_slice_s()
    if got is None or abs(got - seconds) > 1e-9:
        why = f"Linux {platform.release()} ignores custom slices (they need 6.12+)"
        log.info("time slice left at the kernel's default: %s", why)
        return f"{DEFAULT_SLICE} ({why})"
    log.info("time slice %.3g ms", 1e3 * got)
    return f"slice {1e3 * got:.3g} ms"
