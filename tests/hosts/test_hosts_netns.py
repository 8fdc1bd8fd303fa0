"""Three hosts as network namespaces (tests/hosts/_netns.py), one inventory, ``deploy.launch
--inventory FILE --host NAME`` on each: every topology of docs/hosts.md runs the paper scenario in
lockstep, and the log on the world's host holds truth bit-identical to the in-process run.
Skipped (with the reason) where namespaces cannot be made: not root, no iproute2."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from _hostrun import ROOT, inventory_text, logs, run_hosts, write_inventory
from _netns import NetHosts
from deploy.inventory import load as load_inventory
from deploy.launch_hosts import experiment
from deploy.logread import load_run
from deploy.sim import run_in_process

RUNS = {"A": ["world", "recorder"], "B": ["robots:1-2"], "C": ["robots:3-4"]}
LOCKSTEP = 'clock = "lockstep"\nduration_s = 1.5'


@pytest.fixture
def net():
    why = NetHosts.unavailable()
    if why:
        pytest.skip(why)
    with NetHosts(["A", "B", "C"]) as n:
        yield n


def _check_run(net, tmp_path, inv, rc) -> dict:
    bad = {h: c for h, c in rc.items() if c != 0}
    assert not bad, f"hosts {bad} failed:\n" + "\n".join(logs(tmp_path, h) for h in bad)
    sc = experiment(load_inventory(inv))
    got = load_run(tmp_path / "A" / "bus.mcap").poses
    ref = run_in_process(sc).poses
    assert got.shape == ref.shape and np.array_equal(got, ref), "the three-host run differs from the in-process run"
    m = json.loads((tmp_path / "A" / "metrics.json").read_text())
    assert m["verdict"]["passed"] and m["bus"]["missed_deadlines"] == 0
    return m


@pytest.mark.parametrize("mode,central", [("client", False), ("peer", False), ("client", True), ("peer", True)],
                         ids=["router-per-host/clients", "router-per-host/peers", "central-router/clients",
                              "central-router/peers"])
def test_three_hosts_from_one_inventory_match_the_in_process_run(net, tmp_path, mode, central) -> None:
    routers = {"B": not central, "C": not central}
    inv = write_inventory(tmp_path, inventory_text(net, RUNS, mode=mode, routers=routers, extra=LOCKSTEP))
    # the world's host last, the others 0.5 s apart: any order works
    rc = run_hosts(net, inv, tmp_path, order=["C", "B", "A"], gap_s=0.5)
    m = _check_run(net, tmp_path, inv, rc)
    assert m["launch"]["zenoh_mode"] == mode
    assert "every robot saw the world stop" in (tmp_path / "launch-C.log").read_text()


def test_three_hosts_with_tls_credentials_and_acl(net, tmp_path) -> None:
    """[security]: deploy.secure init from the same inventory, every router TLS + usrpwd + ACL."""
    text = inventory_text(net, {**RUNS, "A": ["world", "recorder", "launcher"]}, extra=LOCKSTEP + '\n[security]\ndir = "sec"')
    text = text.replace('key_file = "swarm.key"\n', "")
    inv = write_inventory(tmp_path, text)
    r = subprocess.run([sys.executable, "-m", "deploy.secure", "init", "--inventory", str(inv), "--out",
                        str(tmp_path / "sec")], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stderr
    rc = run_hosts(net, inv, tmp_path, order=["B", "A", "C"], gap_s=0.5)
    _check_run(net, tmp_path, inv, rc)
    assert "tls/10.99.0.3:7447" in (tmp_path / "C" / "logs" / "router.log").read_text()
