"""The report from a log equals the in-process figures for the same seed.

- A real multi-process lockstep run (world, leader, three followers, recorder; signed, 127.0.0.1)
  is recorded; ``deploy.logread.load_run`` of the log must equal ``deploy.sim.run_in_process`` of
  the same scenario bit for bit (true poses, commands, estimates, measurements), and
  ``make_report``'s metrics must equal ``run_metrics`` of the in-process run exactly.
- Without processes: an in-process run written as the recorder would write it reads back
  identically (so a mismatch above is the run's, not the reader's), and a cut log still reports.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from deploy import mcap_io
from deploy.logread import load_log, load_run
from deploy.metrics import run_metrics
from deploy.record import scenario_metadata
from deploy.report import make_report
from deploy.sim import RunResult, run_in_process
from protocol import keys
from protocol.mavlink import Codec
from protocol.messages import (
    AgentStatus,
    FormationMode,
    LandmarkBearing,
    PoseEstimate,
    RelativeObservation,
    RelativeStateEstimate,
    Tick,
    TRUE_POSES_MAX,
    TruePose,
    TruePoses,
    UnicycleCommand,
)
from protocol.scenario import load

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _busproc import Procs  # noqa: E402

EXACT = ("poses", "commands", "leader_mean", "leader_bearings", "follower_s", "follower_true", "follower_meas")
FLOAT32 = ("leader_n_eff", "leader_obs_sv")  # float32 on the wire: equal to the in-process value rounded to float32


def _same(a: RunResult, b: RunResult) -> None:
    assert a.ids == b.ids and a.follower_ids == b.follower_ids
    np.testing.assert_array_equal(a.t_s, b.t_s)
    for name in EXACT:
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape, f"{name}: shape {x.shape} != {y.shape}"
        if not np.array_equal(x, y, equal_nan=True):
            bad = np.argwhere(~((x == y) | (np.isnan(x) & np.isnan(y))))
            pytest.fail(f"{name} differs from the in-process run at {len(bad)} entries, first {bad[0].tolist()}: "
                        f"{x[tuple(bad[0])]!r} vs {y[tuple(bad[0])]!r}")
    for name in FLOAT32:
        x, y = getattr(a, name), np.maximum(getattr(b, name), 0.0).astype(np.float32).astype(np.float64)
        np.testing.assert_array_equal(x, y, err_msg=name)
    # covariances travel as float32
    np.testing.assert_allclose(a.leader_cov, b.leader_cov, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(a.follower_P, b.follower_P, rtol=1e-6, atol=1e-9)


def _upper6(c: np.ndarray) -> tuple[float, ...]:
    return tuple(float(c[i, j]) for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)))


def _log_from_run(run: RunResult, path: Path, key: bytes, truth_per_robot: bool = False,
                  missed_deadlines: int = 3) -> None:
    """Write `run` as the recorder would have recorded the world's and robots' frames.

    ``truth_per_robot``: the truth as logs written before TRUE_POSES hold it (one TRUE_POSE per
    robot on its own key) instead of one TRUE_POSES per group of up to 10 robots, as the world sends."""
    sc = run.scenario
    s = sc.bus.swarm
    world = Codec(keys.WORLD_ID, 1, key)
    robots = {rid: Codec(rid, 1, key) for rid in run.ids}
    lead = sc.leader_robot.id
    lms = sorted(sc.landmarks, key=lambda l: l.id)
    t = time.time_ns()
    with mcap_io.LogWriter(path) as w:
        w.add_metadata("scenario", scenario_metadata(sc, "test"))

        def put(codec: Codec, k: str, msg: object) -> None:
            nonlocal t
            t += 1000
            w.add(w.raw_channel(k), codec.encode(msg, k), t, t)

        n = len(run.t_s)
        order = [r.id for r in sc.robots]
        groups = [order[i:i + TRUE_POSES_MAX] for i in range(0, len(order), TRUE_POSES_MAX)]
        for k in range(n + 1):
            if truth_per_robot:
                for i, rid in enumerate(run.ids):
                    p = run.poses[k, i]
                    put(world, keys.truth(s, rid), TruePose(k, rid, float(p[0]), float(p[1]), float(p[2])))
            else:
                for g in groups:
                    rows = [(rid, *map(float, run.poses[k, run.ids.index(rid)])) for rid in g]
                    put(world, keys.truth(s, g[0]), TruePoses.of(k, rows))
            if k == n:
                break
            if k % 10 == 0:
                w.flush()  # as the recorder does every 0.25 s
            for j, lm in enumerate(lms):
                b = run.leader_bearings[k, j]
                put(world, keys.bearing(s, lead), LandmarkBearing(k, lead, lm.id, 0.0 if np.isnan(b) else float(b),
                                                                  0.0025, not np.isnan(b)))
            for j, fid in enumerate(run.follower_ids):
                ph, al = run.follower_meas[k, j]
                put(world, keys.relobs(s, fid), RelativeObservation(k, fid, sc.robot(fid).leader_id, float(ph),
                                                                    float(al), 4e-4, 4e-4, True))
            put(world, keys.tick(s), Tick(k, float(run.t_s[k]), sc.clock.dt_s))
            for i, rid in enumerate(run.ids):
                v, om = run.commands[k, i]
                put(robots[rid], keys.cmd(s, rid), UnicycleCommand(k, rid, float(v), float(om)))
            m = run.leader_mean[k]
            put(robots[lead], keys.estimate(s, lead), PoseEstimate(k, float(m[0]), float(m[1]), float(m[2]),
                                                                   _upper6(run.leader_cov[k]),
                                                                   float(run.leader_n_eff[k]),
                                                                   float(run.leader_obs_sv[k])))
            for j, fid in enumerate(run.follower_ids):
                x = run.follower_s[k, j]
                put(robots[fid], keys.estimate(s, fid), RelativeStateEstimate(
                    k, sc.robot(fid).leader_id, float(x[0]), float(x[1]), float(x[2]), _upper6(run.follower_P[k, j])))
        put(world, keys.status(s, keys.WORLD_ID), AgentStatus(FormationMode.STOPPED, 0, 0, 0, 0, missed_deadlines,
                                                                  n - 1))


def test_log_reader_rebuilds_an_in_process_run_exactly(tmp_path: Path) -> None:
    sc = load("paper_2lm")
    sc = sc.replace(clock=dataclasses.replace(sc.clock, duration_s=1.5))
    ref = run_in_process(sc)
    path = tmp_path / "synthetic.mcap"
    _log_from_run(ref, path, bytes(range(32)))
    got = load_run(path)
    assert got.scenario == sc
    _same(got, ref)
    m = make_report(path, tmp_path / "rep")
    want = json.loads(json.dumps(run_metrics(ref)))
    assert {k: m[k] for k in want} == want
    assert m["bus"]["missed_deadlines"] == 3 and m["bus"]["ticks"] == sc.n_steps
    for name in m["figures"]:
        assert (tmp_path / "rep" / name).stat().st_size > 10_000

    # a cut log (killed recorder) still reports what it holds
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    run = load_run(cut)
    assert 0 < len(run.t_s) < sc.n_steps
    n = len(run.t_s)
    np.testing.assert_array_equal(run.poses[: n - 5], ref.poses[: n - 5])
    mc = make_report(cut, tmp_path / "rep_cut")
    assert mc["log"]["complete"] is False and mc["bus"]["ticks"] < sc.n_steps


@pytest.mark.parametrize("scenario,truth_per_robot", [("paper_2lm", True), ("echelon_16", False)])
def test_log_reader_reads_old_true_pose_logs_and_groups_of_ten(tmp_path: Path, scenario: str,
                                                               truth_per_robot: bool) -> None:
    """Logs written before TRUE_POSES (one TRUE_POSE per robot) still read; with 16 robots the truth
    is two TRUE_POSES frames per step (robots 1-10 on truth/1, 11-16 on truth/11)."""
    sc = load(scenario)
    sc = sc.replace(clock=dataclasses.replace(sc.clock, duration_s=0.3))
    ref = run_in_process(sc)
    path = tmp_path / "synthetic.mcap"
    _log_from_run(ref, path, bytes(range(32)), truth_per_robot=truth_per_robot)
    log = load_log(path)
    truth_keys = sorted(log.of_kind(keys.SEG_TRUTH))
    if truth_per_robot:
        assert truth_keys == sorted(keys.truth(sc.bus.swarm, r.id) for r in sc.robots)
    else:
        assert truth_keys == sorted(keys.truth(sc.bus.swarm, r) for r in (1, 11))
    assert all(len(v) == sc.n_steps + 1 for v in log.of_kind(keys.SEG_TRUTH).values())
    _same(load_run(path), ref)


@pytest.mark.slow
def test_report_of_multi_process_run_equals_in_process(tmp_path: Path) -> None:
    procs = Procs(tmp_path)
    out = tmp_path / "bus.mcap"
    duration = "6"
    try:
        procs.module("world", "world", "--scenario", "paper_2lm", "--duration", duration, "--wait-for",
                     str(keys.RECORDER_ID), "--start-timeout", "60", listen=True)
        rec = procs.module("recorder", "deploy.record", "--out", str(out), "--swarm", "formation",
                           "--meta", "test=report")
        procs.module("leader1", "agents.leader", "--id", "1")
        for fid in (2, 3, 4):
            procs.module(f"follower{fid}", "agents.follower", "--id", str(fid))
        try:
            rc = procs.procs["world"].wait(180)
        except subprocess.TimeoutExpired:
            pytest.fail("world did not finish\n" + procs.logs())
        assert rc == 0, procs.logs()
        time.sleep(0.5)
        rec.send_signal(signal.SIGINT)
        assert rec.wait(30) == 0, procs.logs()
    finally:
        procs.kill_all()

    log = load_log(out)
    sc = log.scenario()
    expect = load("paper_2lm")
    assert sc == expect.replace(clock=dataclasses.replace(expect.clock, duration_s=float(duration)))
    assert log.metadata["scenario"]["source"].startswith("queryable:")
    ref = run_in_process(sc)
    got = load_run(out)
    _same(got, ref)  # bit for bit

    m = make_report(out, tmp_path / "report")
    want = json.loads(json.dumps(run_metrics(ref)))
    assert {k: m[k] for k in want} == want, "report metrics differ from the in-process run's"
    bus = m["bus"]
    n = sc.n_steps
    assert bus["ticks"] == n and bus["missed_deadlines"] == 0
    print("lost/rejected:", {k: bus[k] for k in ("lost_by_key", "rejected_by_key")})
    # lockstep data goes with congestion control BLOCK: nothing may be lost. (Heartbeats and the
    # recorder's own status use DROP: a loaded machine may lose one.)
    data_lost = {k: v for k, v in bus["lost_by_key"].items()
                 if not k.endswith("/heartbeat") and k != keys.status("formation", keys.RECORDER_ID)}
    assert not data_lost and bus["rejected"] == 0 and bus["recorder_dropped"] == 0, bus["lost_by_key"]
    assert bus["frames"][keys.truth("formation", 1)] == n + 1
    assert bus["frames"][keys.bearing("formation", 1)] == 2 * n
    assert bus["latency_tick_to_cmd_us"]["count"] == 4 * n
    assert 0 < bus["latency_tick_to_cmd_us"]["p50"] < 50_000
    assert set(bus["liveliness"]) >= {"1", "2", "3", "4", "250", "251"}
    on_disk = json.loads((tmp_path / "report" / "metrics.json").read_text())
    assert on_disk == m
    for name in ("paths.png", "leader_errors.png", "formation_errors.png", "estimation_errors.png",
                 "observability.png", "bus_health.png", "fig5_leader.png", "fig6_formation.png"):
        assert (tmp_path / "report" / name).stat().st_size > 10_000, name
    # the paper figures from the log are the in-process run's, pixel for pixel (byte-identical PNGs)
    from deploy import figures

    title = f"{sc.name} (from the log)"
    figures.plot_leader({"2": [ref]}, tmp_path / "ref5.png", title=title)
    figures.plot_formation(ref, tmp_path / "ref6.png", title=title)
    assert (tmp_path / "ref5.png").read_bytes() == (tmp_path / "report" / "fig5_leader.png").read_bytes()
    assert (tmp_path / "ref6.png").read_bytes() == (tmp_path / "report" / "fig6_formation.png").read_bytes()
    # the CLI does the same
    r = subprocess.run([sys.executable, "-m", "deploy.report", str(out), "--out", str(tmp_path / "cli")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "cli" / "metrics.json").read_text())["leader"] == m["leader"]


def _cli(path: Path, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.report", str(path), "--out", str(out)],
                          capture_output=True, text=True, timeout=120)


def test_report_cli_exits_1_naming_the_failed_checks(tmp_path: Path) -> None:
    """The verdict through the report's own path: the scenario (with its [expect]) comes out of the
    log's metadata, the world's missed deadlines out of its last AGENT_STATUS."""
    base = load("paper_2lm")
    sc = base.replace(clock=dataclasses.replace(base.clock, duration_s=6.0),
                      expect=dataclasses.replace(base.expect, rho_min_m=0.5))  # real minimum: 0.18 m
    ref = run_in_process(sc)
    path = tmp_path / "synthetic.mcap"
    _log_from_run(ref, path, bytes(range(32)))  # its world status says 3 missed deadlines
    r = _cli(path, tmp_path / "rep")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "error: verdict failed: min_separation, robots_lost" in r.stderr
    assert "FAIL min_separation   0.1803 vs limit 0.5" in r.stdout
    assert "FAIL robots_lost      3 vs limit 0" in r.stdout and "PASS settle_rho" in r.stdout
    v = json.loads((tmp_path / "rep" / "metrics.json").read_text())["verdict"]
    assert v["passed"] is False and v["failed"] == ["min_separation", "robots_lost"]

    # the same run, logged with no missed deadline and the default [expect]: passes, exit 0
    sc = sc.replace(expect=base.expect)
    ref = dataclasses.replace(ref, scenario=sc)
    _log_from_run(ref, path, bytes(range(32)), missed_deadlines=0)
    r = _cli(path, tmp_path / "rep2")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "verdict: PASS" in r.stdout


def test_report_of_a_log_without_a_run_fails_its_verdict(tmp_path: Path) -> None:
    path = tmp_path / "empty.mcap"
    with mcap_io.LogWriter(path):
        pass
    r = _cli(path, tmp_path / "rep")
    assert r.returncode == 1 and "verdict failed: run_in_log" in r.stderr, r.stdout + r.stderr
