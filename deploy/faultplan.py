"""The launcher's fault plan: executes the process faults of ``Scenario.faults`` at their
simulation time and publishes every event (process and link) as a FAULT_EVENT (docs/faults.md).

The launcher knows the simulation time from the world's FORMATION_TICKs (every step, so an
event is executed at the first step the launcher sees at or after its ``at_s``; in lockstep the
world runs several steps while a signal is being sent: the event's ``step`` says when it really
happened). The end of a ``stop`` of the world or of the recorder is timed in wall seconds: a
stopped world does not advance the clock, and a lockstep world holds it for a stopped recorder.
"""

from __future__ import annotations

import logging
import signal
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from protocol.messages import FaultAction, FaultEvent, FaultPhase, FaultTarget
from protocol.scenario import FaultSpec, Scenario

log = logging.getLogger("launch")

__all__ = ["FaultRunner", "PlannedEvent"]

_TARGET = {"robot": FaultTarget.ROBOT, "world": FaultTarget.WORLD, "recorder": FaultTarget.RECORDER,
           "router": FaultTarget.ROUTER, "link": FaultTarget.LINK}


@dataclass
class PlannedEvent:
    """One start or end of one plan entry for one target (a robot of a group: one each)."""

    time_s: float  # simulation seconds at which it is due
    index: int  # entry of Scenario.faults
    spec: FaultSpec
    phase: FaultPhase
    robot: int = 0  # the robot it acts on (0: world, recorder, router, link)
    wall_due: float | None = None  # monotonic seconds instead of time_s (ends of a stop of world/recorder)
    done: bool = False

    def target_name(self) -> str:
        return f"robot {self.robot}" if self.robot else self.spec.target_kind()


@dataclass
class FaultRunner:
    """Executes the plan through ``ops``, the launcher's hooks on its children by name:
    ``kill(name, planned, wait=False)``, ``signal(name, sig, planned)``, ``start_again(name,
    wrong_key)`` and ``clone(name)``; ``publish`` sends a FAULT_EVENT. Feed it the world's
    time with :meth:`see` and call :meth:`run_due` after."""

    sc: Scenario
    child_of: Callable[[FaultSpec, int], str]  # the launcher's child name of a target
    ops: Any
    publish: Callable[[FaultEvent], None]
    pending: list[PlannedEvent] = field(default_factory=list)
    executed: list[dict[str, Any]] = field(default_factory=list)
    sim_t: float = -1.0
    step: int = 0

    def __post_init__(self) -> None:
        for i, f in enumerate(self.sc.faults):
            robots = f.robot_ids(self.sc) or (0,)
            for rid in robots:
                self.pending.append(PlannedEvent(f.at_s, i, f, FaultPhase.START, rid))
                if f.duration_s > 0:
                    self.pending.append(PlannedEvent(f.end_s, i, f, FaultPhase.END, rid))
        self.pending.sort(key=lambda e: (e.time_s, e.phase, e.index, e.robot))

    def see(self, step: int, sim_time_s: float) -> None:
        if sim_time_s > self.sim_t:
            self.sim_t, self.step = sim_time_s, step

    def due(self) -> list[PlannedEvent]:
        now = time.monotonic()
        return [e for e in self.pending if not e.done and (
            (e.wall_due is not None and now >= e.wall_due) or (e.wall_due is None and self.sim_t >= e.time_s - 1e-9))]

    def run_due(self) -> None:
        for e in self.due():
            e.done = True
            self._execute(e)

    def not_reached(self) -> list[dict[str, Any]]:
        return [{"fault_index": e.index, "action": e.spec.action, "phase": e.phase.name.lower(),
                 "target": e.spec.target_kind(), "target_system": e.robot, "at_s": e.time_s}
                for e in self.pending if not e.done]

    # ---- one event ---------------------------------------------------------------------------
    def _execute(self, e: PlannedEvent) -> None:
        f, start = e.spec, e.phase == FaultPhase.START
        name = None if f.is_link else self.child_of(f, e.robot)
        what = f.action if start else f"end of {f.action}"
        if not f.is_link:
            if f.action == "kill" or (f.action == "restart" and start):
                self.ops.kill(name, planned=True)
            elif f.action == "term":
                self.ops.signal(name, signal.SIGTERM, planned=True)
            elif f.action == "stop":
                if start:
                    self.ops.signal(name, signal.SIGSTOP, planned=False)
                    if e.robot == 0 and f.target in ("world", "recorder"):
                        self._end_of(e).wall_due = time.monotonic() + f.duration_s
                else:
                    self.ops.signal(name, signal.SIGCONT, planned=False)
            elif f.action == "restart":  # its end
                self.ops.start_again(name, wrong_key=False)
            elif f.action == "clone":
                self.ops.clone(name)
            elif f.action == "misconfigure":
                self.ops.kill(name, planned=True, wait=True)
                self.ops.start_again(name, wrong_key=start)
        planned_s = f.at_s if start else f.end_s
        log.warning("fault %d: %s %s at step %d (t = %.2f s; planned %.2f s)", e.index, what, e.target_name(),
                    self.step, max(self.sim_t, 0.0), planned_s)
        ev = FaultEvent(max(self.step, 0), max(self.sim_t, 0.0), planned_s, e.index,
                        int(FaultAction[f.action.upper()]), int(e.phase), int(_TARGET[f.target_kind()]), e.robot)
        try:
            self.publish(ev)
        except Exception as err:  # the bus may be gone with the router: the run goes on
            log.warning("could not publish the fault event: %s", err)
        self.executed.append({"step": ev.step, "sim_time_s": ev.sim_time_s, "at_s": planned_s, "fault_index": e.index,
                              "action": f.action, "phase": e.phase.name.lower(), "target": f.target_kind(),
                              "target_system": e.robot, "wall_time_ns": time.time_ns()})

    def _end_of(self, e: PlannedEvent) -> PlannedEvent:
        return next(x for x in self.pending if x.index == e.index and x.robot == e.robot and x.phase == FaultPhase.END)


def robot_child_name(sc: Scenario, rid: int) -> str:
    return f"{'leader' if sc.robot(rid).role == 'leader' else 'follower'}{rid}"


def child_name(sc: Scenario, f: FaultSpec, rid: int) -> str:
    return robot_child_name(sc, rid) if rid else f.target

