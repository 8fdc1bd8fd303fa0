"""Link-fault rules: :class:`LinkFault` (what, when, on which frames), :func:`parse_link_faults`
(the ``[[faults]]`` tables of a plan) and :class:`SimClock` (the simulation time a process feeds
to its :class:`~protocol.transport.faulty.FaultyTransport`). protocol/transport/faulty.py applies
them; docs/faults.md has the user's view."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from protocol.transport.keyexpr import validate

__all__ = ["LINK_ACTIONS", "LinkFault", "PROCESS_ACTIONS", "SimClock", "parse_link_faults"]

DROP, DELAY, DUPLICATE, REORDER, CORRUPT, PARTITION = "drop", "delay", "duplicate", "reorder", "corrupt", "partition"
LINK_ACTIONS = (DROP, DELAY, DUPLICATE, REORDER, CORRUPT, PARTITION)
PROCESS_ACTIONS = ("kill", "term", "stop", "restart", "clone", "misconfigure")
"""Actions of ``[[faults]]`` entries that act on processes, not links: :func:`parse_link_faults` skips them."""


# --------------------------------------------------------------------------- rules


def _sysids(name: str, value: Iterable[int]) -> frozenset[int]:
    try:
        ids = frozenset(value)
    except TypeError:
        raise ValueError(f"{name} must be a set of system ids 1..255 (got {value!r})") from None
    if not ids or any(isinstance(i, bool) or not isinstance(i, int) or not 1 <= i <= 255 for i in ids):
        raise ValueError(f"{name} must be a non-empty set of system ids 1..255 (got {sorted(ids, key=repr)!r})")
    return ids


@dataclass(frozen=True, slots=True)
class LinkFault:
    """One link fault rule, active for ``at_s <= clock() < at_s + duration_s``.

    ``key``: key expression of the frames it selects (None: all); ``src``/``dst``: system ids of
    the senders / receiving processes it selects (None: all); ``p``: probability per selected
    frame, in [0, 1]; ``delay_s``, ``jitter_s`` (``delay`` only): wall seconds, 0 <= jitter <=
    delay; ``groups`` (``partition`` only): at least two disjoint, non-empty sets of system ids.
    """

    action: str
    at_s: float
    duration_s: float
    key: str | None = None
    src: frozenset[int] | None = None
    dst: frozenset[int] | None = None
    p: float = 1.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    groups: tuple[frozenset[int], ...] = ()

    def __post_init__(self) -> None:
        def num(name: str, v: Any) -> float:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
                raise ValueError(f"{name} must be a number (got {v!r})")
            return float(v)

        if self.action not in LINK_ACTIONS:
            raise ValueError(f"action must be one of {', '.join(LINK_ACTIONS)} (got {self.action!r})")
        at, dur, p = num("at_s", self.at_s), num("duration_s", self.duration_s), num("p", self.p)
        delay, jitter = num("delay_s", self.delay_s), num("jitter_s", self.jitter_s)
        if not 0 <= at < math.inf:
            raise ValueError(f"at_s must be finite and >= 0 (got {self.at_s!r})")
        if not dur > 0:
            raise ValueError(f"duration_s must be > 0 (got {self.duration_s!r})")
        if not 0 <= p <= 1:
            raise ValueError(f"p must be in [0, 1] (got {self.p!r})")
        if not 0 <= delay < math.inf:
            raise ValueError(f"delay_s must be finite and >= 0 (got {self.delay_s!r})")
        if not 0 <= jitter <= delay:
            raise ValueError(f"jitter_s must be in [0, delay_s={delay}] (got {self.jitter_s!r})")
        if self.action != DELAY and (delay or jitter):
            raise ValueError(f"delay_s and jitter_s apply to action 'delay' only (action {self.action!r})")
        if self.key is not None:
            try:
                validate(self.key)
            except (ValueError, AttributeError, TypeError) as e:
                raise ValueError(f"key must be a key expression (got {self.key!r}): {e}") from None
        src = None if self.src is None else _sysids("src", self.src)
        dst = None if self.dst is None else _sysids("dst", self.dst)
        if self.action == PARTITION:
            if self.key is not None or src is not None or dst is not None:
                raise ValueError("groups select a partition: key, src (from) and dst (to) must be None")
            try:
                groups = tuple(_sysids(f"groups[{i}]", g) for i, g in enumerate(self.groups))
            except TypeError:
                raise ValueError(f"groups must be a sequence of sets of system ids (got {self.groups!r})") from None
            if len(groups) < 2:
                raise ValueError(f"groups must hold at least 2 groups for a partition (got {len(groups)})")
            seen: set[int] = set()
            for g in groups:
                if g & seen:
                    raise ValueError(f"groups must be disjoint: {sorted(g & seen)} in more than one group")
                seen |= g
        else:
            if self.groups:
                raise ValueError(f"groups apply to action 'partition' only (action {self.action!r})")
            groups = ()
        for name, v in (("at_s", at), ("duration_s", dur), ("p", p), ("delay_s", delay), ("jitter_s", jitter),
                        ("src", src), ("dst", dst), ("groups", groups)):
            object.__setattr__(self, name, v)

    @property
    def end_s(self) -> float:
        return self.at_s + self.duration_s

    def active(self, t: float) -> bool:
        return self.at_s <= t < self.at_s + self.duration_s


_TOML_KEYS = {"at_s", "action", "duration_s", "key", "from", "to", "p", "delay_s", "jitter_s", "groups"}
_FIELD = {"from": "src", "to": "dst"}


def _ids(where: str, name: str, v: Any) -> frozenset[int]:
    vs = [v] if isinstance(v, int) and not isinstance(v, bool) else v
    if not isinstance(vs, (list, tuple, set, frozenset)):
        raise ValueError(f"{where}.{name} must be a system id or a list of them (got {v!r})")
    return frozenset(vs)


def parse_link_faults(entries: Sequence[Mapping[str, Any]]) -> list[LinkFault]:
    """The link faults of a TOML file's ``[[faults]]`` tables (a list of dicts), in order.

    Entries with a process action (:data:`PROCESS_ACTIONS`) are skipped; an unknown action or an
    unknown key of a link entry is a one-line ValueError naming the entry (``faults[i]``).
    """
    out: list[LinkFault] = []
    for i, e in enumerate(entries):
        where = f"faults[{i}]"
        if not isinstance(e, Mapping):
            raise ValueError(f"{where} must be a table (got {type(e).__name__})")
        action = e.get("action")
        if action in PROCESS_ACTIONS:
            continue
        if action not in LINK_ACTIONS:
            raise ValueError(f"{where}.action must be one of {', '.join(LINK_ACTIONS + PROCESS_ACTIONS)} (got {action!r})")
        unknown = sorted(set(e) - _TOML_KEYS)
        if unknown:
            raise ValueError(f"{where}: unknown key {unknown[0]!r} for a link fault (known: {', '.join(sorted(_TOML_KEYS))})")
        for req in ("at_s", "duration_s"):
            if req not in e:
                raise ValueError(f"{where}.{req} is required")
        kw: dict[str, Any] = {}
        for k, v in e.items():
            if k in ("from", "to"):
                kw[_FIELD[k]] = _ids(where, k, v)
            elif k == "groups":
                if not isinstance(v, (list, tuple)):
                    raise ValueError(f"{where}.groups must be a list of lists of system ids (got {v!r})")
                kw["groups"] = tuple(_ids(where, "groups", g) for g in v)
            else:
                kw[k] = v
        try:
            out.append(LinkFault(**kw))
        except ValueError as err:
            raise ValueError(f"{where}: {err}") from None
    return out


# --------------------------------------------------------------------------- clock


class SimClock:
    """The simulation time of a process: ``see(t)`` feeds it, ``clock()`` reads it.

    A node calls ``see`` with the time of each step it takes (``step * dt``). Between steps the
    clock runs on at the pace the steps came at lately (real time until two steps have been
    seen): a process that a fault cuts off from the world's steps still sees its fault windows
    end. It never runs backwards. ``extrapolate=False`` (the world, which owns the clock and is
    never cut off from its own steps): exactly the newest step's time; a stall of the world
    (a loaded machine, a lockstep wait) must not start or end a window early.
    """

    __slots__ = ("_t", "_wall", "_rate", "_last", "_now", "_extrapolate")

    def __init__(self, t0: float = 0.0, wall: Callable[[], float] = time.monotonic, extrapolate: bool = True) -> None:
        self._extrapolate = bool(extrapolate)
        self._t = float(t0)
        self._now = wall
        self._wall: float | None = None  # when _t was seen
        self._rate = 1.0  # simulation seconds per wall second, from the recent steps
        self._last = float(t0)  # the newest value returned (monotonic)

    def see(self, t: float) -> None:
        if t <= self._t:
            return
        now = self._now()
        if self._wall is not None and now > self._wall:
            r = (t - self._t) / (now - self._wall)
            self._rate = min(max(0.8 * self._rate + 0.2 * r, 0.1), 100.0)
        self._t, self._wall = float(t), now

    def __call__(self) -> float:
        t = self._t if self._wall is None or not self._extrapolate else \
            self._t + self._rate * max(0.0, self._now() - self._wall - 0.05)
        if t > self._last:
            self._last = t
        return self._last


# --------------------------------------------------------------------------- delivery


