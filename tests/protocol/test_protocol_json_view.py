"""The recorder's JSON view of a message (deploy.mcap_io.message_to_json, precomputed per type)
gives what a plain walk over the dataclass fields gives, for every message type, and fits the
JSON schema its channel is written with (deploy.mcap_io.message_json_schema)."""

from __future__ import annotations

import json
from dataclasses import fields
from enum import Enum

import numpy as np
import pytest

from deploy import mcap_io
from protocol import messages as m
from protocol.mavlink import Codec
from protocol_testgen import random_message


def _reference(msg) -> dict:
    out = {}
    for f in fields(msg):
        v = getattr(msg, f.name)
        if isinstance(v, Enum):
            v = int(v.value)
        elif isinstance(v, tuple):
            v = list(v)
        out[f.name] = v
    return out


@pytest.mark.parametrize("cls", m.ALL_MESSAGES, ids=lambda c: c.__name__)
def test_json_view_matches_a_field_walk(cls) -> None:
    rng = np.random.default_rng(5)
    tx, rx = Codec(3, 1, None), Codec(250, 1, None)
    for _ in range(100):
        msg = rx.decode(tx.encode(random_message(rng, cls))).msg  # as the recorder sees it
        got = mcap_io.message_to_json(msg)
        ref = _reference(msg)
        assert got == ref and list(got) == list(ref)
        # same JSON text, types included (no enum or tuple leaks into the encoder)
        assert json.dumps(got) == json.dumps(ref)
        assert all(type(a) is type(b) for a, b in zip(got.values(), ref.values()))


_JSON_TYPES = {"number": (float,), "integer": (int,), "boolean": (bool,)}


@pytest.mark.parametrize("cls", m.ALL_MESSAGES, ids=lambda c: c.__name__)
def test_json_view_fits_its_schema(cls) -> None:
    name, data = mcap_io.message_json_schema(cls.MSG_ID)
    schema = json.loads(data)
    assert name == schema["title"] == f"{mcap_io.DIALECT_SCHEMA_NAME}.{mcap_io.MESSAGE_NAME[cls.MSG_ID]}"
    props = schema["properties"]
    tx, rx = Codec(3, 1, None), Codec(250, 1, None)
    msg = rx.decode(tx.encode(random_message(np.random.default_rng(3), cls))).msg
    got = mcap_io.message_to_json(msg)
    json.dumps(got, allow_nan=False)
    assert set(props) - {"_msg", "_mavlink", "_error"} == set(got)
    for k, v in got.items():
        p = props[k]
        if p["type"] == "array":
            assert len(v) == p["minItems"] == p["maxItems"]
            want = _JSON_TYPES[p["items"]["type"]]
            assert all(type(x) in want for x in v), (k, v)
        else:
            assert type(v) in _JSON_TYPES[p["type"]], (k, v)


def test_header_view_names_every_header_field() -> None:
    frame = Codec(3, 1, bytes(32)).encode(m.UnicycleCommand(4, 3, 0.5, -0.25))
    h = Codec(250, 1, bytes(32)).decode(frame, expected_sender=3).header
    v = mcap_io.header_to_json(h)
    assert v == {"sysid": 3, "compid": 1, "seq": 0, "msgid": m.UnicycleCommand.MSG_ID, "signed": True,
                 "link_id": h.link_id, "timestamp_10us": h.timestamp_10us, "length": len(frame)}
