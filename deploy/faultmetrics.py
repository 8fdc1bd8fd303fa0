"""Per-fault metrics of a run: how fast each fault was detected, when every robot it concerns was
safe, when the formation was back, and how close it came. Pure (numpy only): the inputs are the
run's series, the fault plan's executed events, the world's failsafe events and the robots'
AGENT_STATUS mode changes; :func:`inputs_from_log` gathers them from a log.

    faults = fault_metrics(series, scenario, events, failsafe_events, modes, lost_frames)

One entry per executed fault (plan entry x robot it acts on), in the order of the plan. Times are
seconds after the fault's executed start, on the simulation clock (steps x dt), except where the
world itself is the target: its clock stops with it, so those use the wall clock (send times:
the FAULT_EVENT's and the robots' AGENT_STATUS). Definitions (docs/faults.md, "Fault matrix"):

- ``affected``: the robots the fault concerns: a robot target and the followers that take their
  leader's input from it (with ``orphan_policy = "heal"`` those are retargeted, not stopped:
  only the target); the world: every robot; recorder, router, clone: none (nothing takes
  inputs from them; a clone must be refused).
- ``loss_at_s``: a robot taken down: its first step without a command at or after the fault's
  executed step (the launcher acts on the world's step as it sees it, a step or more late in
  lockstep); else the fault's time. ``detected_after_s`` and ``safe_after_s`` count from it.
- ``detected_after_s``: the first failsafe reaction concerning the fault: a world failsafe event
  (gone / lost / stopped) for the target, or an affected robot's AGENT_STATUS entering FAILSAFE,
  at or after the fault's step (not the target's own: a stopped robot, once continued, reports
  FAILSAFE with the step it was stopped at). None: no reaction (for instance nothing to react to).
- ``safe_after_s``: every affected robot commands (0, 0) or is stopped by the world (a world
  event for it); the latest of their first such steps. A world target: the robots' FAILSAFE
  (they command (0, 0)) in realtime; 0 in lockstep (nothing moves without the world's ticks).
  ``safe_limit_s``: the failsafe timeout that applies, plus one step.
- ``recovered_after_s``: after the fault's end (its end event; the start for an instantaneous
  one), the time until every judged follower's true rho is within ``recover_tol_m`` of its set
  point and stays so until the next fault or the run's end. Judged: every follower except those
  the fault takes down for good and, under ``hold``, their direct followers (they hold by
  design); a follower retargeted by ``heal`` is judged against its healed set point (its new
  leader, at the set point of the robot whose place it takes). None: never within.
- ``min_separation_m``: the smallest true distance between any two robots from the fault's start
  to ``recover_s`` after its end.
- ``max_rho_error_m``: the largest |rho - set point| of the judged followers in that window.
- ``frames_lost``: MAVLink sequence gaps (deploy.logread's counting) of frames sent from the
  fault's start until the next fault's start (a restarted process's counter starts again: its
  jump counts too).
- ``back_after_s``: a robot taken down and brought back: its first command after the end.
- ``v_max_before_mps`` / ``v_max_after_mps``: the target robot's largest commanded v before the
  fault and after its end.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from deploy.verdict import Series, recovery_times, relative_range_bearing

__all__ = ["ModeChange", "fault_metrics", "inputs_from_log", "set_points", "STOPPED_KINDS"]

STOPPED_KINDS = ("gone", "lost", "stopped")  # world failsafe events after which a robot is held at (0, 0)
_DOWN_FOR_GOOD = ("kill", "term")
_OUTAGE = ("stop", "restart", "misconfigure")


@dataclass(frozen=True, slots=True)
class ModeChange:
    """A robot's AGENT_STATUS whose mode differs from its previous one."""

    sysid: int
    step: int  # the status's last_step
    mode: str  # FormationMode name: OK, FAILSAFE, WAITING, ...
    sent_ns: int  # wall clock (Unix ns) when it was sent


def set_points(scenario: Any, ids: Sequence[int], n: int, dt: float,
               failsafe_events: Sequence[Mapping[str, Any]] = ()) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per follower: (leader id, rho_des) at every step, following the world's ``retarget`` events
    (orphan_policy heal): from that step on, the new leader at the set point of the robot just below
    it on the chain (agents/follower/node.py ``_retarget``)."""
    out = {}
    for r in scenario.followers:
        out[r.id] = (np.full(n, r.leader_id, int), np.full(n, r.rho_des_m, float))
    for e in sorted((e for e in failsafe_events if e.get("kind") == "retarget"), key=lambda e: e["step"]):
        fid = int(e["sysid"])
        try:
            new = int(str(e.get("detail", "")).split()[-1])
        except (ValueError, IndexError):
            continue
        if fid not in out:
            continue
        chain, cur = [fid], scenario.robot(fid).leader_id
        while cur != new and scenario.robot(cur).role == "follower":
            chain.append(cur)
            cur = scenario.robot(cur).leader_id
        if cur != new:
            continue
        k = max(0, int(e["step"]))
        out[fid][0][k:] = new
        out[fid][1][k:] = scenario.robot(chain[-1]).rho_des_m
    return out


def _children(scenario: Any, rid: int) -> set[int]:
    return {r.id for r in scenario.followers if r.leader_id == rid}


def _timeout_limit(scenario: Any, action: str, target: str, affected: set[int], rid: int) -> float | None:
    fs, dt = scenario.failsafe, scenario.clock.dt_s
    if target == "world":
        return fs.world_timeout_s + dt if scenario.clock.mode == "realtime" else dt
    if target != "robot" or not affected:
        return None
    if action == "clone":
        return None
    if action == "stop":
        lim = fs.command_timeout_s if scenario.clock.mode == "realtime" else fs.lost_after_misses * dt
        if affected - {rid}:
            lim = max(lim, fs.leader_timeout_s)
        return lim + dt
    # the process dies: its token vanishes at once; its followers hold within leader_timeout_s
    return fs.leader_timeout_s + dt


def fault_metrics(series: Series, scenario: Any, events: Sequence[Mapping[str, Any]],
                  failsafe_events: Sequence[Mapping[str, Any]] = (), modes: Sequence[ModeChange] = (),
                  lost_frames: Sequence[tuple[int, int]] = ()) -> list[dict[str, Any]]:
    """The per-fault metrics (module docstring). ``events``: the executed FAULT_EVENTs
    (deploy.logread.fault_events, or the launcher's list: ``sim_time_s``, ``step``, ``phase``,
    ``action``, ``target``, ``target_system``, ``fault_index``, wall time ``sent_ns`` or
    ``wall_time_ns``); ``failsafe_events``: the world's summary list (kind, sysid, step, detail);
    ``modes``: mode changes of the robots; ``lost_frames``: (sent_ns, frames lost) per gap."""
    t = np.asarray(series.t_s, float)
    n = len(t)
    dt = scenario.clock.dt_s
    ex = scenario.expect
    heal = scenario.failsafe.orphan_policy == "heal"
    col = {rid: i for i, rid in enumerate(series.ids)}
    groups: dict[tuple[int, int], dict[str, Any]] = {}
    for e in events:
        k = (int(e["fault_index"]), int(e["target_system"]))
        g = groups.setdefault(k, {"start": None, "end": None})
        g["start" if e["phase"] == "start" else "end"] = e
    starts = sorted((g["start"] for g in groups.values() if g["start"] is not None),
                    key=lambda e: float(e["sim_time_s"]))
    sp = set_points(scenario, series.ids, n, dt, failsafe_events)
    lost_for_good = {int(e["target_system"]) for e in starts
                     if e["target"] == "robot" and (e["action"] in _DOWN_FOR_GOOD or (
                         e["action"] == "misconfigure" and _spec(scenario, e) is not None
                         and _spec(scenario, e).duration_s == 0))}
    # followers judged on recovery, and their error against the (possibly healed) set point
    judged = [r.id for r in scenario.followers if r.id in col and r.id not in lost_for_good
              and not (not heal and r.leader_id in lost_for_good)]
    err = np.full((n, len(judged)), np.nan)
    for j, fid in enumerate(judged):
        lead, rho_des = sp[fid]
        for lid in set(lead.tolist()):
            if lid not in col:
                continue
            rows = np.nonzero(lead == lid)[0]
            rho, _ = relative_range_bearing(series.poses[rows, col[fid]], series.poses[rows, col[lid]])
            err[rows, j] = rho - rho_des[rows]
    i_pairs, j_pairs = np.triu_indices(len(series.ids), 1)
    out = []
    for (idx, rid), g in sorted(groups.items()):
        e0 = g["start"]
        if e0 is None:
            continue
        action, target = e0["action"], e0["target"]
        spec = _spec(scenario, e0)
        t0, k0 = float(e0["sim_time_s"]), int(e0["step"])
        w0 = _wall(e0)
        if g["end"] is not None:
            t1, w1 = float(g["end"]["sim_time_s"]), _wall(g["end"])
        else:
            t1 = t0 + (spec.duration_s if spec is not None and action not in _DOWN_FOR_GOOD else 0.0)
            w1 = None
        if target == "robot":
            affected = {rid} if action != "clone" else set()
            if action != "clone" and not heal:
                affected |= _children(scenario, rid)
        elif target == "world":
            affected = {r.id for r in scenario.robots}
        else:
            affected = set()
        # A robot's loss starts at the first step it does not command (the launcher sees the
        # world's step a little late, and in lockstep the world runs on while a signal is sent):
        # detection and safe state are timed from there, or from the event if that is later.
        t_loss, k_loss = t0, k0
        if target == "robot" and action in _DOWN_FOR_GOOD + _OUTAGE and rid in col:
            miss = np.nonzero(np.isnan(series.commands[:, col[rid], 0]) & (np.arange(n) >= k0))[0]
            if miss.size and miss[0] > k0:
                k_loss, t_loss = int(miss[0]), float(t[miss[0]])
        world_ev = [fe for fe in failsafe_events if fe.get("kind") in STOPPED_KINDS and int(fe.get("step", -1)) >= k0]
        # a robot target cannot react to its own loss while it is down (a stopped one reports
        # FAILSAFE with its old step once continued): only the world and its followers count
        fs_modes = [mc for mc in modes if mc.mode == "FAILSAFE" and mc.sysid in affected
                    and not (target == "robot" and mc.sysid == rid)]
        # ---- detection
        detected = None
        if target == "world":
            wall = [mc.sent_ns for mc in fs_modes if w0 is not None and mc.sent_ns >= w0]
            if wall:
                detected = (min(wall) - w0) / 1e9
        elif affected:
            cand = [int(fe["step"]) for fe in world_ev if int(fe["sysid"]) == rid]
            cand += [mc.step for mc in fs_modes if mc.step >= k0]
            if cand:
                detected = max(0.0, min(cand) * dt - t_loss)
        # ---- safe state
        safe = None
        if target == "world":
            if scenario.clock.mode != "realtime":
                safe = 0.0
            else:
                firsts = []
                for r in affected:
                    w = [mc.sent_ns for mc in fs_modes if mc.sysid == r and w0 is not None and mc.sent_ns >= w0]
                    firsts.append((min(w) - w0) / 1e9 if w else None)
                safe = None if not firsts or any(x is None for x in firsts) else max(firsts)
        elif affected:
            firsts = []
            for r in affected:
                if r not in col:
                    firsts.append(None)
                    continue
                c = series.commands[:, col[r]]
                zero = (np.abs(c[:, 0]) <= 1e-12) & (np.abs(c[:, 1]) <= 1e-12)
                held = np.zeros(n, bool)
                for fe in world_ev:
                    if int(fe["sysid"]) == r:
                        held |= np.arange(n) >= int(fe["step"])
                ok = np.nonzero((zero | held) & (np.arange(n) >= k0))[0]
                firsts.append(max(0.0, float(t[ok[0]]) - t_loss) if ok.size else None)
            safe = None if any(x is None for x in firsts) else max(firsts)
        # ---- recovery, separation, error
        nxt = min((float(s["sim_time_s"]) for s in starts if float(s["sim_time_s"]) > t0 + 1e-9), default=math.inf)
        rec = None
        if judged and n:
            # the window ends at the next fault's start (a span there closes it)
            spans = [(t0, t1)] + ([(nxt, nxt)] if math.isfinite(nxt) else [])
            rec = recovery_times(t, err, spans, ex.recover_tol_m)[0] if t1 <= t[-1] else None
        win = (t >= t0 - 1e-9) & (t <= t1 + ex.recover_s + 1e-9)
        min_sep = None
        if win.any() and len(series.ids) > 1:
            p = series.poses[win]
            d = np.hypot(p[:, i_pairs, 0] - p[:, j_pairs, 0], p[:, i_pairs, 1] - p[:, j_pairs, 1])
            if np.isfinite(d).any():
                min_sep = float(np.nanmin(d))
        max_err = None
        if win.any() and judged and np.isfinite(err[win]).any():
            max_err = float(np.nanmax(np.abs(err[win])))
        # ---- frames lost from this fault's start to the next one's
        w_next = min((_wall(s) for s in starts if float(s["sim_time_s"]) > t0 + 1e-9 and _wall(s) is not None),
                     default=None)
        frames = None
        if w0 is not None:
            frames = int(sum(k for ns, k in lost_frames if ns >= w0 and (w_next is None or ns < w_next)))
        m: dict[str, Any] = {
            "fault_index": idx, "action": action, "target": _target_name(scenario, e0), "target_system": rid,
            "at_s": t0, "end_s": t1, "loss_at_s": t_loss, "affected": sorted(affected),
            "detected_after_s": detected, "safe_after_s": safe,
            "safe_limit_s": _timeout_limit(scenario, action, target, affected, rid),
            "recovered_after_s": rec, "min_separation_m": min_sep, "max_rho_error_m": max_err,
            "frames_lost": frames, "judged_followers": judged,
        }
        if target == "robot" and rid in col:
            v = series.commands[:, col[rid], 0]
            before = v[t < t0 - 1e-9]
            after = v[t >= t1 - 1e-9]
            m["v_max_before_mps"] = float(np.nanmax(before)) if np.isfinite(before).any() else None
            m["v_max_after_mps"] = float(np.nanmax(after)) if np.isfinite(after).any() else None
            if action in _OUTAGE and g["end"] is not None:
                have = np.nonzero(np.isfinite(v) & (t >= t1 - 1e-9))[0]
                m["back_after_s"] = float(t[have[0]] - t1) if have.size else None
        out.append(m)
    return out


def _spec(scenario: Any, e: Mapping[str, Any]) -> Any:
    i = int(e["fault_index"])
    return scenario.faults[i] if 0 <= i < len(scenario.faults) else None


def _wall(e: Mapping[str, Any]) -> int | None:
    v = e.get("sent_ns", e.get("wall_time_ns"))
    return int(v) if v is not None else None


def _target_name(scenario: Any, e: Mapping[str, Any]) -> str:
    if e["target"] == "robot":
        return f"robot:{int(e['target_system'])}"
    return str(e["target"])


def inputs_from_log(logd: Any, scenario: Any) -> tuple[list[ModeChange], list[tuple[int, int]]]:
    """The robots' mode changes (AGENT_STATUS on their status keys) and the sequence gaps
    (sent_ns, lost) of every key of a decoded log (deploy.logread.LogData)."""
    from deploy.logread import sent_ns
    from protocol import keys
    from protocol import messages as msg
    from protocol.seq import GAP, SeqTracker

    s = scenario.bus.swarm
    modes: list[ModeChange] = []
    for r in scenario.robots:
        last = None
        for f in logd.frames.get(keys.status(s, r.id), ()):
            st = f.msg
            if not isinstance(st, msg.AgentStatus):
                continue
            name = st.mode.name if hasattr(st.mode, "name") else str(st.mode)
            if name != last:
                modes.append(ModeChange(r.id, int(st.last_step), name, sent_ns(f)))
                last = name
    gaps: list[tuple[int, int]] = []
    for key, frames in logd.frames.items():
        tr = SeqTracker()
        for f in sorted(frames, key=lambda f: f.index):
            sender = (f.header.sysid, f.header.compid)
            st = tr._streams.get(sender)
            before = st.lost if st is not None else 0
            if tr.update(sender, f.header.seq) == GAP:
                gaps.append((sent_ns(f), tr._streams[sender].lost - before))
    return modes, gaps
