"""Leader accuracy over seeded Monte Carlo: landmarks help (2 < 1 < 0), PF near the bound.

The full check (150 runs, PF within 1.10x of the trajectory-conditional bound) is in
benchmarks/bench_leader.py --accuracy and docs/leader.md; here a modest version.
"""

from __future__ import annotations

import numpy as np
import pytest

from deploy.experiments_leader import leader_accuracy_mc, table_runtime_and_errors
from protocol.scenario import load


@pytest.fixture(scope="module")
def mc_by_k():
    sc = load("accuracy_2lm")
    return {k: leader_accuracy_mc(sc, 8, k, duration_s=6.0) for k in (0, 1, 2)}


def test_rmse_ordering_two_one_zero_landmarks(mc_by_k):
    r = mc_by_k
    assert r[2]["rmse_xy_m"] < r[1]["rmse_xy_m"] < r[0]["rmse_xy_m"]
    assert r[2]["rmse_theta_rad"] < r[1]["rmse_theta_rad"] < r[0]["rmse_theta_rad"]
    assert r[2]["bound_rmse_xy_m"] < r[1]["bound_rmse_xy_m"] < r[0]["bound_rmse_xy_m"]
    for k in (0, 1, 2):  # no estimator beats the bound by much (MC tolerance, 8 runs)
        assert r[k]["rmse_xy_m"] > 0.8 * r[k]["bound_rmse_xy_m"]


def test_result_dict_shapes(mc_by_k):
    r = mc_by_k[2]
    t = len(r["t_s"])
    assert t == 600 and r["true"].shape == (8, t, 3) and r["est"].shape == (8, t, 3)
    assert r["bound_cov"].shape == (8, t, 3, 3) and r["avg_bound_cov"].shape == (t, 3, 3)
    assert r["rmse_xy_t"].shape == (t,) and r["n_eff"].shape == (8, t)
    assert list(r["seeds"]) == list(range(1, 9))
    # the averaged PCRB is the looser (lower) of the two
    assert r["avg_bound_rmse_xy_m"] <= r["bound_rmse_xy_m"] * 1.02


def test_pf_matches_ekf_and_bound_modest():
    sc = load("accuracy_2lm")
    pf = leader_accuracy_mc(sc, 10, 2)
    ekf = leader_accuracy_mc(sc, 10, 2, filter_kind="ekf")
    # Paired (same seeds, same truths): the PF is no worse than the EKF ...
    assert pf["rmse_xy_m"] < 1.04 * ekf["rmse_xy_m"]
    # ... and near the trajectory-conditional bound (10 runs: seeds 1-10 happen to be hard ones).
    assert pf["ratio_xy"] < 1.35 and pf["ratio_theta"] < 1.25


@pytest.mark.slow
def test_pf_within_bound_30_runs():
    r = leader_accuracy_mc(load("accuracy_2lm"), 30, 2)
    assert r["ratio_xy"] < 1.15
    assert r["ratio_theta"] < 1.10


def test_table_function_runs_and_eif_equals_ekf():
    tab = table_runtime_and_errors(load("table_2lm"), 2)
    res = tab["results"]
    assert set(res) == {(f, k) for f in ("pf", "eif", "ekf") for k in (1, 2)}
    for k in (1, 2):
        for key in ("gamma_max", "theta_max", "x_max", "y_max"):
            assert res[("eif", k)][key] == pytest.approx(res[("ekf", k)][key], abs=1e-9)
        assert res[("pf", k)]["runtime_s"] > 0
        assert res[("pf", k)]["x_min"] <= res[("pf", k)]["x_max"]
    assert tab["paper"][("pf", 1)]["runtime_s"] == 0.199
