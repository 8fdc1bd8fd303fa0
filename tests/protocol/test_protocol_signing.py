"""Swarm key files and the receiver's anti-replay rules."""

from __future__ import annotations

import os
import stat

import pytest

from protocol.signing import (
    KEY_LEN,
    STALE_LIMIT_10US,
    ReplayGuard,
    SenderClock,
    key_from_passphrase,
    load_key,
    load_or_create_key,
    now_10us,
)


def test_load_or_create_key(tmp_path) -> None:
    p = tmp_path / "keys" / "swarm.key"
    k1 = load_or_create_key(p)
    assert len(k1) == KEY_LEN
    assert stat.S_IMODE(os.stat(p).st_mode) == 0o600
    assert load_or_create_key(p) == k1
    raw = tmp_path / "raw.key"
    raw.write_bytes(k1)
    assert load_key(raw) == k1
    bad = tmp_path / "bad.key"
    bad.write_text("abcd\n")
    with pytest.raises(ValueError):
        load_key(bad)


def test_passphrase_key_is_sha256() -> None:
    import hashlib

    assert key_from_passphrase("swarm") == hashlib.sha256(b"swarm").digest()


def test_sender_clock_strictly_increasing_and_near_now() -> None:
    c = SenderClock()
    ts = [c.next() for _ in range(10_000)]
    assert all(b > a for a, b in zip(ts, ts[1:]))
    assert abs(ts[0] - now_10us()) < 100_000


def test_replay_guard_rules() -> None:
    t = [1_000_000_000]
    g = ReplayGuard(window=4, clock=lambda: t[0])
    s = (None, 0, 3, 1)
    assert g.check(s, t[0] - STALE_LIMIT_10US - 1) == "stale_timestamp"  # new stream, too old
    assert g.check(s, t[0]) is None
    assert g.check(s, t[0]) == "replay"
    assert g.check(s, t[0] + 10) is None
    assert g.check(s, t[0] + 5) is None  # late but unseen, within window
    assert g.check(s, t[0] + 5) == "replay"
    for i in range(20, 25):
        assert g.check(s, t[0] + i) is None
    assert g.check(s, t[0] + 15) == "replay"  # older than the remembered window
    t[0] += 10 * STALE_LIMIT_10US
    assert g.check(s, t[0] - 1) is None  # strictly newer is fine whatever the gap
    # receiver clock is not advanced by received timestamps: a sender far in the future
    # does not make a new stream at "now" stale
    assert g.check((None, 0, 4, 1), t[0] + 100 * STALE_LIMIT_10US) is None
    assert g.check((None, 0, 5, 1), t[0]) is None


def test_clock_tolerance_a_sender_up_to_60_s_behind_is_accepted_beyond_refused_naming_the_cause():
    """Signing timestamps tie the hosts' clocks: a receiver refuses a new stream signed more than
    60 s behind its clock, and says how far behind; any amount ahead is accepted."""
    from protocol.errors import SigningError
    from protocol.mavlink import Codec
    from protocol.messages import UnicycleCommand
    from protocol.signing import generate_key

    key = generate_key()
    msg = UnicycleCommand(1, 3, 0.4, 0.0)
    for offset, ok in ((-59.0, True), (-61.0, False), (-3600.0, False), (3600.0, True), (0.0, True)):
        rx = Codec(1, 1, key)
        frame = Codec(3, 1, key, clock_offset_s=offset).encode(msg, "k")
        if ok:
            assert rx.decode(frame, channel="k").msg == msg
        else:
            with pytest.raises(SigningError) as e:
                rx.decode(frame, channel="k")
            assert e.value.reason == "stale_timestamp"
            behind = float(str(e.value).split("signed ")[1].split(" s behind")[0])
            assert behind == pytest.approx(-offset, abs=0.5)
            assert "clock" in str(e.value) and "60 s" in str(e.value)


def test_clock_offset_must_be_finite():
    from protocol.mavlink import Codec

    with pytest.raises(ValueError, match="clock_offset_s"):
        Codec(3, 1, None, clock_offset_s=float("nan"))
