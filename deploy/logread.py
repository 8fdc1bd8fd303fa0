"""Rebuild a run from its MCAP log: the same :class:`deploy.sim.RunResult` the in-process runner
returns, so :func:`deploy.metrics.run_metrics` and the figures give the log's numbers; and the
bus's health (counts, losses, rejects, latency, liveliness) from the recorder's view.

    run = load_run("run.mcap")          # RunResult
    log = load_log("run.mcap")          # LogData: decoded frames per key, metadata, rejects
    health = bus_health(log)            # dict (the report's "bus" section)

Sources (only frames the recorder accepted; rejected ones are listed on ``_recorder/rejected``):

- poses[k]            TRUE_POSES step k (every used entry) on the ``truth/<id>`` keys (one frame
                      per group of up to 10 robots); TRUE_POSE (step k, robot_id) on
                      ``truth/<robot_id>`` in logs written before TRUE_POSES; k = n is the final state
- commands[k]         UNICYCLE_COMMAND step k on ``<id>/cmd`` (sent by robot id)
- leader_mean/cov/..  POSE_ESTIMATE step k on the leader's ``estimate`` (covariance, n_eff and
                      observability_sv are float32 on the wire, so they match the in-process
                      run to float32 precision only; the mean is float64, exact)
- leader_bearings     LANDMARK_BEARING on the leader's ``bearing`` (NaN where not valid)
- follower_s/P        RELATIVE_STATE_ESTIMATE on each follower's ``estimate``
- follower_meas       RELATIVE_OBSERVATION on each follower's ``relobs``
- follower_true       computed from the true poses (world.sensing.relative_observation), as the
                      in-process runner does
- scenario            the ``scenario`` metadata record (msgpack scenario as JSON)
- filter_time_s       not in the log: NaN

Steps with no frame (a cut log, a lost frame) are NaN.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from deploy import mcap_io
from deploy.sim import RunResult, chain_order
from protocol import keys
from protocol import messages as m
from protocol.errors import DecodeError
from protocol.mavlink import Codec, FrameHeader
from protocol.scenario import Scenario, from_dict
from protocol.seq import SeqTracker

__all__ = ["LogData", "Frame", "load_log", "load_run", "run_from_log", "bus_health", "fault_events", "LogError"]


class LogError(ValueError):
    """The log cannot give what was asked (no scenario metadata, no truth ...)."""


@dataclass(frozen=True, slots=True)
class Frame:
    key: str
    index: int  # recorder's receive index on the key
    log_ns: int
    publish_ns: int
    header: FrameHeader
    msg: m.Message


@dataclass
class LogData:
    path: Path
    complete: bool
    error: str | None
    metadata: dict[str, dict[str, str]]
    frames: dict[str, list[Frame]]  # accepted frames per key, in receive order
    raw_counts: dict[str, int]  # every frame recorded per key (accepted + rejected)
    rejected: dict[str, dict[str, int]]  # key -> reason -> count
    undecodable: dict[str, int]  # frames the recorder accepted but this reader could not decode
    alive_events: list[dict[str, Any]]  # {"key", "alive", "sysid", "log_ns"}
    stats: list[dict[str, Any]] = field(default_factory=list)  # the recorder's stats records

    def scenario(self) -> Scenario:
        md = self.metadata.get("scenario")
        if not md or "json" not in md:
            raise LogError(f"{self.path}: no scenario metadata record (was the world serving it?)")
        return from_dict(json.loads(md["json"]))

    def swarm(self) -> str | None:
        return self.metadata.get("run", {}).get("swarm")

    def of_kind(self, kind: str) -> dict[str, list[Frame]]:
        out = {}
        for k, v in self.frames.items():
            try:
                if keys.parse(k).kind == kind:
                    out[k] = v
            except ValueError:
                continue
        return out


def load_log(path: str | Path) -> LogData:
    """Decode every raw frame of the log (finished or cut) that the recorder did not reject."""
    c = mcap_io.read_log(path)
    rej_topic = [cid for cid, ch in c.channels.items() if ch.topic == mcap_io.REJECTED_TOPIC]
    rejected_idx: set[tuple[str, int]] = set()
    rejected: dict[str, dict[str, int]] = {}
    alive: list[dict[str, Any]] = []
    stats: list[dict[str, Any]] = []
    raw_ids = {cid for cid, ch in c.channels.items() if mcap_io.is_raw_channel(ch)}
    alive_ids = {cid for cid, ch in c.channels.items() if ch.metadata.get("kind") == "liveliness"}
    stats_ids = {cid for cid, ch in c.channels.items() if ch.topic == mcap_io.STATS_TOPIC}
    for msg in c.messages:
        if msg.channel_id in rej_topic:
            r = json.loads(bytes(msg.data))
            rejected_idx.add((r["key"], int(r["index"])))
            per = rejected.setdefault(r["key"], {})
            per[r["reason"]] = per.get(r["reason"], 0) + 1
        elif msg.channel_id in alive_ids:
            e = json.loads(bytes(msg.data))
            e["log_ns"] = msg.log_time
            alive.append(e)
        elif msg.channel_id in stats_ids:
            stats.append(json.loads(bytes(msg.data)))
    # Structure only (no key): the recorder already verified signatures and senders.
    quiet = logging.getLogger("protocol.mavlink")
    old = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        codec = Codec(keys.RECORDER_ID, 190, None)
    finally:
        quiet.setLevel(old)
    frames: dict[str, list[Frame]] = {}
    counts: dict[str, int] = {}
    undecodable: dict[str, int] = {}
    for msg in c.messages:
        if msg.channel_id not in raw_ids:
            continue
        key = c.channels[msg.channel_id].topic
        counts[key] = counts.get(key, 0) + 1
        if (key, msg.sequence) in rejected_idx:
            continue
        try:
            d = codec.decode(bytes(msg.data))
        except DecodeError:
            undecodable[key] = undecodable.get(key, 0) + 1
            continue
        frames.setdefault(key, []).append(Frame(key, msg.sequence, msg.log_time, msg.publish_time, d.header, d.msg))
    return LogData(Path(path), c.complete, c.error, c.metadata, frames, counts, rejected, undecodable, alive, stats)


def _cov3(c6: tuple[float, ...]) -> np.ndarray:
    xx, xy, xt, yy, yt, tt = c6
    return np.array([[xx, xy, xt], [xy, yy, yt], [xt, yt, tt]], dtype=float)


def run_from_log(log: LogData, scenario: Scenario | None = None) -> RunResult:
    """The RunResult of a decoded log (see the module docstring for where each array comes from)."""
    from world.sensing import relative_observation

    sc = scenario if scenario is not None else log.scenario()
    s = sc.bus.swarm
    ids = tuple(sorted(r.id for r in sc.robots))
    col = {rid: i for i, rid in enumerate(ids)}
    truth: dict[tuple[int, int], tuple[float, float, float]] = {}
    for key, frames in log.of_kind(keys.SEG_TRUTH).items():
        kp = keys.parse(key)
        if kp.swarm != s:
            continue
        for f in frames:
            t = f.msg
            if isinstance(t, m.TruePoses):
                for rid, x, y, th in t.entries():
                    if rid in col:
                        truth[(t.step, rid)] = (x, y, th)
            elif isinstance(t, m.TruePose) and t.robot_id == kp.sysid and t.robot_id in col:  # an older log
                truth[(t.step, t.robot_id)] = (t.x_m, t.y_m, t.theta_rad)
    if not truth:
        raise LogError(f"{log.path}: no TRUE_POSES (or TRUE_POSE) frames for swarm {s!r}")
    n_full = sc.n_steps
    last = max(k for k, _ in truth)
    n = n_full if last >= n_full else last  # a cut log: the last step with a truth is the final state
    lead_id = sc.leader_robot.id
    fids = tuple(chain_order(sc))
    res = RunResult.allocate(sc, ids, fids, n)
    poses, commands, lbear = res.poses, res.commands, res.leader_bearings
    lmean, lcov, neff, osv = res.leader_mean, res.leader_cov, res.leader_n_eff, res.leader_obs_sv
    fs, fP, ftrue, fmeas = res.follower_s, res.follower_P, res.follower_true, res.follower_meas
    for (k, rid), p in truth.items():
        if k <= n:
            poses[k, col[rid]] = p
    for rid in ids:
        for f in log.frames.get(keys.cmd(s, rid), ()):
            c = f.msg
            if isinstance(c, m.UnicycleCommand) and c.target_system == rid and f.header.sysid == rid and 0 <= c.step < n:
                commands[c.step, col[rid]] = (c.v_mps, c.w_radps)
    for f in log.frames.get(keys.estimate(s, lead_id), ()):
        e = f.msg
        if isinstance(e, m.PoseEstimate) and 0 <= e.step < n:
            lmean[e.step] = (e.x_m, e.y_m, e.theta_rad)
            lcov[e.step] = _cov3(e.covariance)
            neff[e.step] = e.n_eff
            osv[e.step] = e.observability_sv
    lm_col = {lm.id: j for j, lm in enumerate(sorted(sc.landmarks, key=lambda l: l.id))}
    for f in log.frames.get(keys.bearing(s, lead_id), ()):
        b = f.msg
        if isinstance(b, m.LandmarkBearing) and 0 <= b.step < n and b.landmark_id in lm_col and b.valid:
            lbear[b.step, lm_col[b.landmark_id]] = b.bearing_rad
    for j, fid in enumerate(fids):
        for f in log.frames.get(keys.estimate(s, fid), ()):
            e = f.msg
            if isinstance(e, m.RelativeStateEstimate) and 0 <= e.step < n:
                fs[e.step, j] = (e.rho_m, e.phi_rad, e.alpha_rad)
                fP[e.step, j] = _cov3(e.covariance)
        for f in log.frames.get(keys.relobs(s, fid), ()):
            o = f.msg
            if isinstance(o, m.RelativeObservation) and o.target_system == fid and 0 <= o.step < n:
                fmeas[o.step, j] = (o.phi_rad, o.alpha_rad)
        lid = sc.robot(fid).leader_id
        for k in range(n):
            pf, pl = poses[k, col[fid]], poses[k, col[lid]]
            if np.all(np.isfinite(pf)) and np.all(np.isfinite(pl)):
                ftrue[k, j] = relative_observation(pf, pl)
    return res


def load_run(path: str | Path) -> RunResult:
    """The run recorded in ``path`` (finished or cut log) as a :class:`deploy.sim.RunResult`."""
    return run_from_log(load_log(path))


def fault_events(log: LogData, swarm: str | None = None) -> list[dict[str, Any]]:
    """The fault plan's events the launcher published (FAULT_EVENT on ``swarm/<s>/252/fault``), in
    the order received: ``step``, ``sim_time_s`` (when it was executed), ``at_s`` (when the plan set it),
    ``fault_index`` (entry of the scenario's ``faults``), ``action`` (``"kill"``...), ``phase``
    (``"start"`` or ``"end"``), ``target`` (``"robot"``, ``"world"``, ``"recorder"``, ``"router"``,
    ``"link"``), ``target_system`` (robot id, 0 otherwise), ``log_ns`` (the recorder's receive time), ``sent_ns``
    (the launcher's send time, :func:`sent_ns`)."""
    if swarm is None:
        try:
            swarm = log.scenario().bus.swarm
        except LogError:
            swarm = log.swarm() or "formation"
    out = []
    for f in log.frames.get(keys.fault(swarm), ()):
        e = f.msg
        if not isinstance(e, m.FaultEvent) or f.header.sysid != keys.LAUNCHER_ID:
            continue
        try:
            action, phase, target = (m.FaultAction(e.action).name.lower(), m.FaultPhase(e.phase).name.lower(),
                                     m.FaultTarget(e.target_kind).name.lower())
        except ValueError:
            continue  # a value this reader does not know
        out.append({"step": e.step, "sim_time_s": e.sim_time_s, "at_s": e.at_s, "fault_index": e.fault_index,
                    "action": action, "phase": phase, "target": target, "target_system": e.target_system,
                    "log_ns": f.log_ns, "sent_ns": sent_ns(f)})
    return out


def sent_ns(f: Frame) -> int:
    """When the frame was sent: its MAVLink 2 signing timestamp (the sender's clock, 10 us units)
    if signed, else the recorder's receive time. Latencies from send times do not depend on how far
    behind a loaded recorder runs (receive times of a tick and a command queued together differ by
    microseconds); across hosts they need synchronised clocks."""
    return f.publish_ns if f.header.signed else f.log_ns


def _pct(vals: list[float], q: float) -> float:
    return float(np.percentile(vals, q)) if vals else float("nan")


def bus_health(log: LogData, scenario: Scenario | None = None) -> dict[str, Any]:
    """The report's ``bus`` section, from the log alone.

    - ``frames``: frames recorded per key (accepted and rejected); ``frames_total``
    - ``lost``: missing MAVLink sequence numbers per key (per sender stream, 8-bit, as
      :class:`protocol.seq.SeqTracker` counts them), plus duplicated / reordered
    - ``rejected``: per key and reason, as the recorder's decoder judged them
    - ``latency_tick_to_cmd_us``: send time (:func:`sent_ns`) of robot r's command k minus that of
      tick k (p50, p99, max, count; per robot too)
    - ``ticks``: FORMATION_TICKs recorded; ``missed_deadlines``: from the world's last AGENT_STATUS
    - ``liveliness``: token events (appear/vanish per sysid)
    """
    try:
        sc = scenario if scenario is not None else log.scenario()
        swarm = sc.bus.swarm
    except LogError:
        sc = None
        swarm = log.swarm() or "formation"
    lost: dict[str, dict[str, int]] = {}
    for key, frames in log.frames.items():
        t = SeqTracker()
        for f in frames:
            t.update((f.header.sysid, f.header.compid), f.header.seq)
        lost[key] = t.totals()
    tick_key = keys.tick(swarm)
    tick_ns: dict[int, int] = {}
    for f in log.frames.get(tick_key, ()):
        if isinstance(f.msg, m.Tick):
            tick_ns.setdefault(f.msg.step, sent_ns(f))
    lat_all: list[float] = []
    per_robot: dict[str, dict[str, float]] = {}
    for key, frames in log.of_kind(keys.TOPIC_CMD).items():
        rid = keys.parse(key).sysid
        vals = []
        for f in frames:
            c = f.msg
            if isinstance(c, m.UnicycleCommand) and c.step in tick_ns:
                vals.append((sent_ns(f) - tick_ns[c.step]) / 1e3)
        lat_all.extend(vals)
        per_robot[str(rid)] = {"p50": _pct(vals, 50), "p99": _pct(vals, 99), "count": len(vals)}
    world_status = [f.msg for f in log.frames.get(keys.status(swarm, keys.WORLD_ID), ()) if isinstance(f.msg, m.AgentStatus)]
    statuses: dict[str, Any] = {}
    for key, frames in log.of_kind(keys.TOPIC_STATUS).items():
        st = [f.msg for f in frames if isinstance(f.msg, m.AgentStatus)]
        if st:
            s = st[-1]
            statuses[str(keys.parse(key).sysid)] = {"mode": s.mode.name, "rx_frames": s.rx_frames,
                                                    "rx_rejected": s.rx_rejected, "rx_lost": s.rx_lost,
                                                    "tx_frames": s.tx_frames, "missed_deadlines": s.missed_deadlines,
                                                    "last_step": s.last_step}
    alive: dict[str, dict[str, int]] = {}
    for e in log.alive_events:
        a = alive.setdefault(str(e.get("sysid")), {"appeared": 0, "vanished": 0})
        a["appeared" if e.get("alive") else "vanished"] += 1
    rec_stats = log.stats[-1] if log.stats else {}
    summary = log.metadata.get("recorder.summary", {})
    dropped = int(summary.get("dropped", rec_stats.get("dropped", 0)) or 0)
    lost_total = sum(v["lost"] for v in lost.values())
    return {
        "ticks": len(tick_ns),
        "steps_expected": sc.n_steps if sc is not None else None,
        "missed_deadlines": world_status[-1].missed_deadlines if world_status else None,
        "frames": dict(sorted(log.raw_counts.items())),
        "frames_total": sum(log.raw_counts.values()),
        "lost": lost_total,
        "lost_by_key": {k: v for k, v in sorted(lost.items()) if v["lost"] or v["duplicated"] or v["reordered"]},
        "rejected": sum(sum(v.values()) for v in log.rejected.values()),
        "rejected_by_key": {k: dict(v) for k, v in sorted(log.rejected.items())},
        "recorder_dropped": dropped,
        "latency_tick_to_cmd_us": {"p50": _pct(lat_all, 50), "p99": _pct(lat_all, 99),
                                   "max": max(lat_all) if lat_all else float("nan"), "count": len(lat_all),
                                   "per_robot": per_robot},
        "agent_status": statuses,
        "liveliness": alive,
        "log_complete": log.complete,
        "log_error": log.error,
    }
