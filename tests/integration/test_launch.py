"""The main job end to end: `python -m deploy.launch`, its outputs, Ctrl-C and a dying child."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

from mcap.reader import NonSeekingReader, make_reader

from _procs import ROOT, no_orphans


def _launch(out, *extra, **kw):
    argv = [sys.executable, "-m", "deploy.launch", "--out", str(out), "--quiet", *extra]
    return subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL, **kw)


def _count_messages(path) -> int:
    with open(path, "rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages())


def _wait_for(pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return False


def test_launch_writes_log_metrics_and_figures(tmp_path):
    out = tmp_path / "run"
    p = _launch(out, "--duration", "6")
    stdout, stderr = p.communicate(timeout=300)
    assert p.returncode == 0, stderr[-4000:]
    for name in ("bus.mcap", "metrics.json", "swarm.key", "logs/world.log", "logs/follower4.log"):
        assert (out / name).exists(), f"missing {name}"
    assert list(out.glob("*.png")), "no report figures"
    m = json.loads((out / "metrics.json").read_text())
    assert m["steps"] == 600 and m["n_landmarks"] == 2
    assert m["bus"]["ticks"] == 600 and m["bus"]["missed_deadlines"] == 0
    assert m["bus"]["rejected"] == 0 and m["bus"]["lost"] == 0
    assert m["formation"]["min_v_mps"] >= 0.0
    assert all(rc == 0 for rc in m["launch"]["processes"].values())
    assert m["verdict"]["passed"] is True and "verdict: PASS" in stdout
    assert {c["name"] for c in m["verdict"]["checks"]} == {"settle_rho", "min_separation", "never_backwards",
                                                           "robots_lost"}
    assert _count_messages(out / "bus.mcap") > 600 * 10
    assert not no_orphans(str(out)), "processes left behind after a finished run"


def test_a_failed_verdict_exits_1_naming_the_failed_check(tmp_path):
    """A run whose processes all exit cleanly but that misses its [expect]: the real robots never
    come closer than 0.18 m, the scenario file asks for 0.5 m."""
    from protocol.scenario import shipped_path

    sc_file = tmp_path / "too_far.toml"
    sc_file.write_text(shipped_path("paper_2lm").read_text() + "\n[expect]\nrho_min_m = 0.5\n")
    out = tmp_path / "run"
    p = _launch(out, "--scenario", str(sc_file), "--duration", "2")
    stdout, stderr = p.communicate(timeout=300)
    assert p.returncode == 1, stderr[-4000:]
    assert "verdict failed: min_separation" in stderr, stderr[-3000:]
    assert "FAIL min_separation   0.1803 vs limit 0.5" in stdout and "SKIP settle_rho" in stdout, stdout
    m = json.loads((out / "metrics.json").read_text())
    assert m["verdict"]["failed"] == ["min_separation"]
    assert all(rc == 0 for rc in m["launch"]["processes"].values())
    assert not no_orphans(str(out))


def test_ctrl_c_stops_everything_and_keeps_a_readable_log(tmp_path):
    out = tmp_path / "run"
    # Own process group, as in a terminal: Ctrl-C reaches the launcher and every child.
    p = _launch(out, "--duration", "60", start_new_session=True)
    assert _wait_for(lambda: (out / "bus.mcap").exists() and (out / "bus.mcap").stat().st_size > 20_000, 90), \
        "the run never got going"
    os.killpg(p.pid, signal.SIGINT)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 130, stderr[-3000:]
    assert _wait_for(lambda: not no_orphans(str(out)), 10), f"orphans: {no_orphans(str(out))}"
    assert _count_messages(out / "bus.mcap") > 100  # finished, indexed file


def test_a_dying_child_is_named_with_its_exit_code(tmp_path):
    out = tmp_path / "run"
    p = _launch(out, "--duration", "60")

    def follower_pid():
        for pid in no_orphans(str(out)):
            try:
                cmd = open(f"/proc/{pid}/cmdline", "rb").read().split(b"\0")
            except OSError:
                continue
            if b"agents.follower" in cmd and b"3" in cmd[cmd.index(b"--id") + 1:cmd.index(b"--id") + 2]:
                return pid
        return None

    assert _wait_for(lambda: follower_pid() is not None and (out / "bus.mcap").exists()
                     and (out / "bus.mcap").stat().st_size > 20_000, 90)
    os.kill(follower_pid(), signal.SIGKILL)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 1
    assert "follower3 exited with code -9" in stderr, stderr[-3000:]
    assert "last lines of" in stderr
    assert _wait_for(lambda: not no_orphans(str(out)), 10), f"orphans: {no_orphans(str(out))}"
    with open(out / "bus.mcap", "rb") as f:  # the log is still whole
        assert sum(1 for _ in NonSeekingReader(f).iter_messages()) > 100
