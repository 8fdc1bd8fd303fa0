"""Codec: round trips, validation, every rejection reason, pymavlink interop and the signing fix."""

from __future__ import annotations

import logging
import math
import struct

import numpy as np
import pytest

from protocol import messages as m
from protocol.errors import DecodeError, EncodeError, ProtocolError, SigningError
from protocol.mavlink import Codec, FixedSigningMAVLink, dialect, make_pymavlink, peek_header
from protocol.signing import now_10us
from protocol_testgen import random_message

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))


def _pair(key=KEY, **kw):
    return Codec(3, 1, key), Codec(250, 1, key, **kw)


@pytest.mark.parametrize("cls", m.ALL_MESSAGES, ids=lambda c: c.__name__)
def test_round_trip_every_message(cls) -> None:
    rng = np.random.default_rng(1234)
    tx, rx = _pair()
    for _ in range(300):
        msg = random_message(rng, cls)
        frame = tx.encode(msg)
        hdr, out = rx.decode(frame, expected_sender=3)
        assert out == msg
        assert type(out) is cls
        assert hdr.sysid == 3 and hdr.compid == 1 and hdr.msgid == cls.MSG_ID and hdr.signed
    assert rx.counters()["lost"] == 0


@pytest.mark.parametrize("cls", m.ALL_MESSAGES, ids=lambda c: c.__name__)
def test_round_trip_unsigned(cls) -> None:
    rng = np.random.default_rng(99)
    tx, rx = Codec(5, key=None), Codec(6, key=None)
    for _ in range(50):
        msg = random_message(rng, cls)
        assert rx.decode(tx.encode(msg)).msg == msg


def test_doubles_are_bit_identical() -> None:
    tx, rx = _pair()
    rng = np.random.default_rng(7)
    vals = [0.0, -0.0, 5e-324, -5e-324, 1.7976931348623157e308, math.pi, 1 / 3] + list(rng.normal(0, 1e3, 200))
    for v in vals:
        out = rx.decode(tx.encode(m.UnicycleCommand(1, 3, float(v), -float(v)))).msg
        assert struct.pack("<d", out.v_mps) == struct.pack("<d", float(v))
        assert struct.pack("<d", out.w_radps) == struct.pack("<d", -float(v))


@pytest.mark.parametrize("n", [1, 4, 10])
def test_true_poses_round_trip_bit_identical(n: int) -> None:
    rng = np.random.default_rng(100 + n)
    special = [0.0, -0.0, 5e-324, -1.7976931348623157e308, math.pi, 1 / 3]
    tx, rx = _pair()
    for _ in range(20):
        vals = [float(v) for v in rng.normal(0.0, 1e3, 3 * n)]
        vals[: len(special)] = special[: 3 * n]
        rows = [(int(rng.integers(1, 250)), vals[3 * i], vals[3 * i + 1], vals[3 * i + 2]) for i in range(n)]
        msg = m.TruePoses.of(int(rng.integers(0, 2**32)), rows)
        frame = tx.encode(msg, "truth")
        assert len(frame) <= 10 + 255 + 2 + 13
        out = rx.decode(frame, expected_sender=3, channel="truth").msg
        assert out == msg and type(out) is m.TruePoses and out.count == n
        got = out.entries()
        assert [r[0] for r in got] == [r[0] for r in rows]
        for a, b in zip(got, rows):  # bit for bit, -0.0 and denormals included
            assert struct.pack("<3d", *a[1:]) == struct.pack("<3d", *b[1:])


def test_true_poses_payload_is_the_mavlink2_maximum() -> None:
    from protocol.mavlink import LAYOUTS

    lay = LAYOUTS[m.TruePoses]
    assert lay.wire_len == 255 and lay.struct.format == "<10d10d10dIB10B"
    full = m.TruePoses.of(1, [(i + 1, 1.0, 2.0, 3.0) for i in range(10)])
    assert Codec(3, 1, None).encode(full)[1] == 255  # nothing to trim: payload length byte at its max


def test_true_poses_count_above_10_is_rejected_on_decode() -> None:
    """A frame claiming 11 entries (packed by pymavlink, so our encoder's check is bypassed)."""
    _, rx = _pair()
    ok = _pymav_frame(lambda mav: mav.true_poses_encode(1, 10, list(range(1, 11)), [0.5] * 10, [0.0] * 10, [0.0] * 10))
    assert rx.decode(ok).msg.count == 10
    forged = _pymav_frame(lambda mav: mav.true_poses_encode(2, 11, list(range(1, 11)), [0.5] * 10, [0.0] * 10,
                                                              [0.0] * 10))
    with pytest.raises(DecodeError) as e:
        rx.decode(forged)
    assert e.value.reason == "bad_value" and "TRUE_POSES.count=11" in str(e.value)
    assert rx.rejected["bad_value"] == 1


def test_all_zero_message_is_trimmed_and_restored() -> None:
    tx, rx = _pair()
    msg = m.UnicycleCommand(0, 0, 0.0, 0.0)
    frame = tx.encode(msg)
    assert frame[1] == 1  # MAVLink 2 trailing-zero truncation keeps one byte
    assert rx.decode(frame).msg == msg


@pytest.mark.parametrize(
    "msg,field",
    [
        (m.UnicycleCommand(1, 3, float("nan"), 0.0), "UNICYCLE_COMMAND.v_mps is NaN"),
        (m.UnicycleCommand(1, 3, 0.0, float("inf")), "UNICYCLE_COMMAND.w_radps is infinite"),
        (m.UnicycleCommand(-1, 3, 0.0, 0.0), "UNICYCLE_COMMAND.step=-1 out of range"),
        (m.UnicycleCommand(2**32, 3, 0.0, 0.0), "UNICYCLE_COMMAND.step=4294967296 out of range"),
        (m.UnicycleCommand(1, 256, 0.0, 0.0), "UNICYCLE_COMMAND.target_system=256 out of range"),
        (m.UnicycleCommand(1.5, 3, 0.0, 0.0), "UNICYCLE_COMMAND.step must be an int"),
        (m.UnicycleCommand(1, 3, "fast", 0.0), "UNICYCLE_COMMAND.v_mps: not a number"),
        (m.Tick(1, 0.0, 0.0), "FORMATION_TICK.dt_s must be > 0"),
        (m.Tick(1, -1.0, 0.1), "FORMATION_TICK.sim_time_s must be >= 0"),
        (m.LandmarkBearing(1, 1, 1, 0.1, -0.1, True), "LANDMARK_BEARING.variance_rad2 must be >= 0"),
        (m.LandmarkBearing(1, 1, 1, 0.1, 1e39, True), "LANDMARK_BEARING.variance_rad2 is too large for float32"),
        (m.LandmarkBearing(1, 1, 1, 0.1, 0.1, 2), "LANDMARK_BEARING.valid must be a bool"),
        (m.PoseEstimate(1, 0, 0, 0, (1, 0, 0, 1, 0), 1, 1), "POSE_ESTIMATE.covariance: expected 6 values, got 5"),
        (m.PoseEstimate(1, 0, 0, 0, (1, 0, 0, -1, 0, 1), 1, 1), "POSE_ESTIMATE.covariance[3] is a variance"),
        (m.PoseEstimate(1, 0, 0, 0, (1, 0, float("nan"), 1, 0, 1), 1, 1), "POSE_ESTIMATE.covariance[2] is NaN"),
        (m.AgentStatus(9, 0, 0, 0, 0, 0, 0), "AGENT_STATUS.mode=9 is not a FORMATION_MODE"),
        (m.TruePoses(1, 11, (1,) * 10, (0.0,) * 10, (0.0,) * 10, (0.0,) * 10), "TRUE_POSES.count=11 out of range 0..10"),
        (m.TruePoses(1, 2, (1, 256) + (0,) * 8, (0.0,) * 10, (0.0,) * 10, (0.0,) * 10),
         "TRUE_POSES.robot_id[1]=256 out of range"),
        (m.TruePoses(1, 1, (1.0,) + (0,) * 9, (0.0,) * 10, (0.0,) * 10, (0.0,) * 10), "TRUE_POSES.robot_id[0] must be an int"),
        (m.TruePoses(1, 1, (1,) * 10, (0.0,) * 9, (0.0,) * 10, (0.0,) * 10), "TRUE_POSES.x_m: expected 10 values, got 9"),
        (m.TruePoses(1, 1, (1,) * 10, (0.0,) * 10, (0.0, math.inf) + (0.0,) * 8, (0.0,) * 10),
         "TRUE_POSES.y_m[1] is infinite"),
    ],
)
def test_encode_validates_and_names_the_field(msg, field) -> None:
    tx = Codec(3, 1, KEY)
    with pytest.raises(EncodeError) as e:
        tx.encode(msg)
    assert field in str(e.value)
    assert isinstance(e.value, ValueError) and isinstance(e.value, ProtocolError)
    assert tx.tx_frames == 0


def test_encode_rejects_foreign_objects() -> None:
    with pytest.raises(EncodeError):
        Codec(3).encode(object())  # type: ignore[arg-type]


def _reason(codec: Codec, frame: bytes, **kw) -> str:
    with pytest.raises(DecodeError) as e:
        codec.decode(frame, **kw)
    assert e.value.reason in str(e.value)
    return e.value.reason


def _pymav_frame(msg_factory, sysid=3, key=KEY, ts=None) -> bytes:
    """A frame packed by pymavlink itself, bypassing our encoder's validation."""
    mav = make_pymavlink(sysid, 1, key)
    if ts is not None:
        mav.signing.timestamp = ts
    return bytes(msg_factory(mav).pack(mav))


def test_every_rejection_reason() -> None:
    tx, rx = _pair()
    good = tx.encode(m.UnicycleCommand(1, 3, 0.5, 0.1))
    assert _reason(rx, b"") == "truncated"
    assert _reason(rx, good[:5]) == "truncated"
    assert _reason(rx, good[:-1]) == "truncated"
    assert _reason(rx, good + b"\x00") == "bad_length"
    assert _reason(rx, b"\xfe" + good[1:]) == "bad_magic"
    assert _reason(rx, b"\x55" + good[1:]) == "bad_magic"
    assert _reason(rx, good[:2] + b"\x03" + good[3:]) == "bad_flags"
    flipped = bytearray(good)
    flipped[12] ^= 0x10
    assert _reason(rx, bytes(flipped)) == "bad_crc"
    attitude = _pymav_frame(lambda mav: mav.attitude_encode(1, 0, 0, 0, 0, 0, 0))
    assert _reason(rx, attitude) == "unknown_id"
    assert _reason(rx, Codec(3, 1, None).encode(m.UnicycleCommand(1, 3, 0.5, 0.1))) == "unsigned"
    assert _reason(rx, Codec(3, 1, OTHER_KEY).encode(m.UnicycleCommand(1, 3, 0.5, 0.1))) == "bad_signature"
    rx.decode(good)
    assert _reason(rx, good) == "replay"
    assert _reason(rx, tx.encode(m.UnicycleCommand(2, 3, 0.5, 0.1)), expected_sender=4) == "wrong_sender"
    assert _reason(rx, tx.encode(m.UnicycleCommand(3, 3, 0.5, 0.1)), expected_sender=(3, 2)) == "wrong_sender"
    nan = _pymav_frame(lambda mav: mav.unicycle_command_encode(1, 3, float("nan"), 0.0))
    assert _reason(rx, nan) == "bad_value"
    inf_cov = _pymav_frame(lambda mav: mav.pose_estimate_encode(1, 0, 0, 0, [1, 0, float("inf"), 1, 0, 1], 1, 1))
    assert _reason(rx, inf_cov) == "bad_value"
    bad_mode = _pymav_frame(lambda mav: mav.agent_status_encode(7, 0, 0, 0, 0, 0, 0))
    assert _reason(rx, bad_mode) == "bad_value"
    bad_valid = _pymav_frame(lambda mav: mav.landmark_bearing_encode(1, 3, 1, 0.1, 0.1, 5))
    assert _reason(rx, bad_valid) == "bad_value"
    c = rx.counters()
    for r in ("truncated", "bad_length", "bad_magic", "bad_flags", "bad_crc", "unknown_id", "unsigned",
              "bad_signature", "replay", "wrong_sender", "bad_value"):
        assert c["rejected_by_reason"].get(r, 0) >= 1, r
    assert c["rx"] == 1


def test_signing_errors_are_decode_errors() -> None:
    _, rx = _pair()
    with pytest.raises(SigningError):
        rx.decode(Codec(3, 1, OTHER_KEY).encode(m.Tick(1, 0.0, 0.1)))


def test_receiver_clock_starts_at_now_so_old_frames_of_a_new_stream_are_refused() -> None:
    # a frame signed two minutes ago (recorded earlier) offered to a receiver started now
    old = _pymav_frame(lambda mav: mav.unicycle_command_encode(1, 3, 0.1, 0.1), ts=now_10us() - 120 * 100_000)
    _, rx = _pair()
    assert _reason(rx, old) == "stale_timestamp"
    # 30 s old is within the spec's one minute for a new stream
    recent = _pymav_frame(lambda mav: mav.unicycle_command_encode(1, 3, 0.1, 0.1), ts=now_10us() - 30 * 100_000)
    assert rx.decode(recent).msg.v_mps == 0.1


def test_reordered_signed_frames_within_window_accepted_once() -> None:
    tx, rx = _pair(replay_window=8)
    frames = [tx.encode(m.UnicycleCommand(i, 3, 0.0, 0.0)) for i in range(20)]
    order = [0, 2, 1, 3, 5, 4, 6, 7]
    for i in order:
        assert rx.decode(frames[i]).msg.step == i
    for i in order:
        assert _reason(rx, frames[i]) == "replay"
    for i in range(8, 20):
        rx.decode(frames[i])
    # frame 8 is now older than the 8 remembered timestamps: refused although never replayed before? it was
    # accepted; a frame older than the window that was never seen is refused too (cannot be told apart)
    tx2, rx2 = _pair(replay_window=4)
    fr = [tx2.encode(m.UnicycleCommand(i, 3, 0.0, 0.0)) for i in range(10)]
    for i in range(1, 10):
        rx2.decode(fr[i])
    assert _reason(rx2, fr[0]) == "replay"
    assert rx.counters()["reordered"] == 2


def test_pymavlink_parses_our_frames_and_we_parse_theirs() -> None:
    rng = np.random.default_rng(5)
    tx = Codec(3, 1, KEY)
    mav = make_pymavlink(200, 1, KEY)
    for _ in range(50):
        msg = random_message(rng)
        got = _good(mav.parse_buffer(tx.encode(msg)))
        assert len(got) == 1
        pm = got[0]
        assert pm.get_msgId() == msg.MSG_ID and pm.get_srcSystem() == 3
        for f in pm.fieldnames:
            a, b = getattr(pm, f), getattr(msg, f)
            if isinstance(a, list):
                assert tuple(a) == tuple(b)
            else:
                assert a == b, f
    assert mav.signing.goodsig_count == 50
    rx = Codec(250, 1, KEY)
    peer = make_pymavlink(9, 1, KEY)
    frame = peer.unicycle_command_encode(7, 9, 1.5, 0.25).pack(peer)
    assert rx.decode(frame, expected_sender=9).msg == m.UnicycleCommand(7, 9, 1.5, 0.25)
    hb = m.Heartbeat.robot()
    pm = make_pymavlink(201, 1, KEY).parse_buffer(tx.encode(hb))[0]
    assert pm.get_type() == "HEARTBEAT" and pm.type == dialect.MAV_TYPE_GROUND_ROVER


def _good(msgs) -> list:
    """pymavlink messages that are not BAD_DATA (robust_parsing reports rejects as BAD_DATA)."""
    return [x for x in (msgs or []) if x.get_type() != "BAD_DATA"]


def _forged_future(sysid: int = 3) -> bytes:
    """A frame claiming sysid 3 with a timestamp an hour ahead, signed with the wrong key."""
    forger = make_pymavlink(sysid, 1, OTHER_KEY)
    forger.signing.timestamp = now_10us() + 3600 * 100_000
    return bytes(forger.unicycle_command_encode(1, sysid, 9.9, 9.9).pack(forger))


def test_stock_pymavlink_is_blocked_by_a_forged_future_frame_but_the_fixed_one_is_not() -> None:
    genuine = Codec(3, 1, KEY)
    frames = [genuine.encode(m.UnicycleCommand(i, 3, 0.1, 0.1)) for i in range(3)]
    stock = make_pymavlink(250, 1, KEY, fixed=False)
    fixed = make_pymavlink(250, 1, KEY, fixed=True)
    assert isinstance(fixed, FixedSigningMAVLink) and not isinstance(stock, FixedSigningMAVLink)
    for mav in (stock, fixed):
        assert len(_good(mav.parse_buffer(frames[0]))) == 1
        assert _good(mav.parse_buffer(_forged_future())) == []  # rejected by both...
    assert _good(stock.parse_buffer(frames[1])) == []  # ...but stock pymavlink now drops genuine frames
    assert _good(stock.parse_buffer(frames[2])) == []
    assert len(_good(fixed.parse_buffer(frames[1]))) == 1
    assert len(_good(fixed.parse_buffer(frames[2]))) == 1
    # our own decoder: same
    rx = Codec(250, 1, KEY)
    rx.decode(frames[0])
    assert _reason(rx, _forged_future()) == "bad_signature"
    assert rx.decode(frames[1]).msg.step == 1
    assert rx.decode(frames[2]).msg.step == 2


def test_sequence_numbers_per_channel() -> None:
    tx, rx = _pair()
    for i in range(300):
        ch = "a" if i % 3 else "b"
        rx.decode(tx.encode(m.Tick(i, 0.0, 0.1), ch), channel=ch)
    c = rx.counters()
    assert c["lost"] == 0 and c["duplicated"] == 0 and c["reordered"] == 0
    assert set(c["per_sender"]) == {"a|3|1", "b|3|1"}


def test_signing_off_is_loud(caplog) -> None:
    with caplog.at_level(logging.WARNING):
        c = Codec(7, 1, None)
    assert any("signing is OFF" in r.message for r in caplog.records)
    assert not c.signing
    # an unsigned receiver accepts signed and unsigned frames (it cannot check them)
    assert c.decode(Codec(3, 1, KEY).encode(m.Tick(1, 0.0, 0.1))).msg.step == 1
    assert c.decode(Codec(3, 1, None).encode(m.Tick(2, 0.0, 0.1))).msg.step == 2


def test_accept_unsigned_option() -> None:
    rx = Codec(250, 1, KEY, accept_unsigned=True)
    assert rx.decode(Codec(3, 1, None).encode(m.Tick(1, 0.0, 0.1))).msg.step == 1
    assert _reason(rx, Codec(3, 1, OTHER_KEY).encode(m.Tick(1, 0.0, 0.1))) == "bad_signature"


def test_bad_constructor_args() -> None:
    for kw in ({"sysid": 0}, {"sysid": 256}, {"sysid": 1, "compid": -1}, {"sysid": 1, "link_id": 300}):
        with pytest.raises(ValueError):
            Codec(**kw)
    with pytest.raises(ValueError):
        Codec(1, 1, b"short")


def test_peek_header() -> None:
    tx = Codec(3, 4, KEY, link_id=9)
    h = peek_header(tx.encode(m.Tick(1, 0.0, 0.1)))
    assert h is not None and (h.sysid, h.compid, h.msgid, h.link_id, h.signed) == (3, 4, 59000, 9, True)
    assert peek_header(b"\x00") is None


def test_fast_path_and_generic_path_agree() -> None:
    """numpy scalars, ints for floats and plain ints for enums take the generic path;
    the bytes must be the ones the fast path makes for the equivalent Python values."""
    from protocol.mavlink_layout import LAYOUTS, _flatten

    rng = np.random.default_rng(11)
    for _ in range(200):
        msg = random_message(rng)
        lay = LAYOUTS[type(msg)]
        assert lay.pack(msg) == lay.struct.pack(*_flatten(lay, msg))
    a = m.PoseEstimate(1, np.float64(1.5), 2, 3.0, (1, 0, 0, 1, 0, 1), np.float32(0.5), 1)
    b = m.PoseEstimate(1, 1.5, 2.0, 3.0, (1.0, 0.0, 0.0, 1.0, 0.0, 1.0), 0.5, 1.0)
    lay = LAYOUTS[m.PoseEstimate]
    assert lay.pack(a) == lay.pack(b)
    st = LAYOUTS[m.AgentStatus]
    assert st.pack(m.AgentStatus(2, 1, 2, 3, 4, 5, 6)) == st.pack(m.AgentStatus(m.FormationMode.FAILSAFE, 1, 2, 3, 4, 5, 6))
    lb = LAYOUTS[m.LandmarkBearing]
    assert lb.pack(m.LandmarkBearing(1, 2, 3, 0.5, 0.1, 1)) == lb.pack(m.LandmarkBearing(1, 2, 3, 0.5, 0.1, True))
    out = Codec(9, key=None).decode(Codec(8, key=None).encode(m.AgentStatus(2, 1, 2, 3, 4, 5, 6))).msg
    assert out.mode is m.FormationMode.FAILSAFE
