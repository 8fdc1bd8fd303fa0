"""The typed scenario: shipped files load, bad input is named, the wire form round-trips."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol import scenario as S


@pytest.mark.parametrize("name", S.shipped())
def test_shipped_scenarios_load_and_round_trip(name):
    sc = S.load(name)
    assert sc.name == name
    assert S.from_msgpack(S.to_msgpack(sc)) == sc
    assert S.from_dict(S.to_dict(sc)) == sc


def test_shipped_set_covers_the_paper():
    names = set(S.shipped())
    assert {"paper_0lm", "paper_1lm", "paper_2lm", "accuracy_2lm", "table_2lm"} <= names
    for k in (0, 1, 2):
        assert len(S.load(f"paper_{k}lm").landmarks) == k


def test_paper_values():
    sc = S.load("paper_2lm")
    assert sc.clock.dt_s == 0.01 and sc.pf.n_particles == 500
    assert sc.pf.process_std == (0.05, 0.05, 0.05) and sc.pf.bearing_std_rad == 0.05
    assert (sc.control.k1, sc.control.k2) == (0.85, 0.15)
    chain = {r.id: r.leader_id for r in sc.followers}
    assert chain == {2: 1, 3: 2, 4: 3}
    assert [r.rho_des_m for r in sc.followers] == [0.45, 0.45, 0.75]
    assert sc.leader_input(10.0) == (0.4, -math.pi / 5) and sc.leader_input(13.0) == (0.4, math.pi / 5)
    assert sc.leader_input(5.0) == (0.4, 0.0)


def test_run_overrides_apply_and_bad_values_are_named():
    sc = S.load("paper_2lm")
    assert sc.with_overrides() == sc
    o = sc.with_overrides(duration_s=2.5, clock="realtime", seed=7, deadline_s=0.1)
    assert (o.clock.duration_s, o.clock.mode, o.seed, o.clock.deadline_s) == (2.5, "realtime", 7, 0.1)
    assert o.replace(clock=sc.clock, seed=sc.seed) == sc
    for kw, opt in [({"duration_s": 0.0}, "--duration"), ({"duration_s": math.inf}, "--duration"),
                    ({"duration_s": math.nan}, "--duration"), ({"deadline_s": -1.0}, "--deadline"),
                    ({"clock": "fast"}, "--clock"), ({"seed": -1}, "--seed")]:
        with pytest.raises(S.ScenarioError, match=f"^{opt} must be") as e:
            sc.with_overrides(**kw)
        assert "\n" not in str(e.value)


def test_robot_ids_are_the_protocol_range():
    from protocol.keys import MAX_ROBOT_ID

    d = S.to_dict(S.load("paper_2lm"))
    d["robots"][-1]["id"] = MAX_ROBOT_ID  # the last follower: nobody follows it
    assert S.from_dict(d).robots[-1].id == MAX_ROBOT_ID
    d["robots"][-1]["id"] = MAX_ROBOT_ID + 1
    with pytest.raises(S.ScenarioError, match=f"range 1..{MAX_ROBOT_ID}"):
        S.from_dict(d)


def test_accuracy_scenario_has_matched_noise():
    sc = S.load("accuracy_2lm")
    assert sc.world.process_std == sc.pf.process_std == (0.005, 0.005, 0.005)
    assert [r.role for r in sc.robots] == ["leader"]


def _text():
    return S.shipped_path("paper_2lm").read_text()


def test_unknown_key_is_named():
    with pytest.raises(S.ScenarioError, match=r"unknown key control\.k3"):
        S.loads(_text().replace("k2 = 0.15", "k2 = 0.15\nk3 = 1.0"))
    with pytest.raises(S.ScenarioError, match=r"unknown key colour"):
        S.loads('colour = "red"\n' + _text())


def test_wrong_type_and_missing_key_are_named():
    with pytest.raises(S.ScenarioError, match=r"pf\.n_particles: expected an integer"):
        S.loads(_text().replace("n_particles = 500", 'n_particles = "many"'))
    with pytest.raises(S.ScenarioError, match=r"missing required key name"):
        S.from_dict({"seed": 1})
    with pytest.raises(S.ScenarioError, match=r"clock\.mode: must be one of"):
        S.loads(_text().replace('mode = "lockstep"', 'mode = "fast"'))


def test_semantic_errors_are_named():
    with pytest.raises(S.ScenarioError, match=r"leader_id = 9"):
        S.loads(_text().replace("leader_id = 3", "leader_id = 9"))
    with pytest.raises(S.ScenarioError, match="not valid TOML"):
        S.loads("name = ")
    with pytest.raises(S.ScenarioError, match="scenario file not found"):
        S.load("/nonexistent/file.toml")
    with pytest.raises(S.ScenarioError, match="not valid msgpack"):
        S.from_msgpack(b"\xc1\xc1")
    with pytest.raises(S.ScenarioError, match="must be finite"):
        S.from_dict({"name": "x", "clock": {"dt_s": float("nan")}})


def test_seed_streams_are_independent_and_reproducible():
    sc = S.load("paper_2lm")
    a = sc.rng("world.sensor").normal(size=4)
    assert np.array_equal(a, sc.rng("world.sensor").normal(size=4))
    assert not np.array_equal(a, sc.rng("world.process").normal(size=4))
    assert not np.array_equal(sc.rng("agent", 2).normal(size=4), sc.rng("agent", 3).normal(size=4))
    assert not np.array_equal(a, sc.replace(seed=2).rng("world.sensor").normal(size=4))
    with pytest.raises(S.ScenarioError, match="unknown random stream"):
        sc.rng("nope")
