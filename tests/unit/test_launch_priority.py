"""The world's priority: higher with the realtime clock (when permitted), as given otherwise."""

from __future__ import annotations

import os
from dataclasses import replace

import pytest

from deploy.launch import Launcher
from deploy.priorities import FIFO_ROBOT, FIFO_WORLD, WORLD_NICE_REALTIME, can_raise_priority, can_use_fifo
from deploy.launch_args import build_parser
from protocol.scenario import load


def _world_nice(tmp_path, mode: str, *extra: str) -> int:
    sc = load("paper_2lm")
    sc = replace(sc, clock=replace(sc.clock, mode=mode))
    args = build_parser("launch").parse_args(["--out", str(tmp_path), *extra])
    launcher = Launcher(args, sc, tmp_path)
    launcher.plan()
    return next(c for c in launcher.children if c.name == "world").nice


def test_the_realtime_world_runs_at_a_higher_priority_when_permitted(tmp_path) -> None:
    want = WORLD_NICE_REALTIME if can_raise_priority(WORLD_NICE_REALTIME) else 0
    assert WORLD_NICE_REALTIME < 0
    assert _world_nice(tmp_path / "rt", "realtime") == want
    assert _world_nice(tmp_path / "ls", "lockstep") == 0
    assert _world_nice(tmp_path / "x", "realtime", "--world-nice", "5") == 5


@pytest.mark.skipif(os.geteuid() != 0, reason="raising a priority needs root here")
def test_root_may_raise_the_worlds_priority(tmp_path) -> None:
    assert can_raise_priority(-10)
    assert _world_nice(tmp_path, "lockstep", "--world-nice", "-5") == -5


def _fifo(tmp_path, *extra: str) -> dict[str, int]:
    sc = load("paper_2lm")
    args = build_parser("launch").parse_args(["--out", str(tmp_path), *extra])
    launcher = Launcher(args, sc, tmp_path)
    launcher.plan()
    return {c.name: c.fifo for c in launcher.children}


def test_sched_fifo_puts_the_world_above_the_robots_and_leaves_the_rest_normal(tmp_path) -> None:
    assert set(_fifo(tmp_path / "a").values()) == {0}  # off by default
    got = _fifo(tmp_path / "b", "--sched-fifo")
    if not can_use_fifo(FIFO_WORLD):
        assert set(got.values()) == {0}  # said and dropped
        return
    assert got["world"] == FIFO_WORLD > FIFO_ROBOT
    assert got["leader1"] == got["follower2"] == got["follower4"] == FIFO_ROBOT
    assert got["router"] == got["recorder"] == 0


@pytest.mark.skipif(os.geteuid() != 0 or not hasattr(os, "sched_setscheduler"), reason="SCHED_FIFO needs root here")
def test_a_child_started_with_fifo_runs_in_the_real_time_class(tmp_path) -> None:
    import sys

    from deploy.children import Child

    c = Child("world", [sys.executable, "-c", "import os; print(os.sched_getscheduler(0) == os.SCHED_FIFO, "
                                              "os.sched_getparam(0).sched_priority)"],
              tmp_path / "w.log", fifo=FIFO_WORLD)
    c.start(tmp_path)
    c.proc.wait(30)
    c.poll()
    assert (tmp_path / "w.log").read_text().split() == ["True", str(FIFO_WORLD)]
