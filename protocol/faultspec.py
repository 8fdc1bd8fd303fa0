"""A fault plan's entries: :class:`FaultSpec` (one ``[[faults]]`` table of a scenario or of a
``--faults FILE``), the actions and what each kind of target takes, and :func:`load_fault_plan`.
The launcher executes the process faults (deploy/launch.py); every process applies the link
faults to what it receives (protocol/transport/faulty.py). docs/faults.md has the user's view."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from protocol.errors import ScenarioError

if TYPE_CHECKING:
    from protocol.scenario import Scenario

__all__ = ["FAULT_ACTIONS", "FaultSpec", "LINK_FAULT_ACTIONS", "PROCESS_FAULT_ACTIONS", "load_fault_plan"]

PROCESS_FAULT_ACTIONS = ("kill", "term", "stop", "restart", "clone", "misconfigure")
"""Fault actions on processes, executed by the launcher (deploy/launch.py)."""
LINK_FAULT_ACTIONS = ("drop", "delay", "duplicate", "reorder", "corrupt", "partition")
"""Fault actions on links, applied by each process's transport (protocol/transport/faulty.py)."""
FAULT_ACTIONS = PROCESS_FAULT_ACTIONS + LINK_FAULT_ACTIONS

# Which process faults each kind of target takes. A restarted world would start again from step
# 0, which the robots ignore; a restarted recorder would overwrite the log; the world and the
# recorder refuse nothing, so a clone or a wrong key means nothing there.
TARGET_ACTIONS = {
    "robot": PROCESS_FAULT_ACTIONS,
    "world": ("kill", "term", "stop"),
    "recorder": ("kill", "term", "stop"),
    "router": ("kill", "term", "stop", "restart"),
}


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """One ``[[faults]]`` entry: a process fault (the launcher executes it) or a link fault (every
    process's transport applies it; protocol/transport/faulty.py's LinkFault, same field names,
    ``src``/``dst`` for its ``from``/``to``). Times are simulation seconds. docs/faults.md."""

    at_s: float
    action: str  # FAULT_ACTIONS
    # Process faults: "world", "leader", "robot:N", "robots:2-4" or "robots:2,4", "recorder",
    # "router". Link faults: "" (they select frames with key/src/dst, or cut groups).
    target: str = ""
    # stop, restart: > 0 (how long the process is stopped / down); misconfigure: 0 = for good,
    # > 0 = restarted with the right key after it; a link fault: > 0, the window it is active.
    duration_s: float = 0.0
    key: str | None = None  # link: key expression of the frames it selects (None: all)
    src: tuple[int, ...] | None = None  # link: senders' system ids (TOML also `from`)
    dst: tuple[int, ...] | None = None  # link: receiving processes' system ids (TOML also `to`)
    p: float = 1.0  # link: probability per selected frame
    delay_s: float = 0.0  # link, delay: wall seconds
    jitter_s: float = 0.0  # link, delay: +- uniform wall seconds, <= delay_s
    groups: tuple[tuple[int, ...], ...] = ()  # link, partition: disjoint groups of system ids

    @property
    def is_link(self) -> bool:
        return self.action in LINK_FAULT_ACTIONS

    @property
    def end_s(self) -> float:
        """When the fault ends (at_s for an instantaneous one: kill, term, clone, misconfigure for good)."""
        return self.at_s + self.duration_s

    def target_kind(self) -> str:
        """"robot", "world", "recorder", "router" or "link"."""
        if self.is_link:
            return "link"
        return "robot" if self.target == "leader" or self.target.startswith(("robot:", "robots:")) else self.target

    def robot_ids(self, sc: "Scenario") -> tuple[int, ...]:
        """The robots a process fault targets, in order (empty for world, recorder, router, links)."""
        t = self.target
        if t == "leader":
            return (sc.leader_robot.id,)
        if t.startswith("robot:"):
            return (_int_id(t[len("robot:"):], t),)
        if t.startswith("robots:"):
            body = t[len("robots:"):]
            if "-" in body and "," not in body:
                lo, hi = (_int_id(x, t) for x in body.split("-", 1))
                if hi < lo:
                    raise ValueError(f"range {lo}-{hi} is empty")
                return tuple(range(lo, hi + 1))
            ids = tuple(_int_id(x, t) for x in body.split(","))
            if len(set(ids)) != len(ids):
                raise ValueError(f"{t!r} names a robot twice")
            return ids
        return ()

    def link_fault(self) -> Any:
        """This link fault as a :class:`protocol.transport.faulty.LinkFault` (ValueError if invalid)."""
        from protocol.transport.faulty import LinkFault

        return LinkFault(
            action=self.action, at_s=self.at_s, duration_s=self.duration_s, key=self.key,
            src=None if self.src is None else frozenset(self.src),
            dst=None if self.dst is None else frozenset(self.dst), p=self.p, delay_s=self.delay_s,
            jitter_s=self.jitter_s, groups=tuple(frozenset(g) for g in self.groups))


def _int_id(text: str, target: str) -> int:
    text = text.strip()
    if not text.isdigit():
        raise ValueError(f"{text!r} in target {target!r} is not a robot id")
    return int(text)


def load_fault_plan(path: str | Path) -> dict[str, Any]:
    """A ``--faults FILE``: its parsed TOML (``[[faults]]`` and optionally ``seed``), for
    :meth:`Scenario.with_faults`. ScenarioError if the file is missing or not TOML."""
    p = Path(path)
    if not p.is_file():
        raise ScenarioError(f"fault plan not found: {path}")
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{path}: not valid TOML: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(f"{path}: cannot read: {e}") from None
