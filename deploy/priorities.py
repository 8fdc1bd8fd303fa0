"""Process priorities of a run: which nice level the world and the recorder get, and why.

The world is the physics and the clock: with the realtime clock a tick it misses because a crowd
of robots woke first is late for every robot, so it runs higher when permitted (docs/scale.md:
16 robots, late ticks 9-25 % -> 3-10 %). The recorder runs lower, so that a robot or the world
that wakes always gets a core first (docs/processes.md). With ``--sched-fifo`` the world and
the robots leave the normal class for SCHED_FIFO (the world above the robots), as control loops
run on real robots: the tick is on time however many robots wake at once (docs/scale.md).
Nice levels act only between processes of one session when the kernel groups by session
(``kernel.sched_autogroup_enabled``); the launcher keeps its children in its own session.
"""

from __future__ import annotations

import logging
import os

__all__ = ["WORLD_NICE_REALTIME", "FIFO_WORLD", "FIFO_ROBOT", "can_raise_priority", "can_use_fifo", "fifo_priorities",
           "world_nice", "recorder_nice"]

log = logging.getLogger("launch")

WORLD_NICE_REALTIME = -10
"""The world's default nice increment with the realtime clock."""


def can_raise_priority(n: int) -> bool:
    """Whether a child may run ``n`` (< 0) nice levels higher than this process: root, or
    RLIMIT_NICE allows it."""
    if n >= 0:
        return True
    if os.geteuid() == 0:
        return True
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_NICE)  # the ceiling is 20 - soft
    return soft == resource.RLIM_INFINITY or 20 - soft <= os.getpriority(os.PRIO_PROCESS, 0) + n


FIFO_WORLD = 20
"""The world's SCHED_FIFO priority with --sched-fifo: above every robot, so its tick is never late
behind a crowd of robots that woke at once."""
FIFO_ROBOT = 10
"""Every robot's SCHED_FIFO priority with --sched-fifo. The router, the recorder and the GCS bridge
stay in the normal (CFS) class: Linux keeps 5 % of each second for it (kernel.sched_rt_runtime_us)
and gives it whatever the real-time processes leave."""


def can_use_fifo(prio: int = FIFO_WORLD) -> bool:
    """Whether a child may switch itself to SCHED_FIFO at ``prio``: root, or RLIMIT_RTPRIO allows it."""
    if not hasattr(os, "sched_setscheduler"):
        return False
    if os.geteuid() == 0:
        return True
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return soft == resource.RLIM_INFINITY or soft >= prio


def fifo_priorities(requested: bool) -> dict[str, int]:
    """``--sched-fifo``: the SCHED_FIFO priority by role ("world", "robot"); empty when not
    requested, or (said once) when this user may not (root or RLIMIT_RTPRIO >= FIFO_WORLD)."""
    if not requested:
        return {}
    if not can_use_fifo(FIFO_WORLD):
        log.warning("--sched-fifo: not permitted for this user (root or RLIMIT_RTPRIO >= %d); normal scheduling",
                    FIFO_WORLD)
        return {}
    return {"world": FIFO_WORLD, "robot": FIFO_ROBOT}


def world_nice(requested: int | None, clock_mode: str) -> int:
    """The world's nice increment: ``requested`` (--world-nice), else WORLD_NICE_REALTIME with the
    realtime clock when this user may raise priority, else 0; a raise that is not permitted is
    said and dropped."""
    n = requested
    if n is None:
        n = WORLD_NICE_REALTIME if clock_mode == "realtime" else 0
        if n < 0 and not can_raise_priority(n):
            log.info("the world runs at this process's priority (raising it needs root or RLIMIT_NICE)")
            n = 0
    elif n < 0 and not can_raise_priority(n):
        log.warning("--world-nice %d: not permitted for this user (root or RLIMIT_NICE); the world runs at 0", n)
        n = 0
    return n


def recorder_nice(requested: int | None, clock_mode: str) -> int:
    """The recorder's (and the GCS bridge's) nice increment: ``requested`` (--recorder-nice, at
    least 0), else 10 with the realtime clock and 19 in lockstep (--help says why)."""
    if requested is not None:
        return max(0, requested)
    return 10 if clock_mode == "realtime" else 19
