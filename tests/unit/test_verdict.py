"""The verdict (deploy/verdict.py) on synthetic series: it passes a run that does what [expect]
asks, and each check fails on the run that breaks it; plus the shipped paper scenario, in process."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from deploy.verdict import Check, Series, Verdict, evaluate, recovery_times, relative_range_bearing
from protocol import scenario as S

DT = 0.1
T = np.arange(100) * DT  # 10 s


def _scenario(**expect):
    return S.from_dict({
        "name": "synthetic",
        "clock": {"dt_s": DT, "duration_s": 10.0},
        "robots": [
            {"id": 1, "role": "leader", "initial": {"x_m": 0.0, "y_m": 0.0, "theta_rad": 0.0}},
            {"id": 2, "role": "follower", "leader_id": 1, "rho_des_m": 0.5, "phi_des_rad": 0.0,
             "initial": {"x_m": -0.8, "y_m": 0.0, "theta_rad": 0.0}},
        ],
        "expect": expect,
    })


def _series(rho_err=None, heading=0.0, v2=0.4, missed=0, t=T):
    """Leader along x at 0.4 m/s; the follower behind it on the same line at rho_des + rho_err(t),
    facing +x (phi = 0) or turned by `heading` (phi = -heading)."""
    e = 0.3 * np.exp(-t) if rho_err is None else rho_err
    poses = np.zeros((len(t), 2, 3))
    poses[:, 0, 0] = 0.4 * t
    poses[:, 1, 0] = 0.4 * t - (0.5 + e)
    poses[:, 1, 2] = heading
    cmds = np.zeros((len(t), 2, 2))
    cmds[:, 0, 0] = 0.4
    cmds[:, 1, 0] = v2
    return Series(t, (1, 2), poses, cmds, missed)


def _check(v: Verdict, name: str) -> Check:
    return next(c for c in v.checks if c.name == name)


def test_a_run_that_does_what_expect_asks_passes():
    v = evaluate(_series(), _scenario())
    assert v.passed and v.failed == []
    assert [c.name for c in v.checks] == ["settle_rho", "min_separation", "never_backwards", "robots_lost"]
    s = _check(v, "settle_rho")
    assert s.value == pytest.approx(0.3 * math.exp(-5.0)) and s.limit == 0.05
    assert "all within since 1.80 s" in s.detail  # 0.3 e^-t <= 0.05 from t = ln 6 = 1.79 s
    assert _check(v, "min_separation").value == pytest.approx(0.5 + 0.3 * math.exp(-T[-1]))
    assert _check(v, "min_separation").limit == 0.15  # control.rho_min_m by default
    assert _check(v, "never_backwards").limit == 0.0
    text = v.format()
    assert text.splitlines()[0] == "verdict: PASS" and len(text.splitlines()) == 5
    assert "PASS settle_rho" in text


@pytest.mark.parametrize("series,expect,name,value", [
    (dict(rho_err=np.full(100, 0.1)), {}, "settle_rho", 0.1),
    (dict(), {"settle_tol_m": 1e-6}, "settle_rho", 0.3 * math.exp(-5.0)),
    (dict(heading=0.3), {"settle_phi_tol_rad": 0.1}, "settle_phi", 0.3),
    (dict(), {"rho_min_m": 0.6}, "min_separation", 0.5 + 0.3 * math.exp(-9.9)),
    (dict(v2=-0.01), {}, "never_backwards", -0.01),
    (dict(), {"v_min_mps": 0.5}, "never_backwards", 0.4),
    (dict(missed=2), {}, "robots_lost", 2),
], ids=["rho_off", "tight_tol", "phi_off", "too_close", "backwards", "too_slow", "missed_deadlines"])
def test_each_check_fails_on_the_run_that_breaks_it(series, expect, name, value):
    v = evaluate(_series(**series), _scenario(**expect))
    assert not v.passed and v.failed == [name]
    c = _check(v, name)
    assert not c.passed and c.value == pytest.approx(value)
    assert f"verdict: FAIL ({name})" in v.format() and f"FAIL {name}" in v.format()


def test_rounding_below_v_min_is_not_backwards():
    assert evaluate(_series(v2=-1e-12), _scenario()).passed


def test_missing_commands_are_lost_robots_unless_planned():
    s = _series()
    s.commands[40:43, 1] = np.nan  # R2 silent for three steps
    v = evaluate(s, _scenario())
    c = _check(v, "robots_lost")
    assert v.failed == ["robots_lost"] and c.value == 3 and "R2 3" in c.detail
    v = evaluate(s, _scenario(), planned_losses={2})
    assert v.passed and "planned losses [2]" in _check(v, "robots_lost").detail
    assert _check(v, "settle_rho").judged is False  # the planned loss is not judged on settling


def test_skipped_steps_shorter_than_the_command_timeout_are_not_a_loss():
    """A realtime robot takes the newest step and skips older ones: a run of missing commands no
    longer than failsafe.command_timeout_s (the world's rule for stopping a robot) is not a loss."""
    sc = _scenario()
    n_to = round(sc.failsafe.command_timeout_s / DT)
    s = _series()
    s.commands[40:40 + n_to, 1] = np.nan
    s.commands[60, 1] = np.nan
    assert evaluate(s, sc).passed
    s.commands[70:71 + n_to, 1] = np.nan  # one step longer: lost
    c = _check(evaluate(s, sc), "robots_lost")
    assert not c.passed and c.value == n_to + 1


def test_unknown_world_counters_are_said_not_guessed():
    s = Series(T, (1, 2), _series().poses, _series().commands, None)
    c = _check(evaluate(s, _scenario()), "robots_lost")
    assert c.passed and "unknown" in c.detail


def test_a_run_that_ends_before_settle_s_is_not_judged_on_settling():
    t = T[:30]
    v = evaluate(_series(rho_err=np.full(30, 0.2), t=t), _scenario())
    c = _check(v, "settle_rho")
    assert v.passed and not c.judged and "before settle_s = 5.0 s" in c.detail
    assert "SKIP settle_rho" in v.format()
    # a samples without truth after settle_s counts as outside the tolerance
    s = _series()
    s.poses[80, 1] = np.nan
    c = _check(evaluate(s, _scenario()), "settle_rho")
    assert not c.passed and "1 samples without truth" in c.detail


def test_recovery_times_per_fault_span():
    t = np.arange(200) * 0.1
    err = np.zeros((200, 2))
    err[30:50, 0] = 0.3                                      # fault 3-5 s, follower 0 off until 6.0 s
    err[50:60, 0] = 0.1
    err[120:140, 1] = 0.2                                    # fault 12-14 s, still off to 16.5 s
    err[140:165, 1] = 0.2
    got = recovery_times(t, err, [(12.0, 14.0), (3.0, 5.0)], tol=0.05)
    assert got == [pytest.approx(2.5), pytest.approx(1.0)]  # in the order given
    assert recovery_times(t, err, [(3.0, 19.95)], tol=0.05) == [None]  # ends in the fault, no time left
    err[190:, 1] = 1.0
    assert recovery_times(t, err, [(12.0, 14.0)], tol=0.05) == [None]  # out again at the end: never
    assert recovery_times(t, err[:, 0], [(3.0, 5.0)], tol=0.05) == [pytest.approx(1.0)]
    with pytest.raises(ValueError, match="ends before it starts"):
        recovery_times(t, err, [(5.0, 3.0)], tol=0.05)


def test_the_verdict_judges_recovery_when_fault_spans_are_given():
    e = 0.3 * np.exp(-T)
    e[60:70] = 0.2                      # a fault from 6 to 7 s pushes R2 back by 20 cm
    e[70:] = 0.2 * np.exp(-(T[70:] - 7.0) * 2)  # back within 5 cm ln(4)/2 = 0.69 s later
    s = _series(rho_err=e)
    v = evaluate(s, _scenario(settle_s=9.5), fault_spans=[(6.0, 7.0)])
    c = _check(v, "recovery")
    assert v.passed and c.value == pytest.approx(0.7) and c.limit == 5.0 and "fault 6-7 s: 0.70 s" in c.detail
    v = evaluate(s, _scenario(settle_s=9.5, recover_s=0.5), fault_spans=[(6.0, 7.0)])
    assert v.failed == ["recovery"]
    assert "recovery" not in [c.name for c in evaluate(s, _scenario(settle_s=9.5)).checks]


def test_relative_range_bearing_is_the_worlds():
    from world.sensing import relative_observation

    rng = np.random.default_rng(7)
    f = rng.uniform(-3, 3, size=(200, 3))
    l = rng.uniform(-3, 3, size=(200, 3))
    rho, phi = relative_range_bearing(f, l)
    ref = np.array([relative_observation(a, b) for a, b in zip(f, l)])
    np.testing.assert_allclose(rho, ref[:, 0], rtol=1e-12)
    np.testing.assert_allclose(phi, ref[:, 1], atol=1e-12)


def test_to_dict_is_json_and_reads_back():
    v = evaluate(_series(v2=-0.01), _scenario(settle_phi_tol_rad=0.5))
    d = json.loads(json.dumps(v.to_dict()))
    assert d["passed"] is False and d["failed"] == ["never_backwards"]
    w = Verdict.from_dict(d)
    assert w.format() == v.format() and w.failed == v.failed


def test_expect_table_defaults_and_unknown_keys():
    assert S.load("paper_2lm").expect == S.ExpectSpec()
    with pytest.raises(S.ScenarioError, match=r"unknown key expect\.settle_time"):
        _scenario(settle_time=3.0)
    with pytest.raises(S.ScenarioError, match=r"expect\.settle_tol_m = 0\.0 outside its range: > 0"):
        _scenario(settle_tol_m=0.0)


@pytest.mark.parametrize("name", S.shipped())
def test_every_shipped_scenario_passes_its_verdict_in_process(name):
    from deploy.sim import run_in_process

    sc = S.load(name)
    v = evaluate(Series.from_run(run_in_process(sc)), sc)
    assert v.passed, v.format()
    if sc.followers:
        assert _check(v, "settle_rho").judged and _check(v, "min_separation").judged


def test_a_log_cut_by_its_recorder_is_judged_up_to_its_end():
    """The recorder killed at 6 s: the series has no truth after it. With log_cut the verdict
    judges settling up to the log's end and calls recovery not measurable; without it the
    missing steps fail settling (a step without truth cannot be called settled)."""
    s = _series()
    s.poses[61:] = np.nan
    s.commands[61:] = np.nan
    sc = _scenario()
    spans = [(6.0, 6.0)]
    cut = evaluate(s, sc, fault_spans=spans, log_cut=True)
    assert cut.passed, cut.format()
    assert "the log ends at 6.00 s" in _check(cut, "settle_rho").detail
    rec = _check(cut, "recovery")
    assert not rec.judged and "not measurable" in rec.detail
    whole = evaluate(s, sc, fault_spans=spans)
    assert not whole.passed and "recovery" in whole.failed
