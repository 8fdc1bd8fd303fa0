"""A lockstep world holds its clock while the recorder's log is more than --recorder-window steps
behind (the recorder's AGENT_STATUS.last_step), resumes when it catches up, and stops waiting if
the recorder is gone. A real WorldNode and a real Zenoh pair on 127.0.0.1; the test's own session
plays the recorder (sysid 251: liveliness token, AGENT_STATUS)."""

from __future__ import annotations

import threading
from dataclasses import replace
import time

from _busproc import until
from protocol import keys
from protocol.bus import Bus
from protocol.transport.zenoh_transport import free_tcp_endpoint
from protocol.mavlink import Codec
from protocol.messages import AgentStatus, FormationMode, Heartbeat
from protocol.scenario import load
from world.node import WorldNode, default_recorder_window, frames_per_step

KEY = bytes(range(32))


def _status(last_step: int) -> AgentStatus:
    return AgentStatus(FormationMode.OK, 0, 0, 0, 0, 0, last_step)


def test_the_world_waits_for_a_lagging_recorder_and_not_for_a_gone_one() -> None:
    sc = load("paper_2lm")
    s = sc.bus.swarm
    ep = free_tcp_endpoint()
    world_bus = Bus.open(Codec(keys.WORLD_ID, 1, KEY), listen=[ep])
    rec_bus = Bus.open(Codec(keys.RECORDER_ID, 1, KEY), listen=[], connect=[ep])
    try:
        node = WorldNode(sc, world_bus, wait_for=[keys.RECORDER_ID], start_timeout_s=1.0, recorder_window=20)
        pub = rec_bus.publisher(keys.status(s, keys.RECORDER_ID))
        token = rec_bus.alive(keys.alive(s, keys.RECORDER_ID))
        # admitted on its token and a signed frame (a heartbeat)
        hb = Heartbeat.ground(onboard=True)
        assert until(lambda: (rec_bus.put(keys.heartbeat(s, keys.RECORDER_ID), hb), node._poll_alive(),
                              keys.RECORDER_ID in node.alive)[-1])
        assert until(lambda: (pub.put(_status(0)), node._recorder_progress(), node.recorder_step == 0)[-1])

        node._pace_recorder(20)  # within the window: no wait
        assert node.recorder_waits == 0

        done = threading.Event()
        waiter = threading.Thread(target=lambda: (node._pace_recorder(50), done.set()), daemon=True)
        waiter.start()
        time.sleep(0.4)
        assert not done.is_set(), "step 50 went ahead of a log at step 0 with a window of 20"
        pub.put(_status(25))  # still 25 behind
        time.sleep(0.3)
        assert not done.is_set()
        pub.put(_status(30))  # 50 - 30 = 20: inside the window
        assert done.wait(3.0), "the world did not resume once the log caught up"
        waiter.join(2.0)
        assert node.recorder_waits == 1 and node.recorder_wait_s >= 0.6 and node.recorder_step == 30

        # a recorder that is gone is not waited for
        token.undeclare()
        t0 = time.monotonic()
        node._pace_recorder(500)
        assert time.monotonic() - t0 < 3.0 and node.recorder_window == 0
    finally:
        rec_bus.close()
        world_bus.close()


def test_no_pacing_in_realtime_or_without_a_recorder() -> None:
    sc = load("paper_2lm")
    ep = free_tcp_endpoint()
    bus = Bus.open(Codec(keys.WORLD_ID, 1, KEY), listen=[ep])
    try:
        rt = WorldNode(sc.replace(clock=replace(sc.clock, mode="realtime")), bus,
                       wait_for=[keys.RECORDER_ID], start_timeout_s=1.0, recorder_window=20)
        assert rt.recorder_window == 0
        t0 = time.monotonic()
        rt._pace_recorder(10_000)
        assert time.monotonic() - t0 < 0.1
    finally:
        bus.close()
    bus = Bus.open(Codec(keys.WORLD_ID, 1, KEY), listen=[free_tcp_endpoint()])
    try:
        assert WorldNode(sc, bus, wait_for=[], start_timeout_s=1.0, recorder_window=20).recorder_window == 0
    finally:
        bus.close()


def test_default_window_keeps_the_backlog_under_half_the_ring() -> None:
    for name in ("paper_2lm", "echelon_16"):
        sc = load(name)
        assert default_recorder_window(sc) == 500
    # frames per step as a recorder counts them: paper 2 bearings + 3 observations + tick + 1 truth + 4 cmd + 4 est
    assert frames_per_step(load("paper_2lm")) == 15
    assert frames_per_step(load("echelon_16")) == 2 + 15 + 1 + 2 + 32
    # 61 robots (the leader and 60 followers): 2 + 60 + 1 + 7 truth frames + 122 = 192 frames a step;
    # 500 steps of that would be 96,000 frames, more than half the ring: the window shrinks to 341
    big = load("echelon_16")
    followers = [r for r in big.robots if r.role == "follower"]
    extra = tuple(replace(r, id=r.id + off, leader_id=r.leader_id + off) for off in (16, 31, 46) for r in followers)
    many = big.replace(robots=big.robots + extra)
    assert len(many.robots) == 61 and frames_per_step(many) == 192
    assert default_recorder_window(many) == (1 << 16) // 192 == 341
