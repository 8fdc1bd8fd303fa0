"""The ground-station bridge: every robot as its own MAVLink vehicle for MAVProxy or QGroundControl.

    python -m deploy.gcs [ENDPOINT] --key-file swarm.key [--connect tcp/HOST:7447] [--origin LAT,LON,ALT]
    python -m deploy.launch --gcs udpout:127.0.0.1:14550          # the same, as one more child

ENDPOINT (default udpout:127.0.0.1:14550, where QGroundControl and ``mavproxy.py
--master=udpin:127.0.0.1:14550`` listen): ``udpout:HOST:PORT`` sends to a GCS that listens,
``udpin:HOST:PORT`` listens for a GCS that sends first, ``tcp:HOST:PORT`` connects to a GCS's TCP
server, ``tcpin:HOST:PORT`` accepts one.

The bridge is a process of its own on the bus (system 253): it reads the robots' heartbeats,
AGENT_STATUS, commands, estimates and the launcher's FAULT_EVENTs, and speaks standard MAVLink 2
(common/ardupilotmega messages) on the GCS link, one system per robot (its own sequence numbers):
HEARTBEAT and SYS_STATUS at 1 Hz; LOCAL_POSITION_NED, GLOBAL_POSITION_INT and ATTITUDE at
``--rate`` from the robot's own estimate (the leader's particle filter; a follower's relative
estimate composed with its leader's, at the same step); STATUSTEXT for mode changes (failsafes,
holds), lost robots and faults. It shows what the robots believe; truth only with
``--ghost-truth``, as separate vehicles (system ``--ghost-offset`` + id). The world (250),
recorder (251), launcher (252) and the bridge are never shown as vehicles.

Missions: a waypoint leader takes a mission upload (MISSION_COUNT, MISSION_REQUEST_INT /
MISSION_ITEM_INT, MISSION_ACK; NAV_WAYPOINT items in a global frame from ``--origin``, or
LOCAL_NED) as its new waypoints (LEADER_WAYPOINTS on the bus, up to 12).

Commands back: SET_MODE, COMMAND_LONG/COMMAND_INT MAV_CMD_DO_SET_MODE (custom mode HOLD = 4 holds;
FOLLOW 6, AUTO 10 or GUIDED 15 resumes) and MAV_CMD_DO_PAUSE_CONTINUE (0 hold, 1 resume), to a
robot (target_system = its id) or to every robot (0). The bridge sends OPERATOR_HOLD on the bus
and answers COMMAND_ACK from the robot's system once the robot reports the mode (ACCEPTED), or
FAILED after ``--confirm-timeout``. Modes, messages and figures: docs/gcs.md.
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import logging
import math
import os
import signal
import sys
import time
from typing import Any

from deploy import gcs_core as g
from protocol import keys
from protocol.cli import (
    StopRequested,
    add_common_args,
    agent_status,
    die,
    fetch_scenario,
    install_stop_handlers,
    open_bus,
    resolve_scenario,
    setup_logging,
    signing_key,
)
from protocol.messages import (
    AgentStatus,
    FaultEvent,
    FormationMode,
    Heartbeat,
    LeaderWaypoints,
    OperatorHold,
    PoseEstimate,
    RelativeStateEstimate,
    TruePoses,
    UnicycleCommand,
)
from protocol.scenario import Scenario
from protocol.signing import key_from_passphrase, now_10us

__all__ = ["Bridge", "main", "build_parser"]

MAV_TYPE_GROUND_ROVER = 10
AUTOPILOTS = {"generic": 0, "ardupilotmega": 3}
SENSORS = 2048 | 32768  # MAV_SYS_STATUS_SENSOR_VISION_POSITION (the bearing camera) | MOTOR_OUTPUTS
GEOFENCE = 1 << 20  # MAV_SYS_STATUS_GEOFENCE: no fence, so never breached (MAVProxy says "fence breach" without)
CMD_SET_MODE_MSG = 11  # ArduPilot answers a SET_MODE message with COMMAND_ACK.command = its message id
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_DO_PAUSE_CONTINUE = 193


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m deploy.gcs", description=__doc__.split("\n\n")[0],
                                epilog=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("endpoint", nargs="?", default="udpout:127.0.0.1:14550",
                   help="the GCS link: udpout:HOST:PORT (default udpout:127.0.0.1:14550), udpin:HOST:PORT, "
                        "tcp:HOST:PORT or tcpin:HOST:PORT")
    p.add_argument("--swarm", default="formation", help="swarm name (default formation)")
    p.add_argument("--scenario", metavar="NAME|FILE",
                   help="the scenario (robots, roles, step) from a file instead of the world's queryable")
    p.add_argument("--fetch-timeout", type=float, default=120.0, metavar="S",
                   help="how long to wait for the world to serve the scenario (default 120 s)")
    p.add_argument("--origin", default=None, metavar="LAT,LON[,ALT]",
                   help="map position of the world frame's origin for GLOBAL_POSITION_INT (degrees, degrees, "
                        f"metres; default {g.DEFAULT_ORIGIN.lat_deg},{g.DEFAULT_ORIGIN.lon_deg},"
                        f"{g.DEFAULT_ORIGIN.alt_m:g}, PX4 SITL's home); world x is east, y is north")
    p.add_argument("--rate", type=float, default=10.0, metavar="HZ",
                   help="position and attitude messages per robot per second (default 10; heartbeats 1 Hz)")
    p.add_argument("--autopilot", choices=sorted(AUTOPILOTS), default="generic",
                   help="HEARTBEAT.autopilot: generic (default; MAVProxy names the modes either way) or "
                        "ardupilotmega (QGroundControl then names ArduRover modes and offers them)")
    p.add_argument("--confirm-timeout", type=float, default=2.0, metavar="S",
                   help="answer a hold/resume FAILED if the robot has not reported the mode within S s (default 2)")
    p.add_argument("--ghost-truth", action="store_true",
                   help="also show the world's true poses, as separate vehicles (system GHOST_OFFSET + id)")
    p.add_argument("--ghost-offset", type=int, default=100, metavar="N",
                   help="system id offset of the truth ghosts (default 100)")
    p.add_argument("--gcs-passphrase", metavar="TEXT",
                   help="sign the GCS link with sha256(TEXT) as key (MAVProxy: signing key TEXT) and refuse "
                        "unsigned or wrongly signed frames from the GCS")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until stopped)")
    add_common_args(p)
    return p


def _clip(v: float, lo: int, hi: int) -> int:
    return int(min(max(v, lo), hi)) if math.isfinite(v) else 0


class Bridge:
    """The bus side and the GCS side of the bridge, one loop (:meth:`run`). ``conn`` is a mavutil
    connection (anything with ``write(bytes)`` and ``recv_msg()``); ``mod`` the GCS-side dialect."""

    def __init__(self, sc: Scenario, bus: Any, conn: Any, mod: Any, log: logging.Logger, *,
                 origin: g.Origin = g.DEFAULT_ORIGIN, rate_hz: float = 10.0, autopilot: int = 0,
                 confirm_timeout_s: float = 2.0, ghost_offset: int | None = None,
                 sign_key: bytes | None = None) -> None:
        self.sc, self.bus, self.conn, self.mod, self.log = sc, bus, conn, mod, log
        self.origin = origin
        self.period = 1.0 / rate_hz
        self.autopilot = autopilot
        self.dt = sc.clock.dt_s
        self.robots = {r.id: r for r in sc.robots}
        self.view = g.SwarmView([(r.id, r.role == "leader", r.leader_id if r.role == "follower" else None)
                                 for r in sc.robots])
        self.book = g.EstimateBook()
        self.commands = g.CommandBook(confirm_timeout_s)
        self.ghost_offset = ghost_offset
        self.ghost: dict[int, tuple[int, float, float, float]] = {}
        self.sign_key = sign_key
        self.senders = g.SystemSenders(mod, conn, 1, self._sign if sign_key else None)
        self.gcs_seen: set[tuple[int, int]] = set()
        self.requests = 0
        # mission uploads (MISSION_ITEM_INT protocol) for a waypoint leader, per (leader, GCS)
        self.waypoint_leaders = ({r.id for r in sc.robots if r.role == "leader"} if sc.leader.mode == "waypoints"
                                 else set())
        self.skip_home = autopilot == AUTOPILOTS["ardupilotmega"]  # ArduPilot's item 0 is home
        self.uploads: dict[tuple[int, tuple[int, int]], g.MissionUpload] = {}
        self.missions = 0
        self.rx_gcs = 0
        s = sc.bus.swarm
        self.hb_in = bus.subscribe(keys.all_of_topic(s, keys.TOPIC_HEARTBEAT), maxlen=1024, types=(Heartbeat,))
        self.status_in = bus.subscribe(keys.all_of_topic(s, keys.TOPIC_STATUS), maxlen=1024, types=(AgentStatus,))
        self.cmd_in = bus.inbox(keys.all_of_topic(s, keys.TOPIC_CMD), maxlen=8192, types=(UnicycleCommand,))
        self.est_in = bus.inbox(keys.all_of_topic(s, keys.TOPIC_ESTIMATE), maxlen=8192,
                                types=(PoseEstimate, RelativeStateEstimate))
        self.fault_in = bus.subscribe(keys.fault(s), maxlen=256, types=(FaultEvent,))
        self.alive_in = bus.watch_alive(keys.all_alive(s))
        self.truth_in = (bus.inbox(keys.all_truth(s), maxlen=4096, types=(TruePoses,))
                         if ghost_offset is not None else None)
        self.pub_op = bus.publisher(keys.operator(s))
        self.pub_mission = bus.publisher(keys.mission(s))
        self.pub_status = bus.publisher(keys.status(s, keys.GCS_ID), block=False)
        self.hb = bus.start_heartbeat(keys.heartbeat(s, keys.GCS_ID), lambda: Heartbeat.ground(onboard=True))
        self.token = bus.alive(keys.alive(s, keys.GCS_ID))  # only now: every subscription is up
        self._next_pos = 0.0
        self._next_hb = 0.0

    # ---- GCS-side signing ------------------------------------------------------------------------
    def _sign(self, mav: Any) -> None:
        mav.signing.secret_key = self.sign_key
        mav.signing.link_id = 0
        mav.signing.timestamp = now_10us()
        mav.signing.sign_outgoing = True

    # ---- bus side --------------------------------------------------------------------------------
    def pump_bus(self, now: float) -> None:
        view, texts = self.view, []
        for ev in self.alive_in.drain():
            if ev.sysid is not None:
                texts += view.set_alive(ev.sysid, ev.alive, now)
        for rx in self.hb_in.drain():
            sid = rx.header.sysid
            view.heard(sid, now)
            r = view.robots.get(sid)
            if r is not None and r.mode is None:  # its mode until its first AGENT_STATUS
                try:
                    texts += view.set_mode(sid, FormationMode(rx.msg.custom_mode), now)
                except ValueError:
                    pass
        for rx in self.status_in.drain():
            sid = rx.header.sysid
            if sid in view.robots:
                view.robots[sid].status = rx.msg
                texts += view.set_mode(sid, rx.msg.mode, now)
        for rx in self.cmd_in.drain():
            c, r = rx.msg, view.robots.get(rx.header.sysid)
            if r is not None and (r.cmd is None or c.step >= r.cmd[0]):
                r.cmd = (c.step, c.v_mps, c.w_radps)
            view.heard(rx.header.sysid, now)
        for rx in self.est_in.drain():
            e, sid = rx.msg, rx.header.sysid
            if sid not in view.robots:
                continue
            if type(e) is PoseEstimate:
                self.book.pose_estimate(sid, e.step, e.x_m, e.y_m, e.theta_rad)
            else:
                self.book.relative_estimate(sid, e.step, e.leader_id, e.rho_m, e.phi_rad, e.alpha_rad)
        for rx in self.fault_in.drain():
            f = rx.msg
            texts += view.fault(f.action, f.phase, f.target_kind, f.target_system, f.fault_index, now)
        if self.truth_in is not None:
            for rx in self.truth_in.drain():
                for rid, x, y, th in rx.msg.entries():
                    self.ghost[rid] = (rx.msg.step, x, y, th)
        texts += view.due(now)
        for t in texts:
            self.statustext(t)
        for ack in self.commands.resolve(view, now):
            self.ack(*ack)

    # ---- GCS side: out ---------------------------------------------------------------------------
    def statustext(self, t: g.Text) -> None:
        (self.log.warning if t.severity <= g.MAV_SEVERITY_WARNING else self.log.info)("STATUSTEXT %d: %s",
                                                                                        t.sysid, t.text)
        self.senders.send(t.sysid, self.mod.MAVLink_statustext_message(t.severity, t.text.encode()[:50], 0, 0))

    def ack(self, rid: int, command: int, result: int, gcs: tuple[int, int]) -> None:
        self.log.info("COMMAND_ACK from %d: command %d result %d", rid, command, result)
        self.senders.send(rid, self.mod.MAVLink_command_ack_message(command, result, 0, 0, gcs[0], gcs[1]))

    def _heartbeat(self, sysid: int, mode: FormationMode | None, leader: bool) -> None:
        vm = g.vehicle_mode(mode if mode is not None else FormationMode.WAITING, leader)
        self.senders.send(sysid, self.mod.MAVLink_heartbeat_message(
            MAV_TYPE_GROUND_ROVER, self.autopilot, vm.base_mode, vm.custom_mode, vm.system_status, 3))

    def _sys_status(self, r: g.RobotView) -> None:
        st = r.status
        health = SENSORS
        if r.mode == FormationMode.FAILSAFE:
            health &= ~2048
        if r.mode == FormationMode.STOPPED:
            health &= ~32768
        drop = errors = missed = 0
        if st is not None:
            total = st.rx_frames + st.rx_lost
            drop = _clip(10000.0 * st.rx_lost / total, 0, 10000) if total else 0
            errors = _clip(st.rx_rejected, 0, 65535)
            missed = _clip(st.missed_deadlines, 0, 65535)
        self.senders.send(r.rid, self.mod.MAVLink_sys_status_message(
            SENSORS, SENSORS, health | GEOFENCE, 0, 65535, -1, -1, drop, errors, missed, 0, 0, 0))

    def _pose_messages(self, sysid: int, step: int, pose: tuple[float, float, float], v: float, w: float) -> None:
        north, east, yaw = g.ned(pose)
        th = pose[2]
        vn, ve = v * math.sin(th), v * math.cos(th)
        t_ms = _clip(round(step * self.dt * 1000.0), 0, 0xFFFFFFFF)
        mod, send = self.mod, self.senders.send
        send(sysid, mod.MAVLink_local_position_ned_message(t_ms, north, east, 0.0, vn, ve, 0.0))
        send(sysid, mod.MAVLink_attitude_message(t_ms, 0.0, 0.0, yaw, 0.0, 0.0, -w))
        lat, lon = self.origin.geodetic(north, east)
        hdg = _clip(round(math.degrees(yaw) * 100.0) % 36000, 0, 35999)
        send(sysid, mod.MAVLink_global_position_int_message(
            t_ms, _clip(round(lat * 1e7), -900000000, 900000000), _clip(round(lon * 1e7), -1800000000, 1800000000),
            _clip(round(self.origin.alt_m * 1000.0), -2**31, 2**31 - 1), 0,
            _clip(round(vn * 100), -32768, 32767), _clip(round(ve * 100), -32768, 32767), 0, hdg))

    def send_due(self, now: float) -> None:
        shown = self.view.shown(now)
        if now >= self._next_hb:
            self._next_hb = now + 1.0
            for rid in shown:
                r = self.view.robots[rid]
                self._heartbeat(rid, r.mode, r.leader)
                self._sys_status(r)
            if self.ghost_offset is not None:
                for rid in self.ghost:
                    if rid in self.robots:
                        self._heartbeat(self.ghost_offset + rid, self.view.robots[rid].mode,
                                        self.robots[rid].role == "leader")
        if now >= self._next_pos:
            self._next_pos = now + self.period
            for rid in shown:
                got = self.book.newest(rid)
                if got is not None:
                    cmd = self.view.robots[rid].cmd
                    v, w = (cmd[1], cmd[2]) if cmd is not None else (0.0, 0.0)
                    self._pose_messages(rid, got[0], got[1], v, w)
            if self.ghost_offset is not None:
                for rid, (k, x, y, th) in self.ghost.items():
                    if rid in self.robots:
                        cmd = self.view.robots[rid].cmd
                        v, w = (cmd[1], cmd[2]) if cmd is not None else (0.0, 0.0)
                        self._pose_messages(self.ghost_offset + rid, k, (x, y, th), v, w)

    # ---- GCS side: in ----------------------------------------------------------------------------
    def pump_gcs(self, now: float) -> None:
        for _ in range(1000):
            try:
                m = self.conn.recv_msg()
            except (OSError, ConnectionError) as e:
                self.log.debug("GCS link: %s", e)
                return
            if m is None:
                return
            self.rx_gcs += 1
            t = m.get_type()
            src = (m.get_srcSystem(), m.get_srcComponent())
            if t == "BAD_DATA" or src[0] in self.robots:
                continue
            if src not in self.gcs_seen:
                self.gcs_seen.add(src)
                self.log.info("GCS system %d component %d on the link (%s)", src[0], src[1], t)
            if t == "SET_MODE":
                custom = m.custom_mode if m.base_mode & g.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED else None
                self._mode_request(m.target_system, custom, CMD_SET_MODE_MSG, src, now)
            elif t in ("COMMAND_LONG", "COMMAND_INT"):
                if m.target_component not in (0, 1):
                    continue
                if m.command == MAV_CMD_DO_SET_MODE:
                    custom = int(m.param2) if int(m.param1) & g.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED else None
                    self._mode_request(m.target_system, custom, m.command, src, now)
                elif m.command == MAV_CMD_DO_PAUSE_CONTINUE:
                    hold = int(m.param1) == 0
                    self._hold_request(m.target_system, hold, m.command, src, now)
                else:
                    for rid in self._targets(m.target_system, now):
                        self.ack(rid, m.command, g.MAV_RESULT_UNSUPPORTED, src)
            elif t == "MISSION_REQUEST_LIST":
                for rid in self._targets(m.target_system, now):  # no mission download: an empty one
                    self.senders.send(rid, self.mod.MAVLink_mission_count_message(src[0], src[1], 0,
                                                                                  getattr(m, "mission_type", 0)))
            elif t == "MISSION_COUNT" and m.target_system in self.robots:
                self._mission_start(m.target_system, m.count, getattr(m, "mission_type", 0), src, now)
            elif t in ("MISSION_ITEM_INT", "MISSION_ITEM") and m.target_system in self.robots:
                self._mission_item(m, t == "MISSION_ITEM_INT", src, now)
            elif t == "MISSION_CLEAR_ALL" and m.target_system in self.robots:
                self._mission_start(m.target_system, 0, getattr(m, "mission_type", 0), src, now)

    # ---- missions -------------------------------------------------------------------------------
    def _mission_ack(self, rid: int, gcs: tuple[int, int], result: int, mission_type: int = 0) -> None:
        self.log.info("MISSION_ACK from %d: %d", rid, result)
        self.senders.send(rid, self.mod.MAVLink_mission_ack_message(gcs[0], gcs[1], result, mission_type))

    def _mission_request(self, up: g.MissionUpload, seq: int, now: float) -> None:
        up.deadline = now + 1.0
        self.senders.send(up.rid, self.mod.MAVLink_mission_request_int_message(up.gcs[0], up.gcs[1], seq,
                                                                              up.mission_type))

    def _mission_start(self, rid: int, count: int, mission_type: int, src: tuple[int, int], now: float) -> None:
        if mission_type != 0 or rid not in self.waypoint_leaders:
            why = ("not a mission" if mission_type != 0 else "not a waypoint leader" if rid not in
                   {r.id for r in self.sc.robots if r.role == "leader"} else "the leader flies a velocity profile")
            self.log.warning("mission upload to robot %d refused: %s", rid, why)
            self._mission_ack(rid, src, g.MAV_MISSION_UNSUPPORTED, mission_type)
            return
        if count - (1 if self.skip_home and count else 0) > LeaderWaypoints.MAX_ENTRIES:
            self._mission_ack(rid, src, g.MAV_MISSION_NO_SPACE)
            return
        up = g.MissionUpload(rid, src, count, self.origin, self.skip_home)
        if count == 0:
            self._mission_done(up)
            return
        self.uploads[(rid, src)] = up
        self._mission_request(up, 0, now)

    def _mission_item(self, m: Any, scaled: bool, src: tuple[int, int], now: float) -> None:
        up = self.uploads.get((m.target_system, src))
        if up is None:
            return
        what, arg = up.item(m.seq, m.frame, m.command, m.x, m.y, scaled)
        if what == "request":
            self._mission_request(up, arg, now)
            return
        del self.uploads[(up.rid, src)]
        if what == "fail":
            self._mission_ack(up.rid, src, arg)
        else:
            self._mission_done(up)

    def _mission_done(self, up: g.MissionUpload) -> None:
        self.missions += 1
        if len(up.points) > LeaderWaypoints.MAX_ENTRIES:  # more items than counted: cannot happen
            self._mission_ack(up.rid, up.gcs, g.MAV_MISSION_NO_SPACE)
            return
        self.pub_mission.put(LeaderWaypoints.of(up.rid, self.missions, up.points))
        self.log.warning("mission %d for robot %d: %d waypoints %s%s", self.missions, up.rid, len(up.points),
                         [(round(x, 2), round(y, 2)) for x, y in up.points],
                         f" ({up.skipped} other items skipped)" if up.skipped else "")
        self.statustext(g.Text(up.rid, g.MAV_SEVERITY_NOTICE, f"robot {up.rid} mission: {len(up.points)} waypoints"))
        self._mission_ack(up.rid, up.gcs, g.MAV_MISSION_ACCEPTED)

    def _mission_timeouts(self, now: float) -> None:
        for key, up in list(self.uploads.items()):
            if now < up.deadline:
                continue
            if up.retries >= 5:
                del self.uploads[key]
                self.log.warning("mission upload to robot %d: no item %d after 5 requests: cancelled", up.rid,
                                 up.next_seq)
                self._mission_ack(up.rid, up.gcs, g.MAV_MISSION_OPERATION_CANCELLED)
                continue
            up.retries += 1
            self._mission_request(up, up.next_seq, now)

    def _targets(self, target: int, now: float) -> list[int]:
        if target == 0:
            return self.view.shown(now)
        return [target] if target in self.robots else []

    def _mode_request(self, target: int, custom: int | None, command: int, src: tuple[int, int],
                      now: float) -> None:
        hold = g.requested_hold(custom) if custom is not None else None
        if hold is None:
            for rid in self._targets(target, now):
                self.log.warning("GCS asks robot %d for mode %s: not a mode of this swarm", rid,
                                 g.ROVER_MODES.get(custom, custom))
                self.ack(rid, command, g.MAV_RESULT_UNSUPPORTED, src)
            return
        self._hold_request(target, hold, command, src, now)

    def _hold_request(self, target: int, hold: bool, command: int, src: tuple[int, int], now: float) -> None:
        send, acks = self.commands.request(self.view, target, hold, command, src, now)
        for a in acks:
            if a[2] != g.MAV_RESULT_ACCEPTED:
                self.ack(*a)
        if send:
            self.requests += 1
            who = "every robot" if target == 0 else f"robot {target}"
            self.log.warning("GCS %d: %s %s (request %d)", src[0], "HOLD" if hold else "resume", who, self.requests)
            self.pub_op.put(OperatorHold(0 if target == 0 else target, hold, self.requests))
        for a in acks:
            if a[2] == g.MAV_RESULT_ACCEPTED:
                self.ack(*a)

    # ---- loop ------------------------------------------------------------------------------------
    def status(self) -> AgentStatus:
        return agent_status(self.bus, FormationMode.OK, 0, 0)

    def run(self, duration_s: float | None = None) -> int:
        t0 = time.monotonic()
        last_status = 0.0
        while True:
            now = time.monotonic()
            self.pump_bus(now)
            self.pump_gcs(now)
            if self.uploads:
                self._mission_timeouts(now)
            self.send_due(now)
            if now - last_status >= 1.0:
                last_status = now
                self.pub_status.put(self.status())
            if duration_s is not None and now - t0 >= duration_s:
                return 0
            self.est_in.wait(0.01)


def _open_link(ep: g.Endpoint, log: logging.Logger) -> tuple[Any, Any]:
    """The mavutil connection of ``ep`` and the GCS-side dialect module (MAVLink 2, ardupilotmega)."""
    os.environ["MAVLINK20"] = "1"  # before pymavlink picks its dialect: MAVLink 2 on the GCS link
    from pymavlink import mavutil

    try:
        conn = mavutil.mavlink_connection(str(ep), source_system=keys.GCS_ID, source_component=191,
                                          dialect="ardupilotmega", autoreconnect=ep.kind == "tcp")
    except Exception as e:  # socket errors, a refused TCP connection
        die(f"cannot open the GCS endpoint {ep}: {e}")
    return conn, mavutil.mavlink


def _hmac_first(conn: Any, key: bytes) -> None:
    """pymavlink records a stream's timestamp before it checks the HMAC (docs/protocol.md): check it
    first, so a forged frame with a future timestamp cannot block the GCS's genuine ones."""
    mav = conn.mav
    orig = mav.check_signature

    def check(msgbuf: Any, src_system: int, src_component: int) -> bool:
        if not hmac.compare_digest(hashlib.sha256(key + bytes(msgbuf[:-6])).digest()[:6], bytes(msgbuf[-6:])):
            return False
        return orig(msgbuf, src_system, src_component)

    mav.check_signature = check
    mav.signing.secret_key = key
    mav.signing.timestamp = now_10us()
    mav.signing.allow_unsigned_callback = None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    log = setup_logging(args.log_level, "gcs")
    try:
        ep = g.parse_endpoint(args.endpoint)
        origin = g.parse_origin(args.origin) if args.origin is not None else g.DEFAULT_ORIGIN
    except ValueError as e:
        die(str(e))
    if not (math.isfinite(args.rate) and 0 < args.rate <= 100):
        die(f"--rate must be in (0, 100] Hz, got {args.rate}")
    if not args.confirm_timeout > 0:
        die(f"--confirm-timeout must be > 0 s, got {args.confirm_timeout}")
    try:
        keys.prefix(args.swarm)
    except ValueError as e:
        die(str(e))
    try:
        install_stop_handlers(args.exit_with_parent)
    except StopRequested:
        return 0
    local = resolve_scenario(args.scenario)
    key = signing_key(args, local)
    try:
        with open_bus(args, keys.GCS_ID, key) as bus:
            sc = local if local is not None else fetch_scenario(bus, keys.scenario(args.swarm), args.fetch_timeout)
            ghost = None
            if args.ghost_truth:
                bad = [r.id for r in sc.robots if not keys.MIN_ROBOT_ID <= args.ghost_offset + r.id <= keys.MAX_ROBOT_ID
                       or args.ghost_offset + r.id in {x.id for x in sc.robots}]
                if bad:
                    die(f"--ghost-offset {args.ghost_offset}: the ghosts of robots {bad} would not have a free "
                        f"system id in {keys.MIN_ROBOT_ID}..{keys.MAX_ROBOT_ID}")
                ghost = args.ghost_offset
            conn, mod = _open_link(ep, log)
            sign = key_from_passphrase(args.gcs_passphrase) if args.gcs_passphrase else None
            if sign is not None:
                _hmac_first(conn, sign)
            bridge = None
            try:
                bridge = Bridge(sc, bus, conn, mod, log, origin=origin, rate_hz=args.rate,
                                autopilot=AUTOPILOTS[args.autopilot], confirm_timeout_s=args.confirm_timeout,
                                ghost_offset=ghost, sign_key=sign)
                log.info("bridge up: swarm %s (%d robots) on %s%s%s", sc.bus.swarm, len(sc.robots), ep,
                         ", signed" if sign else "", f", truth ghosts at {ghost}+id" if ghost is not None else "")
                return bridge.run(args.duration)
            finally:
                conn.close()
                if bridge is not None:
                    c = bus.counters()["codec"]
                    log.info("sent %d frames to the GCS (per system: %s), received %d; %d hold/resume requests, "
                             "%d missions; bus frames in %d (rejected %d, lost %d); CPU %.2f s",
                             sum(bridge.senders.sent.values()), dict(sorted(bridge.senders.sent.items())),
                             bridge.rx_gcs, bridge.requests, bridge.missions, c["rx"], c["rejected"], c["lost"],
                             time.process_time())
    except StopRequested as e:
        log.info("stopped by %s", e)
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
