"""The world's priority: higher with the realtime clock (when permitted), as given otherwise."""

from __future__ import annotations

import os
from dataclasses import replace

import pytest

from deploy.launch import Launcher
from deploy.priorities import WORLD_NICE_REALTIME, can_raise_priority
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
