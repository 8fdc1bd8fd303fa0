"""The ground-station bridge end to end: the launcher's swarm (real processes, real Zenoh on
127.0.0.1) with ``--gcs``, and pymavlink's mavutil as the ground station on a UDP port."""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

import pytest  # noqa: E402

from _procs import ROOT, no_orphans  # noqa: E402
from deploy.gcs_core import Origin  # noqa: E402
from deploy.logread import load_log  # noqa: E402
from protocol import keys  # noqa: E402
from protocol.messages import AgentStatus, FormationMode, PoseEstimate, RelativeStateEstimate  # noqa: E402
from protocol.signing import generate_key, key_from_passphrase, save_key  # noqa: E402
from protocol.transport.zenoh_transport import free_tcp_endpoint  # noqa: E402

ORIGIN = "47.0,8.0,100"
HOLD, FOLLOW = 4, 6
MISSION = [(2.0, 1.0), (1.5, 2.0)]  # world frame (x east, y north), uploaded as lat/lon from ORIGIN


def _waypoint_scenario(tmp_path: Path) -> Path:
    """The paper scenario with a waypoint leader (heading east to (8, 0)) whose particle filter's
    noise is matched to the world's (cm, not the paper's 0.5 m): it flies the uploaded mission."""
    text = (ROOT / "deploy" / "scenarios" / "paper_2lm.toml").read_text()
    new = text.replace('[leader]\nmode = "profile"', '[leader]\nmode = "waypoints"\nwaypoints = [[8.0, 0.0]]')
    new = new.replace("process_std = [0.05, 0.05, 0.05]", "process_std = [0.005, 0.005, 0.005]")
    assert new.count("process_std = [0.005") == 1 and 'mode = "waypoints"' in new
    p = tmp_path / "waypoints.toml"
    p.write_text(new)
    return p


def _listen() -> tuple[object, int]:
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0")
    return conn, conn.port.getsockname()[1]


class Capture:
    """What the ground station saw on its UDP port, and when."""

    def __init__(self) -> None:
        self.seqs: dict[tuple[int, int], list[int]] = {}
        self.hb: dict[int, list[tuple[float, int, int]]] = {}  # sysid -> (t, custom_mode, system_status)
        self.local: list[tuple[int, int, float, float]] = []  # (sysid, time_boot_ms, north, east)
        self.glob: list[tuple[int, int, int, int]] = []
        self.acks: list[tuple[float, int, int, int]] = []  # (t, sysid, command, result)
        self.mission_acks: list[tuple[float, int, int]] = []  # (t, sysid, type)
        self.mission_requests: list[tuple[int, int]] = []  # (sysid, seq)
        self.texts: list[tuple[int, str]] = []
        self.t_first: float | None = None

    def take(self, m, now: float) -> None:
        t = m.get_type()
        if t == "BAD_DATA":
            return
        self.t_first = self.t_first or now
        src = (m.get_srcSystem(), m.get_srcComponent())
        self.seqs.setdefault(src, []).append(m.get_seq())
        if t == "HEARTBEAT":
            self.hb.setdefault(src[0], []).append((now, m.custom_mode, m.system_status))
        elif t == "LOCAL_POSITION_NED":
            self.local.append((src[0], m.time_boot_ms, m.x, m.y))
        elif t == "GLOBAL_POSITION_INT":
            self.glob.append((src[0], m.time_boot_ms, m.lat, m.lon))
        elif t == "COMMAND_ACK":
            self.acks.append((now, src[0], m.command, m.result))
        elif t == "STATUSTEXT":
            self.texts.append((src[0], m.text))
        elif t == "MISSION_ACK":
            self.mission_acks.append((now, src[0], m.type))
        elif t == "MISSION_REQUEST_INT":
            self.mission_requests.append((src[0], m.seq))


def _composer(log):
    """pose(rid, k): the robots' own estimates in the log, composed here (independently of the bridge)."""
    s = "formation"
    pe = {f.msg.step: f.msg for f in log.frames[keys.estimate(s, 1)] if type(f.msg) is PoseEstimate}
    rse = {r: {f.msg.step: f.msg for f in log.frames[keys.estimate(s, r)] if type(f.msg) is RelativeStateEstimate}
           for r in (2, 3, 4)}

    def pose(rid: int, k: int):
        if rid == 1:
            e = pe.get(k)
            return None if e is None else (e.x_m, e.y_m, e.theta_rad)
        e, lead = rse[rid].get(k), pose(rid - 1, k)
        if e is None or lead is None:
            return None
        th = lead[2] - e.alpha_rad
        return (lead[0] - e.rho_m * math.cos(th + e.phi_rad), lead[1] - e.rho_m * math.sin(th + e.phi_rad), th)

    return pose


@pytest.fixture(scope="module")
def gcs_run(tmp_path_factory):
    """Realtime run (12 s, the paper's robots, a waypoint leader) with the bridge, mavutil as the GCS:
    2 s after the robots drive a mission of two waypoints is uploaded to the leader (and one to robot
    2, which is no leader); at 3 s robot 3 is asked to HOLD (SET_MODE), 2.5 s later to resume
    (COMMAND_LONG DO_SET_MODE FOLLOW)."""
    tmp_path = tmp_path_factory.mktemp("gcs")
    conn, port = _listen()
    out = tmp_path / "run"
    key = tmp_path / "swarm.key"
    save_key(key, generate_key())  # --key-file: the run signs with this key
    argv = [sys.executable, "-m", "deploy.launch", "--out", str(out), "--quiet", "--clock", "realtime",
            "--duration", "12", "--no-report", "--key-file", str(key), "--gcs", f"udpout:127.0.0.1:{port}",
            "--gcs-origin", ORIGIN, "--scenario", str(_waypoint_scenario(tmp_path))]
    p = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         stdin=subprocess.DEVNULL)
    cap = Capture()
    asked: dict[str, float] = {}
    origin = Origin(*map(float, ORIGIN.split(",")))
    try:
        t_end = time.monotonic() + 90
        while time.monotonic() < t_end:
            m = conn.recv_match(blocking=True, timeout=0.1)
            now = time.monotonic()
            if m is None:
                if p.poll() is not None:
                    break
                continue
            cap.take(m, now)
            hb = cap.hb
            driving = all(hb.get(r) and hb[r][-1][1] in (6, 10) for r in (1, 2, 3, 4))
            if "mission" not in asked and driving and now - cap.t_first > 2.0:
                conn.mav.mission_count_send(1, 1, len(MISSION), 0)
                conn.mav.mission_count_send(2, 1, 1, 0)  # a follower has no mission: UNSUPPORTED
                asked["mission"] = now
            if m.get_type() == "MISSION_REQUEST_INT" and m.get_srcSystem() == 1 and m.seq < len(MISSION):
                x, y = MISSION[m.seq]
                lat, lon = origin.geodetic(y, x)
                conn.mav.mission_item_int_send(1, 1, m.seq, mavutil.mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                               mavutil.mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                                               round(lat * 1e7), round(lon * 1e7), 0.0, 0)
            if "hold" not in asked and driving and now - cap.t_first > 3.0:
                conn.mav.set_mode_send(3, mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, HOLD)
                asked["hold"] = now
            if "hold" in asked and "resume" not in asked and now - asked["hold"] > 2.5:
                conn.mav.command_long_send(3, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0,
                                           mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, FOLLOW, 0, 0, 0, 0, 0)
                asked["resume"] = now
        rc = p.wait(30)
        stderr = p.stderr.read()
        loss = conn.mav_loss
    finally:
        if p.poll() is None:
            p.kill()
        conn.close()
    assert rc == 0, stderr[-3000:]
    return {"cap": cap, "asked": asked, "out": out, "key": key, "loss": loss, "log": load_log(out / "bus.mcap")}


def test_the_gcs_sees_the_four_robots_and_nobody_else_with_no_sequence_gap(gcs_run) -> None:
    cap = gcs_run["cap"]
    # heartbeats of the four robots and of nobody else (world, recorder, launcher, bridge)
    assert sorted(cap.hb) == [1, 2, 3, 4], sorted(cap.hb)
    assert {s for s, _ in cap.seqs} == {1, 2, 3, 4} and {c for _, c in cap.seqs} == {1}
    times = [ts for v in cap.hb.values() for ts, _, _ in v]
    assert max(times) - min(times) >= 9.0
    for src, s in cap.seqs.items():
        gaps = sum((b - a - 1) % 256 for a, b in zip(s, s[1:]))
        assert gaps == 0, (src, gaps)
    assert gcs_run["loss"] == 0
    assert (1, "robot 1 (leader) on the bus") in cap.texts
    assert not no_orphans(str(gcs_run["out"]))


def test_a_robot_holds_when_the_gcs_asks_and_resumes(gcs_run) -> None:
    cap, asked, log = gcs_run["cap"], gcs_run["asked"], gcs_run["log"]
    # ACKs accepted (SET_MODE acked as command 11, as ArduPilot does; then DO_SET_MODE 176)
    assert "resume" in asked, f"the swarm never drove: {[(r, v[-1]) for r, v in cap.hb.items()]}"
    assert [(s, c, r) for _, s, c, r in cap.acks] == [(3, 11, 0), (3, 176, 0)], cap.acks
    t_hold_ack, t_resume_ack = cap.acks[0][0], cap.acks[1][0]
    assert t_hold_ack - asked["hold"] < 1.0 and t_resume_ack - asked["resume"] < 1.0
    modes3 = [(ts, cm) for ts, cm, _ in cap.hb[3]]
    assert any(cm == HOLD for ts, cm in modes3 if t_hold_ack < ts < asked["resume"])
    assert any(cm == FOLLOW for ts, cm in modes3 if ts > t_resume_ack)
    assert not any(cm == HOLD for r in (1, 2, 4) for ts, cm, _ in cap.hb[r] if ts < t_resume_ack)
    s = "formation"
    cmds3 = {f.msg.step: (f.msg.v_mps, f.msg.w_radps) for f in log.frames[keys.cmd(s, 3)]}
    status3 = [(f.msg.last_step, f.msg.mode) for f in log.frames[keys.status(s, 3)] if type(f.msg) is AgentStatus]
    held = [k for k, m in status3 if m == FormationMode.HOLD]
    resumed = [k for k, m in status3 if m == FormationMode.OK and held and k > held[0]]
    assert held and resumed, status3
    k0, k1 = held[0], resumed[0]
    assert k1 - k0 >= 200  # held ~2.5 s at 100 Hz
    assert all(cmds3[k] == (0.0, 0.0) for k in range(k0, k1) if k in cmds3)
    # realtime: a robot that falls behind takes the newest step and sends nothing for those it skipped
    assert sum(1 for k in range(k0, k1) if k in cmds3) >= 0.5 * (k1 - k0)
    assert any(cmds3.get(k, (0.0, 0.0))[0] > 0.0 for k in range(k1, k1 + 100))  # drives again
    assert (3, "robot 3 HOLD: by the operator") in cap.texts


def test_the_waypoint_leader_flies_a_mission_uploaded_by_the_gcs(gcs_run) -> None:
    """MISSION_COUNT / MISSION_REQUEST_INT / MISSION_ITEM_INT / MISSION_ACK to the leader: ACCEPTED,
    and it turns from its scenario's heading (east) to the uploaded waypoints (lat/lon from the
    origin), passing within 0.3 m of the first; the upload to a follower is UNSUPPORTED."""
    cap, asked, log = gcs_run["cap"], gcs_run["asked"], gcs_run["log"]
    assert "mission" in asked
    assert cap.mission_requests[:2] == [(1, 0), (1, 1)], cap.mission_requests
    assert sorted((s, t) for _, s, t in cap.mission_acks) == [(1, 0), (2, 3)], cap.mission_acks
    assert (1, f"robot 1 mission: {len(MISSION)} waypoints") in cap.texts
    truth = sorted((f.msg.step, e[1], e[2]) for frames in log.of_kind("truth").values() for f in frames
                   for e in f.msg.entries() if e[0] == 1)
    cmds = {f.msg.step: f.msg.w_radps for f in log.frames[keys.cmd("formation", 1)]}
    d1 = [math.hypot(x - MISSION[0][0], y - MISSION[0][1]) for k, x, y in truth]
    assert min(d1) < 0.3, min(d1)
    got = re.search(r"mission 1 from the ground station after step (\d+)",
                    (gcs_run["out"] / "logs" / "leader1.log").read_text())
    assert got, "the leader never logged the mission"
    k_up = int(got.group(1))
    assert truth[d1.index(min(d1))][0] > k_up
    assert max(abs(y) for k, x, y in truth if k <= k_up) < 0.1  # straight east before the upload
    turn = [cmds[k] for k in range(k_up + 1, k_up + 100) if k in cmds]
    assert sum(turn) / len(turn) > 0.2  # left, towards the first waypoint, at once
    assert max(y for k, x, y in truth) > MISSION[0][1]  # and on towards the second


def _check_positions(cap: Capture, log) -> dict[int, int]:
    pose = _composer(log)
    truth = {}
    for frames in log.of_kind("truth").values():
        for f in frames:
            for rid, x, y, th in f.msg.entries():
                truth[(rid, f.msg.step)] = (x, y)
    assert truth
    checked = {1: 0, 2: 0, 3: 0, 4: 0}
    err, rel_err = [], []
    for sysid, t_ms, north, east in cap.local:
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
    # what they believe is near the truth: the paper's particle filter is coarse (0.48 m RMSE with two
    # landmarks, docs/results.md), the followers' relative estimates are not (cm)
    err.sort()
    rel_err.sort()
    assert err[len(err) // 2] < 0.75 and err[-1] < 1.5, (err[len(err) // 2], err[-1])
    assert rel_err[len(rel_err) // 2] < 0.05 and rel_err[-1] < 0.2, (rel_err[len(rel_err) // 2], rel_err[-1])
    o = Origin(*map(float, ORIGIN.split(",")))
    for sysid, t_ms, lat, lon in cap.glob[::10]:
        ref = pose(sysid, round(t_ms / 10))
        la, lo = o.geodetic(ref[1], ref[0])
        assert abs(lat - la * 1e7) <= 1 and abs(lon - lo * 1e7) <= 1
    return checked


def test_positions_are_the_robots_own_estimates(gcs_run) -> None:
    """Every LOCAL_POSITION_NED is the robots' estimates in bus.mcap, composed at its step (1e-5 m);
    every GLOBAL_POSITION_INT the same point from the origin (1e-7 deg)."""
    checked = _check_positions(gcs_run["cap"], gcs_run["log"])
    assert min(checked.values()) >= 50, checked
    assert not gcs_run["log"].rejected  # every frame of the run verified with --key-file's key


def test_a_replayed_log_drives_the_bridge_the_same_way_on_a_signed_link(gcs_run, tmp_path: Path) -> None:
    """deploy.replay of the run's bus.mcap (x4, re-signed) into a bridge started with the run's
    scenario file, a GCS passphrase and --ghost-truth: the same four vehicles, every frame signed, no
    gap, the same positions for the same steps, and truth ghosts 101-104 at the true poses; an
    unsigned SET_MODE is ignored, a signed one answered."""
    out, key = gcs_run["out"], str(gcs_run["key"])
    conn, port = _listen()
    conn.setup_signing(key_from_passphrase("replay pass"), sign_outgoing=True)
    zenoh = free_tcp_endpoint()
    bridge = subprocess.Popen([sys.executable, "-m", "deploy.gcs", f"udpout:127.0.0.1:{port}", "--scenario",
                               str(out / "scenario.toml"), "--key-file", key, "--listen", zenoh, "--origin", ORIGIN,
                               "--gcs-passphrase", "replay pass", "--ghost-truth"],
                              cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True)
    replay = subprocess.Popen([sys.executable, "-m", "deploy.replay", str(out / "bus.mcap"), "--speed", "4",
                               "--resign", key, "--key-file", key, "--connect", zenoh, "--start-delay", "1"], cwd=ROOT,
                              stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    cap = Capture()
    unsigned_at = signed_at = None
    signed = []
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end:
            m = conn.recv_match(blocking=True, timeout=0.1)
            now = time.monotonic()
            if m is not None:
                cap.take(m, now)
                if m.get_type() != "BAD_DATA":
                    signed.append(bool(getattr(m, "_signed", False)))
            if unsigned_at is None and {1, 2, 3, 4} <= set(cap.hb):
                conn.mav.signing.sign_outgoing = False
                conn.mav.set_mode_send(3, 1, HOLD)  # no key: must be ignored
                conn.mav.signing.sign_outgoing = True
                unsigned_at = now
            if signed_at is None and unsigned_at is not None and now - unsigned_at > 0.5:
                conn.mav.set_mode_send(3, 1, HOLD)
                signed_at = now
            if replay.poll() is not None and cap.acks and now - cap.acks[-1][0] > 0.5:
                break
        assert replay.wait(30) == 0, replay.stderr.read()[-2000:]
        loss = conn.mav_loss
    finally:
        for proc in (replay, bridge):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        assert bridge.wait(15) == 0, bridge.stderr.read()[-2000:]
        conn.close()
    assert sorted(cap.hb) == [1, 2, 3, 4, 101, 102, 103, 104] and loss == 0
    assert signed and all(signed)
    truth = {(rid, f.msg.step): (x, y) for frames in gcs_run["log"].of_kind("truth").values() for f in frames
             for rid, x, y, th in f.msg.entries()}
    ghosts = [(sysid - 100, round(t_ms / 10), north, east) for sysid, t_ms, north, east in cap.local if sysid > 100]
    assert len(ghosts) >= 40
    for rid, k, north, east in ghosts:
        assert abs(east - truth[(rid, k)][0]) < 1e-5 and abs(north - truth[(rid, k)][1]) < 1e-5
    cap.local = [x for x in cap.local if x[0] <= 4]
    cap.glob = [x for x in cap.glob if x[0] <= 4]
    checked = _check_positions(cap, gcs_run["log"])
    assert min(checked.values()) >= 10, checked
    # one answer, to the signed request (the replayed robot 3 does not obey: FAILED, unless its recorded
    # HOLD happens to be replayed within the confirmation time)
    assert len(cap.acks) == 1 and cap.acks[0][0] > signed_at, (cap.acks, unsigned_at, signed_at)
    assert cap.acks[0][1:3] == (3, 11) and cap.acks[0][3] in (0, 4)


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
