"""The scenario generator (deploy/scenario_gen.py): formations of N robots whose starts are their
set points (or near them), valid scenarios that round-trip through TOML, and runs that converge
(in process, no bus) and pass their verdict."""

from __future__ import annotations

import itertools
import math
import subprocess
import sys

import numpy as np
import pytest

from deploy.scenario_gen import FORMATIONS, formation, make
from deploy.sim import run_in_process
from deploy.verdict import Series, evaluate
from protocol.scenario import load, loads, to_toml
from world.sensing import relative_observation


def _pose(r):
    return np.array([r.initial.x_m, r.initial.y_m, r.initial.theta_rad])


@pytest.mark.parametrize("kind", FORMATIONS)
def test_every_follower_starts_at_its_set_point_and_no_two_share_a_place(kind):
    sc = make(load("paper_2lm"), kind, 32)
    assert len(sc.robots) == 32 and sc.leader_robot.id == 1 and sc.name == f"{kind}_32"
    for r in sc.followers:
        rho, phi, alpha = relative_observation(_pose(r), _pose(sc.robot(r.leader_id)))
        assert rho == pytest.approx(r.rho_des_m, abs=1e-9) and phi == pytest.approx(r.phi_des_rad, abs=1e-9)
        assert alpha == pytest.approx(0.0, abs=1e-12) and r.rho0_guess_m == r.rho_des_m
        assert math.cos(r.phi_des_rad) > 0  # behind its leader: the stable side (docs/follower.md)
    gap = min(math.dist(_pose(a)[:2], _pose(b)[:2]) for a, b in itertools.combinations(sc.robots, 2))
    assert gap >= sc.control.rho_min_m * 2, (kind, gap)
    assert loads(to_toml(sc)) == sc  # what the CLI writes reads back equal


def test_formation_shapes():
    assert [f[1] for f in formation("echelon", 4)] == [1, 2, 3]
    assert [f[1] for f in formation("vee", 6)] == [1, 1, 2, 3, 4]
    assert [f[1] for f in formation("tree", 7)] == [1, 1, 2, 2, 3, 3]
    tree = {i: rho for i, _, rho, _ in formation("tree", 7, rho_m=0.5)}
    assert tree[2] == 1.0 and tree[7] == 0.5  # the range doubles at each level up
    assert [math.copysign(1, f[3]) for f in formation("chain", 5)] == [1, -1, 1, -1]
    with pytest.raises(ValueError, match="formation must be one of"):
        formation("ring", 4)
    with pytest.raises(ValueError, match="n must be 2..249"):
        formation("chain", 250)
    with pytest.raises(ValueError, match="angle must be in"):
        formation("chain", 4, angle_rad=2.0)


def test_jitter_is_seeded_and_needs_a_generator():
    base = load("paper_2lm")
    a = make(base, "vee", 9, jitter_m=0.05, rng=np.random.default_rng(1))
    b = make(base, "vee", 9, jitter_m=0.05, rng=np.random.default_rng(1))
    c = make(base, "vee", 9, jitter_m=0.05, rng=np.random.default_rng(2))
    assert a == b and a != c
    off = [math.dist(_pose(r)[:2], _pose(s)[:2]) for r, s in zip(a.robots, make(base, "vee", 9).robots)]
    assert off[0] == 0 and all(o == pytest.approx(0.05) for o in off[1:])
    with pytest.raises(ValueError, match="needs a numpy Generator"):
        make(base, "vee", 9, jitter_m=0.05)


@pytest.mark.parametrize("kind", FORMATIONS)
def test_a_generated_formation_converges_and_passes_its_verdict(kind):
    """8 robots started 5 cm off their set points, 8 s in process: every follower within 5 cm of its
    range from 5 s on, no two closer than rho_min, forward only."""
    sc = make(load("paper_2lm").with_overrides(duration_s=8.0), kind, 8, jitter_m=0.05,
              rng=np.random.default_rng(7))
    v = evaluate(Series.from_run(run_in_process(sc)), sc)
    assert v.passed, v.format()


def test_cli_writes_a_loadable_file_and_refuses_bad_input(tmp_path):
    out = tmp_path / "e.toml"
    r = subprocess.run([sys.executable, "-m", "deploy.scenarios", "make", "echelon", "--n", "6", "--seed", "3",
                        "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    sc = load(out)
    assert sc.seed == 3 and len(sc.robots) == 6
    bad = subprocess.run([sys.executable, "-m", "deploy.scenarios", "make", "vee", "--n", "1"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.strip() == "error: n must be 2..249 robots (got 1)"
