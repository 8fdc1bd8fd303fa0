"""Fuzz the decoder: >= 100,000 random and mutated frames, with and without signing.

Nothing but DecodeError may come out; with signing, no frame that is not byte-for-byte a
genuine frame is ever accepted, and genuine frames keep being accepted after forged
frames with future timestamps.
"""

from __future__ import annotations

import math
import time

import numpy as np
from fastcrc.crc16 import mcrf4xx
import pytest

from protocol import messages as m
from protocol.errors import DecodeError
from protocol.mavlink import Codec, LAYOUTS_BY_ID, make_pymavlink
from protocol.signing import now_10us
from protocol_testgen import random_message

KEY = bytes(range(100, 132))
WRONG = bytes(range(32))
N_PER_MODE = 100_000  # x2 modes = 200,000 frames


def _nan_frames(key: bytes | None) -> list[bytes]:
    """Well-formed (CRC and signature valid) frames carrying NaN/inf/out-of-range values."""
    mav = make_pymavlink(3, 1, key)
    nan, inf = float("nan"), float("inf")
    fac = [
        lambda: mav.unicycle_command_encode(1, 3, nan, 0.0),
        lambda: mav.unicycle_command_encode(1, 3, 0.0, -inf),
        lambda: mav.formation_tick_encode(1, nan, 0.1),
        lambda: mav.formation_tick_encode(1, 0.0, 0.0),
        lambda: mav.landmark_bearing_encode(1, 3, 1, inf, 0.1, 1),
        lambda: mav.landmark_bearing_encode(1, 3, 1, 0.1, -1.0, 1),
        lambda: mav.relative_observation_encode(1, 3, 2, 0.1, nan, 0.1, 0.1, 1),
        lambda: mav.pose_estimate_encode(1, 0, 0, nan, [1, 0, 0, 1, 0, 1], 1, 1),
        lambda: mav.pose_estimate_encode(1, 0, 0, 0, [1, 0, 0, 1, 0, nan], 1, 1),
        lambda: mav.relative_state_estimate_encode(1, 2, 1.0, 0.0, 0.0, [-1, 0, 0, 1, 0, 1]),
        lambda: mav.agent_status_encode(200, 0, 0, 0, 0, 0, 0),
        lambda: mav.true_pose_encode(1, 2, inf, 0, 0),
    ]
    return [bytes(f().pack(mav)) for f in fac for _ in range(3)]


def _mutate(rng: np.random.Generator, frames: list[bytes]) -> bytes:
    base = frames[int(rng.integers(0, len(frames)))]
    op = int(rng.integers(0, 10))
    b = bytearray(base)
    if op == 0:  # bit flips
        for _ in range(int(rng.integers(1, 9))):
            i = int(rng.integers(0, len(b)))
            b[i] ^= 1 << int(rng.integers(0, 8))
    elif op == 1:  # truncation
        b = b[: int(rng.integers(0, len(b)))]
    elif op == 2:  # splice two frames
        other = frames[int(rng.integers(0, len(frames)))]
        b = b[: int(rng.integers(0, len(b) + 1))] + other[int(rng.integers(0, len(other) + 1)) :]
    elif op == 3:  # wrong length byte
        b[1] = int(rng.integers(0, 256))
    elif op == 4:  # trailing garbage
        b += rng.bytes(int(rng.integers(1, 20)))
    elif op == 5:  # random bytes, MAVLink 2 magic
        b = bytearray(b"\xfd" + rng.bytes(int(rng.integers(0, 120))))
    elif op == 6:  # random header fields (sysid, msgid, flags), frame otherwise intact
        i = int(rng.integers(2, 10))
        b[i] = int(rng.integers(0, 256))
    elif op == 7:  # pure noise
        b = bytearray(rng.bytes(int(rng.integers(0, 300))))
    elif op == 8:  # tamper with header/payload and fix the CRC (only the signature can tell)
        end = 10 + b[1]
        if len(b) >= end + 2 and b[0] == 0xFD:
            i = int(rng.integers(3, end))
            b[i] ^= 1 << int(rng.integers(0, 8))
            lay = LAYOUTS_BY_ID.get(b[7] | (b[8] << 8) | (b[9] << 16))
            if lay is not None:
                crc = mcrf4xx(bytes((lay.crc_extra,)), mcrf4xx(bytes(b[1:end])))
                b[end : end + 2] = crc.to_bytes(2, "little")
    # op 9: the genuine frame unchanged (accepted once, then a replay)
    return bytes(b)


def _check_values(msg) -> None:
    for name in msg.__slots__:
        v = getattr(msg, name)
        for x in v if isinstance(v, tuple) else (v,):
            if isinstance(x, float):
                assert math.isfinite(x), (msg, name)


@pytest.mark.parametrize("signed", [True, False], ids=["signed", "unsigned"])
def test_fuzz_decoder(signed: bool) -> None:
    rng = np.random.default_rng(20170 + int(signed))
    key = KEY if signed else None
    tx = Codec(3, 1, key)
    rx = Codec(250, 1, key)
    genuine: set[bytes] = set()
    pool: list[bytes] = []
    for _ in range(400):
        f = tx.encode(random_message(rng))
        genuine.add(f)
        pool.append(f)
    pool += _nan_frames(key)
    forger = make_pymavlink(3, 1, WRONG)
    accepted = rejected = forged_checks = 0
    reasons: dict[str, int] = {}
    t0 = time.perf_counter()
    for i in range(N_PER_MODE):
        if i % 97 == 0:
            # a forged frame from "sysid 3" an hour in the future, then a genuine one
            forger.signing.timestamp = now_10us() + 3600 * 100_000
            forged = bytes(forger.unicycle_command_encode(i, 3, 1.0, 1.0).pack(forger))
            if signed:
                with pytest.raises(DecodeError):
                    rx.decode(forged)
            else:
                rx.decode(forged)  # unsigned receiver cannot tell
            fresh = tx.encode(random_message(rng))
            genuine.add(fresh)
            hdr, msg = rx.decode(fresh, expected_sender=3)
            _check_values(msg)
            forged_checks += 1
            continue
        frame = _mutate(rng, pool)
        try:
            hdr, msg = rx.decode(frame)
        except DecodeError as e:
            rejected += 1
            reasons[e.reason] = reasons.get(e.reason, 0) + 1
            continue
        # anything else propagates and fails the test
        accepted += 1
        _check_values(msg)
        assert hdr.msgid in LAYOUTS_BY_ID
        if signed:
            assert frame in genuine, "accepted a frame that no genuine sender produced"
    elapsed = time.perf_counter() - t0
    assert elapsed < 60
    assert forged_checks > 500
    assert rejected > (0.85 if signed else 0.7) * N_PER_MODE  # unsigned: CRC-fixed tampering passes
    if signed:
        assert reasons.get("bad_signature", 0) > 1000
        assert reasons.get("replay", 0) > 1000
        assert reasons.get("bad_value", 0) > 0  # NaN frames are genuinely signed but refused
    assert reasons.get("bad_crc", 0) > 1000 and reasons.get("truncated", 0) > 1000
    print(f"\nfuzz signed={signed}: {N_PER_MODE} frames in {elapsed:.1f} s, accepted {accepted}, reasons {reasons}")


def test_fuzz_valid_frames_with_nan_fields_always_rejected() -> None:
    for key in (KEY, None):
        rx = Codec(250, 1, key)
        for f in _nan_frames(key):
            with pytest.raises(DecodeError) as e:
                rx.decode(f)
            assert e.value.reason == "bad_value"
