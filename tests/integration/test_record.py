"""The recorder as a real process on 127.0.0.1: every frame the bus carried is in the log, rejects
are recorded raw with their reason, a SIGKILLed recorder loses at most about one flush period and
``--recover`` turns the cut file into a finished, indexed one."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import NonSeekingReader, make_reader

from deploy import mcap_io
from deploy.logread import bus_health, load_log
from protocol import keys

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _busproc import Procs  # noqa: E402

SWARM = "rectest"


@pytest.fixture
def procs(tmp_path: Path):
    p = Procs(tmp_path)
    yield p
    p.kill_all()


def _recorder(procs: Procs, out: Path, *extra: str) -> subprocess.Popen:
    return procs.module("recorder", "deploy.record", "--out", str(out), "--swarm", SWARM, *extra, listen=True)


def _wait(p: subprocess.Popen, timeout: float, procs: Procs) -> int:
    try:
        return p.wait(timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"process did not finish in {timeout} s\n{procs.logs()}")


def test_log_holds_every_frame_the_bus_carried(procs: Procs, tmp_path: Path) -> None:
    out = tmp_path / "bus.mcap"
    rec = _recorder(procs, out, "--meta", "launcher_run=test-1", "--meta", "note=a b=c")
    sent_file = tmp_path / "sent.json"
    gen = procs.generator("gen", sent_file, "--swarm", SWARM, "--robots", "4", "--landmarks", "2", "--rate", "200",
                          "--steps", "300", "--forged", "7", "--garbled", "4", "--skip", "3",
                          "--wait-for", str(keys.RECORDER_ID))
    assert _wait(gen, 60, procs) == 0, procs.logs()
    time.sleep(0.3)
    rec.send_signal(signal.SIGINT)
    assert _wait(rec, 20, procs) == 0, procs.logs()
    sent = json.loads(sent_file.read_text())

    # finished file: opens with its index
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        md = {m.name: m.metadata for m in reader.iter_metadata()}
    for name in ("run", "versions", "launcher", "recorder.summary"):
        assert name in md, f"metadata record {name!r} missing: {sorted(md)}"
    assert md["launcher"] == {"launcher_run": "test-1", "note": "a b=c"}
    assert md["run"]["swarm"] == SWARM and md["run"]["hostname"]
    assert md["versions"]["mcap"] and md["versions"]["eclipse-zenoh"]

    log = load_log(out)
    assert log.complete
    generated = {k: v for k, v in log.raw_counts.items() if not k.endswith(("/heartbeat", "/status"))}
    assert generated == sent["counts"], "per-key frame counts in the log differ from what was sent"
    # per step: 1 TRUE_POSES (4 robots), 2 bearings, 3 relobs, 1 tick, 4 cmd, 4 estimates
    assert sum(sent["counts"].values()) == 300 * (1 + 2 + 3 + 1 + 4 + 4) + 7 + 4 - 3
    assert sent["counts"][keys.truth(SWARM, 1)] == 300 and keys.truth(SWARM, 2) not in sent["counts"]
    # the recorder's own heartbeat/status are on the bus too, hence in the log
    assert log.raw_counts.get(keys.heartbeat(SWARM, keys.RECORDER_ID), 0) >= 1

    # rejects: recorded raw, counted, with the reason
    assert log.rejected == {keys.cmd(SWARM, 1): {"bad_signature": 7, "bad_crc": 4}}
    bus = bus_health(log)
    assert bus["rejected"] == 11 and bus["recorder_dropped"] == 0
    # the 3 frames the generator encoded but never sent show as sequence gaps on that key only
    assert bus["lost"] == 3
    assert bus["lost_by_key"] == {keys.cmd(SWARM, 2): {"received": 297, "lost": 3, "duplicated": 0, "reordered": 0}}
    assert bus["ticks"] == 300
    assert bus["agent_status"][str(keys.RECORDER_ID)]["rx_frames"] > 0  # the recorder's own AGENT_STATUS
    # ... whose last_step is the newest tick it wrote (a lockstep world paces itself on it)
    assert bus["agent_status"][str(keys.RECORDER_ID)]["last_step"] == 299
    assert len(log.frames[keys.cmd(SWARM, 1)]) == 300  # accepted ones only

    # JSON view: one per raw frame, with the decoded fields or the reason
    by_topic = mcap_io.read_log(out).by_topic()
    view = [json.loads(bytes(m.data)) for m in by_topic[keys.cmd(SWARM, 1) + mcap_io.JSON_SUFFIX]]
    assert len(view) == 311
    errs = [v["_error"]["reason"] for v in view if "_error" in v]
    assert sorted(errs) == ["bad_crc"] * 4 + ["bad_signature"] * 7
    ok = [v for v in view if "_error" not in v]
    assert ok[0]["_msg"] == "UNICYCLE_COMMAND" and ok[0]["v_mps"] == 0.4 and ok[0]["_mavlink"]["sysid"] == 1
    # raw frames byte-identical to a fresh encoding is not checkable here; publish_time is the signing time
    raw = by_topic[keys.tick(SWARM)]
    for m in raw[:50]:
        assert abs(m.publish_time - m.log_time) < 1e9, "publish_time is not the frame's signing time"
        assert m.publish_time != m.log_time
    # channels: raw ones are mavlink2 with the dialect schema; views are json + jsonschema
    c = mcap_io.read_log(out)
    for ch in c.channels.values():
        if ch.message_encoding == "mavlink2":
            s = c.schemas[ch.schema_id]
            assert s.name == "formation" and b"<mavlink>" in s.data
        else:
            assert ch.message_encoding == "json" and c.schemas[ch.schema_id].encoding == "jsonschema"
    # liveliness of the recorder itself was seen
    assert any(e["sysid"] == keys.RECORDER_ID and e["alive"] for e in log.alive_events)


def test_sigkill_loses_at_most_one_flush_period_and_recover_fixes_the_file(procs: Procs, tmp_path: Path) -> None:
    out = tmp_path / "cut.mcap"
    flush = 0.25
    rec = _recorder(procs, out, "--flush-period", str(flush))
    sent_file = tmp_path / "sent.json"
    gen = procs.generator("gen", sent_file, "--swarm", SWARM, "--robots", "4", "--landmarks", "2", "--rate", "100",
                          "--steps", "400", "--wait-for", str(keys.RECORDER_ID))
    # kill the recorder in the middle of the traffic (the generator runs 4 s once the recorder is up)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and (not out.exists() or out.stat().st_size < 60_000):
        time.sleep(0.05)
    # the size grows at flushes, so this point is just after one: 1.2 s later is late in a flush
    # period (about 0.2 s of unflushed traffic), near the worst case the bound allows
    time.sleep(1.2)
    kill_ns = time.time_ns()
    os.kill(rec.pid, signal.SIGKILL)
    rec.wait(5)
    assert _wait(gen, 60, procs) == 0, procs.logs()
    sent = json.loads(sent_file.read_text())

    # the cut file: make_reader's index is gone, NonSeekingReader reads up to the cut
    with open(out, "rb") as f:
        with pytest.raises(Exception):
            s = make_reader(f).get_summary()
            if s is None:
                raise ValueError("no summary")
    n_cut = 0
    with open(out, "rb") as f:
        try:
            for _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                n_cut += 1
        except Exception:
            pass
    assert n_cut > 1000

    fixed = tmp_path / "fixed.mcap"
    r = subprocess.run([sys.executable, "-m", "deploy.record", "--recover", str(out), "--out", str(fixed)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "salvaged" in r.stdout
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == n_cut
        assert "recovery" in {m.name for m in reader.iter_metadata()}
    salvaged = int(r.stdout.split("salvaged ")[1].split()[0])
    assert salvaged == n_cut

    # loss bound: on each key, every frame sent before kill - (flush period + margin) is in the log
    log = load_log(fixed)
    margin_ns = int((flush + 0.25) * 1e9)
    lost_total = 0
    for key, times in sent["sent_ns"].items():
        have = log.raw_counts.get(key, 0)
        lost_before = [t for t in times[have:] if t < kill_ns - margin_ns]
        assert not lost_before, (f"{key}: {len(lost_before)} frames sent more than {margin_ns / 1e9} s before the "
                                 f"kill are missing (log has {have} of {len(times)})")
        lost_total += sum(1 for t in times[have:] if t < kill_ns)
    # and the log indeed ends near the kill: something was recorded in the last second before it
    last = max(f.log_ns for frames in log.frames.values() for f in frames)
    assert kill_ns - last < 1e9
    print(f"frames sent before the kill but not in the log: {lost_total}; log ends {(kill_ns - last) / 1e6:.0f} ms "
          f"before the kill")
