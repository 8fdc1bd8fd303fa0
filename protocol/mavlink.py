"""Typed messages <-> MAVLink 2 frames (the only module that imports pymavlink code).

One :class:`Codec` per link end (one process = one sysid/compid). ``encode`` validates
the message, frames it with the next sequence number and signs it. ``decode`` parses
one complete frame on its own (there is no stream parser to desynchronise: one Zenoh
sample = one frame) and either returns ``(FrameHeader, message)`` or raises
:class:`~protocol.errors.DecodeError` whose ``reason`` names the problem; it never raises
anything else, whatever the bytes.

Framing follows the MAVLink 2 spec exactly (so pymavlink, MAVProxy and QGroundControl
parse our frames and we parse theirs); the per-message layout (field order, struct
format, CRC_EXTRA) comes from the generated dialect ``protocol/dialect/formation.py``.
The frame handling is written here rather than through ``pymavlink.MAVLink.parse_char``
because it is faster (docs/protocol.md has the figures), has no parser state to poison, and
verifies the signature before it touches the anti-replay state (see :mod:`protocol.signing`).

:class:`FixedSigningMAVLink` is a pymavlink ``MAVLink`` subclass with the same HMAC-first
fix, for code that must use pymavlink's own parser (e.g. a bridge to a ground station).
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import math
import struct
from typing import Any, Callable, NamedTuple

from fastcrc import crc16 as _crc16

from protocol import messages as m
from protocol.errors import DecodeError, EncodeError, SigningError
from protocol.mavlink_layout import LAYOUTS, LAYOUTS_BY_ID, MESSAGE_NAMES  # noqa: F401  (re-exported)
from protocol.seq import SeqTracker
from protocol.signing import STALE_LIMIT_10US, ReplayGuard, SenderClock, check_key, now_10us

log = logging.getLogger(__name__)

_mcrf4xx = _crc16.mcrf4xx
_tnew = tuple.__new__
_sha256 = hashlib.sha256
_compare = hmac.compare_digest

STX_V2 = 0xFD
STX_V1 = 0xFE
HEADER_LEN = 10
CRC_LEN = 2
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01
MIN_FRAME = HEADER_LEN + CRC_LEN
_HEADER = struct.Struct("<BBBBBBBHB")
_SIGN_TAIL = struct.Struct("<BQ")

SIGNING_REASONS = ("unsigned", "bad_signature", "replay", "stale_timestamp")
REJECT_REASONS = (
    "truncated",
    "bad_length",
    "bad_magic",
    "bad_flags",
    "bad_crc",
    "unknown_id",
    "wrong_sender",
    "bad_value",
) + SIGNING_REASONS


class FrameHeader(NamedTuple):
    """What the frame says about itself. ``timestamp_10us``/``link_id`` are None if unsigned.

    (A NamedTuple rather than a dataclass: it is built once per received frame and is cheaper to build.)
    """

    sysid: int
    compid: int
    seq: int
    msgid: int
    signed: bool
    link_id: int | None
    timestamp_10us: int | None
    length: int


class Decoded(NamedTuple):
    header: FrameHeader
    msg: m.Message


class Codec:
    """MAVLink 2 encoder/decoder of one link end.

    Args:
        sysid, compid: this end's MAVLink system/component id (1..255 / 0..255).
        key: the swarm's 32-byte signing key, or None to run unsigned (logged as a warning).
        link_id: signing link id (0..255) of this end's outgoing frames.
        accept_unsigned: with a key, still accept unsigned frames (default False: rejected).
        replay_window: how many recent timestamps per stream are remembered, so frames
            reordered by up to this many are still accepted once (see protocol.signing).
        clock: time source in MAVLink signing units (10 us since 2015), for tests.
        clock_offset_s: shift this codec's outgoing signing timestamps (seconds), as a host
            whose clock is off would (tests of the clock tolerance; protocol.signing).

    Not thread-safe: one Codec per thread (the Bus keeps the encode and decode sides
    under locks of their own).
    """

    def __init__(
        self,
        sysid: int,
        compid: int = 1,
        key: bytes | None = None,
        link_id: int = 0,
        *,
        accept_unsigned: bool = False,
        replay_window: int = 32,
        clock: Callable[[], int] = now_10us,
        clock_offset_s: float = 0.0,
    ) -> None:
        if not (isinstance(sysid, int) and 1 <= sysid <= 255):
            raise ValueError(f"sysid must be 1..255 (got {sysid!r})")
        if not (isinstance(compid, int) and 0 <= compid <= 255):
            raise ValueError(f"compid must be 0..255 (got {compid!r})")
        if not (isinstance(link_id, int) and 0 <= link_id <= 255):
            raise ValueError(f"link_id must be 0..255 (got {link_id!r})")
        self.sysid = sysid
        self.compid = compid
        self.link_id = link_id
        self.key = None if key is None else check_key(key)
        self.accept_unsigned = accept_unsigned or self.key is None
        self._hbase = _sha256(self.key) if self.key is not None else None  # sha256 state after the key
        if self.key is None:
            log.warning(
                "MAVLink signing is OFF for sysid %d: frames are sent unsigned and any frame is accepted. "
                "Debugging runs only.",
                sysid,
            )
        self._seqs: dict[str | None, int] = {}
        if not math.isfinite(clock_offset_s):
            raise ValueError(f"clock_offset_s must be finite (got {clock_offset_s!r})")
        self._clock = SenderClock(round(clock_offset_s * 100_000))
        self._guard = ReplayGuard(replay_window, clock)
        self._now = clock
        self.seq = SeqTracker()
        self.tx_frames = 0
        self.rx_frames = 0
        self.rejected: dict[str, int] = {r: 0 for r in REJECT_REASONS}

    @property
    def signing(self) -> bool:
        return self.key is not None

    # ----------------------------------------------------------------- encode
    def encode(self, msg: m.Message, channel: str | None = None) -> bytes:
        """Validate ``msg`` and return one signed MAVLink 2 frame; advances the sequence number.

        ``channel``: sequence numbers are counted per channel (the Bus passes the Zenoh key,
        so a receiver of one key sees a gap-free sequence). Raises EncodeError (a
        ProtocolError and ValueError) naming the offending field.
        """
        lay = LAYOUTS.get(type(msg))
        if lay is None:
            raise EncodeError(f"not a protocol message: {type(msg).__name__}")
        payload = lay.pack(msg)
        return self._frame(lay.msgid, lay.crc_extra_b, payload, channel)

    def _frame(self, msgid: int, crc_extra_b: bytes, payload: bytes, channel: str | None = None) -> bytes:
        seq = self._seqs.get(channel, 0)
        plen = len(payload)
        while plen > 1 and payload[plen - 1] == 0:  # MAVLink 2 trailing-zero truncation
            plen -= 1
        payload = payload[:plen]
        signed = self.key is not None
        hdr = _HEADER.pack(
            STX_V2, plen, IFLAG_SIGNED if signed else 0, 0, seq, self.sysid, self.compid, msgid & 0xFFFF, msgid >> 16
        )
        body = hdr + payload
        crc = _mcrf4xx(crc_extra_b, _mcrf4xx(body[1:]))
        frame = body + crc.to_bytes(2, "little")
        if signed:
            frame += _SIGN_TAIL.pack(self.link_id, self._clock.next())[:7]
            h = self._hbase.copy()
            h.update(frame)
            frame += h.digest()[:6]
        self._seqs[channel] = (seq + 1) & 0xFF
        self.tx_frames += 1
        return frame

    # ----------------------------------------------------------------- decode
    def decode(
        self,
        data: bytes | bytearray | memoryview,
        expected_sender: int | tuple[int, int] | None = None,
        channel: str | None = None,
    ) -> Decoded:
        """Parse and check one complete frame. Raises only DecodeError (``.reason`` tags it).

        ``expected_sender``: sysid, or (sysid, compid), that must have sent the frame.
        ``channel``: the receiving subscription (the Bus passes its key). Sequence counters
        (:attr:`seq`) are kept per (channel, sysid, compid) and the anti-replay state per
        (channel, link_id, sysid, compid), so two overlapping subscriptions of one process
        each accept the same genuine sample once.
        """
        try:
            out = self._decode(data, expected_sender, channel)
        except DecodeError as e:
            self.rejected[e.reason] = self.rejected.get(e.reason, 0) + 1
            raise
        except Exception as e:  # pragma: no cover - defensive: the contract is DecodeError only
            self.rejected["bad_value"] += 1
            raise DecodeError("bad_value", f"unexpected {type(e).__name__}: {e}") from e
        self.rx_frames += 1
        h = out.header
        self.seq.update((h.sysid, h.compid) if channel is None else (channel, h.sysid, h.compid), h.seq)  # type: ignore[arg-type]
        return out

    def _decode(self, data: Any, expected_sender: Any, channel: str | None) -> Decoded:
        if not isinstance(data, bytes):
            try:
                data = bytes(data)
            except Exception:
                raise DecodeError("bad_value", f"not bytes: {type(data).__name__}") from None
        n = len(data)
        if n == 0:
            raise DecodeError("truncated", "empty frame")
        stx = data[0]
        if stx != STX_V2:
            if stx == STX_V1:
                raise DecodeError("bad_magic", "MAVLink 1 frame (0xFE); only MAVLink 2 is accepted")
            raise DecodeError("bad_magic", f"start byte 0x{stx:02X} is not MAVLink 2 (0xFD)")
        if n < MIN_FRAME:
            raise DecodeError("truncated", f"{n} bytes, shorter than a MAVLink 2 header + CRC")
        mlen = data[1]
        iflags = data[2]
        if iflags & ~IFLAG_SIGNED:
            raise DecodeError("bad_flags", f"unknown incompat_flags 0x{iflags:02X}")
        signed = bool(iflags & IFLAG_SIGNED)
        expected = HEADER_LEN + mlen + CRC_LEN + (SIGNATURE_LEN if signed else 0)
        if n < expected:
            raise DecodeError("truncated", f"{n} bytes, header announces {expected}")
        if n > expected:
            raise DecodeError("bad_length", f"{n} bytes, header announces {expected} ({n - expected} trailing)")
        msgid = data[7] | (data[8] << 8) | (data[9] << 16)
        lay = LAYOUTS_BY_ID.get(msgid)
        if lay is None:
            raise DecodeError("unknown_id", f"message id {msgid} is not handled by this protocol")
        end = HEADER_LEN + mlen
        crc = _mcrf4xx(lay.crc_extra_b, _mcrf4xx(data[1:end]))
        if crc != data[end] | (data[end + 1] << 8):
            raise DecodeError("bad_crc", f"CRC mismatch for {lay.name} (id {msgid})")
        sysid, compid, seq = data[5], data[6], data[4]
        link_id = ts = None
        if signed:
            link_id = data[end + 2]
            ts = int.from_bytes(data[end + 3 : end + 9], "little")
            if self.key is not None:
                h = self._hbase.copy()
                h.update(data[:-6])
                if not _compare(h.digest()[:6], data[-6:]):
                    raise SigningError("bad_signature", f"{lay.name} from {sysid}/{compid}: signature does not match the key")
                # only an authenticated frame may touch the anti-replay state
                why = self._guard.check((channel, link_id, sysid, compid), ts)  # type: ignore[arg-type]
                if why is not None:
                    if why == "stale_timestamp":
                        behind = (self._now() - ts) / 100_000
                        raise SigningError(why, f"{lay.name} from {sysid}/{compid} is signed {behind:.1f} s behind this "
                                                f"host's clock (the limit is {STALE_LIMIT_10US / 100_000:.0f} s): that "
                                                "host's clock is off; synchronise the hosts' clocks (NTP, chrony)")
                    raise SigningError(why, f"{lay.name} from {sysid}/{compid} link {link_id} timestamp {ts}")
        elif not self.accept_unsigned:
            raise SigningError("unsigned", f"unsigned {lay.name} from {sysid}/{compid}")
        if expected_sender is not None:
            if isinstance(expected_sender, tuple):
                ok = (sysid, compid) == expected_sender
            else:
                ok = sysid == expected_sender
            if not ok:
                raise DecodeError("wrong_sender", f"{lay.name} from {sysid}/{compid}, expected {expected_sender}")
        payload = data[HEADER_LEN:end]
        if mlen < lay.wire_len:
            payload = payload + bytes(lay.wire_len - mlen)
        elif mlen > lay.wire_len:
            payload = payload[: lay.wire_len]  # extension fields of a newer dialect: ignored
        msg = lay.unpack(payload)
        # tuple.__new__ directly: NamedTuple's generated __new__ is a Python frame per call
        return _tnew(Decoded, (_tnew(FrameHeader, (sysid, compid, seq, msgid, signed, link_id, ts, n)), msg))

    # ----------------------------------------------------------------- counters
    def counters(self) -> dict[str, Any]:
        """tx/rx totals, rejections by reason, and sequence counters (totals and per sender)."""
        seq = self.seq.totals()
        return {
            "tx": self.tx_frames,
            "rx": self.rx_frames,
            "rejected": sum(self.rejected.values()),
            "rejected_by_reason": {k: v for k, v in self.rejected.items() if v},
            "lost": seq["lost"],
            "duplicated": seq["duplicated"],
            "reordered": seq["reordered"],
            "per_sender": {"|".join(map(str, k)): v for k, v in self.seq.counters().items()},
        }


def split_frames(data: bytes) -> list[bytes]:
    """Cut a concatenation of MAVLink 2 frames (a history reply) into frames, by their length
    bytes; a tail that is not a whole frame is returned last as it is (its decode says why)."""
    out: list[bytes] = []
    i, n = 0, len(data)
    while i < n:
        if data[i] != STX_V2 or i + 3 > n:
            out.append(data[i:])
            break
        size = HEADER_LEN + data[i + 1] + CRC_LEN + (SIGNATURE_LEN if data[i + 2] & IFLAG_SIGNED else 0)
        out.append(data[i:i + size])
        i += size
    return out


def peek_header(data: bytes) -> FrameHeader | None:
    """Header fields of a frame without any check (for the recorder's indexing); None if too short."""
    if len(data) < MIN_FRAME or data[0] != STX_V2:
        return None
    signed = bool(data[2] & IFLAG_SIGNED)
    end = HEADER_LEN + data[1]
    link_id = ts = None
    if signed and len(data) >= end + CRC_LEN + SIGNATURE_LEN:
        link_id = data[end + 2]
        ts = int.from_bytes(data[end + 3 : end + 9], "little")
    return FrameHeader(data[5], data[6], data[4], data[7] | (data[8] << 8) | (data[9] << 16), signed, link_id, ts, len(data))


# --------------------------------------------------------------------------- pymavlink interop
#
# The full generated pymavlink module (common.xml and all) costs ~75 MB and 0.25 s to import, so
# the codec runs on the compact layout table instead, and pymavlink interop (FixedSigningMAVLink,
# make_pymavlink, dialect) lives in protocol/pymavlink_compat.py, loaded on first use.

_LAZY = {"FixedSigningMAVLink", "make_pymavlink", "dialect"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        from protocol import pymavlink_compat

        return getattr(pymavlink_compat, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
