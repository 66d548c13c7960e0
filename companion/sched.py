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
"""

from __future__ import annotations

import contextlib
import logging
import os
import resource
from collections.abc import Iterator

__all__ = [
    "RT_PRIORITY_MAX",
    "RT_PRIORITY_MIN",
    "check_rt_priority",
    "realtime",
    "realtime_permitted",
]

log = logging.getLogger(__name__)

RT_PRIORITY_MIN, RT_PRIORITY_MAX = 1, 99  # SCHED_FIFO's range on Linux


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
