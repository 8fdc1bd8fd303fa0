"""The Foxglove scene end to end: in bus.mcap of a launcher run, and served live over WebSocket.

Real processes on 127.0.0.1 (the launcher's router, world, robots, recorder, live server); the
client is the ``websockets`` package speaking the Foxglove SDK's protocol. No mocks.
"""

from __future__ import annotations

import json
import math
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from deploy.foxglove.scene import ERRORS_TOPIC, TF_TOPIC, TOPICS, compose_follower, schema
from deploy.logread import load_run

jsonschema = pytest.importorskip("jsonschema")

ROOT = Path(__file__).resolve().parents[2]


def _launch(out: Path, *extra: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "deploy.launch", "--out", str(out), "--quiet", *extra], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tf(obj: dict, child: str) -> tuple[float, float, float]:
    t = next(t for t in obj["transforms"] if t["child_frame_id"] == child)
    q = t["rotation"]
    return t["translation"]["x"], t["translation"]["y"], 2 * math.atan2(q["z"], q["w"])


def _same_pose(a, b, tol: float) -> bool:
    return abs(a[0] - b[0]) <= tol and abs(a[1] - b[1]) <= tol and abs(math.remainder(a[2] - b[2], 2 * math.pi)) <= tol


def test_bus_mcap_has_the_scene_and_it_is_the_runs_truth_and_estimates(tmp_path):
    out = tmp_path / "run"
    p = _launch(out, "--duration", "2", "--seed", "5")
    _, err = p.communicate(timeout=120)
    assert p.returncode == 0, err[-3000:]
    log = out / "bus.mcap"
    by_time: dict[int, dict[str, dict]] = {}
    with open(log, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        chans = {ch.topic: ch for ch in summary.channels.values() if ch.topic.startswith("scene/")}
        assert {t: (ch.message_encoding, summary.schemas[ch.schema_id].name, summary.schemas[ch.schema_id].encoding)
                for t, ch in chans.items()} == {t: ("json", name, "jsonschema") for t, name in TOPICS.items()}
        validators = {}
        for t, ch in chans.items():
            sch = summary.schemas[ch.schema_id]
            assert sch.data == schema(sch.name)
            validators[t] = jsonschema.Draft202012Validator(json.loads(sch.data))
        for _sch, ch, msg in reader.iter_messages(topics=list(TOPICS)):
            obj = json.loads(msg.data)
            validators[ch.topic].validate(obj)  # every message of every scene channel
            assert msg.log_time == msg.publish_time
            by_time.setdefault(msg.log_time, {})[ch.topic] = obj
    run = load_run(log)
    sc = run.scenario
    n = len(run.t_s)
    steps = {v[ERRORS_TOPIC]["step"]: v for v in by_time.values()}
    every = 5  # the recorder's default --scene-every
    assert sorted(steps) == sorted(set(range(0, n, every)) | {n})  # and the final state, once each
    assert all(set(v) == set(TOPICS) for v in steps.values())
    leader_of = {r.id: r.leader_id for r in sc.robots if r.role == "follower"}
    lead = sc.leader_robot.id
    est_match = est_total = 0
    for k in range(0, n, every):
        tf = steps[k][TF_TOPIC]
        for i, rid in enumerate(run.ids):
            assert _same_pose(_tf(tf, f"truth/{rid}"), run.poses[k, i], 1e-12), (k, rid)
        # estimates: the leader's PF mean of step k; followers composed down the chain
        exp = {lead: tuple(run.leader_mean[k])}
        while len(exp) < len(run.ids):
            for j, fid in enumerate(run.follower_ids):
                if fid not in exp and leader_of[fid] in exp:
                    exp[fid] = compose_follower(exp[leader_of[fid]], *run.follower_s[k, j])
        for rid, p in exp.items():
            est_total += 1
            est_match += _same_pose(_tf(tf, f"estimate/{rid}"), p, 1e-9)
        e = steps[k][ERRORS_TOPIC]
        for j, fid in enumerate(run.follower_ids):
            rho_des = next(r.rho_des_m for r in sc.robots if r.id == fid)
            assert e["rho_err_m"][f"robot{fid}"] == pytest.approx(run.follower_true[k, j, 0] - rho_des, abs=1e-12)
    # an estimate that reached the recorder after the tick lag_steps (50) on is held from the step
    # before (deploy/foxglove/scene.py); in a lockstep run on 127.0.0.1 that is rare
    assert est_match >= 0.98 * est_total, (est_match, est_total)


def _ws_connect(port: int, deadline_s: float):
    from websockets.sync.client import connect

    deadline = time.monotonic() + deadline_s
    while True:
        try:
            return connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=2)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def test_live_server_advertises_and_streams_the_scene(tmp_path):
    pytest.importorskip("foxglove")
    pytest.importorskip("websockets")
    port = _free_port()
    out = tmp_path / "live"
    p = _launch(out, "--duration", "4", "--clock", "realtime", "--live", str(port))
    try:
        ws = _ws_connect(port, 30.0)
        with ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            info = json.loads(ws.recv(timeout=10))
            assert info["op"] == "serverInfo"
            chans: dict[int, dict] = {}
            while {c["topic"] for c in chans.values()} != set(TOPICS):
                m = json.loads(ws.recv(timeout=10))
                if m["op"] == "advertise":
                    chans.update({c["id"]: c for c in m["channels"]})
            for c in chans.values():
                assert (c["encoding"], c["schemaName"], c["schemaEncoding"]) == ("json", TOPICS[c["topic"]], "jsonschema")
                assert json.loads(c["schema"]) == json.loads(schema(c["schemaName"]))
            ws.send(json.dumps({"op": "subscribe",
                                "subscriptions": [{"id": i, "channelId": cid} for i, cid in enumerate(chans)]}))
            topic_of = {i: chans[cid]["topic"] for i, cid in enumerate(chans)}
            got: dict[str, list[dict]] = {t: [] for t in TOPICS}
            deadline = time.monotonic() + 20.0
            while min(len(v) for v in got.values()) < 5 and time.monotonic() < deadline:
                m = ws.recv(timeout=10)
                if isinstance(m, bytes) and m[0] == 1:  # messageData: opcode, subscription id, log time, payload
                    sub, _log_ns = struct.unpack_from("<IQ", m, 1)
                    got[topic_of[sub]].append(json.loads(m[13:]))
        for t, objs in got.items():
            assert len(objs) >= 5, {k: len(v) for k, v in got.items()}
            v = jsonschema.Draft202012Validator(json.loads(schema(TOPICS[t])))
            for o in objs:
                v.validate(o)
        assert {tf["child_frame_id"] for tf in got[TF_TOPIC][-1]["transforms"]} >= {"truth/1", "estimate/1", "estimate/4"}
        _, err = p.communicate(timeout=60)
        assert p.returncode == 0, err[-3000:]
        assert "sent" in (out / "logs" / "live.log").read_text()
    finally:
        if p.poll() is None:
            p.terminate()
            p.wait(20)


def test_without_foxglove_sdk_live_is_a_one_line_error(tmp_path):
    hide = "import sys; sys.modules['foxglove'] = None; sys.argv[0] = 'x'; import runpy; runpy.run_module(sys.argv.pop(1), run_name='__main__')"
    for argv in (["deploy.launch", "--live", "--out", str(tmp_path / "x"), "--duration", "1"],
                 ["deploy.live", "--no-signing", "--duration", "1"]):
        p = subprocess.run([sys.executable, "-c", hide, *argv], cwd=ROOT, capture_output=True, text=True, timeout=60)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1, p.stderr
        assert "foxglove-sdk" in lines[0] and "'live'" in lines[0]


def test_live_on_a_port_in_use_is_a_one_line_error():
    pytest.importorskip("foxglove")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        p = subprocess.run([sys.executable, "-m", "deploy.live", "--port", str(port), "--no-signing", "--duration", "1"],
                           cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().splitlines()[-1].startswith(f"error: cannot serve on 127.0.0.1:{port}")
