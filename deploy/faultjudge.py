"""How a fault-matrix row is judged: its requirements (:class:`Req`, :func:`judge`) against what
docs/faults.md promises, the WARNING it must leave in the right log, and the documented reasons
(:data:`WHY`, :data:`REASONS`) for the requirements a row cannot meet. deploy/faults.py runs the
rows and writes the tables."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any


if TYPE_CHECKING:
    from deploy.faults import Row, RowResult

__all__ = ["REASONS", "Req", "WHY", "judge", "reason", "row_ok"]


# Requirements a row cannot meet, with the reason (measured: docs/faults.md, "Fault matrix").
# Key: (row, clock or "*", requirement).
WHY: dict[str, str] = {}
# Requirements a row cannot meet: (row, clock or "*", requirement) -> a key of WHY. Empty: every
# row of the matrix meets every requirement (docs/faults.md); a reason added here must say why.
REASONS: dict[tuple[str, str, str], str] = {}


def reason(row: str, clock: str, req: str) -> str | None:
    return REASONS.get((row, clock, req)) or REASONS.get((row, "*", req))


@dataclass(frozen=True)
class Req:
    name: str
    passed: bool | None  # None: not judged for this row
    value: Any = None
    limit: Any = None
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "passed": self.passed, "value": self.value, "limit": self.limit, "note": self.note}


_TS = re.compile(r"^(\d\d):(\d\d):(\d\d)(?:\.(\d+))?\s+(\S+)\s+WARNING\s+(.*)$")


def warnings(path: Path) -> list[tuple[float | None, str]]:
    """(seconds of the local day, message) of every WARNING line of a process log."""
    out = []
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return out
    for line in text.splitlines():
        m = _TS.match(line)
        if m:
            h, mi, s, frac = m.group(1), m.group(2), m.group(3), m.group(4) or "0"
            out.append((int(h) * 3600 + int(mi) * 60 + int(s) + float("0." + frac), m.group(6)))
    return out


_LOGS = {"leader": "leader1.log", "robot:3": "follower3.log", "robot:4": "follower4.log"}
_ANY_TS = re.compile(r"^(\d\d):(\d\d):(\d\d)(?:\.(\d+))?\s")


def _restart_time(path: Path) -> float | None:
    """Seconds of the day of the first timestamped line after the first "---- started again"
    marker the launcher writes into a restarted process's log."""
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return None
    seen = False
    for line in lines:
        if line.startswith("---- started again"):
            seen = True
            continue
        m = _ANY_TS.match(line) if seen else None
        if m:
            h, mi, s, frac = m.group(1), m.group(2), m.group(3), m.group(4) or "0"
            return int(h) * 3600 + int(mi) * 60 + int(s) + float("0." + frac)
    return None


def _day_s(ns: int) -> float:
    d = datetime.fromtimestamp(ns / 1e9)
    return d.hour * 3600 + d.minute * 60 + d.second + d.microsecond / 1e6


def expected_warning(row: Row, clock: str, sc_robot_ids: dict[str, int]) -> tuple[str, str]:
    """(log file, regex) of the WARNING that must name the row's fault."""
    rid = {"leader": 1, "robot:3": 3, "robot:4": 4}.get(row.target)
    if row.target in ("leader", "robot:3", "robot:4"):
        if row.heal:
            return "world.log", r"failsafe \(heal\)" if row.target != "leader" else rf"robot {rid} is gone"
        if row.action == "stop":
            return "world.log", rf"failsafe: robot {rid} is {'stopped' if clock == 'realtime' else 'lost'}"
        if row.action == "misconfigure":
            return "world.log", rf"rejecting frames from sysid {rid}\b"
        if row.action == "clone":
            return "launch.log", r"clone1 exited with code 5: refused"
        return "world.log", rf"failsafe: robot {rid} is gone"
    if row.target == "world" and clock == "realtime":
        return "follower2.log", r"failsafe: no sensing from the world"
    if row.target == "recorder" and row.action == "kill":
        return "launch.log", r"the recorder was killed: recovered"
    return "launch.log", rf"fault 0: {row.action} {row.target}"


def judge(res: RowResult, ref_speed: float | None = None) -> list[Req]:
    """The row's requirements (module docstring), each passed / failed / not judged (None)."""
    from protocol.scenario import load

    row, clock = res.row, res.clock
    if res.pending:
        return [Req("ran", None, note=res.pending)]
    sc = load("paper_2lm")
    dt, fs, ex = sc.clock.dt_s, sc.failsafe, sc.expect
    m = res.metrics
    # the launcher exits 0 on a passed verdict, 1 on a failed one (the failed checks are judged
    # below on their own); anything else (a crash, a timeout, no report) is a failure of the row
    v_passed = (m.get("verdict") or {}).get("passed") if m else None
    want = row.expect_rc if v_passed else 1
    reqs = [Req("exit_code", res.rc == want, res.rc, want)]
    if not m:
        reqs.append(Req("metrics", False, note="no metrics.json (the report was not written)"))
        return reqs
    verdict = m.get("verdict") or {}
    sep = next((c for c in verdict.get("checks", ()) if c["name"] == "min_separation"), None)
    rho_min = sc.control.rho_min_m if ex.rho_min_m is None else ex.rho_min_m
    per = res.faults
    seps = [f["min_separation_m"] for f in per if f.get("min_separation_m") is not None]
    whole = sep.get("value") if sep else None
    vals = [v for v in seps + [whole] if isinstance(v, (int, float))]
    reqs.append(Req("min_separation", bool(vals) and min(vals) >= rho_min, min(vals) if vals else None, rho_min))
    if row.is_reference:
        reqs.append(Req("verdict", bool(verdict.get("passed")), ",".join(verdict.get("failed") or ()) or None))
        return _with_reasons(row, clock, reqs)
    if not per:
        reqs.append(Req("fault_executed", False, note="no fault event in the log"))
        return reqs
    for f in per:
        lim = f.get("safe_limit_s")
        if lim is not None and f.get("affected"):
            s = f.get("safe_after_s")
            reqs.append(Req("safe", s is not None and s <= lim + 1e-9, s, lim))
        if row.action == "stop" and row.target in ("leader", "robot:3", "robot:4"):
            lim_d = (fs.command_timeout_s if clock == "realtime" else fs.lost_after_misses * dt) + dt
            d = f.get("detected_after_s")
            reqs.append(Req("hang_detected", d is not None and d <= lim_d + 1e-9, d, lim_d))
        r = f.get("recovered_after_s")
        if row.target == "world" and row.action in ("kill", "term"):
            reqs.append(Req("recovered", None, r, ex.recover_s, "the run ends with the world: nothing to recover"))
        elif row.target == "recorder" and r is None and _log_end_s(m, dt) < f["end_s"] + ex.recover_s:
            reqs.append(Req("recovered", None, r, ex.recover_s,
                            f"the log ends with the recorder at {_log_end_s(m, dt):.2f} s: not measurable"))
        else:
            reqs.append(Req("recovered", r is not None and r <= ex.recover_s + 1e-9, r, ex.recover_s))
        if row.action == "restart" and row.target in ("robot:3", "robot:4"):
            # the bound in force before the fault is the scenario's v_max_mps: the restarted
            # process must apply it again (it fetches the scenario from the world); the peaks
            # before and after are shown (a follower left behind must outrun its leader to
            # catch up, so its pre-fault peak speed is no bound)
            a, b = f.get("v_max_after_mps"), f.get("v_max_before_mps")
            reqs.append(Req("speed_bound", a is not None and a <= sc.control.v_max_mps + 1e-9, a,
                            sc.control.v_max_mps, f"peak v {_f(b)} m/s before, {_f(a)} m/s after"))
    if row.action in ("kill", "term") and row.target in ("leader", "robot:3", "robot:4") and clock == "lockstep" \
            and not row.heal:
        sp = res.speed
        if ref_speed and sp:
            reqs.append(Req("lockstep_speed", sp >= 0.8 * ref_speed, round(sp / ref_speed, 3), 0.8))
        else:
            reqs.append(Req("lockstep_speed", None, sp, 0.8, "no reference run"))
    logname, pattern = expected_warning(row, clock, {})
    logf = res.out / (logname if logname == "launch.log" else f"logs/{logname}")
    w = [(ts, msg) for ts, msg in warnings(logf) if re.search(pattern, msg)]
    if logname == "launch.log" and not w:  # the launcher's own lines have no milliseconds
        text = logf.read_text(errors="replace") if logf.is_file() else ""
        w = [(None, ln) for ln in text.splitlines() if "WARNING" in ln and re.search(pattern, ln)]
    reqs.append(Req("warning", bool(w), f"{logname}: {w[0][1][:80]}" if w else None, pattern))
    if row.action == "misconfigure":
        # from the wrong-key process's first log line (it is on the bus from then: its start-up,
        # 0.5-1 s of imports and session on this machine, is not the world's to shorten), and
        # from the fault event for information
        ev = next((e for e in res.executed.get("executed", ()) if e["phase"] == "start"), None)
        started = _restart_time(res.out / f"logs/{_LOGS.get(row.target, '')}")
        if started is not None and w and w[0][0] is not None:
            # signed, across midnight; its first frames go out before its first log line, so the
            # WARNING may come before it: that is a lag of 0
            lag = max(0.0, (w[0][0] - started + 43200.0) % 86400.0 - 43200.0)
            since = f"{(w[0][0] - _day_s(ev['wall_time_ns'])) % 86400.0:.2f} s after the fault event" if ev else ""
            reqs.append(Req("wrong_key_named", lag <= 1.0, round(lag, 3), 1.0,
                            f"{lag:.2f} s after the wrong-key process's first line, {since}"))
        else:
            reqs.append(Req("wrong_key_named", False, None, 1.0, "no WARNING or no restarted process log"))
    return _with_reasons(row, clock, reqs)


def _with_reasons(row: Row, clock: str, reqs: list[Req]) -> list[Req]:
    """A failed requirement with a documented reason (REASONS) is shown, not counted."""
    out = []
    for q in reqs:
        why = reason(row.name, clock, q.name)
        if q.passed is False and why:
            q = Req(q.name, None, q.value, q.limit, f"not met ({why}: below the table)")
        out.append(q)
    return out


def _log_end_s(m: dict[str, Any], dt: float) -> float:
    """The last step the log holds (its ticks), in seconds."""
    ticks = (m.get("bus") or {}).get("ticks") or 0
    return ticks * dt


def row_ok(reqs: list[Req]) -> bool:
    return all(q.passed is not False for q in reqs)


# ---------------------------------------------------------------------------------------- output


def _f(v: Any, unit: str = "", nd: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, str):
        return v
    if isinstance(v, (list, tuple)):
        return ",".join(map(str, v)) or "-"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return f"{v:.{nd}f}{unit}"
