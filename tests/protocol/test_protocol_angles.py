"""protocol.angles: the project's one wrap to [-pi, pi), for arrays and for floats."""

from __future__ import annotations

import math

import numpy as np

from protocol.angles import wrap, wrap_f


def test_wrap_range():
    a = np.linspace(-20, 20, 1001)
    w = wrap(a)
    assert np.all(w >= -math.pi) and np.all(w < math.pi)
    assert np.allclose(np.sin(w), np.sin(a)) and np.allclose(np.cos(w), np.cos(a))
    assert wrap(math.pi) == -math.pi
    assert type(wrap(1.0)) is float and isinstance(wrap(np.array([1.0])), np.ndarray)


def test_wrap_f_is_wrap_for_floats():
    rng = np.random.default_rng(1)
    for a in rng.uniform(-20, 20, 200).tolist() + [math.pi, -math.pi, 0.0]:
        assert wrap_f(a) == wrap(a)
