"""world/watchdog.py: admission, lost and stopped robots, and their way back (pure rules)."""

from __future__ import annotations

import pytest

from world.watchdog import Watchdog


def _kinds(events):
    return [(e.kind, e.sysid) for e in events]


def test_admission_needs_a_token_and_a_signed_frame():
    w = Watchdog((1, 2), lost_after_misses=2, command_timeout_steps=20)
    assert _kinds(w.token(1, True, 0)) == []  # a token alone is unsigned: not enough
    assert w.unverified() == {1} and not w.moving(1)
    assert _kinds(w.verify(1, 0)) == [("admitted", 1)]
    assert w.moving(1) and w.awaited(1)
    assert _kinds(w.verify(2, 0)) == [] and _kinds(w.token(2, True, 0)) == [("admitted", 2)]  # either order
    assert _kinds(w.token(1, False, 5)) == [("gone", 1)]
    assert not w.moving(1)
    assert _kinds(w.token(1, True, 6)) == []  # a new process must verify again
    assert _kinds(w.verify(1, 6)) == [("admitted", 1)]


def test_lockstep_misses_in_a_row_declare_lost_and_a_recent_command_brings_back():
    w = Watchdog((1, 2), lost_after_misses=3, command_timeout_steps=20)
    for r in (1, 2):
        w.token(r, True, 0), w.verify(r, 0)
    assert w.deadline_missed([2], 10) == []
    w.command(2, 11, 11)  # a command in between resets the count
    assert w.deadline_missed([2], 12) == [] and w.deadline_missed([2], 13) == []
    ev = w.deadline_missed([2], 14)
    assert _kinds(ev) == [("lost", 2)] and "3 command deadlines" in ev[0].detail
    assert not w.awaited(2) and w.awaited(1)
    assert w.deadline_missed([2], 15) == []  # reported once
    assert _kinds(w.command(2, 3, 40)) == []  # an old command (a backlog) does not bring it back
    assert not w.moving(2)
    assert _kinds(w.command(2, 39, 40)) == [("back", 2)]
    assert w.moving(2)


def test_realtime_old_commands_stop_a_robot():
    w = Watchdog((1, 2), lost_after_misses=2, command_timeout_steps=20)
    for r in (1, 2):
        w.token(r, True, 0), w.verify(r, 0)
    assert w.check_age({1: 99, 2: 80}, 100) == []  # 20 steps old: still within the timeout
    ev = w.check_age({1: 99, 2: 79}, 100)
    assert _kinds(ev) == [("stopped", 2)] and "21 steps" in ev[0].detail
    assert w.check_age({1: 100, 2: 79}, 101) == []  # reported once
    assert _kinds(w.command(2, 101, 101)) == [("back", 2)]


def test_bad_parameters():
    with pytest.raises(ValueError):
        Watchdog((1,), lost_after_misses=0, command_timeout_steps=20)
