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
    with pytest.raises(S.ScenarioError, match="clock.duration_s = 0.004 outside its range"):
        sc.with_overrides(duration_s=0.004)  # valid as a number, but less than one step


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


# ---- ranges: every refusal names the key, the value and the allowed range (docs/scenario.md) ----


def _set(d, path, value):
    """d with the value at dotted `path` replaced (list indices as numbers: robots.1.rho_des_m)."""
    *head, last = path.split(".")
    cur = d
    for part in head:
        cur = cur[int(part)] if isinstance(cur, list) else cur[part]
    if isinstance(cur, list):
        cur[int(last)] = value
    else:
        cur[last] = value
    return d


_SEG = {"t_start_s": 0.0, "t_end_s": 9.0, "v_mps": 0.4, "w_radps": 0.0}
BAD = [
    # (dotted key, bad value, substring of the message)
    ("seed", -1, "seed = -1 outside its range: 0 .. 2**64 - 1"),
    ("name", " ", "name = ' ' outside its range"),
    ("clock.duration_s", 0.004, "clock.duration_s = 0.004 outside its range: >= clock.dt_s = 0.01"),
    ("clock.deadline_s", 0.0, "clock.deadline_s = 0.0 outside its range: > 0"),
    ("clock.deadline_s", -0.5, "clock.deadline_s = -0.5 outside its range: > 0"),
    ("world.process_std", [0.0, -1e-3, 0.0], "world.process_std[1] = -0.001 outside its range: >= 0"),
    ("sensors.bearing_std_rad", -0.05, "sensors.bearing_std_rad = -0.05 outside its range: >= 0"),
    ("sensors.phi_std_rad", -0.02, "sensors.phi_std_rad = -0.02 outside its range: >= 0"),
    ("sensors.alpha_std_rad", -0.02, "sensors.alpha_std_rad = -0.02 outside its range: >= 0"),
    ("sensors.fov_rad", 0.0, "sensors.fov_rad = 0.0 outside its range: (0, 2 pi]"),
    ("sensors.fov_rad", 7.0, "sensors.fov_rad = 7.0 outside its range: (0, 2 pi]"),
    ("sensors.range_m", -1.0, "sensors.range_m = -1.0 outside its range: > 0"),
    ("landmarks.0.id", 256, "landmarks.id = 256 outside its range: 0 .. 255"),
    ("leader.profile.1.t_end_s", 8.0, "leader.profile[1].t_end_s = 8.0 outside its range: > its t_start_s = 9.0"),
    ("leader.profile.1", dict(_SEG, t_start_s=8.0, t_end_s=12.0),
     "leader.profile[1].t_start_s = 8.0 outside its range: >= the previous segment's t_end_s = 9.0"),
    ("leader.profile.0.t_start_s", -1.0, "leader.profile[0].t_start_s = -1.0 outside its range: >= 0"),
    ("leader.mode", "waypoints", "leader.waypoints = [] outside its range: at least one waypoint"),
    ("leader.waypoint_speed_mps", 0.0, "leader.waypoint_speed_mps = 0.0 outside its range: > 0"),
    ("leader.waypoint_radius_m", -0.2, "leader.waypoint_radius_m = -0.2 outside its range: > 0"),
    ("leader.waypoint_gain", -1.5, "leader.waypoint_gain = -1.5 outside its range: > 0"),
    ("leader.waypoint_slow_sigma_m", 0.0, "leader.waypoint_slow_sigma_m = 0.0 outside its range: > 0"),
    ("leader.waypoint_min_speed_ratio", 1.5, "leader.waypoint_min_speed_ratio = 1.5 outside its range: (0, 1]"),
    ("leader.waypoint_min_speed_ratio", 0.0, "leader.waypoint_min_speed_ratio = 0.0 outside its range: (0, 1]"),
    ("robots", [], "robots = [] outside its range: at least one robot"),
    ("robots.1.phi_des_rad", 1.5707963267948966, "robots[id=2].phi_des_rad = 1.5707963267948966 outside its range"),
    ("robots.1.rho0_guess_m", 0.0, "robots[id=2].rho0_guess_m = 0.0 outside its range: > 0"),
    ("robots.1.rho_des_m", -0.45, "robots[id=2].rho_des_m must be > 0"),
    ("pf.process_std", [0.05, 0.05, -0.05], "pf.process_std[2] = -0.05 outside its range: >= 0"),
    ("pf.bearing_std_rad", 0.0, "pf.bearing_std_rad = 0.0 outside its range: > 0"),
    ("pf.init_std", [-0.1, 0.1, 0.05], "pf.init_std[0] = -0.1 outside its range: >= 0"),
    ("pf.n_particles", 0, "pf.n_particles must be >= 1"),
    ("pf.resample_ess_ratio", 1.5, "pf.resample_ess_ratio must be in (0, 1]"),
    ("ukf.q", [1e-6, -1e-5, 1e-6], "ukf.q[1] = -1e-05 outside its range: >= 0"),
    ("ukf.r", [3e-2, 0.0], "ukf.r[1] = 0.0 outside its range: > 0"),
    ("ukf.p0", [-1e-3, 1.13, 1.13], "ukf.p0[0] = -0.001 outside its range: > 0"),
    ("ukf.alpha", 0.0, "ukf.alpha = 0.0 outside its range: (0, 1]"),
    ("ukf.beta", -2.0, "ukf.beta = -2.0 outside its range: >= 0"),
    ("ukf.kappa", -3.0, "ukf.kappa = -3.0 outside its range: > -3"),
    ("control.k1", -0.85, "control.k1 = -0.85 outside its range: > 0"),
    ("control.k2", 0.0, "control.k2 = 0.0 outside its range: > 0"),
    ("control.v_max_mps", 0.0, "control.v_max_mps = 0.0 outside its range: > 0"),
    ("control.w_max_radps", -3.0, "control.w_max_radps = -3.0 outside its range: > 0"),
    ("control.cos_phi_min", 1.0, "control.cos_phi_min = 1.0 outside its range: (0, 1)"),
    ("control.rho_min_m", -0.15, "control.rho_min_m = -0.15 outside its range: >= 0"),
    ("bus.key_file", "", "bus.key_file = '' outside its range"),
    ("bus.swarm", "a/b", "bus.swarm must be a non-empty key chunk"),
    ("expect.settle_s", -1.0, "expect.settle_s = -1.0 outside its range: >= 0"),
    ("expect.settle_tol_m", 0.0, "expect.settle_tol_m = 0.0 outside its range: > 0"),
    ("expect.settle_phi_tol_rad", 4.0, "expect.settle_phi_tol_rad = 4.0 outside its range: (0, pi]"),
    ("expect.rho_min_m", -0.1, "expect.rho_min_m = -0.1 outside its range: >= 0"),
    ("expect.recover_s", 0.0, "expect.recover_s = 0.0 outside its range: > 0"),
    ("expect.recover_tol_m", -0.05, "expect.recover_tol_m = -0.05 outside its range: > 0"),
]


@pytest.mark.parametrize("path,value,message", BAD, ids=[f"{p}={v!r}"[:60] for p, v, _ in BAD])
def test_values_outside_their_range_are_refused_with_key_value_and_range(path, value, message):
    d = _set(S.to_dict(S.load("paper_2lm")), path, value)
    with pytest.raises(S.ScenarioError) as e:
        S.from_dict(d)
    assert message in str(e.value)
    assert "\n" not in str(e.value)  # one line


@pytest.mark.parametrize("literal", ["nan", "inf", "-inf"])
@pytest.mark.parametrize("key", ["bearing_std_rad = 0.05", "k1 = 0.85", "x_m = 5.0"])
def test_nan_and_inf_are_refused_in_toml(key, literal):
    name = key.split(" = ")[0]
    text = _text().replace(key, f"{name} = {literal}", 1)
    assert text != _text()
    with pytest.raises(S.ScenarioError, match=rf"{name}: must be finite"):
        S.loads(text)


def test_a_run_of_zero_steps_and_no_robots_are_refused_in_toml():
    with pytest.raises(S.ScenarioError, match=r"clock\.duration_s = 0\.001 outside its range"):
        S.loads(_text().replace("duration_s = 16.0", "duration_s = 0.001"))
    with pytest.raises(S.ScenarioError, match=r"robots = \[\] outside its range"):
        S.loads('name = "empty"\n')


def test_a_scenario_on_the_edges_of_the_ranges_loads():
    d = S.to_dict(S.load("paper_2lm"))
    for path, value in [("sensors.bearing_std_rad", 0.0), ("world.process_std", [0.0, 0.0, 0.0]),
                        ("sensors.fov_rad", 2 * math.pi), ("control.rho_min_m", 0.0), ("clock.duration_s", 0.01),
                        ("pf.resample_ess_ratio", 1.0), ("ukf.alpha", 1.0), ("seed", 0)]:
        _set(d, path, value)
    sc = S.from_dict(d)
    assert sc.n_steps == 1
