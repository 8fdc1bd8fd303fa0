"""The inventory (deploy/inventory.py) and the launcher's --inventory / --print-commands: parsing,
one-line refusals, and what each host runs in each topology. No bus, no namespaces."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from deploy import inventory, secure
from deploy.launch_hosts import experiment
from protocol.signing import generate_key, save_key

ROOT = Path(__file__).resolve().parents[2]
THREE = """
[[hosts]]
name = "A"
address = "10.99.0.1"
runs = ["world", "recorder"]
[[hosts]]
name = "B"
address = "10.99.0.2"
runs = ["robots:1-2"]
[[hosts]]
name = "C"
address = "10.99.0.3"
runs = ["robot:3", "robot:4"]
"""


def _inv(tmp_path: Path, head: str, hosts: str = THREE) -> Path:
    p = tmp_path / "inv.toml"
    p.write_text(head + "\n" + hosts)
    return p


def _plan(inv: inventory.Inventory, name: str) -> inventory.HostPlan:
    sc = experiment(inv)
    inventory.check_scenario(inv, sc)
    return inventory.host_plan(inv, sc, name, Path("/out"), ["--key-file", "/k"])


def _args(plan: inventory.HostPlan, name: str) -> list[str]:
    return list(next(c for c in plan.commands if c.name == name).args)


def test_shipped_examples_load_and_secure_reads_the_same_hosts() -> None:
    plain = inventory.load(ROOT / "deploy" / "hosts.example.toml")
    assert [h.name for h in plain.hosts] == ["A", "B", "C"] and plain.zenoh_mode == "client"
    assert plain.world_host.name == "A" and plain.topology() == "router-per-host/clients"
    assert plain.key_file == ROOT / "deploy" / "swarm.key"
    sec = inventory.load(ROOT / "deploy" / "hosts.secure.example.toml")
    assert sec.tls and sec.security_dir == ROOT / "deploy" / "secure"
    _, hosts = secure.load_inventory(ROOT / "deploy" / "hosts.secure.example.toml")
    assert [h.runs for h in hosts] == [("world", "recorder", "launcher"), ("robot-1", "robot-2"),
                                       ("robot-3", "robot-4")]


def test_router_per_host_clients(tmp_path) -> None:
    inv = inventory.load(_inv(tmp_path, 'clock = "lockstep"\nduration_s = 2'))
    a, b, c = (_plan(inv, h) for h in "ABC")
    assert [x.name for x in a.commands] == ["router", "recorder", "world"]
    assert [x.name for x in c.commands] == ["router", "follower3", "follower4"]
    # one link per pair of routers: each connects to those listed before it
    assert _args(a, "router") == ["--listen", "tcp/10.99.0.1:7447"]
    assert _args(c, "router") == ["--listen", "tcp/10.99.0.3:7447", "--connect", "tcp/10.99.0.1:7447",
                                  "--connect", "tcp/10.99.0.2:7447"]
    w = _args(a, "world")
    assert w[w.index("--wait-for") + 1] == "251" and ["--clock", "lockstep", "--duration", "2"] == \
        w[w.index("--clock"):w.index("--clock") + 4]
    f3 = _args(c, "follower3")
    assert f3[f3.index("--mode") + 1] == "client" and f3[f3.index("--connect") + 1] == "tcp/10.99.0.3:7447"
    assert "--listen" not in f3 and "--scenario" not in f3  # robots fetch the world's scenario
    assert "--stop-when-world-stops" not in _args(a, "recorder")  # the launcher stops it after the world
    by_hand = inventory.host_plan(inv, experiment(inv), "A", Path("/out"), [], by_hand=True)
    assert "--stop-when-world-stops" in _args(by_hand, "recorder")


def test_peers_listen_where_the_other_hosts_reach_them(tmp_path) -> None:
    inv = inventory.load(_inv(tmp_path, 'zenoh_mode = "peer"'))
    f3 = _args(_plan(inv, "C"), "follower3")
    assert f3[f3.index("--listen") + 1] == "tcp/10.99.0.3:0" and f3[f3.index("--mode") + 1] == "peer"


def test_a_host_without_a_router_uses_every_router(tmp_path) -> None:
    hosts = THREE.replace('runs = ["robots:1-2"]', 'runs = ["robots:1-2"]\nrouter = false')
    hosts = hosts.replace('runs = ["robot:3", "robot:4"]', 'runs = ["robot:3", "robot:4"]\nrouter = false')
    inv = inventory.load(_inv(tmp_path, "", hosts))
    assert inv.topology() == "central-router/clients"
    b = _plan(inv, "B")
    assert [x.name for x in b.commands] == ["leader1", "follower2"]
    a1 = _args(b, "leader1")
    assert [a1[i + 1] for i, x in enumerate(a1) if x == "--connect"] == ["tcp/10.99.0.1:7447"]


@pytest.mark.parametrize("head,hosts,why", [
    ("", THREE.replace('runs = ["world", "recorder"]', 'runs = ["recorder"]'), "no host runs the world"),
    ("", THREE.replace('"robots:1-2"', '"robots:1-3"'), "robot-3 runs on several hosts (B, C)"),
    ("", THREE.replace('runs = ["world", "recorder"]', 'runs = ["world"]').replace('"robots:1-2"', '"robots:1-2", "recorder"'),
     "the recorder runs on host B, the world on A"),
    ('zenoh_mode = "star"', THREE, "zenoh_mode must be client or peer"),
    ('colck = "lockstep"', THREE, "unknown key(s) colck"),
    ("", THREE.replace('address = "10.99.0.2"', 'adress = "10.99.0.2"'), "host 2 needs name and address"),
    ("", THREE.replace('name = "B"\naddress = "10.99.0.2"', 'name = "B"\naddress = "10.99.0.2"\nrouter = false')
     .replace('"10.99.0.3"', '"10.99.0.3"\nrouter = false').replace('"10.99.0.1"', '"10.99.0.1"\nrouter = false'),
     "no host runs a router"),
    ('zenoh_mode = "peer"\n[security]\ndir = "s"', THREE, "only routers enforce the ACL"),
    ('[security]\ndir = "s"', THREE.replace('"10.99.0.3"', '"10.99.0.3"\nrouter = false'),
     "needs a router on every host that runs something (C"),
    ('zenoh_mode = "peer"', THREE.replace('"10.99.0.3"', '"127.0.0.1"'),
     "host(s) C have a loopback address, which peers on the other hosts cannot reach"),
])
def test_bad_inventories_are_refused_in_one_line(tmp_path, head, hosts, why) -> None:
    with pytest.raises(inventory.InventoryError) as e:
        inventory.load(_inv(tmp_path, head, hosts))
    assert why in str(e.value) and "\n" not in str(e.value), str(e.value)


def test_robots_must_match_the_scenario(tmp_path) -> None:
    inv = inventory.load(_inv(tmp_path, "", THREE.replace('"robot:3", "robot:4"', '"robot:3"')))
    with pytest.raises(inventory.InventoryError, match="robot.s. 4 of scenario 'paper_2lm' run on no host"):
        inventory.check_scenario(inv, experiment(inv))
    inv = inventory.load(_inv(tmp_path, "", THREE.replace('"robot:3", "robot:4"', '"robots:3-5"')))
    with pytest.raises(inventory.InventoryError, match="robot.s. 5 in the inventory are not in scenario"):
        inventory.check_scenario(inv, experiment(inv))


def _launch(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.launch", *argv], capture_output=True, text=True, cwd=ROOT,
                          timeout=60)


def test_print_commands_and_one_line_refusals_of_the_launcher(tmp_path) -> None:
    save_key(tmp_path / "swarm.key", generate_key())
    inv = _inv(tmp_path, 'key_file = "swarm.key"\nclock = "lockstep"')
    r = _launch("--inventory", str(inv), "--print-commands")
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("python -m")]
    assert len(lines) == 3 + 3 + 3 and lines[0].startswith("python -m deploy.router --listen tcp/10.99.0.1:7447")
    assert all(f"--key-file {tmp_path / 'swarm.key'}" in ln for ln in lines if "deploy.router" not in ln)
    r = _launch("--inventory", str(inv), "--print-commands", "systemd", "--host", "C")
    assert r.returncode == 0 and r.stdout.count("[Service]") == 3 and "bf-C-follower4.service" in r.stdout
    assert "After=bf-C-router.service" in r.stdout and "CPUSchedulingPolicy" not in r.stdout
    r = _launch("--inventory", str(inv), "--print-commands", "systemd", "--host", "C", "--sched-fifo")
    units = {u.split(".service")[0]: u for u in r.stdout.split("/etc/systemd/system/bf-C-")[1:]}
    assert r.returncode == 0 and "CPUSchedulingPolicy=fifo\nCPUSchedulingPriority=10\n" in units["follower4"]
    assert "CPUSchedulingPolicy" not in units["router"], units["router"]
    for argv, why in [(["--host", "D"], "--host D: not in"),
                      ([], "--inventory needs --host NAME (this host: one of A, B, C)"),
                      (["--host", "A", "--duration", "3"], "--duration with --inventory: set it in the inventory"),
                      (["--host", "A", "--key-file", str(tmp_path / "nokey")], "signing key file not found")]:
        r = _launch("--inventory", str(inv), *argv)
        assert r.returncode == 2 and why in r.stderr and r.stderr.count("\n") == 1, (argv, r.stderr)
    r = _launch("--inventory", str(_inv(tmp_path, "")), "--host", "A")
    assert r.returncode == 2 and "no signing key: set key_file in the inventory" in r.stderr
    r = _launch("--host", "A")
    assert r.returncode == 2 and "need --inventory FILE" in r.stderr
