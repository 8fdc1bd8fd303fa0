"""Sequence counters on streams with injected loss, duplication and reordering (with wraparound)."""

from __future__ import annotations

import numpy as np
import pytest

from protocol import messages as m
from protocol.mavlink import Codec
from protocol.seq import DUPLICATE, FIRST, GAP, IN_ORDER, REORDERED, SeqTracker

S = (3, 1)


def _feed(seqs) -> SeqTracker:
    t = SeqTracker()
    for s in seqs:
        t.update(S, s % 256)
    return t


def test_in_order_across_wraparound() -> None:
    t = _feed(range(250, 250 + 600))
    assert t.counters()[S] == {"received": 600, "lost": 0, "duplicated": 0, "reordered": 0}


def test_loss_across_wraparound() -> None:
    seqs = [s for s in range(240, 280) if s not in (254, 255, 256, 260)]
    t = _feed(seqs)
    assert t.counters()[S]["lost"] == 4
    assert t.counters()[S]["reordered"] == 0


def test_duplicates_including_old_ones() -> None:
    seqs = list(range(250, 262)) + [261, 255, 250]  # 255 and 250 again, across the wrap
    t = _feed(seqs)
    c = t.counters()[S]
    assert c == {"received": 15, "lost": 0, "duplicated": 3, "reordered": 0}


def test_reordering_across_wraparound_is_not_loss() -> None:
    seqs = [253, 254, 0, 255, 1, 3, 2, 4]  # 255 and 2 late
    t = SeqTracker()
    kinds = [t.update(S, s) for s in seqs]
    assert kinds == [FIRST, IN_ORDER, GAP, REORDERED, IN_ORDER, GAP, REORDERED, IN_ORDER]
    assert t.counters()[S] == {"received": 8, "lost": 0, "duplicated": 0, "reordered": 2}
    assert t.update(S, 2) == DUPLICATE


def test_random_stream_against_ground_truth() -> None:
    rng = np.random.default_rng(2024)
    n = 20_000
    sent = np.arange(n)
    keep = rng.random(n) > 0.05  # 5 % loss
    stream = list(sent[keep])
    # duplicate 2 %, right after the original or a few frames later
    dup_idx = sorted(rng.choice(len(stream), size=len(stream) // 50, replace=False), reverse=True)
    for i in dup_idx:
        stream.insert(int(i) + int(rng.integers(1, 5)), stream[int(i)])
    # swap 2 % of neighbours (reordering by one)
    swaps = 0
    i = 0
    while i < len(stream) - 1:
        if rng.random() < 0.02 and stream[i] != stream[i + 1]:
            stream[i], stream[i + 1] = stream[i + 1], stream[i]
            swaps += 1
            i += 2
        else:
            i += 1
    t = _feed(int(s) for s in stream)
    c = t.counters()[S]
    unique = len(set(int(s) for s in stream))
    true_lost = (int(max(stream)) - int(min(stream)) + 1) - unique
    assert c["received"] == len(stream)
    assert c["duplicated"] == len(stream) - unique
    assert c["lost"] == true_lost
    assert c["reordered"] > 0 and c["reordered"] <= swaps + len(dup_idx)


def test_streams_are_independent() -> None:
    t = SeqTracker()
    for s in range(10):
        t.update((1, 1), s)
        t.update((2, 1), s * 2)
    assert t.counters()[(1, 1)]["lost"] == 0
    assert t.counters()[(2, 1)]["lost"] == 9
    assert t.totals()["lost"] == 9
    t.reset((2, 1))
    assert (2, 1) not in t.counters()


@pytest.mark.parametrize("signed", [False, True])
def test_codec_counts_loss_and_reorder_on_real_frames(signed: bool) -> None:
    key = bytes(32) if signed else None
    tx, rx = Codec(3, 1, key), Codec(250, 1, key)
    frames = [tx.encode(m.Tick(i, 0.0, 0.1)) for i in range(600)]  # wraps twice
    order = [i for i in range(600) if i % 100 != 7]  # lose 6
    order[10], order[11] = order[11], order[10]  # reorder one pair
    for i in order:
        rx.decode(frames[i])
    c = rx.counters()
    assert (c["lost"], c["reordered"], c["duplicated"]) == (6, 1, 0)
    if not signed:  # with signing a duplicate is a replay and is rejected before counting
        rx.decode(frames[599])
        assert rx.counters()["duplicated"] == 1
    else:
        with pytest.raises(Exception):
            rx.decode(frames[599])
        assert rx.counters()["rejected_by_reason"] == {"replay": 1}
