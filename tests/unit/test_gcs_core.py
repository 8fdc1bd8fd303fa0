"""The ground-station bridge's pure core: modes a GCS names, positions from the robots' estimates,
the map origin, endpoints, per-system sequence numbers, STATUSTEXT lines and command ACKs."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as apm  # noqa: E402

from deploy import gcs_core as g  # noqa: E402
from protocol.messages import FormationMode  # noqa: E402
from world.sensing import relative_xyt  # noqa: E402


def _mode_name(vm: g.VehicleMode) -> str:
    hb = apm.MAVLink_heartbeat_message(apm.MAV_TYPE_GROUND_ROVER, apm.MAV_AUTOPILOT_GENERIC, vm.base_mode,
                                       vm.custom_mode, vm.system_status, 3)
    return mavutil.mode_string_v10(hb)


def test_modes_are_named_by_a_ground_station() -> None:
    """mavutil (MAVProxy's naming) names every mode; FAILSAFE is HOLD with a CRITICAL system status."""
    names = {(mode, lead): _mode_name(g.vehicle_mode(mode, lead)) for mode in FormationMode for lead in (True, False)}
    assert names[(FormationMode.OK, True)] == "AUTO" and names[(FormationMode.OK, False)] == "FOLLOW"
    assert names[(FormationMode.COASTING, False)] == "FOLLOW"
    assert {names[(FormationMode.HOLD, x)] for x in (True, False)} == {"HOLD"}
    assert names[(FormationMode.FAILSAFE, False)] == "HOLD"
    assert names[(FormationMode.WAITING, True)] == "INITIALISING"
    assert g.vehicle_mode(FormationMode.FAILSAFE, False).system_status == apm.MAV_STATE_CRITICAL
    assert g.vehicle_mode(FormationMode.HOLD, False).system_status == apm.MAV_STATE_ACTIVE
    armed = {m for m in FormationMode if g.vehicle_mode(m, False).base_mode & apm.MAV_MODE_FLAG_SAFETY_ARMED}
    assert armed == {FormationMode.OK, FormationMode.COASTING, FormationMode.HOLD, FormationMode.FAILSAFE}
    assert all(g.vehicle_mode(m, x).base_mode & apm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
               for m in FormationMode for x in (True, False))


def test_requested_modes() -> None:
    by_name = {v: k for k, v in mavutil.mode_mapping_rover.items()}
    assert g.requested_hold(by_name["HOLD"]) is True
    for name in ("FOLLOW", "AUTO", "GUIDED"):
        assert g.requested_hold(by_name[name]) is False
    for name in ("MANUAL", "ACRO", "RTL", "SMART_RTL", "LOITER"):
        assert g.requested_hold(by_name[name]) is None


def test_follower_pose_inverts_the_worlds_relative_observation() -> None:
    """Composition against world/sensing.py's (rho, phi, alpha): separate code, same geometry."""
    rng = np.random.default_rng(13)
    for _ in range(200):
        lx, ly, fx, fy = rng.uniform(-5, 5, 4)
        lth, fth = rng.uniform(-math.pi, math.pi, 2)
        rho, phi, alpha = relative_xyt(fx, fy, fth, lx, ly, lth)
        x, y, th = g.follower_pose((lx, ly, lth), rho, phi, alpha)
        assert math.hypot(x - fx, y - fy) < 1e-9
        assert abs(math.remainder(th - fth, 2 * math.pi)) < 1e-12


def test_ned_axes_and_yaw() -> None:
    assert g.ned((1.0, 2.0, 0.0)) == pytest.approx((2.0, 1.0, math.pi / 2))  # facing +x = east
    assert g.ned((0.0, 0.0, math.pi / 2))[2] == pytest.approx(0.0)  # facing +y = north
    assert g.ned((0.0, 0.0, math.pi))[2] == pytest.approx(-math.pi / 2)  # facing -x = west


def test_origin_geodetic_scale() -> None:
    o = g.Origin(47.0, 8.0, 500.0)
    lat, lon = o.geodetic(1000.0, 0.0)
    assert (lat - 47.0) * 111_200 == pytest.approx(1000.0, rel=0.005)  # ~111.2 km per degree of latitude
    lat, lon = o.geodetic(0.0, 1000.0)
    assert lat == 47.0 and (lon - 8.0) * 111_320 * math.cos(math.radians(47.0)) == pytest.approx(1000.0, rel=0.005)
    assert g.Origin(0.0, 179.99999).geodetic(0.0, 10.0)[1] < -179.9  # wraps at the antimeridian


@pytest.mark.parametrize("text, msg", [
    ("47.4", "expected LAT,LON"), ("a,b", "must be numbers"), ("91,0", "latitude"), ("0,181", "longitude"),
    ("nan,0", "finite"), ("1,2,3,4", "expected LAT,LON"),
])
def test_bad_origins_are_named(text: str, msg: str) -> None:
    with pytest.raises(ValueError, match=msg) as e:
        g.parse_origin(text)
    assert repr(text) in str(e.value)


def test_origins_and_endpoints_parse() -> None:
    assert g.parse_origin("47.5, 8.5") == g.Origin(47.5, 8.5, 0.0)
    assert g.parse_origin("-33.9,151.2,12") == g.Origin(-33.9, 151.2, 12.0)
    assert g.parse_endpoint("udpout:127.0.0.1:14550") == ("udpout", "127.0.0.1", 14550)
    assert str(g.parse_endpoint("tcpin:0.0.0.0:5760")) == "tcpin:0.0.0.0:5760"


@pytest.mark.parametrize("text", ["udp:127.0.0.1:14550", "udpout:127.0.0.1", "udpout::14550", "udpin:h:0",
                                  "tcp:h:70000", "tcp:h:port", "", "14550"])
def test_bad_endpoints_are_named(text: str) -> None:
    with pytest.raises(ValueError, match="bad GCS endpoint") as e:
        g.parse_endpoint(text)
    assert repr(text) in str(e.value)


def test_estimate_book_composes_a_chain_at_one_step() -> None:
    b = g.EstimateBook()
    b.pose_estimate(1, 10, 1.0, 0.0, 0.0)
    b.relative_estimate(2, 10, 1, 0.5, 0.0, 0.0)  # leader straight ahead, same heading
    b.relative_estimate(3, 10, 2, 0.5, math.pi / 2, 0.0)  # leader to its left
    assert b.pose_at(2, 10) == pytest.approx((0.5, 0.0, 0.0))
    assert b.pose_at(3, 10) == pytest.approx((0.5, -0.5, 0.0))
    # step 11: the follower's estimate came before its leader's: the newest known pose is of step 10
    b.relative_estimate(2, 11, 1, 0.6, 0.0, 0.0)
    assert b.newest(2) == (10, pytest.approx((0.5, 0.0, 0.0)))
    b.pose_estimate(1, 11, 2.0, 0.0, 0.0)
    assert b.newest(2) == (11, pytest.approx((1.4, 0.0, 0.0)))
    assert b.pose_at(4, 10) is None and b.newest(4) is None


def test_estimate_book_keeps_a_bounded_history() -> None:
    b = g.EstimateBook(keep=50)
    for k in range(1000):
        b.pose_estimate(1, k, float(k), 0.0, 0.0)
    assert len(b.own[1]) <= 50 + 64 and b.newest(1)[0] == 999


class _Wire:
    def __init__(self) -> None:
        self.buf = bytearray()

    def write(self, data: bytes) -> None:
        self.buf += data


def test_each_system_numbers_its_own_frames() -> None:
    """Frames of four systems interleaved on one link: each system's sequence has no gap, so a GCS
    counts no loss (mavutil's mav_loss, MAVProxy's link statistics)."""
    wire = _Wire()
    senders = g.SystemSenders(apm, wire)
    rng = np.random.default_rng(5)
    order = rng.integers(1, 5, 1000)
    for sysid in order:
        senders.send(int(sysid), apm.MAVLink_heartbeat_message(10, 0, 1, 6, 4, 3))
    parser = apm.MAVLink(None)
    seqs: dict[int, list[int]] = {}
    for m in parser.parse_buffer(bytes(wire.buf)) or []:
        seqs.setdefault(m.get_srcSystem(), []).append(m.get_seq())
    assert sorted(seqs) == [1, 2, 3, 4]
    for sysid, s in seqs.items():
        assert s == [i % 256 for i in range(len(s))], sysid
        assert len(s) == int((order == sysid).sum()) == senders.sent[sysid]
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0")  # a GCS's own loss count over the same frames
    try:
        for m in apm.MAVLink(None).parse_buffer(bytes(wire.buf)) or []:
            conn.post_message(m)
        assert conn.mav_loss == 0 and conn.mav_count == 1000
    finally:
        conn.close()


def _view() -> g.SwarmView:
    v = g.SwarmView([(1, True, None), (2, False, 1), (3, False, 2), (4, False, 3)])
    for rid in (1, 2, 3, 4):
        v.set_alive(rid, True, 0.0)
        v.set_mode(rid, FormationMode.OK, 0.0)
    return v


def test_swarm_view_shows_robots_only_and_names_changes() -> None:
    v = _view()
    assert v.shown(1.0) == [1, 2, 3, 4]
    v.heard(250, 1.0)  # the world is never a vehicle
    assert v.set_mode(250, FormationMode.OK, 1.0) == []
    assert v.shown(1.0) == [1, 2, 3, 4]
    t = v.set_mode(3, FormationMode.FAILSAFE, 1.0)
    assert t == [g.Text(3, g.MAV_SEVERITY_CRITICAL, "robot 3 FAILSAFE: holding (v = w = 0)")]
    assert v.set_mode(3, FormationMode.FAILSAFE, 1.1) == []  # no repeat
    assert v.shown(3.5) == [3]  # the others have been silent for more than 3 s
    assert v.set_alive(3, False, 3.6) == [] and 3 not in v.shown(3.6)
    assert v.due(3.7) == []  # its last status may still come
    lost = v.due(4.2)
    assert lost == [g.Text(3, g.MAV_SEVERITY_CRITICAL, "robot 3 LOST: its process is gone")] and v.due(5.0) == []
    v.set_mode(2, FormationMode.STOPPED, 5.0)
    v.set_alive(2, False, 5.0)
    v.set_mode(2, FormationMode.STOPPED, 5.1)
    assert v.due(5.6) == [g.Text(2, g.MAV_SEVERITY_INFO, "robot 2 exited")]
    assert all(len(x.text) <= 50 for x in t + lost)  # STATUSTEXT.text is 50 characters
    f = v.fault(0, 0, 0, 2, 0, 1.0)
    assert f == [g.Text(2, g.MAV_SEVERITY_WARNING, "FAULT 0: kill robot 2 start")]


def test_command_book_acks_when_the_robot_reports_the_mode() -> None:
    v = _view()
    book = g.CommandBook(timeout_s=2.0)
    gcs = (255, 190)
    send, acks = book.request(v, 3, True, 176, gcs, 1.0)
    assert send == [3] and acks == []
    assert book.resolve(v, 1.5) == []  # still driving
    v.set_mode(3, FormationMode.HOLD, 1.6)
    assert book.resolve(v, 1.6) == [(3, 176, g.MAV_RESULT_ACCEPTED, gcs)]
    send, acks = book.request(v, 3, False, 11, gcs, 2.0)  # resume: accepted once it drives
    v.set_mode(3, FormationMode.OK, 2.1)
    assert book.resolve(v, 2.1) == [(3, 11, g.MAV_RESULT_ACCEPTED, gcs)]
    send, acks = book.request(v, 0, True, 176, gcs, 3.0)  # the whole swarm
    assert send == [1, 2, 3, 4] and acks == []
    assert sorted(book.resolve(v, 5.5)) == [(r, 176, g.MAV_RESULT_FAILED, gcs) for r in (1, 2, 3, 4)]
    assert book.request(v, 7, True, 176, gcs, 6.0) == ([], [])  # not a robot of this swarm: not ours
    v.set_alive(2, False, 6.0)
    assert book.request(v, 2, True, 176, gcs, 6.0) == ([], [(2, 176, g.MAV_RESULT_TEMPORARILY_REJECTED, gcs)])


def test_origin_local_inverts_geodetic() -> None:
    o = g.Origin(47.397742, 8.545594, 488.0)
    rng = np.random.default_rng(3)
    for north, east in rng.uniform(-500, 500, (50, 2)):
        n, e = o.local(*o.geodetic(north, east))
        assert abs(n - north) < 1e-6 and abs(e - east) < 1e-6


def test_mission_upload_state_machine() -> None:
    o = g.Origin(47.0, 8.0)
    lat, lon = o.geodetic(1.5, 2.0)  # world (2, 1.5)
    up = g.MissionUpload(1, (255, 190), 4, o, skip_home=True)
    home = (0, 16, round(47.0 * 1e7), round(8.0 * 1e7))
    assert up.item(0, 6, *home[1:], True) == ("request", 1)  # home skipped
    assert up.item(2, 6, 16, 0, 0, True) == ("request", 1)  # out of order: ask for 1 again
    assert up.item(1, 6, 16, round(lat * 1e7), round(lon * 1e7), True) == ("request", 2)
    assert up.item(2, 6, 16, round(lat * 1e7), round(lon * 1e7), True) == ("request", 3)
    assert up.item(3, 6, 16, round(lat * 1e7), round(lon * 1e7), True) == ("done", 0) and len(up.points) == 3
    up2 = g.MissionUpload(1, (255, 190), 3, o)
    assert up2.item(0, 1, 16, 30000, 10000, True) == ("request", 1)  # LOCAL_NED x north 3 m, y east 1 m
    assert up2.item(1, 3, 178, 0.0, 0.0, False) == ("request", 2)  # DO_CHANGE_SPEED: skipped
    assert up2.item(2, 3, 16, lat, lon, False) == ("done", 0)
    assert up2.points[0] == pytest.approx((1.0, 3.0)) and up2.points[1] == pytest.approx((2.0, 1.5), abs=1e-6)
    assert up2.skipped == 1
    bad = g.MissionUpload(1, (255, 190), 1, o)
    assert bad.item(0, 8, 16, 0, 0, True) == ("fail", g.MAV_MISSION_UNSUPPORTED_FRAME)  # MAV_FRAME_BODY_NED
    assert up.points[0] == pytest.approx((2.0, 1.5), abs=2e-2)  # 1e-7 deg ~ 1 cm
