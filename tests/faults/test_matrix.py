"""The fault matrix, one test per row and clock: the launcher with the row's fault plan (real
processes, real Zenoh on 127.0.0.1, seeded scenario), judged by deploy.faults.judge: exit code,
minimum true separation >= rho_min, safe within the failsafe timeout plus one step, recovery
within recover_s of the fault's end, the WARNING that names the fault in the right log, and
the row's own requirement (hang detected, wrong key named within 1 s, restarted follower's speed,
lockstep speed with a dead robot). A requirement the row cannot meet passes only with its
documented reason (deploy.faults.REASONS; figures in docs/faults.md).

A representative subset runs by default (about 15-20 s each); the rest is marked slow:
``pytest -m slow tests/faults``. Link-fault rows are skipped while the processes do not apply
link faults (deploy.faults.links_wired)."""

from __future__ import annotations

from pathlib import Path

import pytest

from deploy import faults as F
from deploy.logread import fault_events, load_log

DURATION_S = 12.0
AT_S = 4.0

# One row per kind of failsafe: a middle follower killed (its follower holds; the lockstep speed
# against the reference), a robot hung in realtime (the world's command timeout), a wrong key
# (named within 1 s, back within 5 cm), the recorder killed (the log recovered), a middle
# follower hung in lockstep (the way back: catch-up gain, the world's applied inputs) and a
# 3 s partition of robots 3 and 4 (the leader's command history across the gap).
DEFAULT = {("robot3-kill", "lockstep"), ("robot4-stop", "realtime"), ("leader-misconfigure", "lockstep"),
           ("robot3-stop", "lockstep"), ("partition-34", "lockstep"),
           ("recorder-kill", "lockstep")}

CASES = []
for _row in F.rows():
    if _row.is_reference:
        continue
    for _clock in ("lockstep", "realtime"):
        marks = [] if (_row.name, _clock) in DEFAULT else [pytest.mark.slow]
        CASES.append(pytest.param(_row, _clock, id=f"{_row.name}-{_clock}", marks=marks))


def _needs_reference(row: F.Row, clock: str) -> bool:
    return (clock == "lockstep" and row.action in ("kill", "term") and not row.heal
            and row.target in ("leader", "robot:3", "robot:4"))


@pytest.fixture(scope="session")
def reference(tmp_path_factory):
    """The fault-free reference run's speed per clock, run once when a row needs it."""
    cache: dict[str, float | None] = {}

    def get(clock: str) -> float | None:
        if clock not in cache:
            res = F.run_row(F.rows()[0], clock, tmp_path_factory.mktemp(f"reference-{clock}"), DURATION_S, AT_S)
            assert res.rc == 0, (res.out / "launch.log").read_text()[-3000:]
            cache[clock] = res.speed
        return cache[clock]

    return get


def test_the_matrix_has_every_target_and_action():
    from protocol.faultspec import TARGET_ACTIONS

    names = {r.name for r in F.rows()}
    for short, target in F.TARGETS.items():
        kind = "robot" if short in ("leader", "robot3", "robot4") else target
        for action in TARGET_ACTIONS[kind]:
            assert f"{short}-{action}" in names
    assert {"reference", "leader-kill-heal", "partition-34"} <= names
    assert all(f"link-{a}-robot3" in names for a in F.LINK_ACTIONS)


@pytest.mark.timeout(400)
@pytest.mark.parametrize("row, clock", CASES)
def test_row(row: F.Row, clock: str, tmp_path: Path, reference) -> None:
    if row.is_link and not F.links_wired():
        pytest.skip("link faults are not applied by the processes yet (no with_link_faults in agents/, world/)")
    res = F.run_row(row, clock, tmp_path / row.name, DURATION_S, AT_S)
    ref = reference(clock) if _needs_reference(row, clock) else None
    reqs = F.judge(res, ref)
    tail = (res.out / "launch.log").read_text(errors="replace")[-2500:]
    failed = [q for q in reqs if q.passed is False]
    assert not failed, f"{[q.to_dict() for q in failed]}\n{tail}"
    judged = {q.name for q in reqs if q.passed is True}
    assert {"exit_code", "min_separation", "warning"} <= judged, reqs
    per = res.faults
    assert per and per[0]["action"] == row.action
    if per[0].get("affected") and per[0].get("safe_limit_s") is not None:
        assert "safe" in {q.name for q in reqs}
    # a readable log: it opens (finished, or recovered by the launcher) and holds the fault event
    logd = load_log(res.out / "bus.mcap")
    assert logd.complete, logd.error
    if row.target == "recorder" and row.action in ("kill", "term"):
        # the recorder is gone when its own fault is published: the launcher's list has it
        events = res.executed.get("executed", [])
    else:
        events = fault_events(logd)
    assert any(e["action"] == row.action and e["phase"] == "start" for e in events)
