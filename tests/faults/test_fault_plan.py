"""The fault plan in the scenario: ``[[faults]]`` and ``--faults FILE`` load, validate with one
line naming the entry, round-trip through msgpack and TOML, and build the transport's LinkFaults."""

from __future__ import annotations

import pytest

from protocol import scenario as S
from protocol.transport.faulty import LINK_ACTIONS, PROCESS_ACTIONS, LinkFault, parse_link_faults

PLAN = """
seed = 11

[[faults]]
at_s = 2.0
action = "kill"
target = "robot:3"

[[faults]]
at_s = 1.0
action = "stop"
target = "robots:2-4"
duration_s = 0.5

[[faults]]
at_s = 1.5
action = "misconfigure"
target = "robots:2,4"
duration_s = 1.0

[[faults]]
at_s = 3.0
action = "drop"
duration_s = 2.0
key = "swarm/formation/*/cmd"
from = 1
to = [2, 3]
p = 0.3

[[faults]]
at_s = 4.0
action = "partition"
duration_s = 1.0
groups = [[250, 1, 2], [3, 4]]
"""


def _plan(tmp_path, text=PLAN):
    f = tmp_path / "plan.toml"
    f.write_text(text)
    return S.load("paper_2lm").with_faults(S.load_fault_plan(f), str(f))


def test_a_plan_merges_into_the_scenario_and_round_trips(tmp_path):
    sc = _plan(tmp_path)
    assert sc.seed == 11 and len(sc.faults) == 5
    kill, stop, mis, drop, part = sc.faults
    assert (kill.at_s, kill.action, kill.robot_ids(sc), kill.end_s) == (2.0, "kill", (3,), 2.0)
    assert stop.robot_ids(sc) == (2, 3, 4) and stop.end_s == 1.5
    assert mis.robot_ids(sc) == (2, 4)
    assert drop.src == (1,) and drop.dst == (2, 3) and drop.is_link and drop.target_kind() == "link"
    assert S.from_msgpack(S.to_msgpack(sc)) == sc  # what the world serves
    assert S.loads(S.to_toml(sc)) == sc  # what the launcher hands the world
    # the same entries through the transport's own parser give the same LinkFaults
    import tomllib

    assert [f.link_fault() for f in sc.faults if f.is_link] == parse_link_faults(tomllib.loads(PLAN)["faults"])


def test_every_shipped_scenario_round_trips_through_toml():
    for name in S.shipped():
        sc = S.load(name)
        assert S.loads(S.to_toml(sc)) == sc and sc.faults == ()


def test_the_actions_are_the_transports():
    assert S.PROCESS_FAULT_ACTIONS == PROCESS_ACTIONS and S.LINK_FAULT_ACTIONS == LINK_ACTIONS


def test_leader_target_and_link_fault_type():
    sc = S.load("paper_2lm").with_faults({"faults": [{"at_s": 0.5, "action": "term", "target": "leader"}]})
    assert sc.faults[0].robot_ids(sc) == (1,)
    f = S.FaultSpec(1.0, "delay", duration_s=2.0, delay_s=0.1, jitter_s=0.05, src=(1,))
    assert f.link_fault() == LinkFault("delay", 1.0, 2.0, src=frozenset({1}), delay_s=0.1, jitter_s=0.05)


@pytest.mark.parametrize("entry, message", [
    ({"at_s": 1.0, "action": "explode", "target": "robot:3"}, r"faults\[0\]\.action = 'explode' outside"),
    ({"at_s": -1.0, "action": "kill", "target": "robot:3"}, r"faults\[0\]\.at_s = -1\.0 outside its range: >= 0"),
    ({"at_s": 1.0, "action": "kill", "target": "robot:9"}, r"faults\[0\]\.target = 'robot:9' outside"),
    ({"at_s": 1.0, "action": "kill", "target": "moon"}, r"faults\[0\]\.target = 'moon' outside"),
    ({"at_s": 1.0, "action": "kill", "target": "robots:4-2"}, r"faults\[0\]\.target = 'robots:4-2': range"),
    ({"at_s": 1.0, "action": "kill", "target": "robot:3", "colour": 1}, r"unknown key faults\[0\]\.colour"),
    ({"at_s": 1.0, "action": "stop", "target": "robot:3"}, r"faults\[0\]\.duration_s = 0\.0 outside its range: > 0"),
    ({"at_s": 1.0, "action": "kill", "target": "robot:3", "duration_s": 1.0}, r"0 \(kill is instantaneous\)"),
    ({"at_s": 1.0, "action": "restart", "target": "world", "duration_s": 1.0}, r"for target world: one of"),
    ({"at_s": 1.0, "action": "kill", "target": "robot:3", "p": 0.5}, r"faults\[0\]\.p applies to link faults only"),
    ({"at_s": 1.0, "action": "drop", "duration_s": 0.0}, r"faults\[0\]: duration_s must be > 0"),
    ({"at_s": 1.0, "action": "drop", "duration_s": 1.0, "p": 2.0}, r"faults\[0\]: p must be in \[0, 1\]"),
    ({"at_s": 1.0, "action": "drop", "duration_s": 1.0, "target": "robot:2"}, r"faults\[0\]\.target = 'robot:2'"),
    ({"at_s": 1.0, "action": "partition", "duration_s": 1.0, "groups": [[1]]}, r"faults\[0\]: groups must hold"),
    ({"at_s": 1.0, "action": "drop", "duration_s": 1.0, "from": [1], "src": [2]}, r"faults\[0\]: both from and src"),
])
def test_bad_entries_are_refused_with_one_line(entry, message):
    with pytest.raises(S.ScenarioError, match=message) as e:
        S.load("paper_2lm").with_faults({"faults": [entry]}, "plan.toml")
    assert "\n" not in str(e.value) and str(e.value).startswith("plan.toml: ")


def test_a_plan_file_with_other_keys_or_bad_toml_is_refused(tmp_path):
    with pytest.raises(S.ScenarioError, match=r"unknown key clock \(a fault plan has only"):
        _plan(tmp_path, "[clock]\nmode = 'realtime'\n")
    with pytest.raises(S.ScenarioError, match="not valid TOML"):
        _plan(tmp_path, "[[faults]\n")
    with pytest.raises(S.ScenarioError, match="fault plan not found"):
        S.load_fault_plan(tmp_path / "nope.toml")


def test_a_scenario_file_may_carry_its_own_faults():
    text = S.shipped_path("paper_2lm").read_text() + '\n[[faults]]\nat_s = 1.0\naction = "clone"\ntarget = "robot:2"\n'
    sc = S.loads(text)
    assert sc.faults == (S.FaultSpec(1.0, "clone", "robot:2"),)
