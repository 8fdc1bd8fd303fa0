"""The ground-station bridge end to end: the launcher's swarm (real processes, real Zenoh on
127.0.0.1) with ``--gcs``, and pymavlink's mavutil as the ground station on a UDP port."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from _procs import ROOT, no_orphans  # noqa: E402
from deploy.gcs_core import Origin  # noqa: E402
from deploy.logread import load_log  # noqa: E402
from protocol import keys  # noqa: E402
from protocol.messages import AgentStatus, FormationMode, PoseEstimate, RelativeStateEstimate  # noqa: E402
from protocol.signing import generate_key, save_key  # noqa: E402

ORIGIN = "47.0,8.0,100"
HOLD, FOLLOW = 4, 6


def _listen() -> tuple[object, int]:
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0")
    return conn, conn.port.getsockname()[1]


def test_a_ground_station_sees_four_vehicles_their_estimates_and_holds_one(tmp_path: Path) -> None:
    """Realtime paper run (10 s) with the bridge; the GCS sees heartbeats of systems 1-4 only, no
    sequence gap, positions that are the robots' own estimates (composed here from bus.mcap at the
    same step), and robot 3 stops on SET_MODE HOLD (ACK accepted) and drives on after DO_SET_MODE
    FOLLOW (ACK accepted)."""
    conn, port = _listen()
    out = tmp_path / "run"
    key = tmp_path / "swarm.key"
    save_key(key, generate_key())  # --key-file: the run signs with this key
    argv = [sys.executable, "-m", "deploy.launch", "--out", str(out), "--quiet", "--clock", "realtime",
            "--duration", "10", "--no-report", "--key-file", str(key), "--gcs", f"udpout:127.0.0.1:{port}",
            "--gcs-origin", ORIGIN]
    p = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         stdin=subprocess.DEVNULL)
    seqs: dict[tuple[int, int], list[int]] = {}
    hb: dict[int, list[tuple[float, int, int]]] = {}  # sysid -> (t, custom_mode, system_status)
    local: list[tuple[int, int, float, float]] = []  # (sysid, time_boot_ms, north, east)
    glob: list[tuple[int, int, int, int]] = []
    acks: list[tuple[float, int, int, int]] = []  # (t, sysid, command, result)
    asked: dict[str, float] = {}
    t_first = None
    try:
        t_end = time.monotonic() + 90
        while time.monotonic() < t_end:
            m = conn.recv_match(blocking=True, timeout=0.1)
            now = time.monotonic()
            if m is None:
                if p.poll() is not None:
                    break
                continue
            t = m.get_type()
            if t == "BAD_DATA":
                continue
            t_first = t_first or now
            src = (m.get_srcSystem(), m.get_srcComponent())
            seqs.setdefault(src, []).append(m.get_seq())
            if t == "HEARTBEAT":
                hb.setdefault(src[0], []).append((now, m.custom_mode, m.system_status))
            elif t == "LOCAL_POSITION_NED":
                local.append((src[0], m.time_boot_ms, m.x, m.y))
            elif t == "GLOBAL_POSITION_INT":
                glob.append((src[0], m.time_boot_ms, m.lat, m.lon))
            elif t == "COMMAND_ACK":
                acks.append((now, src[0], m.command, m.result))
            driving = all(hb.get(r) and hb[r][-1][1] in (6, 10) for r in (1, 2, 3, 4))
            if "hold" not in asked and driving and now - t_first > 3.0:
                conn.mav.set_mode_send(3, mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, HOLD)
                asked["hold"] = now
            if "hold" in asked and "resume" not in asked and now - asked["hold"] > 2.5:
                conn.mav.command_long_send(3, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0,
                                           mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, FOLLOW, 0, 0, 0, 0, 0)
                asked["resume"] = now
        rc = p.wait(30)
        stderr = p.stderr.read()
    finally:
        if p.poll() is None:
            p.kill()
        conn.close()
    assert rc == 0, stderr[-3000:]

    # heartbeats of the four robots and of nobody else (world, recorder, launcher, bridge)
    assert sorted(hb) == [1, 2, 3, 4], sorted(hb)
    assert {s for s, _ in seqs} == {1, 2, 3, 4} and {c for _, c in seqs} == {1}
    # no sequence gap on any system, over the whole run
    span = max(ts for v in hb.values() for ts, _, _ in v) - min(ts for v in hb.values() for ts, _, _ in v)
    assert span >= 9.0, span
    for src, s in seqs.items():
        gaps = sum((b - a - 1) % 256 for a, b in zip(s, s[1:]))
        assert gaps == 0, (src, gaps)
    assert conn.mav_loss == 0

    # the hold: ACKs accepted (SET_MODE acked as command 11, as ArduPilot does; then DO_SET_MODE)
    assert "resume" in asked, f"the swarm never drove: {[(r, v[-1]) for r, v in hb.items()]}"
    assert [(s, c, r) for _, s, c, r in acks] == [(3, 11, 0), (3, 176, 0)], acks
    t_hold_ack, t_resume_ack = acks[0][0], acks[1][0]
    assert t_hold_ack - asked["hold"] < 1.0 and t_resume_ack - asked["resume"] < 1.0
    modes3 = [(ts, cm) for ts, cm, _ in hb[3]]
    assert any(cm == HOLD for ts, cm in modes3 if t_hold_ack < ts < asked["resume"])
    assert modes3[-1][1] in (FOLLOW, HOLD)  # FOLLOW after the resume, HOLD (stopped) at the very end
    assert any(cm == FOLLOW for ts, cm in modes3 if ts > t_resume_ack)
    assert not any(cm == HOLD for r in (1, 2, 4) for ts, cm, _ in hb[r] if ts < t_resume_ack)

    log = load_log(out / "bus.mcap")
    s = "formation"
    cmds3 = {f.msg.step: (f.msg.v_mps, f.msg.w_radps) for f in log.frames[keys.cmd(s, 3)]}
    status3 = [(f.msg.last_step, f.msg.mode) for f in log.frames[keys.status(s, 3)] if type(f.msg) is AgentStatus]
    held = [k for k, m in status3 if m == FormationMode.HOLD]
    resumed = [k for k, m in status3 if m == FormationMode.OK and held and k > held[0]]
    assert held and resumed, status3
    k0, k1 = held[0], resumed[0]
    assert k1 - k0 >= 200  # held ~2.5 s at 100 Hz
    assert all(cmds3[k] == (0.0, 0.0) for k in range(k0, k1) if k in cmds3)
    assert sum(1 for k in range(k0, k1) if k in cmds3) >= 0.9 * (k1 - k0)
    assert any(cmds3.get(k, (0.0, 0.0))[0] > 0.0 for k in range(k1, k1 + 100))  # drives again

    # positions: the robots' own estimates, composed here from the log at the step the GCS was told
    pe = {f.msg.step: f.msg for f in log.frames[keys.estimate(s, 1)] if type(f.msg) is PoseEstimate}
    rse = {r: {f.msg.step: f.msg for f in log.frames[keys.estimate(s, r)] if type(f.msg) is RelativeStateEstimate}
           for r in (2, 3, 4)}
    truth = {}
    for frames in log.of_kind("truth").values():
        for f in frames:
            for rid, x, y, th in f.msg.entries():
                truth[(rid, f.msg.step)] = (x, y)
    assert truth

    def pose(rid: int, k: int):
        if rid == 1:
            e = pe.get(k)
            return None if e is None else (e.x_m, e.y_m, e.theta_rad)
        e, lead = rse[rid].get(k), pose(rid - 1, k)
        if e is None or lead is None:
            return None
        th = lead[2] - e.alpha_rad
        return (lead[0] - e.rho_m * math.cos(th + e.phi_rad), lead[1] - e.rho_m * math.sin(th + e.phi_rad), th)

    checked = {1: 0, 2: 0, 3: 0, 4: 0}
    err, rel_err = [], []
    for sysid, t_ms, north, east in local:
        k = round(t_ms / 10)
        ref = pose(sysid, k)
        assert ref is not None, (sysid, k)
        assert abs(north - ref[1]) < 1e-5 and abs(east - ref[0]) < 1e-5, (sysid, k, north, east, ref)
        tx, ty = truth[(sysid, k)]
        err.append(math.hypot(east - tx, north - ty))
        if sysid > 1:  # the follower's place relative to its leader, as shown, against the truth
            lead, (lx, ly) = pose(sysid - 1, k), truth[(sysid - 1, k)]
            rel_err.append(math.hypot((east - lead[0]) - (tx - lx), (north - lead[1]) - (ty - ly)))
        checked[sysid] += 1
    assert min(checked.values()) >= 50, checked
    # what they believe is near the truth: the paper's particle filter is coarse (0.48 m RMSE with two
    # landmarks, docs/results.md), the followers' relative estimates are not (cm)
    err.sort()
    rel_err.sort()
    assert err[len(err) // 2] < 0.75 and err[-1] < 1.5, (err[len(err) // 2], err[-1])
    assert rel_err[len(rel_err) // 2] < 0.05 and rel_err[-1] < 0.2, (rel_err[len(rel_err) // 2], rel_err[-1])
    o = Origin(*map(float, ORIGIN.split(",")))
    for sysid, t_ms, lat, lon in glob[::20]:
        ref = pose(sysid, round(t_ms / 10))
        la, lo = o.geodetic(ref[1], ref[0])
        assert abs(lat - la * 1e7) <= 1 and abs(lon - lo * 1e7) <= 1
    assert not log.rejected  # every frame of the run verified with --key-file's key
    assert not no_orphans(str(out))


def test_bad_endpoints_and_origins_are_one_line_errors(tmp_path: Path) -> None:
    for args, expect in ((["udp:1.2.3.4:5"], "bad GCS endpoint 'udp:1.2.3.4:5'"),
                         (["--origin", "95,0"], "bad origin '95,0'"),
                         (["--rate", "0"], "--rate must be in")):
        r = subprocess.run([sys.executable, "-m", "deploy.gcs", *args, "--no-signing"], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)
        lines = [x for x in r.stderr.splitlines() if x.strip()]
        assert r.returncode == 2 and len(lines) == 1 and expect in lines[0], r.stderr
    r = subprocess.run([sys.executable, "-m", "deploy.launch", "--out", str(tmp_path / "x"), "--gcs", "tcp:h"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.strip().startswith("error: --gcs: bad GCS endpoint 'tcp:h'"), r.stderr
