"""The world node and every robot node in one process, on threads, over the in-memory transport:
no process, no socket, no Zenoh session. Their per-step logic, run as the processes run it (the
same node classes, the same signed frames), matches deploy.sim.run_in_process bit for bit."""

from __future__ import annotations

import dataclasses
import logging
import threading
import time

import numpy as np
import pytest

from agents.follower.node import FollowerNode
from agents.leader.node import LeaderNode
from deploy.sim import run_in_process
from protocol import keys
from protocol.bus import Bus
from protocol.mavlink import Codec
from protocol.messages import LeaderWaypoints, OperatorHold, TruePoses, UnicycleCommand
from protocol.scenario import load
from protocol.transport import MemoryHub
from world.node import WorldNode

KEY = bytes(range(32))


def _run_on_hub(sc, kill: tuple[int, int] | None = None, hang: tuple[int, int, int] | None = None,
                operator: list[tuple[int, int, bool]] | None = None,
                mission: tuple[int, list[tuple[float, float]]] | None = None,
                est_steps: dict[int, list[int]] | None = None, stall: tuple[int, float] | None = None):
    """Run ``sc`` on one hub; ``kill = (robot_id, step)``: that robot dies as by SIGKILL (its node
    stops, its session closes and its token vanishes) once the world's truth reaches ``step``;
    ``hang = (robot_id, step, until)``: that robot's node blocks in its step ``step`` until the
    world's tick reaches step ``until``, as a SIGSTOPped process (its frames wait in its rings).
    ``operator``: (step, target_system, hold) requests sent as the GCS bridge would, at those ticks;
    ``mission``: (step, waypoints) for robot 1, sent as the bridge would at that tick;
    ``est_steps``: filled with each robot's estimate steps as published;
    ``stall = (step, seconds)``: every robot's node blocks in its step ``step`` for that many wall
    seconds (a host whose link stalled, a machine that froze the robots)."""
    hub = MemoryHub()
    tap = Bus(Codec(keys.LAUNCHER_ID, 9, KEY), hub.session())
    s = sc.bus.swarm
    truth = tap.subscribe(keys.all_truth(s), maxlen=1_000_000, types=(TruePoses,))
    cmds = tap.subscribe(keys.all_of_topic(s, keys.TOPIC_CMD), maxlen=1_000_000, types=(UnicycleCommand,))
    ests = tap.subscribe(keys.all_of_topic(s, keys.TOPIC_ESTIMATE), maxlen=1_000_000) if est_steps is not None else None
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
    nodes = {}
    for r in sc.robots:
        bus = Bus(Codec(r.id, 1, KEY), hub.session())
        buses.append(bus)
        cls = LeaderNode if r.role == "leader" else FollowerNode
        node = nodes[r.id] = cls(sc, bus, r.id, logging.getLogger(f"{r.role}{r.id}"))
        threads.append(threading.Thread(target=run, args=(f"robot{r.id}", node.run), daemon=True))
    if hang is not None:
        rid, at, until = hang
        node, inner = nodes[rid], nodes[rid].step
        ticks = tap.subscribe(keys.tick(s), maxlen=1_000_000)
        done = []

        def hung_step(k: int, previous: int) -> None:
            if k >= at and not done:
                done.append(k)
                while True:  # blocked until the world's clock reaches `until`
                    rx = ticks.get(timeout=30.0)
                    if rx is None or rx.msg.step >= until:
                        break
            inner(k, previous)

        node.step = hung_step
    if stall is not None:
        at_stall, stall_s = stall
        for node in nodes.values():
            def stalled(k: int, previous: int, inner=node.step, done=[]) -> None:  # noqa: B006 (per node)
                if k >= at_stall and not done:
                    done.append(k)
                    time.sleep(stall_s)
                inner(k, previous)
            node.step = stalled
    if kill is not None:
        victim, at_step = kill
        seen = tap.subscribe(keys.tick(s), maxlen=1_000_000)

        def killer() -> None:
            while True:
                rx = seen.get(timeout=30.0)
                if rx is None or rx.msg.step >= at_step:
                    break
            nodes[victim].stop()
            nodes[victim].bus.close()

        threads.append(threading.Thread(target=killer, daemon=True))
    if operator or mission:
        gcs = Bus(Codec(keys.GCS_ID, 1, KEY), hub.session())
        buses.append(gcs)
        ticks = gcs.subscribe(keys.tick(s), maxlen=1_000_000)
        pub_op = gcs.publisher(keys.operator(s))
        pub_mission = gcs.publisher(keys.mission(s))
        plan = [(at, OperatorHold(target, hold, i)) for i, (at, target, hold) in enumerate(operator or [])]
        if mission:
            plan.append((mission[0], LeaderWaypoints.of(1, 7, mission[1])))
        plan.sort(key=lambda e: e[0])

        def operate() -> None:
            for at, msg in plan:
                while True:
                    rx = ticks.get(timeout=30.0)
                    if rx is None or rx.msg.step >= at:
                        break
                (pub_mission if type(msg) is LeaderWaypoints else pub_op).put(msg)

        threads.append(threading.Thread(target=operate, daemon=True))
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
    if ests is not None:
        for rx in ests.drain():
            est_steps.setdefault(rx.header.sysid, []).append(rx.msg.step)
    for b in buses:
        b.close()
    return results, alive, poses, commands, world, nodes


@pytest.mark.parametrize("name", ["paper_2lm", "paper_0lm"])
def test_nodes_on_the_memory_hub_match_in_process_bit_for_bit(name: str) -> None:
    sc = load(name)
    sc = sc.replace(clock=dataclasses.replace(sc.clock, duration_s=2.0, mode="lockstep"))
    results, alive, poses, commands, world, _ = _run_on_hub(sc)
    assert not alive, f"threads still running: {alive}"
    assert all(v == 0 for v in results.values()), results
    ref = run_in_process(sc)
    assert not np.isnan(poses).any(), "some truth frames never arrived"
    assert np.array_equal(poses, ref.poses), f"max difference {np.abs(poses - ref.poses).max()}"
    assert np.array_equal(commands, ref.commands), f"max difference {np.nanmax(np.abs(commands - ref.commands))}"
    assert world.missed == 0


def test_estimates_every_k_steps_leave_the_run_unchanged() -> None:
    """bus.estimate_every_steps = 10: every robot publishes its estimate on steps 0, 10, 20, ...
    only, and the run (truth and commands) is still the in-process one bit for bit."""
    sc = load("paper_2lm")
    sc = sc.replace(clock=dataclasses.replace(sc.clock, duration_s=1.0, mode="lockstep"),
                    bus=dataclasses.replace(sc.bus, estimate_every_steps=10))
    est: dict[int, list[int]] = {}
    results, alive, poses, commands, _, _ = _run_on_hub(sc, est_steps=est)
    assert not alive and all(v == 0 for v in results.values()), results
    ref = run_in_process(sc)
    assert np.array_equal(poses, ref.poses) and np.array_equal(commands, ref.commands)
    assert sorted(est) == [r.id for r in sc.robots]
    for rid, steps in est.items():
        assert sorted(steps) == list(range(0, sc.n_steps, 10)), (rid, sorted(steps)[:12])


def _rho(poses: np.ndarray, ids: tuple[int, ...], a: int, b: int) -> np.ndarray:
    pa, pb = poses[:, ids.index(a), :2], poses[:, ids.index(b), :2]
    return np.hypot(*(pa - pb).T)


@pytest.mark.parametrize("policy", ["hold", "heal"])
def test_a_dead_leader_orphans_its_follower_who_holds_or_heals(policy: str) -> None:
    """Robot 2 dies at 4 s (lockstep). hold: robot 3 stops within leader_timeout_s + one step
    and stays stopped; heal: the world points robot 3's sensor at robot 1 and robot 3 takes
    robot 2's place behind robot 1 (within 5 cm of robot 2's rho_des within 5 s)."""
    sc = load("paper_2lm")
    sc = sc.replace(clock=dataclasses.replace(sc.clock, duration_s=12.0, mode="lockstep"),
                    failsafe=dataclasses.replace(sc.failsafe, orphan_policy=policy))
    k_kill = 400
    results, alive, poses, commands, world, nodes = _run_on_hub(sc, kill=(2, k_kill))
    assert not alive and results["world"] == 0, results
    ids = tuple(sorted(r.id for r in sc.robots))
    c3 = commands[:, ids.index(3)]
    dt = sc.clock.dt_s
    k_dead = next(e["step"] for e in world.failsafe_events if e["kind"] == "gone" and e["sysid"] == 2)
    assert k_kill <= k_dead <= k_kill + 5
    assert world.missed == 0  # nobody waited for the dead robot
    if policy == "hold":
        held = np.all(c3[k_dead + 2:] == 0.0, axis=1)
        assert held.all(), f"robot 3 moved after its leader died (first at step {k_dead + 2 + np.argmin(held)})"
        assert nodes[3].orphan  # still holding at the end: its leader never came back
    else:
        assert any(e["kind"] == "retarget" and e["sysid"] == 3 for e in world.failsafe_events)
        assert nodes[3].leader_id == 1
        rho31 = _rho(poses[:-1], ids, 3, 1)
        err = np.abs(rho31 - sc.robot(2).rho_des_m)
        k5 = k_dead + int(5.0 / dt)
        assert err[k5:].max() < 0.05, f"robot 3 not within 5 cm of robot 2's place 5 s after: {err[k5:].max():.3f} m"
    # nobody ran into anybody (the dead robot 2 stands where it stopped)
    for a, b in ((1, 3), (2, 3), (3, 4), (2, 4)):
        assert _rho(poses, ids, a, b).min() >= sc.control.rho_min_m, (a, b)


def test_a_hung_follower_comes_back_and_closes_its_gap() -> None:
    """Robot 3 hangs in its step 400 until the world is at step 700 (lockstep): the world declares it lost and steps
    on without it (its leader drives on); when it is back it predicts across the gap with robot
    2's commands and its own motion as the world applied it (stopped), so its range estimate is
    right, and the catch-up gain brings robots 3 and 4 within 5 cm of their set points within 5 s
    of its return; nobody comes closer than rho_min."""
    sc = load("paper_2lm")
    sc = sc.replace(clock=dataclasses.replace(sc.clock, duration_s=14.0, mode="lockstep"))
    results, alive, poses, commands, world, nodes = _run_on_hub(sc, hang=(3, 400, 700))
    assert not alive and results["world"] == 0, results
    ids = tuple(sorted(r.id for r in sc.robots))
    dt = sc.clock.dt_s
    lost = next(e["step"] for e in world.failsafe_events if e["kind"] == "lost" and e["sysid"] == 3)
    back = next(e["step"] for e in world.failsafe_events if e["kind"] == "back" and e["sysid"] == 3)
    assert 400 <= lost <= 403 and back - lost > 50, (lost, back)  # the world went on without it
    rho32 = _rho(poses[:-1], ids, 3, 2)
    assert rho32[back] - sc.robot(3).rho_des_m > 0.3  # its leader drove away meanwhile
    k5 = back + int(5.0 / dt)
    assert k5 < sc.n_steps
    for f in (3, 4):
        err = np.abs(_rho(poses[:-1], ids, f, sc.robot(f).leader_id) - sc.robot(f).rho_des_m)
        assert err[k5:].max() < 0.05, f"robot {f} {err[k5:].max():.3f} m off 5 s after robot 3 is back"
    assert not nodes[3].core.recovering  # the catch-up ended
    for a, b in ((1, 2), (2, 3), (3, 4), (2, 4), (1, 3)):
        assert _rho(poses, ids, a, b).min() >= sc.control.rho_min_m, (a, b)


def test_when_every_robot_stalls_the_lockstep_clock_waits_for_them() -> None:
    """Every robot blocks in its step 300 for 2 s (twice the two deadlines that make a robot lost):
    the world declares them all lost, then waits at that step instead of running the remaining
    steps with nobody in it; they come back, and the run ends with every robot commanding to its
    last step and the formation whole."""
    sc = load("paper_2lm")
    sc = sc.replace(clock=dataclasses.replace(sc.clock, duration_s=6.0, mode="lockstep"))
    results, alive, poses, commands, world, nodes = _run_on_hub(sc, stall=(300, 2.0))
    assert not alive and results["world"] == 0, results
    lost = {e["sysid"] for e in world.failsafe_events if e["kind"] == "lost"}
    back = {e["sysid"] for e in world.failsafe_events if e["kind"] == "back"}
    ids = [r.id for r in sc.robots]
    assert lost == back == set(ids), world.failsafe_events
    assert world.nobody_wait_s > 0.3, world.nobody_wait_s
    missing = np.isnan(commands[:, :, 0]).any(axis=1)  # steps without some robot's command
    assert missing.sum() <= 3 and not missing[310:].any(), np.nonzero(missing)[0]
    for a, b in ((1, 2), (2, 3), (3, 4)):
        assert _rho(poses, ids, a, b).min() >= sc.control.rho_min_m, (a, b)


def test_the_operator_holds_a_robot_then_every_robot_and_they_resume() -> None:
    """OPERATOR_HOLD (what deploy.gcs sends for a ground station's SET_MODE HOLD): robot 3 holds
    (v = w = 0) within a few steps of the request and drives again once resumed; then target 0
    holds every robot, and they all resume."""
    sc = load("paper_2lm")
    sc = sc.replace(clock=dataclasses.replace(sc.clock, duration_s=5.0, mode="lockstep"))
    plan = [(150, 3, True), (250, 3, False), (350, 0, True), (420, 0, False)]
    results, alive, poses, commands, world, nodes = _run_on_hub(sc, operator=plan)
    assert not alive and all(v == 0 for v in results.values()), results
    ids = tuple(sorted(r.id for r in sc.robots))
    zero = np.all(commands == 0.0, axis=2)  # (steps, robots)
    r3 = zero[:, ids.index(3)]
    lag = 10  # a request is applied at the robot's next step; the world may be a few steps on
    assert r3[150 + lag:250].all(), "robot 3 moved while held"
    assert not r3[250 + lag:350].any(), "robot 3 did not resume"
    assert not zero[250 + lag:350, ids.index(2)].any(), "robot 2 was held with robot 3"
    assert zero[350 + lag:420].all(), "some robot moved while the swarm was held"
    assert not zero[420 + lag:].any(axis=1).any(), "some robot did not resume"
    assert not nodes[3].operator_hold and world.missed == 0
    for a, b in ((1, 2), (2, 3), (3, 4)):
        assert _rho(poses, ids, a, b).min() >= sc.control.rho_min_m, (a, b)


def test_a_waypoint_leader_flies_an_uploaded_mission() -> None:
    """LEADER_WAYPOINTS (what deploy.gcs sends after a GCS's MISSION_ITEM_INT upload) replaces a
    waypoint leader's waypoints: it drives east towards its scenario's (8, 0) and, from the upload
    on, turns left towards (2, 1.5) then (1, 3), and stops there (its last waypoint)."""
    sc = load("paper_2lm")
    sc = sc.replace(clock=dataclasses.replace(sc.clock, duration_s=13.0, mode="lockstep"),
                    leader=dataclasses.replace(sc.leader, mode="waypoints", waypoints=((8.0, 0.0),)),
                pf=dataclasses.replace(sc.pf, process_std=(0.005, 0.005, 0.005)))  # a PF of cm, not 0.5 m
    results, alive, poses, commands, world, nodes = _run_on_hub(sc, mission=(300, [(2.0, 1.5), (1.0, 3.0)]))
    assert not alive and all(v == 0 for v in results.values()), results
    lead = poses[:, 0]
    assert abs(lead[290, 1]) < 0.3  # straight east before the mission
    assert commands[300:400, 0, 1].mean() > 0.2  # turning left after it
    d1 = np.hypot(lead[300:, 0] - 2.0, lead[300:, 1] - 1.5)
    k1 = 300 + int(np.argmin(d1))
    d2 = np.hypot(lead[k1:, 0] - 1.0, lead[k1:, 1] - 3.0)
    assert d1.min() < 0.3 and d2.min() < 0.3, (d1.min(), d2.min())  # radius 0.2 m on the estimate
    assert nodes[1].core.waypoints == ((2.0, 1.5), (1.0, 3.0)) and nodes[1].core.waypoint_index == 2
    assert (commands[-50:, 0] == 0.0).all()  # stopped at its last waypoint
