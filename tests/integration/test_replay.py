"""deploy.replay as a real process: a live subscriber receives the recorded frames byte for byte,
in order, with the recorded spacing / --speed; --resign makes an old log acceptable to a signed
consumer that rejects it as stale otherwise."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from deploy import mcap_io
from deploy.logread import load_log
from deploy.replay import resign_frame
from protocol import keys
from protocol.mavlink import Codec
from protocol.messages import Tick, TruePoses, UnicycleCommand
from protocol.signing import now_10us

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _busproc import Procs, open_test_bus  # noqa: E402

from protocol.transport.zenoh_transport import free_tcp_endpoint  # noqa: E402

SWARM = "replaytest"


@pytest.fixture
def procs(tmp_path: Path):
    p = Procs(tmp_path)
    yield p
    p.kill_all()


def _synthetic_log(path: Path, key: bytes, n_steps: int = 150, age_s: float = 0.0) -> list[tuple[int, str, bytes]]:
    """A log as the recorder writes it: world + 2 robots, irregular spacing over ~1.5 s.

    ``age_s`` > 0: the frames' signing timestamps are that much in the past (an old recording).
    """
    rng = np.random.default_rng(7)
    world, r1, r2 = Codec(keys.WORLD_ID, 1, key), Codec(1, 1, key), Codec(2, 1, key)
    t_ns = time.time_ns()
    ts0 = now_10us() - int(age_s * 100_000)
    frames: list[tuple[int, str, bytes]] = []
    for k in range(n_steps):
        t_ns += int(rng.uniform(2e6, 18e6))  # 2..18 ms between steps
        step = [(world, keys.truth(SWARM, 1), TruePoses.of(k, [(1, 0.1 * k, 0.0, 0.0), (2, 0.1 * k, -0.4, 0.0)])),
                (world, keys.tick(SWARM), Tick(k, 0.01 * k, 0.01)),
                (r1, keys.cmd(SWARM, 1), UnicycleCommand(k, 1, 0.4, 0.0)),
                (r2, keys.cmd(SWARM, 2), UnicycleCommand(k, 2, 0.41, 0.01))]
        for j, (c, kk, msg) in enumerate(step):
            f = c.encode(msg, kk)
            if age_s:
                f = resign_frame(f, key, ts0 + 10 * len(frames))
            frames.append((t_ns + j * 20_000, kk, f))
    with mcap_io.LogWriter(path) as w:
        alive = w.alive_channel(keys.alive(SWARM, keys.WORLD_ID))
        w.add_json(alive, {"alive": True, "sysid": keys.WORLD_ID, "key": keys.alive(SWARM, keys.WORLD_ID)},
                   frames[0][0] - 10**9)  # the world was alive before the first frame
        for t, kk, f in frames:
            w.add(w.raw_channel(kk), f, t, t)
        w.add_json(alive, {"alive": False, "sysid": keys.WORLD_ID, "key": keys.alive(SWARM, keys.WORLD_ID)},
                   frames[-1][0] + 40 * 10**6)
    return frames


def _replay(procs: Procs, path: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.replay", str(path), "--connect", procs.endpoint,
                           "--no-signing", "--start-delay", "0.8", *extra],
                          capture_output=True, text=True, timeout=120, cwd=Path(__file__).resolve().parents[2])


def _collect(sub, expect: int, timeout_s: float) -> list:
    got = []
    deadline = time.monotonic() + timeout_s
    while len(got) < expect and time.monotonic() < deadline:
        s = sub.get(timeout=0.1)
        if s is not None:
            got.append(s)
    got.extend(sub.drain())
    return got


def test_replay_at_speed_4_same_frames_same_timing(procs: Procs, tmp_path: Path) -> None:
    log_path = tmp_path / "syn.mcap"
    frames = _synthetic_log(log_path, procs.key)
    with open_test_bus(200, procs.key, listen=procs.endpoint) as bus:
        sub = bus.subscribe_raw(keys.everything(SWARM), maxlen=100_000)
        tokens = bus.watch_alive(keys.all_alive(SWARM))
        r = _replay(procs, log_path, "--speed", "4")
        assert r.returncode == 0, r.stderr
        got = _collect(sub, len(frames), 5.0)
        time.sleep(0.2)
        events = tokens.drain()
    # the recorded liveliness is re-enacted: the world's token appears before the first frame and goes
    assert [(e.sysid, e.alive) for e in events] == [(keys.WORLD_ID, True), (keys.WORLD_ID, False)]
    assert events[0].recv_ns <= got[0].recv_ns  # declared during the start delay
    assert events[1].recv_ns >= got[-1].recv_ns  # withdrawn 40 ms (log time) after the last frame
    assert len(got) == len(frames), f"received {len(got)} of {len(frames)} frames\n{r.stderr}"
    # per key: same bytes in the same order
    for kk in {k for _, k, _ in frames}:
        assert [g.payload for g in got if g.key == kk] == [f for _, k, f in frames if k == kk]
    # timing: arrival offsets = recorded offsets / 4
    rec = np.array([t for t, _, _ in frames], dtype=np.int64)
    arr = np.array([g.recv_ns for g in got], dtype=np.int64)
    want = (rec - rec[0]) / 4.0
    have = arr - arr[0]
    # a constant offset after the first frames (a one-off start-up delay of a few ms somewhere on
    # the path) is not a pacing error: measure deviations from the median offset
    off = np.median(have - want)
    err_ms = np.abs(have - want - off) / 1e6
    span_ms = want[-1] / 1e6
    print(f"replay timing error: median {np.median(err_ms):.2f} ms, p99 {np.percentile(err_ms, 99):.2f} ms, "
          f"max {err_ms.max():.2f} ms over {span_ms:.0f} ms (constant offset {off / 1e6:.2f} ms)")
    assert abs(off) < 10e6
    assert np.median(err_ms) < 3.0
    assert np.percentile(err_ms, 99) < 15.0
    assert abs(have[-1] / 1e6 - span_ms) < 20.0


def test_old_log_is_stale_for_a_signed_consumer_unless_resigned(procs: Procs, tmp_path: Path) -> None:
    log_path = tmp_path / "old.mcap"
    frames = _synthetic_log(log_path, procs.key, n_steps=40, age_s=600.0)  # recorded 10 minutes ago
    for resign in (False, True):
        procs.endpoint = free_tcp_endpoint()
        with open_test_bus(201, procs.key, listen=procs.endpoint) as bus:
            sub = bus.subscribe(keys.everything(SWARM), maxlen=10_000)  # decodes and verifies signatures
            raw = bus.subscribe_raw(keys.everything(SWARM), maxlen=10_000)
            extra = ("--speed", "8") + (("--resign", str(procs.key_file)) if resign else ())
            r = _replay(procs, log_path, *extra)
            assert r.returncode == 0, r.stderr
            got_raw = _collect(raw, len(frames), 5.0)
            time.sleep(0.2)
            ok = sub.drain()
            rejected = bus.counters()["links"][keys.everything(SWARM)]["rejected_by_reason"]
        assert len(got_raw) == len(frames)
        if not resign:
            assert ok == [] and rejected == {"stale_timestamp": len(frames)}
            assert [g.payload for g in got_raw] == [f for _, _, f in frames]  # byte-identical
        else:
            assert len(ok) == len(frames) and not rejected
            for g, (_, kk, f) in zip(got_raw, frames):
                assert g.key == kk
                assert g.payload[:-13] == f[:-13] and g.payload[-13] == f[-13]  # only timestamp + HMAC differ
            assert [rx.msg for rx in ok] == [Codec(250, 1, None).decode(f).msg for _, _, f in frames]


def test_replayed_run_recorded_again_is_identical(procs: Procs, tmp_path: Path) -> None:
    """Record a generated run, replay it at x4 into a second recorder: same frames per key, none rejected."""
    first = tmp_path / "first.mcap"
    rec = procs.module("rec1", "deploy.record", "--out", str(first), "--swarm", SWARM, listen=True)
    sent = tmp_path / "sent.json"
    gen = procs.generator("gen", sent, "--swarm", SWARM, "--robots", "3", "--rate", "100", "--steps", "150",
                          "--wait-for", str(keys.RECORDER_ID))
    assert gen.wait(60) == 0, procs.logs()
    rec.send_signal(signal.SIGINT)
    assert rec.wait(20) == 0, procs.logs()

    second = tmp_path / "second.mcap"
    procs.endpoint = free_tcp_endpoint()
    rec2 = procs.module("rec2", "deploy.record", "--out", str(second), "--swarm", SWARM, listen=True)
    time.sleep(1.5)
    r = _replay(procs, first, "--speed", "4")
    assert r.returncode == 0, r.stderr
    time.sleep(0.5)
    rec2.send_signal(signal.SIGTERM)  # the launcher's --exit-with-parent sends SIGTERM: also a clean finish
    assert rec2.wait(20) == 0, procs.logs()

    a, b = mcap_io.read_log(first), mcap_io.read_log(second)
    assert a.complete and b.complete
    ta, tb = a.by_topic(), b.by_topic()
    gen_keys = json.loads(sent.read_text())["counts"]
    for kk, n in gen_keys.items():
        assert [bytes(m.data) for m in ta[kk]] == [bytes(m.data) for m in tb[kk]], kk
        assert len(ta[kk]) == n
    lb = load_log(second)
    assert not {k: v for k, v in lb.rejected.items() if k in gen_keys}, lb.rejected
