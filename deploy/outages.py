"""Outages the world detected during a run (its failsafe events), and those its fault plan does
not explain: a host cut off, whose robots the verdict then judges as faults (deploy/verdict.py,
``detected_outages``; docs/hosts.md, "The verdict of a partitioned run"). Pure: no I/O."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

__all__ = ["detected_outages", "unplanned_outages"]

_LOSS_KINDS = ("lost", "stopped", "gone")
_BACK_KINDS = ("back", "admitted")


def detected_outages(failsafe_events: Iterable[Mapping[str, Any]], dt_s: float,
                     robot_ids: Iterable[int] | None = None) -> dict[int, list[tuple[float, float]]]:
    """The outages the world detected, from its failsafe events (world_summary.json's
    ``failsafe_events``: kind, sysid, step): per robot, (start_s, end_s) from a loss (``lost``:
    lockstep deadlines missed, ``stopped``: realtime commands too old, ``gone``: its liveliness
    token vanished) to the world taking it back (``back``, or ``admitted`` again), where its token
    vanished on the way (``gone``: the routers closed its link, its host was cut off longer than
    their lease, or its process went and came back). Not outages: a robot lost for good (it stays
    lost), and one stopped and back with its token up all along (its commands were late: a
    stalled process or machine, which ``robots_lost`` judges as before). ``robot_ids``: the
    scenario's robots (other sysids are ignored)."""
    ids = None if robot_ids is None else set(robot_ids)
    down: dict[int, int] = {}
    gone: set[int] = set()
    out: dict[int, list[tuple[float, float]]] = {}
    for e in sorted(failsafe_events, key=lambda e: int(e.get("step", 0))):
        try:
            rid, step, kind = int(e["sysid"]), int(e["step"]), str(e["kind"])
        except (KeyError, TypeError, ValueError):
            continue
        if ids is not None and rid not in ids:
            continue
        if kind in _LOSS_KINDS:
            down.setdefault(rid, step)
            if kind == "gone":
                gone.add(rid)
        elif kind in _BACK_KINDS and rid in down:
            start = down.pop(rid)
            if rid in gone:
                out.setdefault(rid, []).append((start * dt_s, step * dt_s))
            gone.discard(rid)
    return out


def unplanned_outages(detected: Mapping[int, Sequence[tuple[float, float]]], planned: set[int],
                      outages: Mapping[int, Sequence[tuple[float, float]]],
                      fault_spans: Sequence[tuple[float, float]], grace_s: float) -> dict[int, list[tuple[float, float]]]:
    """``detected`` without what the plan explains: robots it takes down for good, and outages
    that overlap one of its faults or of its outages of that robot (widened by ``grace_s``: the
    world detects a loss some steps after it starts, and takes the robot back after it ends)."""
    out: dict[int, list[tuple[float, float]]] = {}
    for rid, spans in detected.items():
        if rid in planned:
            continue
        plan = list(fault_spans) + list(outages.get(rid, ()))
        for a, b in spans:
            if not any(a <= e + grace_s and s - grace_s <= b for s, e in plan):
                out.setdefault(rid, []).append((a, b))
    return out
