"""Fault plans through the launcher, end to end: real processes, real Zenoh on 127.0.0.1.

Each test runs `python -m deploy.launch --faults PLAN` and checks what the plan did from the
outputs: the launcher's exit code and stderr, bus.mcap (FAULT_EVENTs, AGENT_STATUS), the
processes' logs, faults_executed.json, and that no process is left behind."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "integration"))
from _procs import ROOT, no_orphans  # noqa: E402

from deploy.logread import fault_events, load_log  # noqa: E402
from protocol import keys  # noqa: E402
from protocol.messages import AgentStatus, FormationMode  # noqa: E402


def _launch(out, plan_text, *extra, tmp, **kw):
    plan = tmp / "plan.toml"
    plan.write_text(plan_text)
    argv = [sys.executable, "-m", "deploy.launch", "--out", str(out), "--quiet", "--faults", str(plan), *extra]
    return subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL, **kw)


def _run(tmp_path, plan_text, *extra, timeout=120):
    out = tmp_path / "run"
    p = _launch(out, plan_text, *extra, tmp=tmp_path)
    stdout, stderr = p.communicate(timeout=timeout)
    return out, p.returncode, stdout, stderr


def _rc_per_verdict(out, rc, stderr):
    """The launcher exited as its verdict says: a planned death is a fault of the run, not its end."""
    m = json.loads((out / "metrics.json").read_text())
    assert rc == (0 if m["verdict"]["passed"] else 1), stderr[-3000:]
    assert "died during the run" not in stderr and "before the world finished" not in stderr, stderr[-3000:]
    return m


def _no_orphans(out):
    deadline = time.monotonic() + 10
    while no_orphans(str(out)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not no_orphans(str(out)), f"orphans: {no_orphans(str(out))}"


def _log_time(line: str) -> float:
    """Seconds of the day of a process log line (HH:MM:SS.mmm)."""
    t = datetime.strptime(line.split()[0], "%H:%M:%S.%f")
    return t.hour * 3600 + t.minute * 60 + t.second + t.microsecond / 1e6


def test_a_sigkilled_follower_is_a_planned_loss_and_its_follower_holds(tmp_path):
    out, rc, stdout, stderr = _run(tmp_path, '[[faults]]\nat_s = 2.0\naction = "kill"\ntarget = "robot:3"\n',
                                   "--clock", "realtime", "--duration", "5")
    m = _rc_per_verdict(out, rc, stderr)
    assert "follower3 exited with code -9 (the fault plan)" in stderr
    assert m["fault_plan"]["planned_losses"] == [3]
    logd = load_log(out / "bus.mcap")
    (ev,) = fault_events(logd)
    assert (ev["action"], ev["phase"], ev["target"], ev["target_system"], ev["at_s"]) == ("kill", "start", "robot", 3, 2.0)
    assert 2.0 <= ev["sim_time_s"] < 2.05 and ev["step"] == round(ev["sim_time_s"] / 0.01)
    # follower 4 holds within leader_timeout_s + one step of the kill: its FAILSAFE status
    # (sent at once on the change) against the FAULT_EVENT, both as the recorder received them
    fs = [f for f in logd.frames[keys.status("formation", 4)]
          if isinstance(f.msg, AgentStatus) and f.msg.mode == FormationMode.FAILSAFE]
    assert fs, "follower 4 never reported FAILSAFE"
    sc = logd.scenario()
    assert 0 <= (fs[0].log_ns - ev["log_ns"]) / 1e9 <= sc.failsafe.leader_timeout_s + sc.clock.dt_s
    assert re.search(r"follower4 WARNING failsafe: leader 3.*: HOLD", (out / "logs/follower4.log").read_text())
    ex = json.loads((out / "faults_executed.json").read_text())
    assert [e["action"] for e in ex["executed"]] == ["kill"] and ex["not_reached"] == []
    _no_orphans(out)


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_a_restarted_follower_resumes_its_estimate_and_recovers(tmp_path, clock):
    """Warm restart: the new process resumes its saved estimate, predicts across the gap with its
    leader's command history, and is back within 5 cm within 5 s of the fault's end (the
    verdict's recovery), in both clocks: in lockstep the world waits for the restarted robot
    (simulated time does not pass while a process starts), in realtime it is stopped meanwhile."""
    out, rc, stdout, stderr = _run(
        tmp_path, '[[faults]]\nat_s = 4.0\naction = "restart"\ntarget = "robot:3"\nduration_s = 1.0\n',
        "--duration", "16", "--clock", clock)  # the fault after the formation settled (3.9 s)
    m = _rc_per_verdict(out, rc, stderr)
    log3 = (out / "logs/follower3.log").read_text()
    assert "---- started again by the fault plan" in log3
    again = log3.split("---- started again")[1]
    assert re.search(r"joining a running swarm at step \d+", again), log3[-2000:]
    assert "warm restart: resuming the estimate of step" in again, again[-2000:]
    assert re.search(r"predicting across the gap with the leader's commands \(\d+ heard, [1-9]\d* from its history",
                     again), again[-2000:]
    rec = next(c for c in m["verdict"]["checks"] if c["name"] == "recovery")
    assert rec["passed"] and rec["value"] < 5.0, rec
    if clock == "lockstep":
        assert re.search(r"robot 3 is back after [\d.]+ s: stepping on", (out / "logs/world.log").read_text())
    assert m["steps"] == 1600 and m["bus"]["ticks"] == 1600  # the run completed
    assert [(e["phase"], e["step"] >= 400) for e in m["fault_plan"]["events"]] == [("start", True), ("end", True)]
    assert "3" in m["fault_plan"]["outages"] and m["fault_plan"]["planned_losses"] == []
    _no_orphans(out)


def test_a_clone_is_refused_and_the_run_passes(tmp_path):
    out, rc, stdout, stderr = _run(tmp_path, '[[faults]]\nat_s = 1.0\naction = "clone"\ntarget = "robot:2"\n',
                                   "--duration", "6")
    assert rc == 0, stderr[-3000:]
    assert "follower2.clone1 exited with code 5: refused" in stderr
    lines = (out / "logs/follower2.clone1.log").read_text().strip().splitlines()
    assert lines[-1].startswith("error: robot 2 is already running") and "refusing to start a second process" in lines[-1]
    assert "verdict: PASS" in stdout
    _no_orphans(out)


def test_a_misconfigured_robot_is_rejected_by_name_and_does_not_stall_the_run(tmp_path):
    t0 = time.monotonic()
    out, rc, stdout, stderr = _run(
        tmp_path, '[[faults]]\nat_s = 0.0\naction = "misconfigure"\ntarget = "robot:4"\n', "--duration", "6")
    assert time.monotonic() - t0 < 40, "the run stalled"
    m = _rc_per_verdict(out, rc, stderr)
    assert m["bus"]["ticks"] == 600 and m["fault_plan"]["planned_losses"] == [4]
    log4 = (out / "logs/follower4.log").read_text().split("---- started again by the fault plan")[1]
    started = _log_time(log4.strip().splitlines()[1])  # its first log line
    warn = [ln for ln in (out / "logs/world.log").read_text().splitlines()
            if "WARNING rejecting frames from sysid 4: bad_signature" in ln]
    assert warn, "the world never named the misconfigured sender"
    assert -0.5 <= _log_time(warn[0]) - started <= 1.0, (warn[0], log4[:500])
    _no_orphans(out)


def test_a_killed_recorder_leaves_a_recovered_log(tmp_path):
    out, rc, stdout, stderr = _run(tmp_path, '[[faults]]\nat_s = 1.0\naction = "kill"\ntarget = "recorder"\n',
                                   "--duration", "4")
    assert "recorder exited with code -9 (the fault plan)" in stderr, stderr[-3000:]
    assert "the recorder was killed: recovered" in stderr and "deploy.record --recover" in stderr
    assert (out / "bus.cut.mcap").exists() and (out / "bus.mcap").exists()
    m = _rc_per_verdict(out, rc, stderr)
    assert m["log"]["complete"] is True and m["launch"]["log"].startswith("recovered")
    # cut at the kill: what the recorder had flushed (at nice 19 in lockstep it lags the world, so
    # that may be little), recovered into a finished file the report reads
    assert m["bus"]["ticks"] < 400 and m["log"]["recovery"]
    assert m["launch"]["processes"]["world"] == 0  # the world ran to the end without its recorder
    assert json.loads((out / "world_summary.json").read_text())
    _no_orphans(out)


@pytest.mark.parametrize("entry, message", [
    ('action = "explode"\ntarget = "robot:3"', r"faults\[0\]\.action = 'explode' outside its range"),
    ('action = "kill"\ntarget = "robot:99"', r"faults\[0\]\.target = 'robot:99' outside its range"),
    ('action = "kill"\ntarget = "robot:3"\nat_s = -1.0', r"faults\[0\]\.at_s = -1\.0 outside its range"),
    ('action = "kill"\ntarget = "robot:3"\ncolour = "red"', r"unknown key faults\[0\]\.colour"),
])
def test_a_bad_plan_is_refused_with_one_line_and_exit_2(tmp_path, entry, message):
    text = "[[faults]]\n" + entry + ("\n" if "at_s" in entry else "\nat_s = 1.0\n")
    out, rc, stdout, stderr = _run(tmp_path, text, timeout=30)
    assert rc == 2
    assert re.search(message, stderr) and stderr.startswith("error: ") and stderr.count("\n") == 1, stderr
    assert not out.exists()  # nothing started, nothing written


def test_a_second_ctrl_c_exits_130_at_once_without_a_traceback(tmp_path):
    out = tmp_path / "run"
    p = _launch(out, '[[faults]]\nat_s = 100.0\naction = "kill"\ntarget = "robot:3"\n', "--duration", "200",
                tmp=tmp_path, start_new_session=True)
    deadline = time.monotonic() + 60
    while not ((out / "bus.mcap").exists() and (out / "bus.mcap").stat().st_size > 20_000):
        assert time.monotonic() < deadline and p.poll() is None, "the run never got going"
        time.sleep(0.05)
    # to the launcher only, so that the children are left to it: it starts stopping them cleanly,
    # then the second one must kill every one of them at once
    p.send_signal(signal.SIGINT)
    time.sleep(0.1)
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=30)
    assert p.returncode == 130, stderr[-3000:]
    assert "Traceback" not in stderr, stderr[-3000:]
    assert stderr.strip().splitlines()[-1].startswith("interrupted again: killed every process"), stderr[-3000:]
    _no_orphans(out)


def _refused(out) -> str:
    p = subprocess.run([sys.executable, "-m", "deploy.launch", "--out", str(out), "--quiet"], cwd=ROOT,
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and p.stderr.startswith("error: ") and p.stderr.count("\n") == 1, p.stderr
    return p.stderr


def test_an_out_that_cannot_be_created_fails_before_anything_starts(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert "cannot create output directory" in _refused(blocker / "run")
    assert "cannot create output directory" in _refused(blocker)  # exists, not a directory
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "bus.mcap").mkdir()  # an output path taken by a directory
    assert "cannot write" in _refused(tmp_path / "run") and not no_orphans(str(tmp_path))


def test_an_unwritable_out_fails_before_anything_starts(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):
            pytest.skip("running as a user who can write anywhere (root)")
        for target in (locked / "run", locked):
            assert str(locked) in _refused(target)
        assert list(locked.iterdir()) == []
    finally:
        locked.chmod(0o700)
