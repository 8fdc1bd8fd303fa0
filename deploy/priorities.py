"""Process priorities of a run: which nice level the world and the recorder get, and why.

The world is the physics and the clock: with the realtime clock a tick it misses because a crowd
of robots woke first is late for every robot, so it runs higher when permitted (docs/scale.md:
16 robots, late ticks 9-25 % -> 3-10 %). The recorder runs lower, so that a robot or the world
that wakes always gets a core first (docs/processes.md).
"""

from __future__ import annotations

import logging
import os

__all__ = ["WORLD_NICE_REALTIME", "can_raise_priority", "world_nice", "recorder_nice"]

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
