"""python -m deploy.secure init: its files, and its configs on real Zenoh sessions over 127.0.0.1:
TLS routers with mutual TLS, usrpwd and the ACL; what passes, what Zenoh refuses, and one-line
errors when a session cannot open."""

from __future__ import annotations

import dataclasses
import json
import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from deploy import secure
from deploy.sim import run_in_process
from protocol import keys
from protocol.bus import Bus
from protocol.mavlink import Codec
from protocol.messages import Tick, TruePoses, UnicycleCommand
from protocol.scenario import load, to_toml
from protocol.signing import load_key
from protocol.transport.zenoh_diagnose import explain_open_failure
from protocol.transport.zenoh_transport import free_tcp_endpoint, make_config, open_session

ROOT = Path(__file__).resolve().parents[2]
S = "formation"


def _port() -> int:
    return int(free_tcp_endpoint().rsplit(":", 1)[1])


def _init(out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.secure", "init", "--out", str(out), *extra],
                          capture_output=True, text=True, cwd=ROOT, timeout=60)


def _until(cond, timeout_s: float = 5.0) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


@pytest.fixture(scope="module")
def swarm_dir(tmp_path_factory):
    """Two hosts on 127.0.0.1 (free ports), every process's config on each."""
    out = tmp_path_factory.mktemp("sec") / "swarm"
    r = _init(out, "--hosts", f"A=127.0.0.1:{_port()},B=127.0.0.1:{_port()}")
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="module")
def routers(swarm_dir):
    """Both hosts' routers from their generated configs (in this process), linked to each other."""
    sessions = [open_session(make_config(mode="router", config_file=swarm_dir / "hosts" / h / "router.json5",
                                         connect_timeout_ms=None)) for h in ("A", "B")]
    yield sessions
    for s in sessions:
        s.close()


def _bus(swarm_dir, host: str, user: str, sysid: int, **kw) -> Bus:
    cfg = make_config(config_file=swarm_dir / "hosts" / host / f"{user}.json5", **kw)
    return Bus.open(Codec(sysid, 1, load_key(swarm_dir / "swarm.key")), cfg)


# ------------------------------------------------------------------------------- pure parts

def test_hosts_and_inventory_are_checked(tmp_path) -> None:
    hs = secure.parse_hosts("A,B=10.99.0.2,C=10.99.0.2:7500,D")
    assert [(h.name, h.address, h.port) for h in hs] == [("A", "127.0.0.1", 7447), ("B", "10.99.0.2", 7447),
                                                         ("C", "10.99.0.2", 7500), ("D", "127.0.0.1", 7448)]
    assert hs[1].endpoint == "tls/10.99.0.2:7447"
    for bad, why in [("A_1", "bad host name"), ("A=10.0.0.1:x", "bad port"), ("A=bad_addr", "bad address"),
                     ("A=1.2.3.4:70000", "bad port")]:
        with pytest.raises(secure.SecureError, match=why):
            secure.parse_hosts(bad)
    assert secure.parse_robots("1-3,7") == (1, 2, 3, 7) and secure.parse_robots([2, "4-5"]) == (2, 4, 5)
    with pytest.raises(secure.SecureError, match="bad robot ids"):
        secure.parse_robots("0-3")
    with pytest.raises(secure.SecureError, match="host names must differ"):
        secure.make_plan(S, (1,), secure.parse_hosts("A,A"))
    inv = tmp_path / "inv.toml"
    inv.write_text('[[hosts]]\nname = "A"\naddress = "10.99.0.1"\nruns = ["world", "recorder", "robots:1-2"]\n'
                   '[[hosts]]\nname = "B"\naddress = "10.99.0.2"\nport = 7500\nruns = ["robot:3", "robot:4"]\n')
    top, hosts = secure.load_inventory(inv)
    plan = secure.make_plan(S, (1, 2, 3, 4), hosts)
    assert plan.hosts[0].runs == ("world", "recorder", "robot-1", "robot-2") and plan.hosts[1].port == 7500
    assert set(plan.users) == {"world", "recorder", "launcher", "robot-1", "robot-2", "robot-3", "robot-4",
                               "router-A", "router-B"}
    ex = secure.make_plan(S, (1, 2, 3, 4), secure.load_inventory(ROOT / "deploy" / "inventory.example.toml")[1])
    assert [h.runs for h in ex.hosts] == [("world", "recorder", "launcher"), ("robot-1", "robot-2"),
                                          ("robot-3", "robot-4")]
    inv.write_text('[[hosts]]\nname = "A"\naddress = "10.99.0.1"\nruns = ["robot:9"]\n')
    with pytest.raises(secure.SecureError, match="robot-9 not in the swarm"):
        secure.make_plan(S, (1, 2), secure.load_inventory(inv)[1])
    inv.write_text('[[hosts]]\nname = "A"\nadress = "10.99.0.1"\n')
    with pytest.raises(secure.SecureError, match="needs name and address"):
        secure.load_inventory(inv)


def test_acl_gives_each_process_its_own_keys_only() -> None:
    acl = secure.acl_config(S, (1, 2), ["router-A"])
    rules = {r["id"]: r for r in acl["rules"]}
    assert acl["default_permission"] == "deny" and acl["enabled"] is True
    assert rules["robot-2-publish"]["key_exprs"] == [f"swarm/{S}/2/{t}" for t in ("cmd", "estimate", "status",
                                                                                "heartbeat")]
    assert rules["robot-2-serve"]["key_exprs"] == [keys.cmd_history(S, 2)]
    assert rules["world-publish"]["key_exprs"] == [f"swarm/{S}/250/*", f"swarm/{S}/*/bearing", f"swarm/{S}/*/relobs",
                                                   keys.all_truth(S)]
    pol = {p["id"]: p for p in acl["policies"]}
    assert "no-truth" in pol["robot-1"]["rules"] and "no-truth" not in pol["recorder"]["rules"]
    assert not any(k.endswith(("bearing", "relobs", "tick")) for r in acl["rules"] if r["id"].startswith("robot-")
                   for k in r["key_exprs"])


def test_init_writes_every_file_with_owner_only_secrets(swarm_dir) -> None:
    m = json.loads((swarm_dir / "manifest.json").read_text())
    assert set(m["hosts"]) == {"A", "B"} and m["robots"] == [1, 2, 3, 4]
    for secret in ("swarm.key", "ca/ca.key", "credentials.txt", "hosts/A/host.key", "hosts/A/router.json5",
                   "hosts/B/robot-3.json5"):
        assert stat.S_IMODE(os.stat(swarm_dir / secret).st_mode) == 0o600, secret
    assert not (swarm_dir / "hosts" / "A" / "ca.key").exists()  # the CA's key never goes to a host
    assert load_key(swarm_dir / "hosts" / "B" / "swarm.key") == load_key(swarm_dir / "swarm.key")
    users = [ln.split(":")[0] for ln in (swarm_dir / "hosts" / "A" / "credentials.txt").read_text().split()]
    assert "router-B" in users and "robot-3" in users
    for f in (swarm_dir / "hosts" / "A").glob("*.json5"):
        make_config(config_file=f)  # Zenoh accepts every generated config


def test_init_gives_one_line_errors(tmp_path) -> None:
    for argv, why in [(["--hosts", "A,b@d"], "bad host name 'b@d'"),
                      (["--inventory", str(tmp_path / "none.toml")], "inventory file not found"),
                      (["--robots", "1-x"], "bad robot ids"),
                      (["--scenario", str(tmp_path / "none.toml")], "scenario file not found")]:
        r = _init(tmp_path / "o", *argv)
        assert r.returncode == 2 and why in r.stderr and r.stderr.count("\n") == 1, (argv, r.stderr)
    r = _init(tmp_path / "missing" / "o")
    assert r.returncode == 2 and "folder not found" in r.stderr
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    r = _init(tmp_path / "full")
    assert r.returncode == 2 and "never overwritten" in r.stderr
    r = subprocess.run([sys.executable, "-m", "deploy.secure", "init", "--help"], capture_output=True, text=True,
                       cwd=ROOT, timeout=60)
    assert r.returncode == 0 and "--inventory" in r.stdout


# --------------------------------------------------------------------------- real sessions

def test_tls_usrpwd_acl_a_frame_passes_and_foreign_keys_are_refused(swarm_dir, routers) -> None:
    """World on host A, robot 3 on host B, a recorder on A: signed frames cross the two TLS routers;
    robot 3 speaking on robot 2's key, on the world's tick or on truth is dropped by Zenoh (the
    ACL), and truth never reaches a robot."""
    world = _bus(swarm_dir, "A", "world", keys.WORLD_ID)
    robot = _bus(swarm_dir, "B", "robot-3", 3)
    rec = _bus(swarm_dir, "A", "recorder", keys.RECORDER_ID)
    try:
        cmds = world.subscribe(keys.all_of_topic(S, keys.TOPIC_CMD), expected_sender=None)
        ticks_w = world.subscribe(keys.tick(S), expected_sender=None)
        truth_w = world.subscribe(keys.all_truth(S), expected_sender=None)
        ticks_r = robot.subscribe(keys.tick(S))
        truth_r = robot.subscribe(keys.all_truth(S))
        truth_rec = rec.subscribe(keys.all_truth(S))
        pub_tick, pub_truth = world.publisher(keys.tick(S)), world.publisher(keys.truth(S, 1))
        own, other = robot.publisher(keys.cmd(S, 3)), robot.publisher(keys.cmd(S, 2))
        forged_tick, forged_truth = robot.publisher(keys.tick(S)), robot.publisher(keys.truth(S, 1))
        k = 0
        assert _until(lambda: (pub_tick.put(Tick(0, 0.0, 0.01)), own.put(UnicycleCommand(k, 3, 0.1, 0.0)),
                               len(ticks_r) > 0 and len(cmds) > 0)[-1], 10), "no frame crossed the routers"
        for k in range(1, 21):
            own.put(UnicycleCommand(k, 3, 0.1, 0.0))
            other.put(UnicycleCommand(k, 2, 9.0, 9.0))
            forged_tick.put(Tick(k, 0.0, 0.01))
            forged_truth.put(TruePoses.of(k, [(1, 9.0, 9.0, 0.0)]))
            pub_truth.put(TruePoses.of(k, [(1, 0.0, 0.0, 0.0)]))
        assert _until(lambda: len(truth_rec) >= 20)
        time.sleep(0.3)
        got = cmds.drain()
        assert {r.key for r in got} == {keys.cmd(S, 3)} and len(got) >= 21
        assert all(r.header.sysid == keys.WORLD_ID for r in ticks_w.drain())  # only its own tick
        assert all(r.msg.x_m[0] == 0.0 for r in truth_w.drain() + truth_rec.drain())  # never the forged truth
        assert len(truth_r) == 0, "a robot was sent truth"
    finally:
        for b in (world, robot, rec):
            b.close()


def test_plain_tcp_wrong_password_and_untrusted_ca_cannot_join(swarm_dir, routers, tmp_path) -> None:
    ep = json.loads(make_config(config_file=swarm_dir / "hosts" / "A" / "world.json5").get_json("connect/endpoints"))[0]
    plain = make_config(mode="client", connect=[ep.replace("tls/", "tcp/")], connect_timeout_ms=800)
    with pytest.raises(Exception) as e:
        open_session(plain)
    assert "speaks TLS" in explain_open_failure(plain, e.value)

    tree = json.loads(json.dumps(secure.load_config(swarm_dir / "hosts" / "A" / "world.json5")))
    tree["transport"]["auth"]["usrpwd"]["password"] = "wrong"
    (tmp_path / "wrong.json5").write_text(json.dumps(tree))
    cfg = make_config(config_file=tmp_path / "wrong.json5", connect_timeout_ms=800)
    with pytest.raises(Exception) as e:
        open_session(cfg)
    msg = explain_open_failure(cfg, e.value)
    assert msg.startswith(ep) and "wrong credentials for user 'world'" in msg, msg

    other = tmp_path / "other"
    assert _init(other, "--hosts", f"A=127.0.0.1:{_port()}").returncode == 0  # another swarm's CA
    tree = secure.load_config(swarm_dir / "hosts" / "A" / "world.json5")
    tree["transport"]["link"]["tls"]["root_ca_certificate"] = str(other / "hosts" / "A" / "ca.crt")
    (tmp_path / "ca.json5").write_text(json.dumps(tree))
    cfg = make_config(config_file=tmp_path / "ca.json5", connect_timeout_ms=800)
    with pytest.raises(Exception) as e:
        open_session(cfg)
    assert "untrusted certificate" in explain_open_failure(cfg, e.value)
    tree = secure.load_config(swarm_dir / "hosts" / "A" / "world.json5")
    tree["transport"]["link"]["tls"].update(connect_certificate=str(other / "hosts" / "A" / "host.crt"),
                                            connect_private_key=str(other / "hosts" / "A" / "host.key"))
    (tmp_path / "cert.json5").write_text(json.dumps(tree))
    cfg = make_config(config_file=tmp_path / "cert.json5", connect_timeout_ms=800)
    with pytest.raises(Exception) as e:
        open_session(cfg)
    assert "refuses this side's certificate" in explain_open_failure(cfg, e.value)


def test_a_process_with_a_wrong_password_says_so_in_one_line(swarm_dir, routers, tmp_path) -> None:
    tree = secure.load_config(swarm_dir / "hosts" / "B" / "robot-2.json5")
    tree["transport"]["auth"]["usrpwd"]["password"] = "wrong"
    tree["connect"]["timeout_ms"] = 1000  # the file's key wins over the 10 s default
    (tmp_path / "r2.json5").write_text(json.dumps(tree))
    r = subprocess.run([sys.executable, "-m", "agents.follower", "--id", "2", "--scenario", "paper_2lm",
                        "--zenoh-config", str(tmp_path / "r2.json5"), "--key-file", str(swarm_dir / "swarm.key")],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "wrong credentials for user 'robot-2'" in lines[0] and "tls/127.0.0.1:" in lines[0], lines[0]


def test_a_lockstep_run_through_two_tls_routers_is_unchanged(tmp_path) -> None:
    """Leader and follower on host B, the world on host A, each host's router a deploy.router
    process from its generated config: the truth is bit-identical to the in-process run."""
    sc = load("paper_2lm")
    sc = sc.replace(robots=sc.robots[:2], clock=dataclasses.replace(sc.clock, duration_s=1.0))
    (tmp_path / "sc.toml").write_text(to_toml(sc))
    d = tmp_path / "swarm"
    inv = tmp_path / "inv.toml"
    inv.write_text(f'[[hosts]]\nname = "A"\naddress = "127.0.0.1"\nport = {_port()}\nruns = ["world", "recorder"]\n'
                   f'[[hosts]]\nname = "B"\naddress = "127.0.0.1"\nport = {_port()}\nruns = ["robots:1-2"]\n')
    assert (r := _init(d, "--inventory", str(inv), "--scenario", str(tmp_path / "sc.toml"))).returncode == 0, r.stderr
    h = d / "hosts"
    py = [sys.executable, "-m"]
    logs = {}

    def start(name, *argv):
        logs[name] = open(tmp_path / f"{name}.log", "wb")
        return subprocess.Popen(py + list(argv) + ["--exit-with-parent"], cwd=ROOT, stdout=logs[name],
                                stderr=subprocess.STDOUT)

    procs = {"router-A": start("router-A", "deploy.router", "--zenoh-config", str(h / "A" / "router.json5")),
             "router-B": start("router-B", "deploy.router", "--zenoh-config", str(h / "B" / "router.json5"))}
    tap = None
    try:
        tap = _bus(d, "A", "recorder", keys.RECORDER_ID)
        truth = tap.subscribe(keys.all_truth(sc.bus.swarm), maxlen=100_000, types=(TruePoses,))
        for rid, role in ((1, "agents.leader"), (2, "agents.follower")):
            procs[f"robot-{rid}"] = start(f"robot-{rid}", role, "--id", str(rid), "--zenoh-config",
                                          str(h / "B" / f"robot-{rid}.json5"), "--key-file", str(h / "B" / "swarm.key"))
        procs["world"] = start("world", "world", "--scenario", str(tmp_path / "sc.toml"), "--zenoh-config",
                               str(h / "A" / "world.json5"), "--key-file", str(h / "A" / "swarm.key"))
        read = lambda n: (tmp_path / f"{n}.log").read_text()  # noqa: E731
        assert procs["world"].wait(90) == 0, read("world")
        for rid in (1, 2):
            assert procs[f"robot-{rid}"].wait(30) == 0, read(f"robot-{rid}")
        assert "done: 100 steps" in read("world") and "missed deadlines 0" in read("world")
        time.sleep(0.3)
        poses = {}
        for rx in truth.drain():
            for rid, x, y, th in rx.msg.entries():
                poses[(rx.msg.step, rid)] = (x, y, th)
        ref = run_in_process(sc)
        got = np.array([[poses.get((k, rid), (np.nan,) * 3) for rid in (1, 2)] for k in range(ref.poses.shape[0])])
        assert np.array_equal(got, ref.poses), "the run through TLS routers differs from the in-process run"
    finally:
        if tap is not None:
            tap.close()
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
                p.wait(10)
        for f in logs.values():
            f.close()
