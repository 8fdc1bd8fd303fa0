"""Message dataclasses: frozen, slotted; the conventions of their constructors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from protocol import messages as m
from protocol_testgen import random_message


@pytest.mark.parametrize("cls", m.ALL_MESSAGES, ids=lambda c: c.__name__)
def test_frozen_and_slots(cls) -> None:
    msg = random_message(np.random.default_rng(3), cls)
    assert not hasattr(msg, "__dict__")
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(msg, dataclasses.fields(cls)[0].name, 1)


def test_heartbeat_conventions() -> None:
    r = m.Heartbeat.robot(m.FormationMode.COASTING)
    assert (r.type, r.autopilot, r.custom_mode) == (m.MAV_TYPE_GROUND_ROVER, m.MAV_AUTOPILOT_GENERIC, 1)
    g = m.Heartbeat.ground()
    assert g.type == m.MAV_TYPE_GCS
    assert m.Heartbeat.ground(onboard=True).type == m.MAV_TYPE_ONBOARD_CONTROLLER


def test_true_poses_helpers_round_trip() -> None:
    rng = np.random.default_rng(21)
    for n in (0, 1, 4, 10):
        rows = [(int(rng.integers(1, 250)), float(rng.normal()), float(rng.normal()), float(rng.normal()))
                for _ in range(n)]
        msg = m.TruePoses.of(17, rows)
        assert msg.step == 17 and msg.count == n
        assert msg.entries() == rows
        for arr in (msg.robot_id, msg.x_m, msg.y_m, msg.theta_rad):
            assert type(arr) is tuple and len(arr) == m.TRUE_POSES_MAX == m.TruePoses.MAX_ENTRIES
            assert all(x == 0 for x in arr[n:])  # unused entries are 0
        assert all(type(x) is int for x in msg.robot_id)
        assert all(type(x) is float for arr in (msg.x_m, msg.y_m, msg.theta_rad) for x in arr)
    with pytest.raises(ValueError, match="TRUE_POSES.count"):
        m.TruePoses.of(0, [(i, 0.0, 0.0, 0.0) for i in range(1, 12)])
