"""The leader filter registry: every name builds its filter, an unknown name lists the known ones."""

from __future__ import annotations

import numpy as np
import pytest

from agents.estimation.ekf import BearingEIF, BearingEKF
from agents.estimation.particle_filter import BearingParticleFilter
from agents.estimation.registry import LEADER_FILTERS, make_leader_filter
from protocol.scenario import load

LM2 = np.array([[5.0, 5.0], [10.0, -5.0]])


@pytest.mark.parametrize("name,cls", [("pf", BearingParticleFilter), ("ekf", BearingEKF), ("eif", BearingEIF)])
def test_every_registered_name_builds_its_filter(name, cls):
    sc = load("paper_2lm")
    f = make_leader_filter(name, sc.pf, LM2, np.random.default_rng(0), n_particles=50,
                           pf_options={"proposal": "bootstrap"})
    assert type(f) is cls
    f.predict(0.4, 0.1, 0.01)
    f.update(np.array([0.7, -0.4]), np.array([True, True]))
    mean, cov = f.estimate()
    assert mean.shape == (3,) and cov.shape == (3, 3)
    if name == "pf":
        assert f.n == 50 and f.proposal.name == "bootstrap"


def test_the_registry_lists_exactly_the_leader_filters():
    assert tuple(LEADER_FILTERS) == ("pf", "ekf", "eif")
    with pytest.raises(TypeError):
        LEADER_FILTERS["ukf"] = LEADER_FILTERS["ekf"]  # type: ignore[index]


def test_an_unknown_name_names_the_known_ones():
    sc = load("paper_2lm")
    with pytest.raises(ValueError, match=r"unknown leader filter 'ukf'; known: 'pf', 'ekf', 'eif'"):
        make_leader_filter("ukf", sc.pf, LM2, np.random.default_rng(0))


def test_the_pf_from_the_registry_is_the_seeded_pf():
    sc = load("paper_2lm")
    a = make_leader_filter("pf", sc.pf, LM2, sc.rng("agent", 1), pf_options={"jitter_bandwidth": 0.1})
    b = BearingParticleFilter(sc.pf, LM2, sc.rng("agent", 1), jitter_bandwidth=0.1)
    for k in range(50):
        for f in (a, b):
            if k:
                f.predict(0.4, 0.2, 0.01)
            f.update(np.array([0.7, -0.4 + 0.01 * k]))
    assert np.array_equal(a.particles, b.particles) and np.array_equal(a.estimate()[1], b.estimate()[1])
