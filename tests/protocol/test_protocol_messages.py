"""Message dataclasses: frozen, slotted, JSON views for the recorder."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from protocol import messages as m
from protocol_testgen import random_message


@pytest.mark.parametrize("cls", m.ALL_MESSAGES, ids=lambda c: c.__name__)
def test_frozen_slots_and_json(cls) -> None:
    msg = random_message(np.random.default_rng(3), cls)
    assert not hasattr(msg, "__dict__")
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(msg, dataclasses.fields(cls)[0].name, 1)
    d = m.to_dict(msg)
    json.dumps(d, allow_nan=False)
    schema = m.json_schema(cls)
    assert set(schema["required"]) == set(d)
    for k, v in d.items():
        t = schema["properties"][k].get("type")
        if t == "number":
            assert isinstance(v, float)
        elif t == "integer":
            assert isinstance(v, int) and not isinstance(v, bool)
        elif t == "array":
            assert len(v) == 6


def test_heartbeat_conventions() -> None:
    r = m.Heartbeat.robot(m.FormationMode.COASTING)
    assert (r.type, r.autopilot, r.custom_mode) == (m.MAV_TYPE_GROUND_ROVER, m.MAV_AUTOPILOT_GENERIC, 1)
    g = m.Heartbeat.ground()
    assert g.type == m.MAV_TYPE_GCS
    assert m.Heartbeat.ground(onboard=True).type == m.MAV_TYPE_ONBOARD_CONTROLLER
