"""Random valid messages for the protocol tests (seeded numpy Generator)."""

from __future__ import annotations

import numpy as np

from protocol import messages as m


def _f(rng: np.random.Generator, scale: float = 10.0) -> float:
    return float(rng.normal(0.0, scale))


def _f32(rng: np.random.Generator) -> float:
    return float(np.float32(rng.normal(0.0, 1.0)))


def _cov(rng: np.random.Generator) -> tuple[float, ...]:
    c = [float(np.float32(x)) for x in rng.normal(0.0, 1.0, 6)]
    for i in (0, 3, 5):
        c[i] = abs(c[i])
    return tuple(c)


def _u8(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 256))


def _u32(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**32))


def random_message(rng: np.random.Generator, cls: type | None = None) -> m.Message:
    if cls is None:
        cls = m.ALL_MESSAGES[int(rng.integers(0, len(m.ALL_MESSAGES)))]
    if cls is m.Tick:
        return m.Tick(_u32(rng), abs(_f(rng, 1e3)), abs(_f(rng)) + 1e-3)
    if cls is m.LandmarkBearing:
        return m.LandmarkBearing(_u32(rng), _u8(rng), _u8(rng), _f(rng, 3), abs(_f32(rng)), bool(rng.integers(0, 2)))
    if cls is m.RelativeObservation:
        return m.RelativeObservation(_u32(rng), _u8(rng), _u8(rng), _f(rng, 3), _f(rng, 3), abs(_f32(rng)), abs(_f32(rng)), bool(rng.integers(0, 2)))
    if cls is m.UnicycleCommand:
        return m.UnicycleCommand(_u32(rng), _u8(rng), _f(rng, 1), _f(rng, 1))
    if cls is m.PoseEstimate:
        return m.PoseEstimate(_u32(rng), _f(rng), _f(rng), _f(rng, 3), _cov(rng), float(np.float32(abs(_f32(rng)) * 100)), abs(_f32(rng)))
    if cls is m.RelativeStateEstimate:
        return m.RelativeStateEstimate(_u32(rng), _u8(rng), _f(rng), _f(rng, 3), _f(rng, 3), _cov(rng))
    if cls is m.AgentStatus:
        return m.AgentStatus(m.FormationMode(int(rng.integers(0, len(m.FormationMode)))), _u32(rng), _u32(rng), _u32(rng), _u32(rng), _u32(rng), _u32(rng))
    if cls is m.TruePose:
        return m.TruePose(_u32(rng), _u8(rng), _f(rng), _f(rng), _f(rng, 3))
    if cls is m.TruePoses:
        n = int(rng.integers(0, m.TRUE_POSES_MAX + 1))
        return m.TruePoses.of(_u32(rng), [(_u8(rng), _f(rng), _f(rng), _f(rng, 3)) for _ in range(n)])
    if cls is m.FaultEvent:
        return m.FaultEvent(_u32(rng), abs(_f(rng, 1e3)), abs(_f(rng, 1e3)), int(rng.integers(0, 2**16)),
                            int(rng.integers(0, 12)), int(rng.integers(0, 2)), int(rng.integers(0, 5)), _u8(rng))
    if cls is m.OperatorHold:
        return m.OperatorHold(_u8(rng), bool(rng.integers(0, 2)), _u32(rng))
    if cls is m.LeaderWaypoints:
        n = int(rng.integers(0, m.LEADER_WAYPOINTS_MAX + 1))
        return m.LeaderWaypoints.of(_u8(rng), _u32(rng), [(_f(rng), _f(rng)) for _ in range(n)])
    if cls is m.Heartbeat:
        return m.Heartbeat(_u8(rng), _u8(rng), _u8(rng), _u32(rng), _u8(rng), _u8(rng))
    raise TypeError(cls)
