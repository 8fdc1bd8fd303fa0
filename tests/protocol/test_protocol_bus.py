"""The Bus over each transport: real Zenoh sessions on 127.0.0.1 (two in this process, scouting
off) and two sessions of one in-memory hub. The same tests run on both: the semantics the nodes
rely on are the transport interface's, not Zenoh's alone."""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Callable

import pytest

from protocol import keys
from protocol import messages as m
from protocol.bus import Bus
from protocol.channel import Channel
from protocol.transport.zenoh_transport import free_tcp_endpoint, make_config
from protocol.errors import EncodeError
from protocol.mavlink import Codec
from protocol.transport import MemoryHub

KEY = bytes(range(32))
WRONG = bytes(range(1, 33))
S = "bt"


def _until(cond: Callable[[], bool], timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


@pytest.fixture(params=["zenoh", "memory"])
def pair(request):
    """Two buses that hear each other, and ``join(codec)``: a third one on the same medium."""
    if request.param == "zenoh":
        ep = free_tcp_endpoint()
        a = Bus.open(Codec(keys.WORLD_ID, 1, KEY), listen=[ep])

        def join(codec: Codec) -> Bus:
            return Bus.open(codec, listen=[], connect=[ep])
    else:
        hub = MemoryHub()
        a = Bus(Codec(keys.WORLD_ID, 1, KEY), hub.session())

        def join(codec: Codec) -> Bus:
            return Bus(codec, hub.session())
    b = join(Codec(3, 1, KEY))
    try:
        yield a, b, join
    finally:
        b.close()
        a.close()


def _settle(pub_put: Callable[[], object], sub, timeout: float = 5.0) -> None:
    """Publish until the subscriber sees something (subscriptions propagate asynchronously)."""
    assert _until(lambda: (pub_put(), sub.wait(0.05))[1], timeout), "subscription never connected"
    time.sleep(0.1)  # let settling samples still in flight arrive, then forget them
    sub.drain()


def test_typed_pubsub_round_trip_and_counters(pair) -> None:
    a, b, _ = pair
    sub = a.subscribe(keys.cmd(S, 3), maxlen=1000)
    pub = b.publisher(keys.cmd(S, 3))
    _settle(lambda: pub.put(m.UnicycleCommand(0, 3, 0.0, 0.0)), sub)
    sent = [m.UnicycleCommand(i, 3, 0.1 * i, -0.2 * i) for i in range(1, 201)]
    for msg in sent:
        pub.put(msg)
    assert _until(lambda: len(sub) == 200)
    got = sub.drain()
    assert [r.msg for r in got] == sent
    assert all(r.key == keys.cmd(S, 3) and r.header.sysid == 3 and r.header.signed for r in got)
    c = a.counters()
    link = c["links"][keys.cmd(S, 3)]
    assert link["rejected"] == 0 and link["dropped"] == 0 and link["rx"] >= 200
    assert (link["lost"], link["duplicated"], link["reordered"]) == (0, 0, 0)
    assert c["codec"]["lost"] == 0 and c["codec"]["reordered"] == 0
    assert b.counters()["links"][keys.cmd(S, 3)]["tx"] >= 201


def test_encode_error_raises_at_the_publisher(pair) -> None:
    _, b, _ = pair
    with pytest.raises(EncodeError, match="v_mps is NaN"):
        b.publisher(keys.cmd(S, 3)).put(m.UnicycleCommand(1, 3, float("nan"), 0.0))


def test_wrong_key_and_wrong_sender_counted_never_raised(pair, caplog) -> None:
    a, b, join = pair
    sub = a.subscribe(keys.all_of_topic(S, "cmd"))
    good = b.publisher(keys.cmd(S, 3))
    _settle(lambda: good.put(m.UnicycleCommand(0, 3, 0.0, 0.0)), sub)
    spoof = b.publisher(keys.cmd(S, 4))  # robot 3 publishing on robot 4's key
    with join(Codec(3, 1, WRONG)) as evil, caplog.at_level(logging.DEBUG, "protocol.bus"):
        forged = evil.publisher(keys.cmd(S, 3))
        raw = evil.raw_publisher(keys.cmd(S, 3))
        assert _until(lambda: (forged.put(m.UnicycleCommand(1, 3, 9.0, 9.0)),
                               a.counters()["links"][keys.all_of_topic(S, "cmd")]["rejected"] >= 1)[1])
        for _ in range(20):
            forged.put(m.UnicycleCommand(1, 3, 9.0, 9.0))
            raw.put(b"\xfd\x00garbage")
            spoof.put(m.UnicycleCommand(1, 3, 9.0, 9.0))
        good.put(m.UnicycleCommand(2, 3, 0.5, 0.5))
        assert _until(lambda: any(r.msg.step == 2 for r in sub.drain()))
        link = a.counters()["links"][keys.all_of_topic(S, "cmd")]
        assert link["rejected_by_reason"]["bad_signature"] >= 21
        assert link["rejected_by_reason"]["truncated"] == 20
        assert link["rejected_by_reason"]["wrong_sender"] == 20
        assert sub.drain() == []
    # rate-limited debug logging: far fewer lines than rejected frames
    lines = [r for r in caplog.records if "rejected frame" in r.getMessage()]
    assert 1 <= len(lines) <= 10


def test_a_sender_whose_clock_is_behind_is_named_in_one_warning(pair, caplog) -> None:
    """A process signing 90 s behind the receiver's clock (its host's clock off) is refused, and
    the receiver's log says so at WARNING, naming the offset and the cure, not silent rejects."""
    a, b, join = pair
    sub = a.subscribe(keys.all_of_topic(S, "cmd"))
    good = b.publisher(keys.cmd(S, 3))
    _settle(lambda: good.put(m.UnicycleCommand(0, 3, 0.0, 0.0)), sub)
    with join(Codec(4, 1, KEY, clock_offset_s=-90.0)) as late, caplog.at_level(logging.WARNING, "protocol.bus"):
        pub = late.publisher(keys.cmd(S, 4))
        assert _until(lambda: (pub.put(m.UnicycleCommand(1, 4, 0.1, 0.0)),
                               a.counters()["links"][keys.all_of_topic(S, "cmd")]["rejected_by_reason"]
                               .get("stale_timestamp", 0) >= 3)[1])
        assert all(r.msg.target_system == 3 for r in sub.drain())
    lines = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and "behind" in r.getMessage()]
    assert lines and "signed 90" in lines[0] and "clock" in lines[0]


def test_channel_drops_oldest_and_counts() -> None:
    ch: Channel[int] = Channel(3)
    for i in range(10):
        ch.push(i)
    assert ch.dropped == 7 and ch.drain() == [7, 8, 9]
    t0 = time.monotonic()
    assert ch.get(timeout=0.1) is None
    assert 0.08 < time.monotonic() - t0 < 1.0
    assert ch.get(timeout=0) is None
    assert not ch.wait(0.01)
    threading.Timer(0.05, lambda: ch.push(42)).start()
    assert ch.get(timeout=2.0) == 42
    for i in range(3):
        ch.push(i)
    assert ch.latest() == 2 and len(ch) == 0


def test_subscription_ring_overflow_counted(pair) -> None:
    a, b, _ = pair
    sub = a.subscribe(keys.tick(S), maxlen=5)
    w = Codec(keys.WORLD_ID, 1, KEY)
    raw = b.raw_publisher(keys.tick(S))
    _settle(lambda: raw.put(w.encode(m.Tick(0, 0.0, 0.1))), sub)
    for i in range(1, 51):
        raw.put(w.encode(m.Tick(i, 0.0, 0.1)))
    assert _until(lambda: a.counters()["links"][keys.tick(S)]["rx"] >= 51)
    items = sub.drain()
    assert [r.msg.step for r in items] == [46, 47, 48, 49, 50]
    assert a.counters()["links"][keys.tick(S)]["dropped"] >= 45


def test_blocking_get_for_a_lockstep_loop(pair) -> None:
    a, b, _ = pair
    ticks = b.subscribe(keys.tick(S))
    cmds = a.subscribe(keys.cmd(S, 3))
    tick = a.publisher(keys.tick(S))
    cmd = b.publisher(keys.cmd(S, 3))
    _settle(lambda: tick.put(m.Tick(0, 0.0, 0.1)), ticks)
    _settle(lambda: cmd.put(m.UnicycleCommand(0, 3, 0.0, 0.0)), cmds)
    stop = threading.Event()

    def robot() -> None:
        while not stop.is_set():
            r = ticks.get(timeout=0.2)
            if r is not None:
                cmd.put(m.UnicycleCommand(r.msg.step, 3, float(r.msg.step), 0.0))

    th = threading.Thread(target=robot)
    th.start()
    try:
        for k in range(1, 101):
            tick.put(m.Tick(k, 0.1 * k, 0.1))
            r = cmds.get(timeout=2.0)
            assert r is not None and r.msg.step == k and r.msg.v_mps == float(k)
    finally:
        stop.set()
        th.join()


def test_overlapping_subscriptions_each_get_the_sample_once(pair) -> None:
    a, b, _ = pair
    s1 = a.subscribe(keys.cmd(S, 3))
    s2 = a.subscribe(keys.all_of_topic(S, "cmd"))
    pub = b.publisher(keys.cmd(S, 3))
    _settle(lambda: pub.put(m.UnicycleCommand(0, 3, 0.0, 0.0)), s1)
    _settle(lambda: pub.put(m.UnicycleCommand(0, 3, 0.0, 0.0)), s2)
    time.sleep(0.1)
    s1.drain(), s2.drain()
    pub.put(m.UnicycleCommand(7, 3, 1.0, 0.0))
    got1: list = []
    got2: list = []
    assert _until(lambda: (got1.extend(s1.drain()), got2.extend(s2.drain()), bool(got1) and bool(got2))[-1])
    time.sleep(0.1)
    got1 += s1.drain()
    got2 += s2.drain()
    assert [r.msg for r in got1] == [r.msg for r in got2] == [m.UnicycleCommand(7, 3, 1.0, 0.0)]
    assert a.counters()["links"][keys.all_of_topic(S, "cmd")]["rejected"] == 0
    assert a.counters()["links"][keys.cmd(S, 3)]["rejected"] == 0


def test_types_filter(pair) -> None:
    a, b, _ = pair
    sub = a.subscribe(keys.status(S, 3), types=(m.AgentStatus,))
    pub = b.publisher(keys.status(S, 3))
    st = m.AgentStatus(m.FormationMode.OK, 1, 0, 0, 1, 0, 5)
    _settle(lambda: pub.put(st), sub)
    pub.put(m.UnicycleCommand(1, 3, 0.0, 0.0))
    pub.put(st)
    assert _until(lambda: len(sub) == 1)
    assert a.counters()["links"][keys.status(S, 3)]["rejected_by_reason"]["wrong_type"] == 1


def test_liveliness_put_and_delete(pair) -> None:
    a, b, _ = pair
    watch = a.watch_alive(keys.all_alive(S))
    tok = b.alive(keys.alive(S, 3))
    assert _until(lambda: len(watch) >= 1)
    ev = watch.get(0)
    assert ev.alive and ev.sysid == 3 and ev.key == keys.alive(S, 3)
    assert a.alive_now(keys.all_alive(S)) == [keys.alive(S, 3)]
    with b.alive(keys.alive(S, 4)):
        assert _until(lambda: len(watch) >= 1)
        assert watch.get(0).sysid == 4
    assert _until(lambda: len(watch) >= 1)
    ev = watch.get(0)
    assert not ev.alive and ev.sysid == 4
    tok.undeclare()
    assert _until(lambda: len(watch) >= 1)
    ev = watch.get(0)
    assert (ev.key, ev.alive, ev.sysid) == (keys.alive(S, 3), False, 3)


def test_liveliness_history_reports_existing_tokens(pair) -> None:
    a, b, _ = pair
    b.alive(keys.alive(S, 5))
    assert _until(lambda: a.alive_now(keys.all_alive(S)) == [keys.alive(S, 5)])
    watch = a.watch_alive(keys.all_alive(S), history=True)
    assert _until(lambda: len(watch) >= 1)
    ev = watch.get(0)
    assert ev.alive and ev.sysid == 5


def test_serve_and_fetch_bytes(pair) -> None:
    a, b, _ = pair
    blob = bytes(range(256)) * 40
    a.serve_bytes(keys.scenario(S), lambda: blob)
    assert b.fetch_bytes(keys.scenario(S), timeout_s=2.0, retry_until_s=5.0) == blob
    with pytest.raises(TimeoutError):
        b.fetch_bytes(keys.scenario("nobody"), timeout_s=0.3)


def test_fetch_frames_verifies_a_command_history(pair) -> None:
    """A robot's history reply (its signed frames, concatenated) decodes to its commands; a forged
    frame in it (wrong key) and a frame from another sender are rejected and counted, the rest kept;
    the same history fetched twice passes twice (each fetch has its own anti-replay state)."""
    a, b, join = pair
    robot = Codec(3, 1, KEY)
    frames = [robot.encode(m.UnicycleCommand(i, 3, 0.1 * i, 0.0), keys.cmd(S, 3)) for i in range(50)]
    forged = Codec(3, 1, WRONG).encode(m.UnicycleCommand(50, 3, 9.0, 0.0))
    other = Codec(4, 1, KEY).encode(m.UnicycleCommand(51, 4, 9.0, 0.0))
    b.serve_bytes(keys.cmd_history(S, 3), lambda: b"".join(frames + [forged, other]))
    b.fetch_bytes(keys.cmd_history(S, 3), timeout_s=2.0, retry_until_s=5.0)  # the queryable is up
    for _ in range(2):
        got = a.fetch_frames(keys.cmd_history(S, 3), 2.0, types=(m.UnicycleCommand,), retry_until_s=5.0)
        assert [r.msg.step for r in got] == list(range(50))
        assert all(r.header.sysid == 3 and r.header.signed for r in got)
    rej = a.counters()["links"][keys.cmd_history(S, 3)]["rejected_by_reason"]
    assert rej == {"bad_signature": 2, "wrong_sender": 2}
    with pytest.raises(TimeoutError):
        a.fetch_frames(keys.cmd_history(S, 4), 0.3)


def test_split_frames_cuts_by_length() -> None:
    from protocol.mavlink import split_frames
    c = Codec(3, 1, KEY)
    fs = [c.encode(m.UnicycleCommand(i, 3, float(i), 0.0)) for i in range(5)] + [Codec(3).encode(m.UnicycleCommand(9, 3, 0.0, 0.0))]
    assert split_frames(b"".join(fs)) == fs
    assert split_frames(b"".join(fs) + b"\x00\x01") == fs + [b"\x00\x01"]  # a tail that is not a frame
    assert split_frames(b"") == []


def test_raw_pubsub(pair) -> None:
    a, b, _ = pair
    sub = a.subscribe_raw(keys.everything(S))
    raw = b.raw_publisher(keys.truth(S, 2))
    _settle(lambda: raw.put(b"x"), sub)
    frame = Codec(keys.WORLD_ID, 1, KEY).encode(m.TruePose(1, 2, 1.0, 2.0, 3.0))
    raw.put(frame)
    b.put_raw(keys.cmd(S, 2), b"y")
    assert _until(lambda: len(sub) >= 2)
    items = sub.drain()
    assert (items[0].key, items[0].payload) == (keys.truth(S, 2), frame)
    assert (items[1].key, items[1].payload) == (keys.cmd(S, 2), b"y")


def test_heartbeat_thread(pair) -> None:
    a, b, _ = pair
    sub = a.subscribe(keys.heartbeat(S, 3))
    hb = b.start_heartbeat(keys.heartbeat(S, 3), m.Heartbeat.robot, period_s=0.02)
    assert _until(lambda: len(sub) >= 5)
    hb.stop()
    r = sub.get(0)
    assert r.msg.type == m.MAV_TYPE_GROUND_ROVER and r.msg.autopilot == m.MAV_AUTOPILOT_GENERIC


def test_make_config_options(tmp_path) -> None:
    c = make_config(lease_ms=1000, connect=["tcp/127.0.0.1:7447"])
    assert json.loads(c.get_json("transport/link/tx/lease")) == 1000
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("mode")) == "peer"
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(make_config(mode="client", connect=["tcp/127.0.0.1:1"]).get_json("mode")) == "client"
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", scouting: { multicast: { enabled: false } } }')
    c2 = make_config(config_file=str(f), listen=["tcp/127.0.0.1:0"], lease_ms=2000)
    assert json.loads(c2.get_json("transport/link/tx/lease")) == 2000
    with pytest.raises(ValueError):
        make_config(mode="bogus")
    with pytest.raises(ValueError):
        make_config(lease_ms=10)


def test_short_lease_session_opens() -> None:
    with Bus.open(Codec(9, 1, KEY), lease_ms=500) as bus:
        assert not bus.transport.is_closed
    assert bus.transport.is_closed


# --------------------------------------------------------------------------- Inbox


def test_inbox_round_trip_decodes_on_the_consumer_thread(pair) -> None:
    a, b, _ = pair
    ib = a.inbox(keys.all_of_topic(S, "cmd"), maxlen=1000)
    pub = b.publisher(keys.cmd(S, 3))
    _settle(lambda: pub.put(m.UnicycleCommand(0, 3, 0.0, 0.0)), ib)
    sent = [m.UnicycleCommand(i, 3, 0.1 * i, -0.2 * i) for i in range(1, 101)]
    for msg in sent:
        pub.put(msg)
    assert ib.wait(5.0, min_items=100)
    got = ib.drain()
    assert [r.msg for r in got] == sent
    assert {r.key for r in got} == {keys.cmd(S, 3)} and all(r.header.sysid == 3 for r in got)
    assert threading.current_thread() is threading.main_thread()  # nobody else decoded them
    assert not ib.ready() and ib.get(timeout=0) is None
    c = a.counters()["links"][keys.all_of_topic(S, "cmd")]
    assert c["rx"] >= 100 and c["lost"] == 0 and c["rejected"] == 0


def test_inbox_timeouts_end_the_blocking_receive(pair) -> None:
    """zenoh-python's recv() has no timeout: the transport's alarm thread ends it with a
    session-local wake-up sample, which nobody else sees and which is not a frame."""
    a, b, _ = pair
    ib = a.inbox(keys.cmd(S, 3))
    other = b.subscribe(keys.cmd(S, 3))  # a remote subscriber of the same key
    for timeout in (0.25, 0.02, 0.1):
        t0 = time.monotonic()
        assert ib.get(timeout=timeout) is None
        took = time.monotonic() - t0
        assert timeout <= took < timeout + 0.2, (timeout, took)
    t0 = time.monotonic()
    assert not ib.wait(0.1, min_items=2)
    assert time.monotonic() - t0 < 0.4
    time.sleep(0.1)
    assert len(other) == 0  # the alarm's wake-ups never left process a
    assert a.counters()["links"][keys.cmd(S, 3)]["rejected"] == 0


def test_inbox_wakes_for_a_sample_before_the_timeout(pair) -> None:
    a, b, _ = pair
    ib = a.inbox(keys.cmd(S, 3))
    pub = b.publisher(keys.cmd(S, 3))
    _settle(lambda: pub.put(m.UnicycleCommand(0, 3, 0.0, 0.0)), ib)
    timer = threading.Timer(0.1, lambda: pub.put(m.UnicycleCommand(7, 3, 0.5, 0.0)))
    timer.start()
    t0 = time.monotonic()
    rx = ib.get(timeout=5.0)
    took = time.monotonic() - t0
    timer.join()
    assert rx is not None and rx.msg.step == 7
    assert took < 2.0


def test_inbox_rejects_are_counted_and_skipped(pair) -> None:
    a, b, _ = pair
    ib = a.inbox(keys.cmd(S, 3))
    pub = b.publisher(keys.cmd(S, 3))
    _settle(lambda: pub.put(m.UnicycleCommand(0, 3, 0.0, 0.0)), ib)
    b.put_raw(keys.cmd(S, 3), b"\xfdgarbage")
    b.put_raw(keys.cmd(S, 3), b"")  # empty, and 8 bytes like a wake-up that is not ours
    b.put_raw(keys.cmd(S, 3), b"12345678")
    pub.put(m.UnicycleCommand(1, 3, 0.1, 0.0))
    rx = ib.get(timeout=5.0)
    assert rx is not None and rx.msg.step == 1
    assert a.counters()["links"][keys.cmd(S, 3)]["rejected"] == 3


def test_inbox_closed_returns_none(pair) -> None:
    a, _, _ = pair
    ib = a.inbox(keys.cmd(S, 3))
    ib.close()
    assert ib.get(timeout=1.0) is None and ib.drain() == [] and not ib.wait(0.1)


def test_publisher_only_if_heard_sends_nothing_unheard(pair) -> None:
    a, b, _ = pair
    pub = a.publisher(keys.truth(S, 3), only_if_heard=True)  # a is the world: truth is its to send
    time.sleep(0.1)
    assert pub.put(m.TruePose(0, 3, 0.0, 0.0, 0.0)) is None and pub.unheard == 1
    sub = b.subscribe(keys.all_truth(S), maxlen=100)
    assert _until(lambda: pub.heard), "the matching listener never saw the subscriber"
    frame = pub.put(m.TruePose(1, 3, 1.0, 2.0, 3.0))
    assert frame is not None
    rx = sub.get(timeout=5.0)
    assert rx is not None and rx.msg.step == 1 and rx.header.seq == 0  # no sequence number spent unheard
    sub.close()
    assert _until(lambda: not pub.heard)

