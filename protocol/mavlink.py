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
from dataclasses import dataclass, fields
from typing import Any, Callable, NamedTuple

from fastcrc import crc16 as _crc16

from protocol import messages as m
from protocol.dialect.layouts import LAYOUTS as _GEN_LAYOUTS
from protocol.errors import DecodeError, EncodeError, SigningError
from protocol.seq import SeqTracker
from protocol.signing import ReplayGuard, SenderClock, check_key, now_10us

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
_F32_MAX = 3.4028234663852886e38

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


# --------------------------------------------------------------------------- layouts

_NONNEG = "nonneg"
_POS = "pos"
_BOOL = "bool"
_ENUM = "enum"
_COUNT = "count"  # number of used entries of the message's arrays: <= their length

# extra value constraints on top of "float fields are finite, ints fit their wire type"
_CONSTRAINTS: dict[type, dict[str, str]] = {
    m.Tick: {"sim_time_s": _NONNEG, "dt_s": _POS},
    m.LandmarkBearing: {"variance_rad2": _NONNEG, "valid": _BOOL},
    m.RelativeObservation: {"variance_phi_rad2": _NONNEG, "variance_alpha_rad2": _NONNEG, "valid": _BOOL},
    m.PoseEstimate: {"n_eff": _NONNEG, "observability_sv": _NONNEG},
    m.AgentStatus: {"mode": _ENUM},
    m.TruePoses: {"count": _COUNT},
    m.FaultEvent: {"sim_time_s": _NONNEG, "at_s": _NONNEG},
}
_COV_DIAG = (0, 3, 5)  # xx, yy, tt in the upper-triangle layout

_INT_RANGES = {
    "uint8_t": (0, 0xFF),
    "uint16_t": (0, 0xFFFF),
    "uint32_t": (0, 0xFFFFFFFF),
    "uint64_t": (0, 0xFFFFFFFFFFFFFFFF),
    "int8_t": (-0x80, 0x7F),
    "int16_t": (-0x8000, 0x7FFF),
    "int32_t": (-0x80000000, 0x7FFFFFFF),
    "int64_t": (-0x8000000000000000, 0x7FFFFFFFFFFFFFFF),
    "char": (0, 0xFF),
}


@dataclass(frozen=True, slots=True)
class _Field:
    name: str
    kind: str  # "int", "f32", "f64"
    count: int  # 0 for a scalar
    lo: int
    hi: int
    rule: str | None


class _Layout:
    """Wire layout of one message type, from the generated layout table (protocol/dialect/layouts.py)."""

    __slots__ = (
        "cls", "msgid", "name", "crc_extra", "crc_extra_b", "struct", "wire_len", "fields", "ctor_index", "nflat",
        "pack", "unpack",
    )

    def __init__(self, cls: type, gen: Any) -> None:
        self.cls = cls
        self.msgid = gen.id
        self.name = gen.msgname
        self.crc_extra = gen.crc_extra
        self.crc_extra_b = bytes((gen.crc_extra,))
        self.struct = gen.unpacker
        self.wire_len = gen.unpacker.size
        names = [f.name for f in fields(cls)]
        if sorted(names) != sorted(gen.fieldnames):
            raise RuntimeError(f"{cls.__name__} fields {names} != dialect {gen.msgname} fields {gen.fieldnames}")
        types = dict(zip(gen.fieldnames, gen.fieldtypes))
        rules = _CONSTRAINTS.get(cls, {})
        out = []
        arrays = [n for n in gen.array_lengths if n]
        for i, name in enumerate(gen.ordered_fieldnames):
            t = types[name]
            kind = "f64" if t == "double" else "f32" if t == "float" else "int"
            lo, hi = _INT_RANGES.get(t, (0, 0))
            rule = rules.get(name)
            if rule == _COUNT:
                hi = min(hi, *arrays)
            out.append(_Field(name, kind, gen.array_lengths[i], lo, hi, rule))
        self.fields = tuple(out)
        self.nflat = sum(max(1, f.count) for f in out)
        # dataclass positional order -> index into self.fields
        wire_names = [f.name for f in out]
        self.ctor_index = tuple(wire_names.index(n) for n in names)


class _Gen:
    """One entry of the generated layout table, shaped like pymavlink's message class attributes."""

    def __init__(self, entry: dict) -> None:
        self.id = entry["id"]
        self.msgname = entry["msgname"]
        self.crc_extra = entry["crc_extra"]
        self.unpacker = struct.Struct(entry["format"])
        self.fieldnames = entry["fieldnames"]
        self.fieldtypes = entry["fieldtypes"]
        self.ordered_fieldnames = entry["ordered_fieldnames"]
        self.array_lengths = entry["array_lengths"]


_GEN_CLASSES = {
    m.Tick: _Gen(_GEN_LAYOUTS["FORMATION_TICK"]),
    m.LandmarkBearing: _Gen(_GEN_LAYOUTS["LANDMARK_BEARING"]),
    m.RelativeObservation: _Gen(_GEN_LAYOUTS["RELATIVE_OBSERVATION"]),
    m.UnicycleCommand: _Gen(_GEN_LAYOUTS["UNICYCLE_COMMAND"]),
    m.PoseEstimate: _Gen(_GEN_LAYOUTS["POSE_ESTIMATE"]),
    m.RelativeStateEstimate: _Gen(_GEN_LAYOUTS["RELATIVE_STATE_ESTIMATE"]),
    m.AgentStatus: _Gen(_GEN_LAYOUTS["AGENT_STATUS"]),
    m.TruePose: _Gen(_GEN_LAYOUTS["TRUE_POSE"]),
    m.TruePoses: _Gen(_GEN_LAYOUTS["TRUE_POSES"]),
    m.FaultEvent: _Gen(_GEN_LAYOUTS["FAULT_EVENT"]),
    m.Heartbeat: _Gen(_GEN_LAYOUTS["HEARTBEAT"]),
}
LAYOUTS: dict[type, _Layout] = {cls: _Layout(cls, gen) for cls, gen in _GEN_CLASSES.items()}
LAYOUTS_BY_ID: dict[int, _Layout] = {lay.msgid: lay for lay in LAYOUTS.values()}
for _cls, _lay in LAYOUTS.items():
    if _cls.MSG_ID != _lay.msgid:  # pragma: no cover - guarded by tests
        raise RuntimeError(f"{_cls.__name__}.MSG_ID {_cls.MSG_ID} != dialect id {_lay.msgid}")

MESSAGE_NAMES: dict[int, str] = {msgid: lay.name for msgid, lay in LAYOUTS_BY_ID.items()}
"""Message id -> MAVLink name, for the messages this codec handles."""


def _bad_float(v: float, kind: str) -> str | None:
    if v != v:
        return "NaN"
    if v in (math.inf, -math.inf):
        return "infinite"
    if kind == "f32" and abs(v) > _F32_MAX:
        return "too large for float32"
    return None


def _finite_float(label: str, x: Any, kind: str) -> float:
    """``x`` as a float that fits ``kind`` ("f32" or "f64"), or EncodeError naming ``label``."""
    try:
        x = float(x)
    except (TypeError, ValueError):
        raise EncodeError(f"{label}: not a number ({x!r})") from None
    bad = _bad_float(x, kind)
    if bad:
        raise EncodeError(f"{label} is {bad} ({x!r})")
    return x


def _flatten(lay: _Layout, msg: Any) -> list:
    """Validated wire-ordered values of ``msg``; raises EncodeError naming the field."""
    vals: list = []
    name = lay.name
    for f in lay.fields:
        v = getattr(msg, f.name)
        if f.count:
            try:
                seq = tuple(v)
            except TypeError:
                raise EncodeError(f"{name}.{f.name}: expected a sequence of {f.count} numbers, got {type(v).__name__}") from None
            if len(seq) != f.count:
                raise EncodeError(f"{name}.{f.name}: expected {f.count} values, got {len(seq)}")
            if f.kind == "int":
                for j, x in enumerate(seq):
                    if isinstance(x, bool) or not isinstance(x, int):
                        raise EncodeError(f"{name}.{f.name}[{j}] must be an int (got {type(x).__name__} {x!r})")
                    if not f.lo <= x <= f.hi:
                        raise EncodeError(f"{name}.{f.name}[{j}]={x} out of range {f.lo}..{f.hi}")
                    vals.append(int(x))
                continue
            for j, x in enumerate(seq):
                x = _finite_float(f"{name}.{f.name}[{j}]", x, f.kind)
                if j in _COV_DIAG and f.name == "covariance" and x < 0.0:
                    raise EncodeError(f"{name}.{f.name}[{j}] is a variance and must be >= 0 (got {x!r})")
                vals.append(x)
            continue
        if f.kind == "int":
            if f.rule == _BOOL:
                if v not in (0, 1) or isinstance(v, float):
                    raise EncodeError(f"{name}.{f.name} must be a bool (got {v!r})")
                v = int(v)
            elif isinstance(v, bool) or not isinstance(v, int):
                raise EncodeError(f"{name}.{f.name} must be an int (got {type(v).__name__} {v!r})")
            if not f.lo <= v <= f.hi:
                if f.rule == _COUNT:
                    raise EncodeError(f"{name}.{f.name}={v} out of range {f.lo}..{f.hi} (the arrays hold {f.hi} entries)")
                raise EncodeError(f"{name}.{f.name}={v} out of range {f.lo}..{f.hi}")
            if f.rule == _ENUM:
                try:
                    m.FormationMode(v)
                except ValueError:
                    raise EncodeError(f"{name}.{f.name}={v} is not a FORMATION_MODE") from None
            vals.append(int(v))
        else:
            v = _finite_float(f"{name}.{f.name}", v, f.kind)
            if f.rule == _NONNEG and v < 0.0:
                raise EncodeError(f"{name}.{f.name} must be >= 0 (got {v!r})")
            if f.rule == _POS and not v > 0.0:
                raise EncodeError(f"{name}.{f.name} must be > 0 (got {v!r})")
            vals.append(v)
    return vals


def _unflatten(lay: _Layout, flat: tuple) -> Any:
    """Build the dataclass from wire-ordered values; raises DecodeError(bad_value)."""
    wire: list = []
    i = 0
    name = lay.name
    for f in lay.fields:
        if f.count:
            arr = flat[i : i + f.count]
            i += f.count
            if f.kind == "int":  # in range by its wire type
                wire.append(tuple(arr))
                continue
            for j, x in enumerate(arr):
                bad = _bad_float(x, f.kind)
                if bad:
                    raise DecodeError("bad_value", f"{name}.{f.name}[{j}] is {bad}")
                if f.name == "covariance" and j in _COV_DIAG and x < 0.0:
                    raise DecodeError("bad_value", f"{name}.{f.name}[{j}] is a variance < 0 ({x!r})")
            wire.append(tuple(arr))
            continue
        v = flat[i]
        i += 1
        if f.kind == "int":
            if f.rule == _BOOL:
                if v > 1:
                    raise DecodeError("bad_value", f"{name}.{f.name}={v} is not 0/1")
                v = bool(v)
            elif f.rule == _ENUM:
                try:
                    v = m.FormationMode(v)
                except ValueError:
                    raise DecodeError("bad_value", f"{name}.{f.name}={v} is not a FORMATION_MODE") from None
            elif f.rule == _COUNT and v > f.hi:
                raise DecodeError("bad_value", f"{name}.{f.name}={v} out of range {f.lo}..{f.hi} (the arrays hold {f.hi} entries)")
        else:
            bad = _bad_float(v, f.kind)
            if bad:
                raise DecodeError("bad_value", f"{name}.{f.name} is {bad}")
            if f.rule == _NONNEG and v < 0.0:
                raise DecodeError("bad_value", f"{name}.{f.name} must be >= 0 (got {v!r})")
            if f.rule == _POS and not v > 0.0:
                raise DecodeError("bad_value", f"{name}.{f.name} must be > 0 (got {v!r})")
        wire.append(v)
    return lay.cls(*[wire[k] for k in lay.ctor_index])


# --------------------------------------------------------------------------- fast paths
#
# Per message type, a generated straight-line pack / unpack function: one condition that
# accepts the common case (exact Python types, finite values, in range), else a fall back
# to the generic _flatten/_unflatten above, which convert or raise the error naming the
# field. In a ping-pong the codec runs with cold caches, where fewer bytecodes matter
# more than in a tight loop (figures: docs/protocol.md).

_MODES = tuple(m.FormationMode)


def _gen_fast(lay: _Layout) -> None:
    wire_vars: list[str] = []  # names in wire order, arrays expanded
    get_lines: list[str] = []
    enc_conds: list[str] = []
    dec_conds: list[str] = []
    ctor_expr: dict[str, str] = {}
    for f in lay.fields:
        if f.count:
            names = [f"f_{f.name}_{j}" for j in range(f.count)]
            wire_vars += names
            get_lines.append(f"    f_{f.name} = msg.{f.name}")
            get_lines.append(f"    if _type(f_{f.name}) is not tuple or len(f_{f.name}) != {f.count}:")
            get_lines.append("        return _pack(*_flatten(lay, msg))")
            get_lines.append(f"    {', '.join(names)}, = f_{f.name}")
            for j, n in enumerate(names):
                if f.kind == "int":  # in range by its wire type on decode
                    enc_conds.append(f"_type({n}) is int and {f.lo} <= {n} <= {f.hi}")
                    continue
                if f.kind == "f32":
                    enc_conds.append(f"_type({n}) is float and -_F32_MAX <= {n} <= _F32_MAX")
                else:
                    enc_conds.append(f"_type({n}) is float and -_INF < {n} < _INF")
                dec_conds.append(f"isfinite({n})")
                if f.name == "covariance" and j in _COV_DIAG:
                    enc_conds.append(f"{n} >= 0.0")
                    dec_conds.append(f"{n} >= 0.0")
            ctor_expr[f.name] = "(" + ", ".join(names) + ",)"
            continue
        n = f"f_{f.name}"
        wire_vars.append(n)
        get_lines.append(f"    {n} = msg.{f.name}")
        if f.kind == "int":
            if f.rule == _BOOL:
                enc_conds.append(f"({n} is True or {n} is False)")
                dec_conds.append(f"{n} <= 1")
                ctor_expr[f.name] = f"{n} == 1"
            elif f.rule == _ENUM:
                enc_conds.append(f"_type({n}) is _FM and 0 <= {n} < {len(_MODES)}")
                dec_conds.append(f"{n} < {len(_MODES)}")
                ctor_expr[f.name] = f"_MODES[{n}]"
            else:
                enc_conds.append(f"_type({n}) is int and {f.lo} <= {n} <= {f.hi}")
                if f.rule == _COUNT:
                    dec_conds.append(f"{n} <= {f.hi}")
                ctor_expr[f.name] = n
        else:
            if f.kind == "f32":
                enc_conds.append(f"_type({n}) is float and -_F32_MAX <= {n} <= _F32_MAX")
            else:
                enc_conds.append(f"_type({n}) is float and -_INF < {n} < _INF")
            dec_conds.append(f"isfinite({n})")
            if f.rule == _NONNEG:
                enc_conds.append(f"{n} >= 0.0")
                dec_conds.append(f"{n} >= 0.0")
            elif f.rule == _POS:
                enc_conds.append(f"{n} > 0.0")
                dec_conds.append(f"{n} > 0.0")
            ctor_expr[f.name] = n
    ctor_args = ", ".join(ctor_expr[lay.fields[i].name] for i in lay.ctor_index)
    wv = ", ".join(wire_vars)
    src = ["def pack(msg):"] + get_lines
    src.append(f"    if {' and '.join(enc_conds) or 'True'}:")
    src.append(f"        return _pack({wv})")
    src.append("    return _pack(*_flatten(lay, msg))")
    src.append("def unpack(payload):")
    src.append(f"    {wv}, = _unpack(payload)")
    src.append(f"    if {' and '.join(dec_conds) or 'True'}:")
    src.append(f"        return _cls({ctor_args})")
    src.append(f"    return _unflatten(lay, ({wv},))")
    ns: dict[str, Any] = {
        "lay": lay, "_pack": lay.struct.pack, "_unpack": lay.struct.unpack, "_cls": lay.cls,
        "_flatten": _flatten, "_unflatten": _unflatten, "isfinite": math.isfinite, "_F32_MAX": _F32_MAX,
        "_INF": math.inf, "_type": type, "_FM": m.FormationMode, "_MODES": _MODES,
    }
    exec(compile("\n".join(src), f"<protocol.mavlink fast {lay.name}>", "exec"), ns)
    lay.pack = ns["pack"]
    lay.unpack = ns["unpack"]


for _lay in LAYOUTS.values():
    _gen_fast(_lay)


# --------------------------------------------------------------------------- codec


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
        self._clock = SenderClock()
        self._guard = ReplayGuard(replay_window, clock)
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
