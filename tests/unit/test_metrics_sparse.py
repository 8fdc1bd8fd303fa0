"""Metrics and figures of a run whose robots published estimates on every k-th step only
(bus.estimate_every_steps): computed over the steps that have one, not NaN."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from deploy.metrics import run_metrics
from deploy.sim import run_in_process
from protocol.scenario import load


def _sparse(run, k: int):
    keep = (np.arange(len(run.t_s)) % k) == 0
    s, P, m = run.follower_s.copy(), run.follower_P.copy(), run.leader_mean.copy()
    s[~keep], P[~keep], m[~keep] = np.nan, np.nan, np.nan
    return dataclasses.replace(run, follower_s=s, follower_P=P, leader_mean=m)


def test_metrics_of_sparse_estimates_are_those_of_the_steps_that_have_one() -> None:
    sc = load("paper_2lm")
    sc = sc.replace(clock=dataclasses.replace(sc.clock, duration_s=7.0))
    full = run_in_process(sc)
    a, b = run_metrics(full), run_metrics(_sparse(full, 10))
    for f in ("2", "3", "4"):
        fa, fb = a["formation"]["followers"][f], b["formation"]["followers"][f]
        assert np.isfinite(fb["est_rmse_rho_m"])
        assert fb["est_rmse_rho_m"] == pytest.approx(fa["est_rmse_rho_m"], rel=0.3)
        assert fb["rmse_rho_m"] == fa["rmse_rho_m"]  # from the truth: every step
    assert np.isfinite(b["leader"]["rmse_xy_m"]) and np.isfinite(b["leader"]["final_xy_m"])
    assert b["leader"]["rmse_xy_m"] == pytest.approx(a["leader"]["rmse_xy_m"], rel=0.3)
