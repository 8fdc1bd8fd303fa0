"""World and robots as separate OS processes over real Zenoh on 127.0.0.1."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import time

import numpy as np
import pytest

from deploy.sim import run_in_process
from protocol.scenario import load

from _procs import ROOT, Procs, TruthTap

DURATION_S = 3.0


def _scenario(duration_s: float = DURATION_S, mode: str = "lockstep", name: str = "paper_2lm"):
    sc = load(name)
    return sc.replace(clock=dataclasses.replace(sc.clock, duration_s=duration_s, mode=mode))


def _run_processes(tmp_path, world_first: bool, mode: str = "lockstep", duration_s: float = DURATION_S,
                   name: str = "paper_2lm"):
    sc = _scenario(duration_s, mode, name)
    procs = Procs(tmp_path)
    # The test's own session listens; every process connects to it (as on several hosts, where
    # each process is told where the router is). The tap also records the truth.
    tap = TruthTap(procs, listen=True)
    world_args = ["--scenario", name, "--duration", str(duration_s), "--clock", mode]
    try:
        if world_first:
            procs.module("world", "world", *world_args)
            time.sleep(0.5)
            procs.start_all_robots([(r.id, r.role) for r in reversed(sc.robots)])
        else:
            procs.start_all_robots([(r.id, r.role) for r in sc.robots])
            time.sleep(1.5)  # robots wait for the scenario; the world comes last
            procs.module("world", "world", *world_args)
        deadline = time.monotonic() + 60 + 3 * duration_s
        while time.monotonic() < deadline and procs.procs["world"].poll() is None:
            tap.collect()
            time.sleep(0.05)
        codes = procs.wait(20)
        truth = tap.array(tuple(sorted(r.id for r in sc.robots)), sc.n_steps)
    finally:
        tap.close()
        procs.kill_all()
    return sc, procs, codes, truth


@pytest.mark.parametrize("world_first,name", [(True, "paper_2lm"), (False, "paper_2lm"), (True, "paper_0lm")],
                         ids=["world-first", "world-last", "no-landmarks"])
def test_lockstep_processes_match_in_process_bit_for_bit(tmp_path, world_first, name):
    """no-landmarks: the leader has no bearings to start its steps on and uses the world's tick."""
    sc, procs, codes, truth = _run_processes(tmp_path, world_first, name=name)
    assert all(c == 0 for c in codes.values()), f"exit codes {codes}\n{procs.logs()}"
    assert not np.isnan(truth).any(), "some TRUE_POSES frames never arrived"
    ref = run_in_process(sc)
    assert np.array_equal(truth, ref.poses), (
        f"max difference {np.nanmax(np.abs(truth - ref.poses))}: multi-process lockstep is not bit-identical"
    )
    assert "missed deadlines 0" in procs.log("world")


def test_realtime_processes_run_and_keep_up(tmp_path):
    sc, procs, codes, truth = _run_processes(tmp_path, True, mode="realtime", duration_s=3.0)
    assert all(c == 0 for c in codes.values()), f"exit codes {codes}\n{procs.logs()}"
    assert not np.isnan(truth).any()
    # Realtime holds the newest command: the truth differs from lockstep, but the run is sane.
    li = 0
    assert truth[-1, li, 0] > 0.8 * 0.4 * sc.clock.duration_s  # the leader drove ~0.4 m/s forward


def test_bad_arguments_give_one_line_errors(tmp_path):
    def run(*argv):
        return subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True, cwd=ROOT, timeout=60)

    r = run("world", "--scenario", str(tmp_path / "missing.toml"), "--no-signing")
    assert r.returncode == 2 and "scenario file not found" in r.stderr and "Traceback" not in r.stderr
    r = run("agents.follower", "--id", "2", "--key-file", str(tmp_path / "nokey"), "--scenario", "paper_2lm")
    assert r.returncode == 2 and "signing key file not found" in r.stderr and "Traceback" not in r.stderr
    r = run("agents.follower", "--id", "1", "--scenario", "paper_2lm", "--no-signing")
    assert r.returncode == 2 and "is the leader" in r.stderr
    r = run("agents.follower", "--id", "7", "--scenario", "paper_2lm", "--no-signing")
    assert r.returncode == 2 and "robot id 7 is not in scenario" in r.stderr
    r = run("world", "--duration", "-1", "--no-signing")
    assert r.returncode == 2 and "--duration must be a positive" in r.stderr
    r = run("world", "--recorder-window", "-3", "--no-signing", "--start-timeout", "1")
    assert r.returncode == 2 and "--recorder-window must be >= 0 steps" in r.stderr and "Traceback" not in r.stderr
    r = run("deploy.record", "--out", str(tmp_path / "r.mcap"), "--batch-period", "-1", "--no-signing")
    assert r.returncode == 2 and "--batch-period must be >= 0 s" in r.stderr and "Traceback" not in r.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text(load("paper_2lm").__class__.__name__ and (ROOT / "deploy/scenarios/paper_2lm.toml").read_text()
                   .replace("k2 = 0.15", "k2 = 0.15\nkk = 3"))
    r = run("deploy.launch", "--scenario", str(bad), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "unknown key control.kk" in r.stderr
    for mod in ("world", "agents.leader", "agents.follower", "deploy.launch", "deploy.router"):
        r = run(mod, "--help")
        assert r.returncode == 0 and "usage:" in r.stdout


def _rho_errors(sc, truth, t_from_s: float):
    """|rho - rho_des| per follower from the recorded true poses, for t >= t_from_s."""
    ids = tuple(sorted(r.id for r in sc.robots))
    k0 = int(round(t_from_s / sc.clock.dt_s))
    out = {}
    for f in sc.followers:
        pf, pl = truth[k0:, ids.index(f.id), :2], truth[k0:, ids.index(f.leader_id), :2]
        out[f.id] = np.abs(np.hypot(*(pl - pf).T) - f.rho_des_m)
    return out


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_paper_scenario_converges_as_processes(tmp_path, mode):
    """rho within 5 cm of rho_des from t = 5 s on, for every follower, with v >= 0 throughout."""
    sc, procs, codes, truth = _run_processes(tmp_path, True, mode=mode, duration_s=16.0)
    assert all(c == 0 for c in codes.values()), f"exit codes {codes}\n{procs.logs()}"
    assert not np.isnan(truth).any()
    for fid, err in _rho_errors(sc, truth, 5.0).items():
        assert err.max() <= 0.05, f"{mode}: follower {fid} |rho - rho_des| up to {err.max():.3f} m after 5 s"
    # Forward only: true displacement per step never goes backwards along the heading.
    d = np.diff(truth[:, :, :2], axis=0)
    along = d[..., 0] * np.cos(truth[:-1, :, 2]) + d[..., 1] * np.sin(truth[:-1, :, 2])
    assert along.min() > -5 * sc.world.process_std[0], f"{mode}: a robot moved backwards ({along.min():.4f} m)"


def test_processes_join_through_a_router_from_zenoh_config_files(tmp_path):
    """As on several hosts: a router, then the world and the robot as its clients, every process
    configured from a Zenoh JSON5 file rather than flags."""
    import json

    from protocol.transport.zenoh_transport import free_tcp_endpoint
    from protocol.signing import generate_key, save_key

    ep = free_tcp_endpoint()
    (tmp_path / "router.json5").write_text(json.dumps({"mode": "router", "listen": {"endpoints": [ep]},
                                                       "scouting": {"multicast": {"enabled": False}}}))
    (tmp_path / "client.json5").write_text(json.dumps({"mode": "client", "connect": {"endpoints": [ep]},
                                                       "scouting": {"multicast": {"enabled": False}}}))
    key = tmp_path / "swarm.key"
    save_key(key, generate_key())
    py = [sys.executable, "-m"]
    common = ["--zenoh-config", str(tmp_path / "client.json5"), "--key-file", str(key), "--exit-with-parent"]
    logs = {n: open(tmp_path / f"{n}.log", "wb") for n in ("router", "leader", "world")}
    procs = {"router": subprocess.Popen(py + ["deploy.router", "--zenoh-config", str(tmp_path / "router.json5"),
                                              "--exit-with-parent"], cwd=ROOT, stdout=logs["router"], stderr=subprocess.STDOUT)}
    try:
        time.sleep(1.0)
        procs["leader"] = subprocess.Popen(py + ["agents.leader", *common], cwd=ROOT, stdout=logs["leader"],
                                           stderr=subprocess.STDOUT)
        procs["world"] = subprocess.Popen(py + ["world", "--scenario", "accuracy_2lm", "--duration", "1", *common],
                                          cwd=ROOT, stdout=logs["world"], stderr=subprocess.STDOUT)
        assert procs["world"].wait(90) == 0, (tmp_path / "world.log").read_text()
        assert procs["leader"].wait(30) == 0, (tmp_path / "leader.log").read_text()
        assert "done: 100 steps" in (tmp_path / "world.log").read_text()
        assert "sees world" in (tmp_path / "leader.log").read_text()
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
                p.wait(10)


INTRUDER = r'''
import sys, time
import numpy as np
from protocol import keys
from protocol.bus import Bus
from protocol.transport.zenoh_transport import make_config
from protocol.mavlink import Codec
from protocol.messages import RelativeObservation, UnicycleCommand
from protocol.signing import generate_key, load_key
ep, key_file, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
rng = np.random.default_rng(7)
wrong = Codec(250, 1, generate_key())           # forges the world with a wrong key
genuine = Codec(2, 1, load_key(key_file))       # a real key, but robot 2 speaking on robot 3's key
with Bus.open(Codec(99, 1, None), make_config(connect=[ep])) as bus:
    time.sleep(1.0)
    sent, t_end = 0, time.monotonic() + seconds
    while time.monotonic() < t_end:
        bus.put_raw(keys.relobs("formation", 2), rng.bytes(int(rng.integers(1, 80))))       # garbage
        bus.put_raw(keys.relobs("formation", 3), wrong.encode(RelativeObservation(1, 3, 2, 0.5, 0.0, 1e-4, 1e-4, True)))
        bus.put_raw(keys.cmd("formation", 3), genuine.encode(UnicycleCommand(1, 3, 2.0, 3.0)))  # wrong sender
        sent += 3
        time.sleep(0.002)
    print("sent", sent)
'''


def test_forged_and_garbled_frames_change_nothing(tmp_path):
    """An intruder floods robot keys with garbage, wrongly signed frames and a robot speaking for
    another: every process rejects them, keeps running, and the truth is still bit-identical."""
    sc = _scenario(4.0)
    procs = Procs(tmp_path)
    tap = TruthTap(procs, listen=True)
    try:
        # The intruder floods from before the first step until after the last.
        intruder = subprocess.Popen([sys.executable, "-c", INTRUDER, procs.endpoint, str(procs.key_file), "12"],
                                    cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        procs.start_all_robots([(r.id, r.role) for r in sc.robots])
        time.sleep(2.0)
        procs.module("world", "world", "--scenario", "paper_2lm", "--duration", "4.0")
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and procs.procs["world"].poll() is None:
            tap.collect()
            time.sleep(0.05)
        codes = procs.wait(30)
        truth = tap.array(tuple(sorted(r.id for r in sc.robots)), sc.n_steps)
        out = intruder.communicate(timeout=60)[0]
    finally:
        tap.close()
        procs.kill_all()
    assert all(c == 0 for c in codes.values()), f"exit codes {codes}\n{procs.logs()}"
    assert int(out.split()[-1]) > 300, out
    assert np.array_equal(truth, run_in_process(sc).poses), "forged frames changed the run"
    # The rejections were counted where they landed (summary line of each robot).
    import re

    rejected = {n: int(re.search(r"rejected (\d+)", procs.log(n)).group(1)) for n in ("follower2", "follower3", "follower4")}
    # follower2 gets the garbage on its relobs, follower3 the wrongly signed relobs, follower4 the
    # wrong-sender command on its leader's (robot 3's) cmd key.
    assert all(v > 50 for v in rejected.values()), rejected
