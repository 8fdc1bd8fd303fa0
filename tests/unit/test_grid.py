"""The sweep's grid core: keys, values, points, seeds and summaries (no runs, no processes)."""

from __future__ import annotations

import math

import pytest

from deploy.grid import (apply_point, check_axes, flatten_metrics, parse_grid_file, parse_set, points, run_seed,
                         scenario_keys, summarise)
from protocol.scenario import ScenarioError, load


def test_set_parses_values_as_toml_and_splits_only_top_level_commas():
    a = parse_set("world.process_std=[0.001,0.002,0.003],0.004")
    assert a.key == "world.process_std" and a.values == ([0.001, 0.002, 0.003], 0.004)
    assert parse_set("failsafe.orphan_policy=hold,heal").values == ("hold", "heal")
    assert parse_set("control.k1=0.5, 1").values == (0.5, 1)
    lay = parse_set("landmarks=[{id=1,x_m=2.0,y_m=0.0}],[{id=1,x_m=0.0,y_m=3.0},{id=2,x_m=3.0,y_m=3.0}]")
    assert [len(v) for v in lay.values] == [1, 2]


def test_unknown_key_is_named_with_a_suggestion_and_the_valid_keys():
    with pytest.raises(ScenarioError) as e:
        parse_set("sensing.bearing_sd=0.01,0.02")
    msg = str(e.value)
    assert "'sensing.bearing_sd'" in msg and "did you mean sensors.bearing_std_rad" in msg
    assert "valid keys:" in msg and "control.k1" in msg and "robots.n" in msg and "\n" not in msg


def test_bad_values_and_forms_are_refused_naming_the_key():
    base = load("paper_2lm")
    with pytest.raises(ScenarioError, match=r"control\.k1=abc: control\.k1: expected a number"):
        apply_point(base, {"control.k1": "abc"})
    with pytest.raises(ScenarioError, match=r"control\.k1 = -1\.0 outside its range"):
        apply_point(base, {"control.k1": -1})
    with pytest.raises(ScenarioError, match="expected KEY=VALUE"):
        parse_set("control.k1")
    with pytest.raises(ScenarioError, match="empty value"):
        parse_set("control.k1=0.5,")
    with pytest.raises(ScenarioError, match="cannot be swept"):
        parse_set("seed=1,2")
    with pytest.raises(ScenarioError, match="landmarks.count = 3: must be an integer in 0..2"):
        apply_point(base, {"landmarks.count": 3})
    with pytest.raises(ScenarioError, match="swept twice"):
        check_axes([parse_set("control.k1=1"), parse_set("control.k1=2")])
    with pytest.raises(ScenarioError, match="robots.formation needs robots.n"):
        check_axes([parse_set("robots.formation=vee")])


def test_points_apply_real_broadcast_and_derived_keys():
    base = load("paper_2lm")
    axes = [parse_set("control.k1=0.5,1.0"), parse_set("world.process_std=0.001"), parse_set("landmarks.count=0,1"),
            parse_set("robots.n=3,5"), parse_set("robots.formation=vee")]
    grid = points(axes)
    assert len(grid) == 8 and grid[0]["control.k1"] == 0.5 and grid[-1]["control.k1"] == 1.0  # first axis slowest
    sc = apply_point(base, grid[-1])
    assert sc.control.k1 == 1.0 and sc.world.process_std == (0.001, 0.001, 0.001)
    assert len(sc.landmarks) == 1 and len(sc.robots) == 5
    assert {r.leader_id for r in sc.followers} == {1, 2, 3}  # vee: R2, R3 follow R1, R4 R2, R5 R3
    assert apply_point(base, {}) == base


def test_grid_file_axes_nested_tables_and_options():
    axes, opts = parse_grid_file('runs = 4\nseeds = "independent"\n[grid]\n"sensors.bearing_std_rad" = [0.02, 0.05]\n'
                                 'control = { k1 = [0.5, 0.85, 1.2] }\n', "g.toml")
    assert [(a.key, len(a.values)) for a in axes] == [("sensors.bearing_std_rad", 2), ("control.k1", 3)]
    assert opts == {"runs": 4, "seeds": "independent"}
    with pytest.raises(ScenarioError, match="g.toml: unknown key runz"):
        parse_grid_file("runz = 3\n", "g.toml")
    with pytest.raises(ScenarioError, match="g.toml: grid.control.k1 must be a non-empty list"):
        parse_grid_file("[grid.control]\nk1 = 0.5\n", "g.toml")
    with pytest.raises(ScenarioError, match="unknown scenario key 'control.k3'"):
        parse_grid_file("[grid.control]\nk3 = [0.5]\n", "g.toml")


def test_seeds_come_from_the_run_identity_only():
    p, q = {"control.k1": 0.5}, {"control.k1": 1.0}
    assert [run_seed(7, p, i) for i in range(3)] == [7, 8, 9] == [run_seed(7, q, i) for i in range(3)]
    ind = [run_seed(7, p, i, "independent") for i in range(3)]
    assert ind == [run_seed(7, dict(p), i, "independent") for i in range(3)]  # same identity, same seed
    assert len(set(ind) | {run_seed(7, q, i, "independent") for i in range(3)}) == 6
    assert all(0 <= s < 2**63 for s in ind) and run_seed(8, p, 0, "independent") != ind[0]
    with pytest.raises(ScenarioError, match="--seeds must be one of common, independent"):
        run_seed(7, p, 0, "random")


def test_flatten_and_summarise():
    m = {"scenario": "x", "seed": 3, "leader": {"rmse_xy_m": 0.5}, "formation": {"settle_s_max": "inf",
         "followers": {"2": {"rmse_rho_m": 1.0}}}}
    assert flatten_metrics(m) == {"leader.rmse_xy_m": 0.5, "formation.settle_s_max": math.inf}
    s = summarise([{"a": 1.0}, {"a": 2.0}, {"a": 6.0}])["a"]
    assert s == {"n": 3, "mean": 3.0, "median": 2.0, "sd": pytest.approx(2.6457513), "min": 1.0, "max": 6.0}
    assert math.isnan(summarise([{"a": 1.0}])["a"]["sd"])


def test_every_listed_key_applies_to_the_paper_scenario():
    base = load("paper_2lm")
    for k in scenario_keys():
        assert k != "seed"
        if k.startswith(("landmarks.", "robots.")):
            continue
        node = apply_point(base, {})
        for part in k.split("."):
            node = getattr(node, part)  # the key names a real field
