"""A robot's warm-restart state on disk, written in place: two slots, the newest valid one wins.

A follower saves its estimate every few steps so that a restarted process resumes it instead of
starting cold. Creating a file and renaming it over the old one (the usual atomic write) costs
0.5-2 ms of wall time and 230-310 us of CPU on this machine's disk (ext4 allocates and journals
each new file), which at 100 Hz and dozens of robots is a large share of a robot's step.

So the file is opened once, sized to two fixed slots, and every save overwrites the *older* slot
with one ``pwrite`` (2 us). A slot is ``MAGIC | length | crc32 | counter | payload``; a kill in
the middle of a save can tear only the slot being written, whose checksum then fails, and
:func:`load` returns the other one. The payload is the caller's JSON document.
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from pathlib import Path
from typing import Any

MAGIC = b"FST1"
_HEADER = struct.Struct("<4sIIQ")  # magic, payload length, crc32 of the payload, save counter
SLOT_BYTES = 4096
MAX_PAYLOAD = SLOT_BYTES - _HEADER.size


class StateFileError(ValueError):
    """The file exists but holds no valid slot (not a state file, or both slots torn)."""


def _parse(slot: bytes) -> tuple[int, dict] | None:
    if len(slot) < _HEADER.size:
        return None
    magic, n, crc, counter = _HEADER.unpack_from(slot)
    if magic != MAGIC or n > MAX_PAYLOAD or len(slot) < _HEADER.size + n:
        return None
    payload = slot[_HEADER.size:_HEADER.size + n]
    if zlib.crc32(payload) != crc:
        return None
    try:
        doc = json.loads(payload)
    except ValueError:
        return None
    return (counter, doc) if isinstance(doc, dict) else None


def load(path: Path) -> dict | None:
    """The newest valid document in ``path``; None if there is no file. StateFileError if the file
    is there but neither slot is valid; OSError if it cannot be read."""
    path = Path(path)
    if not path.exists():
        return None
    data = path.read_bytes()
    best = None
    for i in range(2):
        got = _parse(data[i * SLOT_BYTES:(i + 1) * SLOT_BYTES])
        if got is not None and (best is None or got[0] > best[0]):
            best = got
    if best is None:
        raise StateFileError(f"{path}: no valid state slot ({len(data)} bytes; not a state file, or torn)")
    return best[1]


class StateWriter:
    """Saves documents into ``path`` in place (see the module's doc). Opens (and creates) the file
    once; OSError if it cannot; ValueError for a document over :data:`MAX_PAYLOAD` bytes."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        os.ftruncate(self._fd, 2 * SLOT_BYTES)
        self._counter = 0
        self._slot = 0
        # continue after what is there (a restarted process): its next save goes to the older slot
        try:
            data = os.pread(self._fd, 2 * SLOT_BYTES, 0)
            for i in range(2):
                got = _parse(data[i * SLOT_BYTES:(i + 1) * SLOT_BYTES])
                if got is not None and got[0] >= self._counter:
                    self._counter, self._slot = got[0], 1 - i
        except OSError:
            pass

    def save(self, doc: dict[str, Any]) -> None:
        payload = json.dumps(doc, separators=(",", ":")).encode()
        if len(payload) > MAX_PAYLOAD:
            raise ValueError(f"state document of {len(payload)} bytes exceeds the slot's {MAX_PAYLOAD}")
        self._counter += 1
        os.pwrite(self._fd, _HEADER.pack(MAGIC, len(payload), zlib.crc32(payload), self._counter) + payload,
                  self._slot * SLOT_BYTES)
        self._slot = 1 - self._slot

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __del__(self) -> None:  # a writer dropped without close(): do not leak the descriptor
        try:
            self.close()
        except Exception:
            pass
