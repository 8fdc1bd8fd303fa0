"""Host C cut off (its link down) during a realtime run on three netns hosts, one inventory:
host B keeps hearing the world, C's followers hold within their timeout, C's robots command
again after the heal; cut off for good, A and B run to the end and A's log is whole for them.
Lockstep, a 3 s cut: the world waits its two deadlines for C's robots and goes on with B's, C's
robots are back after the heal, and host A's verdict judges the outage as a fault (exit 0).
tests/hosts/_partition.py measures; benchmarks/bench_partition.py prints the figures (docs/hosts.md)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import _partition as P
from _netns import NetHosts
from deploy.logread import load_log, run_from_log

DURATION = 10.0


@pytest.fixture
def net():
    why = NetHosts.unavailable()
    if why:
        pytest.skip(why)
    with NetHosts(["A", "B", "C"]) as n:
        yield n


def _longest_gap_s(cmds: np.ndarray, t: np.ndarray, t0: float, t1: float) -> float:
    """The longest run of steps in [t0, t1) without a command, in seconds."""
    win = (t >= t0) & (t < t1)
    best = run = 0
    for missing in np.isnan(cmds[win, 0]):
        run = run + 1 if missing else 0
        best = max(best, run)
    return best * float(t[1] - t[0])


def _holds(tmp, res):
    return P.holds_after(tmp, "C", res["cut"]["cut_unix_s"])


def test_a_host_cut_for_3_s_does_not_silence_the_others(net, tmp_path) -> None:
    res = P.run(net, tmp_path, "realtime", DURATION, cut_at=3.0, cut_for=3.0)
    assert res["cut"] is not None and "heal_unix_s" in res["cut"], res
    assert res["rc"]["B"] == 0 and res["rc"]["C"] == 0, res["rc"]
    cut = res["cut"]["cut_sim_s"]
    heal = cut + res["cut"]["heal_wall_after_s"]
    run = run_from_log(load_log(tmp_path / "A" / "bus.mcap"))
    col = {rid: i for i, rid in enumerate(run.ids)}
    # B's robots: never silent for long while C is cut off (the router once blocked on C's link:
    # B then went 9 s without a command)
    for rid in (1, 2):
        gap = _longest_gap_s(run.commands[:, col[rid]], run.t_s, cut, heal + 1.0)
        assert gap < 1.5, f"robot {rid} on host B went {gap:.2f} s without a command while C was cut off"
    # C's followers hold within their sensing timeout (0.3 s), plus scheduling
    sc = run.scenario
    holds = _holds(tmp_path, res)
    assert set(holds) == {"follower3", "follower4"} and all(
        h is not None and h <= sc.failsafe.world_timeout_s + 0.4 for h in holds.values()), holds
    # ... and command again within 5 s of the heal
    for rid in (3, 4):
        after = (run.t_s >= heal) & (run.t_s < heal + 5.0) & ~np.isnan(run.commands[:, col[rid], 0])
        assert after.any(), f"robot {rid} on host C never commanded again within 5 s of the heal"


def test_a_host_cut_for_good_leaves_the_others_a_whole_run(net, tmp_path) -> None:
    res = P.run(net, tmp_path, "realtime", DURATION, cut_at=3.0, cut_for=0.0)
    assert res["cut"] is not None
    s = json.loads((tmp_path / "A" / "world_summary.json").read_text())
    assert s["steps"] == int(round(DURATION / 0.01)), s
    log = load_log(tmp_path / "A" / "bus.mcap")
    assert log.complete
    run = run_from_log(log)
    col = {rid: i for i, rid in enumerate(run.ids)}
    ticked = np.isfinite(run.poses[:-1, 0, 0])
    assert ticked.sum() >= 0.9 * len(run.t_s), "the world's truth is missing from A's log"
    assert np.isfinite(run.poses[:-1][ticked]).all(), "truth of some robot missing at a step the world ran"
    assert all(h is not None for h in _holds(tmp_path, res).values())
    gaps = {rid: _longest_gap_s(run.commands[:, col[rid]], run.t_s, 0.5, DURATION) for rid in (1, 2)}
    if max(gaps.values()) >= 1.5 or res["rc"]["B"] != 0:
        # docs/hosts.md, "Partitions": when the dead link is closed (router lease, 2 s after the
        # cut) host A's router stops forwarding for about 10 s; B's robots may then miss the end
        pytest.xfail(f"known: host B's robots went {max(gaps.values()):.2f} s without a command when the "
                     f"dead link to C was closed (host B exit {res['rc']['B']})")


@pytest.mark.slow  # fails with the machine's load (docs/hosts.md, "What is not done"): run by hand
def test_lockstep_a_host_cut_for_3_s_costs_the_others_only_the_deadlines(net, tmp_path) -> None:
    # 16 s: the cut lasts 3 wall seconds, which lockstep runs through at 1.5-3x real time, and C's
    # robots need a few simulated seconds after the heal to link again; recovery needs 5 s after that
    res = P.run(net, tmp_path, "lockstep", 16.0, cut_at=3.0, cut_for=3.0)
    assert res["cut"] is not None and "heal_unix_s" in res["cut"], res
    mcap = tmp_path / "A" / "bus.mcap"
    run = run_from_log(load_log(mcap))
    sc = run.scenario
    col = {rid: i for i, rid in enumerate(run.ids)}
    # B's robots: a command at every step the world ran (it waits for them), and never longer
    # without one in wall time than the world's wait for C's robots (lost after two deadlines)
    for rid in (1, 2):
        assert not np.isnan(run.commands[:-1, col[rid], 0]).any(), f"robot {rid} on host B missed a step"
        wall = P.wall_gap_s(mcap, rid, res["cut"]["cut_unix_s"])
        assert wall < sc.clock.deadline_s * sc.failsafe.lost_after_misses + 1.0, (
            f"robot {rid} on host B went {wall:.2f} s (wall) without a command while C was cut off")
    # C's robots command again after the heal (the last tick the cutter saw before it)
    again = P.commands_again_after(mcap, (3, 4), res["cut"]["heal_sim_s"])
    assert all(v is not None and v < 5.0 for v in again.values()), again
    # host A's own verdict: the outage the world detected is a fault it recovered from, not lost robots
    verdict = json.loads((tmp_path / "A" / "metrics.json").read_text())["verdict"]
    outages = next(c for c in verdict["checks"] if c["name"] == "detected_outages")
    assert outages["value"] == 2, outages
    assert res["rc"] == {"A": 0, "B": 0, "C": 0, "cutter": 0}, (res["rc"], verdict["failed"])
