"""Per-sender MAVLink sequence-number tracking (8-bit, wraps at 256).

For each sender (sysid, compid) the tracker keeps the newest sequence number seen
and a 128-bit window of which of the 128 previous numbers arrived, so it can tell:

* ``lost``: numbers skipped when the stream jumps ahead (decremented again if the
  frame turns up late, so ``lost`` is the number still missing);
* ``duplicated``: a number already seen within the window;
* ``reordered``: a number behind the newest one that had not been seen (a late frame).

A jump ahead of 1..127 counts as progress (gap - 1 lost); 128..255 behind counts as
late. A real gap of 128 or more frames is ambiguous with 8-bit numbers and is
miscounted, as in every MAVLink implementation.
"""

from __future__ import annotations

from dataclasses import dataclass

_WINDOW = 128
_MASK = (1 << _WINDOW) - 1

FIRST = "first"
IN_ORDER = "in_order"
GAP = "gap"
DUPLICATE = "duplicate"
REORDERED = "reordered"


@dataclass(slots=True)
class SeqStats:
    received: int = 0
    lost: int = 0
    duplicated: int = 0
    reordered: int = 0
    last_seq: int = -1
    _seen: int = 0  # bit i set: seq (last_seq - i) mod 256 was received

    def as_dict(self) -> dict[str, int]:
        return {"received": self.received, "lost": self.lost, "duplicated": self.duplicated, "reordered": self.reordered}


class SeqTracker:
    """Counts lost / duplicated / reordered frames per sender. Not thread-safe (one per loop)."""

    def __init__(self) -> None:
        self._streams: dict[tuple[int, int], SeqStats] = {}

    def update(self, sender: tuple[int, int], seq: int) -> str:
        """Record frame ``seq`` (0..255) from ``sender``; return its classification."""
        s = self._streams.get(sender)
        if s is None:
            s = self._streams[sender] = SeqStats(received=1, last_seq=seq, _seen=1)
            return FIRST
        s.received += 1
        d = (seq - s.last_seq) & 0xFF
        if d == 0:
            s.duplicated += 1
            return DUPLICATE
        if d < _WINDOW:  # ahead by d
            s.lost += d - 1
            s._seen = ((s._seen << d) | 1) & _MASK
            s.last_seq = seq
            return IN_ORDER if d == 1 else GAP
        back = 256 - d  # behind by 1..128
        if back < _WINDOW:
            bit = 1 << back
            if s._seen & bit:
                s.duplicated += 1
                return DUPLICATE
            s._seen |= bit
        s.reordered += 1
        if s.lost > 0:
            s.lost -= 1
        return REORDERED

    def counters(self) -> dict[tuple[int, int], dict[str, int]]:
        """Per sender: received, lost, duplicated, reordered."""
        return {k: v.as_dict() for k, v in self._streams.items()}

    def totals(self) -> dict[str, int]:
        t = {"received": 0, "lost": 0, "duplicated": 0, "reordered": 0}
        for v in self._streams.values():
            for k, n in v.as_dict().items():
                t[k] += n
        return t

    def reset(self, sender: tuple[int, int] | None = None) -> None:
        """Forget one sender (e.g. after its liveliness token went: it restarts at seq 0) or all."""
        if sender is None:
            self._streams.clear()
        else:
            self._streams.pop(sender, None)
