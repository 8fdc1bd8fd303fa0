"""The world node and every robot node in one process, on threads, over the in-memory transport:
no process, no socket, no Zenoh session. Their per-step logic, run as the processes run it (the
same node classes, the same signed frames), matches deploy.sim.run_in_process bit for bit."""

from __future__ import annotations

import dataclasses
import logging
import threading

import numpy as np
import pytest

from agents.follower.node import FollowerNode
from agents.leader.node import LeaderNode
from deploy.sim import run_in_process
from protocol import keys
from protocol.bus import Bus
from protocol.mavlink import Codec
from protocol.messages import TruePoses, UnicycleCommand
from protocol.scenario import load
from protocol.transport import MemoryHub
from world.node import WorldNode

KEY = bytes(range(32))


def _run_on_hub(sc):
    hub = MemoryHub()
    tap = Bus(Codec(keys.LAUNCHER_ID, 9, KEY), hub.session())
    s = sc.bus.swarm
    truth = tap.subscribe(keys.all_truth(s), maxlen=1_000_000, types=(TruePoses,))
    cmds = tap.subscribe(keys.all_of_topic(s, keys.TOPIC_CMD), maxlen=1_000_000, types=(UnicycleCommand,))
    world_bus = Bus(Codec(keys.WORLD_ID, 1, KEY), hub.session())
    world = WorldNode(sc, world_bus, wait_for=[], start_timeout_s=30.0)
    results: dict[str, int | BaseException] = {}
    buses = [world_bus, tap]

    def run(name: str, fn) -> None:
        try:
            results[name] = fn()
        except BaseException as e:  # reported by the test
            results[name] = e

    threads = []
    for r in sc.robots:
        bus = Bus(Codec(r.id, 1, KEY), hub.session())
        buses.append(bus)
        cls = LeaderNode if r.role == "leader" else FollowerNode
        node = cls(sc, bus, r.id, logging.getLogger(f"{r.role}{r.id}"))
        threads.append(threading.Thread(target=run, args=(f"robot{r.id}", node.run), daemon=True))
    threads.append(threading.Thread(target=run, args=("world", world.run), daemon=True))
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    alive = [t.name for t in threads if t.is_alive()]
    ids = tuple(sorted(r.id for r in sc.robots))
    poses = np.full((sc.n_steps + 1, len(ids), 3), np.nan)
    for rx in truth.drain():
        for rid, x, y, th in rx.msg.entries():
            poses[rx.msg.step, ids.index(rid)] = (x, y, th)
    commands = np.full((sc.n_steps, len(ids), 2), np.nan)
    for rx in cmds.drain():
        c = rx.msg
        commands[c.step, ids.index(c.target_system)] = (c.v_mps, c.w_radps)
    for b in buses:
        b.close()
    return results, alive, poses, commands, world


@pytest.mark.parametrize("name", ["paper_2lm", "paper_0lm"])
def test_nodes_on_the_memory_hub_match_in_process_bit_for_bit(name: str) -> None:
    sc = load(name)
    sc = sc.replace(clock=dataclasses.replace(sc.clock, duration_s=2.0, mode="lockstep"))
    results, alive, poses, commands, world = _run_on_hub(sc)
    assert not alive, f"threads still running: {alive}"
    assert all(v == 0 for v in results.values()), results
    ref = run_in_process(sc)
    assert not np.isnan(poses).any(), "some truth frames never arrived"
    assert np.array_equal(poses, ref.poses), f"max difference {np.abs(poses - ref.poses).max()}"
    assert np.array_equal(commands, ref.commands), f"max difference {np.nanmax(np.abs(commands - ref.commands))}"
    assert world.missed == 0
