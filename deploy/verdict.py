"""The verdict of a run: did it do what its scenario's ``[expect]`` table asks? Pure (numpy only).

    series = Series.from_run(run, bus)     # a RunResult (in-process or rebuilt from a log)
    v = evaluate(series, scenario)         # Verdict: passed, checks, to_dict(), format()

Input is only time series: step times, true poses and commanded (v, w) per robot id, plus what
the world counted (missed deadlines, from its AGENT_STATUS in a log). The formation graph and
every limit come from the scenario (``protocol.scenario.ExpectSpec``, defaults in
docs/verdict.md). The same function judges an in-process run (``deploy.sim.run_in_process``) and a
multi-process one read back from its MCAP log (``deploy.logread.run_from_log`` + ``bus_health``).

Checks (one line each in ``format()``):

- ``settle_rho``: every follower's true rho within ``settle_tol_m`` of rho_des at every step from
  ``settle_s`` to the end; value = worst |rho - rho_des| there;
- ``settle_phi`` (only if ``settle_phi_tol_rad`` is set): the same for wrap(phi - phi_des);
- ``min_separation``: smallest true distance between any two robots over the run >= ``rho_min_m``
  (default control.rho_min_m);
- ``never_backwards``: lowest commanded v of any robot >= ``v_min_mps`` (default
  min(0, control.v_min_mps)), with 1e-9 m/s for rounding;
- ``robots_lost``: steps without a robot's command in the record plus the world's missed
  deadlines, 0 allowed; robots in ``planned_losses`` (a fault plan takes them down) are not
  counted, nor judged on settling;
- ``recovery`` (only with fault spans): after each (start, end) span, the time until every
  follower is back within ``recover_tol_m`` and stays there until the next span or the end,
  at most ``recover_s``;
- ``detected_outages`` (only with ``detected``, informative): the outages the world detected
  and the run did not plan (a host cut off: :func:`detected_outages`), each judged as a fault:
  its missing commands are not lost, its span is one of ``recovery``'s.

True rho and phi are computed here from the poses (phi = bearing of the leader in the follower's
frame, counter-clockwise from its heading: docs/conventions.md, reading 1).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from deploy.outages import detected_outages, unplanned_outages
from protocol.angles import wrap
from protocol.scenario import Scenario

FloatArray = NDArray[np.float64]

__all__ = ["Check", "Verdict", "Series", "evaluate", "outage_ends", "FaultOutcome", "faults_from_events", "detected_outages", "recovery_times", "relative_range_bearing", "V_TOL_MPS"]

# Commands are clipped to exactly control.v_min_mps; this only absorbs rounding of a limit the
# expectation states in other units or arithmetic.
V_TOL_MPS = 1e-9


@dataclass(frozen=True, slots=True)
class Check:
    """One judged property: ``value`` against ``limit`` (None where there is nothing to measure)."""

    name: str
    passed: bool
    value: float | int | None
    limit: float | int | None
    detail: str = ""
    judged: bool = True  # False: nothing to judge in this run (e.g. it ends before settle_s)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "passed": self.passed, "judged": self.judged, "value": _num(self.value),
                "limit": _num(self.limit), "detail": self.detail}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Check:
        return cls(d["name"], bool(d["passed"]), _unnum(d.get("value")), _unnum(d.get("limit")), d.get("detail", ""),
                   bool(d.get("judged", True)))

    def line(self) -> str:
        status = "SKIP" if not self.judged else ("PASS" if self.passed else "FAIL")
        vs = f"{_fmt(self.value)} vs limit {_fmt(self.limit)}" if self.judged else "not judged"
        return f"{status} {self.name:<16} {vs}" + (f"  ({self.detail})" if self.detail else "")


@dataclass(frozen=True, slots=True)
class Verdict:
    checks: list[Check] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    @property
    def failed(self) -> list[str]:
        """Names of the failed checks, in order."""
        return [c.name for c in self.checks if not c.passed]

    def to_dict(self) -> dict[str, Any]:
        return {"passed": self.passed, "failed": self.failed, "checks": [c.to_dict() for c in self.checks]}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Verdict:
        return cls([Check.from_dict(c) for c in d.get("checks", ())])

    def format(self) -> str:
        head = "verdict: PASS" if self.passed else f"verdict: FAIL ({', '.join(self.failed)})"
        return "\n".join([head] + ["  " + c.line() for c in self.checks])


def _num(v: Any) -> Any:
    """JSON-ready: numpy scalars as Python numbers, non-finite floats as strings."""
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return v


def _unnum(v: Any) -> Any:
    if isinstance(v, str):
        try:
            return float(v)
        except ValueError:
            return v
    return v


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


@dataclass(frozen=True)
class Series:
    """What the verdict reads. Step k is at t_s[k]; NaN marks a value the record does not hold.

    t_s (n,); poses (n, R, 3) true [x, y, theta] at step k; commands (n, R, 2) the (v, w) each robot
    commanded for step k; ids the robot id of each column; missed_deadlines the world's count
    (None: not known); vanished liveliness vanish events per robot id (information only: every
    robot's token vanishes when it exits at the end of a run)."""

    t_s: FloatArray
    ids: tuple[int, ...]
    poses: FloatArray
    commands: FloatArray
    missed_deadlines: int | None = None
    vanished: dict[int, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n, r = len(self.t_s), len(self.ids)
        if self.poses.shape != (n, r, 3):
            raise ValueError(f"poses must have shape ({n}, {r}, 3), got {self.poses.shape}")
        if self.commands.shape != (n, r, 2):
            raise ValueError(f"commands must have shape ({n}, {r}, 2), got {self.commands.shape}")

    @classmethod
    def from_run(cls, run: Any, bus: dict[str, Any] | None = None) -> Series:
        """From a ``deploy.sim.RunResult`` (poses has one row more: the final state, dropped) and,
        for a logged run, the report's ``bus`` section (``deploy.logread.bus_health``). Without
        ``bus`` (in process) no deadline can be missed: 0."""
        n = len(run.t_s)
        missed: int | None = 0
        vanished: dict[int, int] = {}
        if bus is not None:
            missed = bus.get("missed_deadlines")
            for sysid, ev in (bus.get("liveliness") or {}).items():
                if str(sysid).isdigit() and int(sysid) in run.ids:
                    vanished[int(sysid)] = int(ev.get("vanished", 0))
        return cls(np.asarray(run.t_s, float), tuple(run.ids), np.asarray(run.poses[:n], float),
                   np.asarray(run.commands, float), missed, vanished)


def relative_range_bearing(follower: FloatArray, leader: FloatArray) -> tuple[FloatArray, FloatArray]:
    """True rho (m) and phi (rad, wrapped) of a follower to its leader from (n, 3) poses."""
    dx = leader[:, 0] - follower[:, 0]
    dy = leader[:, 1] - follower[:, 1]
    return np.hypot(dx, dy), wrap(np.arctan2(dy, dx) - follower[:, 2])


def recovery_times(t_s: FloatArray, err: FloatArray, spans: Sequence[tuple[float, float]],
                   tol: float) -> list[float | None]:
    """Per fault span (start_s, end_s): seconds from end_s until |err| <= tol holds (for every
    column of err) at every step up to the next span's start or the end of the run; None if it
    never does in that window (or the window is empty). err (n,) or (n, F); NaN counts as outside."""
    t = np.asarray(t_s, float)
    e = np.abs(np.asarray(err, float))
    if e.ndim == 1:
        e = e[:, None]
    ok = np.all(e <= tol, axis=1)  # NaN compares False
    order = sorted(range(len(spans)), key=lambda i: spans[i][0])
    out: list[float | None] = [None] * len(spans)
    for pos, i in enumerate(order):
        start, end = spans[i]
        if end < start:
            raise ValueError(f"fault span {spans[i]} ends before it starts")
        nxt = spans[order[pos + 1]][0] if pos + 1 < len(order) else math.inf
        win = np.nonzero((t >= end) & (t < nxt))[0]
        if win.size == 0:
            continue
        bad = np.nonzero(~ok[win])[0]
        if bad.size == 0:
            out[i] = float(t[win[0]] - end)
        elif bad[-1] < win.size - 1:
            out[i] = float(t[win[bad[-1] + 1]] - end)
    return out


def outage_ends(series: Series, outages: Mapping[int, Sequence[tuple[float, float]]],
                steady: int = 1) -> dict[int, list[tuple[float, float]]]:
    """Per robot, each outage (start_s, end_s) of the plan as (start_s, back_s): back_s is the time
    of the robot's first command at or after end_s that starts ``steady`` consecutive steps with
    a command (or runs to the end): a restarted process takes a while to join, in lockstep the
    world does not wait for it, and a robot back from a hang answers stale steps until it has
    caught up with the world; inf if it never comes back."""
    t = series.t_s
    col = {rid: i for i, rid in enumerate(series.ids)}
    out: dict[int, list[tuple[float, float]]] = {}
    for rid, spans in outages.items():
        if rid not in col:
            continue
        have = ~np.isnan(series.commands[:, col[rid], 0])
        # run[i]: consecutive steps with a command from i on
        run = np.zeros(len(have) + 1, int)
        for i in range(len(have) - 1, -1, -1):
            run[i] = run[i + 1] + 1 if have[i] else 0
        for start, end in spans:
            ok = have & (t >= end - 1e-9) & ((run[:-1] >= steady) | (run[:-1] == len(have) - np.arange(len(have))))
            idx = np.nonzero(ok)[0]
            out.setdefault(rid, []).append((float(start), float(t[idx[0]]) if idx.size else math.inf))
    return out


def _merge(spans: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Overlapping or touching fault spans as one: recovery is judged after the last of them."""
    out: list[tuple[float, float]] = []
    for a, b in sorted(spans):
        if out and a <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        else:
            out.append((a, b))
    return out


def _descendants(scenario: Scenario, ids: set[int]) -> set[int]:
    """Followers whose chain of leaders goes through one of ``ids`` (orphans when those are down)."""
    by_id = {r.id: r for r in scenario.robots}
    out = set()
    for r in scenario.followers:
        cur = r
        while cur.role == "follower":
            if cur.leader_id in ids:
                out.add(r.id)
                break
            cur = by_id[cur.leader_id]
    return out - ids


@dataclass(frozen=True)
class FaultOutcome:
    """What a fault plan's executed events mean for the verdict (:func:`faults_from_events`)."""

    planned_losses: frozenset[int] = frozenset()
    fault_spans: tuple[tuple[float, float], ...] = ()
    outages: dict[int, list[tuple[float, float]]] = field(default_factory=dict)
    log_cut: bool = False  # the plan took the recorder down for good: the log may end early


_DOWN = ("kill", "term", "stop", "restart", "misconfigure")


def _from_last_command(series: Series, spans: Mapping[int, Sequence[tuple[float, float]]]) -> dict[int, list[tuple[float, float]]]:
    """Each outage started at the robot's first missing command before the world's detection (it
    detects a loss a timeout after the last command came)."""
    t = series.t_s
    col = {rid: i for i, rid in enumerate(series.ids)}
    out: dict[int, list[tuple[float, float]]] = {}
    for rid, v in spans.items():
        have = ~np.isnan(series.commands[:, col[rid], 0]) if rid in col else None
        for a, b in v:
            if have is not None:
                idx = np.nonzero(have & (t < a - 1e-9))[0]
                if idx.size and idx[-1] + 1 < len(t):
                    a = min(a, float(t[idx[-1] + 1]))
            out.setdefault(rid, []).append((a, b))
    return out


def faults_from_events(events: Sequence[dict[str, Any]], scenario: Scenario) -> FaultOutcome:
    """The verdict's inputs from the FAULT_EVENTs of a run (``deploy.logread.fault_events``, or
    the launcher's own list): robots taken down for good (kill, term, a misconfigure without a
    duration, or a stop/restart/misconfigure whose end the run did not reach) are planned losses;
    robots taken down and brought back have an outage (start, end); every other fault is a span
    (start, end), end = start for an instantaneous one, except the world's kill or term: the run
    ends with it, so there is nothing to recover (no span). Times are the executed ones."""
    starts: dict[tuple[int, int], float] = {}
    ends: dict[tuple[int, int], float] = {}
    action: dict[tuple[int, int], tuple[str, str]] = {}
    for e in events:
        k = (int(e["fault_index"]), int(e["target_system"]))
        (starts if e["phase"] == "start" else ends)[k] = float(e["sim_time_s"])
        action[k] = (e["action"], e["target"])
    lost: set[int] = set()
    log_cut = False
    spans: list[tuple[float, float]] = []
    outages: dict[int, list[tuple[float, float]]] = {}
    for k, t0 in starts.items():
        idx, rid = k
        act, target = action[k]
        spec = scenario.faults[idx] if idx < len(scenario.faults) else None
        end = ends.get(k)
        if target == "world" and act in ("kill", "term"):
            continue  # the run ends with its world: nothing comes after it to recover
        if target == "recorder" and (act in ("kill", "term") or end is None):
            log_cut = True
        if target == "robot" and act in _DOWN:
            for_good = act in ("kill", "term") or (act == "misconfigure" and spec is not None and spec.duration_s == 0)
            if for_good or end is None:
                lost.add(rid)
                spans.append((t0, t0))
            else:
                outages.setdefault(rid, []).append((t0, end))
            continue
        if end is None:
            end = t0 + (spec.duration_s if spec is not None else 0.0)
        if target == "link" and spec is not None:
            # a lossy or cut link: the robots it concerns may miss commands in its window (the
            # world stops them, and back when the frames pass again): an outage, not a loss
            for r in _link_robots(spec, scenario):
                outages.setdefault(r, []).append((t0, max(t0, end)))
        spans.append((t0, max(t0, end)))
    return FaultOutcome(frozenset(lost), tuple(sorted(set(spans))), outages, log_cut)


def _link_robots(spec: Any, scenario: Scenario) -> set[int]:
    """The robots whose commands a link fault can keep from the world: a partition's robots cut
    off from the world's group (every grouped robot if the world is in none), else the rule's
    senders and receivers (every robot when it names neither)."""
    ids = {r.id for r in scenario.robots}
    if spec.groups:
        world_group = next((set(g) for g in spec.groups if 250 in g), None)
        grouped = set().union(*map(set, spec.groups)) & ids
        return grouped - world_group if world_group is not None else grouped
    named = set(spec.src or ()) | set(spec.dst or ())
    return (named & ids) if named - {250} else ids


def evaluate(series: Series, scenario: Scenario, planned_losses: Iterable[int] = (),
             fault_spans: Sequence[tuple[float, float]] = (),
             outages: Mapping[int, Sequence[tuple[float, float]]] | None = None,
             log_cut: bool = False,
             detected: Mapping[int, Sequence[tuple[float, float]]] | None = None) -> Verdict:
    """Judge ``series`` against ``scenario.expect`` (module docstring for each check).

    planned_losses: robot ids a fault plan takes down on purpose for good (not lost, not judged on
    settling, nor are the followers under them, which hold or heal as their failsafe says).
    fault_spans: (start_s, end_s) of each fault; the ``recovery`` check is there only if given,
    and settling is not judged from a span's start to recover_s after its end (recovery is).
    outages: per robot, (start_s, end_s) of the faults that take it down and bring it back
    (stop, restart, a misconfigure with a duration): its missing commands from start_s until it
    is back (:func:`outage_ends`) are not lost, and each such span counts as a fault span that
    ends when the robot is back. log_cut: the plan stopped the recorder for good, so the series
    may end early: settling and recovery are judged up to its last step with truth.
    detected: outages the world detected (:func:`detected_outages`); those the plan does not
    explain are judged as outages too (a host cut off: its robots' missing commands are not
    lost, the formation must recover after they are back) and listed by ``detected_outages``;
    None: not judged (a robot the world lost and took back fails ``robots_lost``)."""
    ex = scenario.expect
    planned = set(planned_losses)
    unplanned: dict[int, list[tuple[float, float]]] = {}
    if detected is not None:
        grace = max(scenario.failsafe.command_timeout_s, scenario.clock.deadline_s * 2) + ex.recover_s
        unplanned = unplanned_outages(detected, planned, outages or {}, fault_spans, grace)
        unplanned = _from_last_command(series, unplanned)
        if unplanned:
            merged = {r: list(v) for r, v in (outages or {}).items()}
            for r, v in unplanned.items():
                merged.setdefault(r, []).extend(v)
            outages = merged
    cut = None  # where a log cut short by its recorder's death ends: judged up to there
    if log_cut:
        have = np.isfinite(series.poses[: len(series.t_s), :, 0]).all(axis=1)
        n = int(np.nonzero(have)[0][-1]) + 1 if have.any() else 0
        series = dataclasses.replace(series, t_s=series.t_s[:n], poses=series.poses[:n],
                                     commands=series.commands[:n])
        cut = float(series.t_s[-1]) if n else 0.0
        spans = [sp for sp in fault_spans if sp[0] <= cut]
        fault_spans = spans
    t = series.t_s
    col = {rid: i for i, rid in enumerate(series.ids)}
    lost_after = max(1, math.ceil(scenario.failsafe.command_timeout_s / scenario.clock.dt_s - 1e-9))
    back = outage_ends(series, outages or {}, steady=lost_after)
    spans = _merge(list(fault_spans) + [sp for v in back.values() for sp in v])
    orphans = _descendants(scenario, planned)
    followers = [r for r in scenario.followers
                 if r.id not in planned and r.id not in orphans and r.id in col and r.leader_id in col]
    rho_err = np.empty((len(t), len(followers)))
    phi_err = np.empty((len(t), len(followers)))
    for j, r in enumerate(followers):
        rho, phi = relative_range_bearing(series.poses[:, col[r.id]], series.poses[:, col[r.leader_id]])
        rho_err[:, j] = rho - r.rho_des_m
        phi_err[:, j] = wrap(phi - r.phi_des_rad)
    excluded = np.zeros(len(t), bool)  # steps in a fault or its recovery: judged by `recovery`
    for start, end in spans:
        excluded |= (t >= start - 1e-9) & (t < end + ex.recover_s)
    checks = [_settle("settle_rho", t, rho_err, followers, ex.settle_s, ex.settle_tol_m, "m", excluded, orphans)]
    if ex.settle_phi_tol_rad is not None:
        checks.append(_settle("settle_phi", t, phi_err, followers, ex.settle_s, ex.settle_phi_tol_rad, "rad",
                              excluded, orphans))
    rho_min = ex.rho_min_m if ex.rho_min_m is not None else scenario.control.rho_min_m
    checks.append(_separation(series, rho_min))
    v_min = ex.v_min_mps if ex.v_min_mps is not None else min(0.0, scenario.control.v_min_mps)
    checks.append(_backwards(series, v_min))
    checks.append(_lost(series, planned, back, lost_after,
                        "planned and detected outages" if unplanned else "planned outages"))
    if spans:
        rec = _recovery(t, rho_err, spans, ex.recover_s, ex.recover_tol_m)
        if cut is not None and (not len(t) or t[-1] < max(e for _, e in spans) + ex.recover_s):
            rec = Check("recovery", True, None, ex.recover_s,
                        f"the log ends at {cut:.2f} s (its recorder stopped): not measurable", judged=False)
        checks.append(rec)
    if cut is not None:
        checks[0] = dataclasses.replace(checks[0], detail=checks[0].detail + f"; the log ends at {cut:.2f} s "
                                        "(its recorder stopped): judged up to there")
    if detected is not None:
        n = sum(len(v) for v in unplanned.values())
        what = "; ".join(f"R{r} {a:.2f}-{b:.2f} s (commanding again from {back_s:.2f} s)"
                         for r in sorted(unplanned)
                         for (a, b), (_, back_s) in zip(unplanned[r], back.get(r, [])[-len(unplanned[r]):]))
        checks.append(Check("detected_outages", True, n, None,
                            ("judged as faults: " + what) if n else "none outside the fault plan", judged=False))
    return Verdict(checks)


def _settle(name: str, t: FloatArray, err: FloatArray, followers: list[Any], settle_s: float, tol: float,
            unit: str, excluded: Any = None, orphans: set[int] = frozenset()) -> Check:
    if not followers:
        note = "; orphans not judged: " + ", ".join(f"R{r}" for r in sorted(orphans)) if orphans else ""
        return Check(name, True, None, tol, "no followers" + note, judged=False)
    win = t >= settle_s - 1e-9
    if excluded is not None:
        win &= ~excluded
    if not win.any():
        end = float(t[-1]) if len(t) else 0.0
        why = (f"the run ends at {end:.2f} s, before settle_s = {settle_s} s" if not (t >= settle_s - 1e-9).any()
               else "every step after settle_s is in a fault or its recovery")
        return Check(name, True, None, tol, why, judged=False)
    e = np.abs(err[win])
    missing = int(np.isnan(e).sum())
    worst = np.where(np.isnan(e), np.inf, e).max(axis=0)  # a step without truth cannot be called settled
    j = int(np.argmax(worst))
    parts = [f"worst R{followers[j].id} {worst[j]:.4g} {unit} after {settle_s:g} s"]
    # when each follower got within tol for good (the last step outside, plus one)
    inside = np.abs(err) <= tol
    last_out = [np.nonzero(~inside[:, c])[0] for c in range(err.shape[1])]
    never = [followers[c].id for c, b in enumerate(last_out) if b.size and b[-1] == len(t) - 1]
    if never:
        parts.append("never within: " + ", ".join(f"R{r}" for r in never))
    else:
        c = int(np.argmax([b[-1] if b.size else -1 for b in last_out]))
        if last_out[c].size:
            parts.append(f"all within since {t[last_out[c][-1] + 1]:.2f} s, R{followers[c].id} last")
        else:
            parts.append("all within throughout")
    if missing:
        parts.append(f"{missing} samples without truth")
    if excluded is not None and excluded.any():
        parts.append(f"{int(excluded.sum())} steps in faults not judged")
    if orphans:
        parts.append("orphans not judged: " + ", ".join(f"R{r}" for r in sorted(orphans)))
    value = float(worst.max())
    return Check(name, bool(value <= tol), value, tol, ", ".join(parts))


def _separation(series: Series, rho_min: float) -> Check:
    p = series.poses
    if p.shape[1] < 2 or p.shape[0] == 0:
        return Check("min_separation", True, None, rho_min, "fewer than two robots", judged=False)
    i, j = np.triu_indices(p.shape[1], 1)
    d = np.hypot(p[:, i, 0] - p[:, j, 0], p[:, i, 1] - p[:, j, 1])  # (n, pairs)
    if np.all(np.isnan(d)):
        return Check("min_separation", False, None, rho_min, "no true poses in the record")
    k, q = np.unravel_index(np.nanargmin(d), d.shape)
    value = float(d[k, q])
    detail = f"R{series.ids[i[q]]}-R{series.ids[j[q]]} at {series.t_s[k]:.2f} s"
    return Check("min_separation", value >= rho_min, value, rho_min, detail)


def _backwards(series: Series, v_min: float) -> Check:
    v = series.commands[:, :, 0]
    if v.size == 0 or np.all(np.isnan(v)):
        return Check("never_backwards", True, None, v_min, "no commands in the record", judged=False)
    k, r = np.unravel_index(np.nanargmin(v), v.shape)
    value = float(v[k, r])
    return Check("never_backwards", value >= v_min - V_TOL_MPS, value, v_min,
                 f"R{series.ids[r]} at {series.t_s[k]:.2f} s")


def _lost(series: Series, planned: set[int], back: Mapping[int, Sequence[tuple[float, float]]] = {},
          lost_after: int = 1, what: str = "planned outages") -> Check:
    """Steps in runs of more than ``lost_after`` consecutive steps without a command (the world
    stops a robot whose newest command is that old: failsafe.command_timeout_s). Shorter runs are
    steps a realtime robot skipped to take the newest one, not a loss."""
    t = series.t_s
    missing: dict[int, int] = {}
    excused = 0
    for c, rid in enumerate(series.ids):
        if rid in planned:
            continue
        gap = np.isnan(series.commands[:, c, 0])
        out = np.zeros(len(t), bool)
        for start, until in back.get(rid, ()):
            out |= (t >= start - 1e-9) & (t < until)
        excused += int((gap & out).sum())
        missing[rid] = _long_runs(gap & ~out, lost_after)
    n_missing = sum(missing.values())
    parts = []
    if n_missing:
        parts.append(f"steps in runs of > {lost_after} without a command: "
                     + ", ".join(f"R{r} {m}" for r, m in missing.items() if m))
    missed = series.missed_deadlines
    value = n_missing
    if missed is None:
        parts.append("world's missed deadlines unknown")
    elif planned or back:
        # The world's count is not per robot: a robot taken down on purpose is missed at least once.
        parts.append(f"world's missed deadlines {missed} (not judged with planned losses or outages)")
    else:
        value += int(missed)
        if missed:
            parts.append(f"world's missed deadlines {missed}")
    if planned:
        parts.append(f"planned losses {sorted(planned)}")
    if excused:
        parts.append(f"{excused} steps of {what} not counted")
    if not parts:
        parts.append("every robot's command at every step")
    return Check("robots_lost", value == 0, value, 0, "; ".join(parts))


def _long_runs(mask: NDArray[np.bool_], longer_than: int) -> int:
    """How many True entries of ``mask`` are in runs of more than ``longer_than`` in a row."""
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    lengths = ends - starts
    return int(lengths[lengths > longer_than].sum())


def _recovery(t: FloatArray, rho_err: FloatArray, spans: Sequence[tuple[float, float]], recover_s: float,
              tol: float) -> Check:
    times = recovery_times(t, rho_err, spans, tol)
    worst = math.inf if any(x is None for x in times) else max(times, default=0.0)
    detail = ", ".join(f"fault {a:g}-{b:g} s: " + ("never" if x is None else f"{x:.2f} s")
                       for (a, b), x in zip(spans, times))
    return Check("recovery", worst <= recover_s, worst, recover_s, f"within {tol} m; {detail}")
