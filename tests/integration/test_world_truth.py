"""The world's truth on the bus: one TRUE_POSES frame per group of up to 10 robots per step, keyed by
the group's first robot (scenario order), values bit-identical to the world's poses, and nothing
built while nobody listens. A real WorldNode on a real Zenoh pair on 127.0.0.1 (no mocks)."""

from __future__ import annotations

import struct
import time

import pytest

from _busproc import until
from protocol import keys
from protocol.bus import Bus
from protocol.transport.zenoh_transport import free_tcp_endpoint
from protocol.mavlink import Codec
from protocol.messages import TruePoses
from protocol.scenario import load
from world.node import WorldNode

KEY = bytes(range(32))


@pytest.mark.parametrize("reverse", [False, True], ids=["ids_ascending", "scenario_order_reversed"])
def test_world_sends_one_true_poses_per_group_of_ten(reverse: bool, monkeypatch) -> None:
    sc = load("echelon_16")
    if reverse:
        sc = sc.replace(robots=tuple(reversed(sc.robots)))
    order = [r.id for r in sc.robots]
    groups = [order[:10], order[10:]]
    s = sc.bus.swarm
    ep = free_tcp_endpoint()
    world_bus = Bus.open(Codec(keys.WORLD_ID, 1, KEY), listen=[ep])
    tap = Bus.open(Codec(keys.LAUNCHER_ID, 9, KEY), listen=[], connect=[ep])
    try:
        node = WorldNode(sc, world_bus, wait_for=[], start_timeout_s=1.0)
        assert [g for g, _ in node.pub_truth] == [tuple(g) for g in groups]
        built = []
        real_of = TruePoses.of.__func__
        monkeypatch.setattr(TruePoses, "of", classmethod(lambda cls, *a: built.append(a[0]) or real_of(cls, *a)))
        tx = lambda: {k: v["tx"] for k, v in world_bus.counters()["links"].items() if "/truth/" in k}  # noqa: E731
        time.sleep(0.2)
        node._publish_truth(0)  # nobody listens: nothing built or sent
        assert built == [] and sum(tx().values()) == 0
        sub = tap.subscribe(keys.all_truth(s), maxlen=100, types=(TruePoses,))
        assert until(lambda: all(p.wanted() for _, p in node.pub_truth)), "the tap never matched"
        for _ in range(3):
            node.core.advance({r: (0.4, 0.1 * (r % 3)) for r in node.robot_ids})
        node._publish_truth(3)
        assert until(lambda: len(sub) >= 2)
        time.sleep(0.1)
        got = {rx.key: rx.msg for rx in sub.drain()}
        assert built == [3, 3] and tx() == {keys.truth(s, g[0]): 1 for g in groups}
    finally:
        tap.close()
        world_bus.close()
    assert sorted(got) == sorted(keys.truth(s, g[0]) for g in groups)
    for g in groups:
        msg = got[keys.truth(s, g[0])]
        assert msg.step == 3 and msg.count == len(g)
        rows = msg.entries()
        assert [r[0] for r in rows] == g
        for rid, x, y, th in rows:
            p = node.core.pose(rid)
            assert struct.pack("<3d", x, y, th) == struct.pack("<3d", float(p[0]), float(p[1]), float(p[2]))
