"""Three OS processes on a real Zenoh session over 127.0.0.1 (multicast scouting off):
world and robot exchange signed frames in lockstep; an intruder with the wrong key
(forging and replaying) gets every frame rejected, and counted."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from protocol.transport.zenoh_transport import free_tcp_endpoint

HERE = Path(__file__).resolve().parent


def _spawn(*args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))
    return subprocess.Popen([sys.executable, "-m", "protocol_peer", *args], cwd=HERE, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _result(p: subprocess.Popen, timeout: float = 90) -> dict:
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate()
        raise AssertionError(f"helper timed out; stderr:\n{err}")
    assert p.returncode == 0, err
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    assert lines, f"no result line; stdout:\n{out}\nstderr:\n{err}"
    return json.loads(lines[-1])


@pytest.mark.slow
def test_signed_lockstep_between_processes_and_an_intruder_is_rejected() -> None:
    key = os.urandom(32).hex()
    wrong = os.urandom(32).hex()
    ep = free_tcp_endpoint()
    steps, forged, replays = 100, 40, 10
    world = _spawn("world", "--endpoint", ep, "--key", key, "--steps", str(steps),
                   "--expect-rejects", str(2 * forged + replays))
    robot = _spawn("robot", "--endpoint", ep, "--key", key, "--steps", str(steps))
    intruder = _spawn("intruder", "--endpoint", ep, "--key", wrong, "--forged", str(forged),
                      "--replays", str(replays))
    w, r, i = _result(world), _result(robot), _result(intruder)
    assert "error" not in w, w
    # lockstep: every tick answered, every answer exact (float64 end to end)
    assert w["received"] == steps and w["missed"] == 0 and w["values_ok"], w
    assert r["answered"] == steps
    # the intruder: everything it sent was rejected, by the right reason, and counted
    assert i["forged_sent"] == 2 * forged and i["replayed"] == replays
    link = w["counters"]["links"]["swarm/mp/*/cmd"]
    assert link["rx"] == steps
    assert w["late_accepted"] == 0
    assert link["rejected_by_reason"].get("bad_signature", 0) == 2 * forged, link
    assert link["rejected_by_reason"].get("replay", 0) == replays, link
    assert link["rejected"] == 2 * forged + replays
    assert set(link["rejected_by_sender"]) == {"3", "4"}
    # no loss, no reordering seen on robot 3's command stream
    codec = w["counters"]["codec"]
    assert codec["lost"] == 0 and codec["reordered"] == 0 and codec["duplicated"] == 0
    # and the intruder could not read the world's ticks either
    assert i["ticks_accepted"] == 0 and i["ticks_rejected"] > 0
    # the robot accepted every tick and rejected nothing
    tick_link = r["counters"]["links"]["swarm/mp/250/tick"]
    assert tick_link["rx"] == steps + 1 and tick_link["rejected"] == 0
