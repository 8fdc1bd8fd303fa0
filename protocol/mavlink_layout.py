"""Per-message wire layouts of the project's MAVLink 2 messages, and their value checks.

For each message class of :mod:`protocol.messages`: the field order, struct format and CRC_EXTRA
from the generated table (protocol/dialect/layouts.py, made from formation.xml), the value rules
(finite floats, ints that fit their wire type, the constraints below), and the compiled
``pack``/``unpack`` of each layout. :class:`protocol.mavlink.Codec` frames, signs and checks
what these produce; nothing here knows about frames.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, fields
from typing import Any

from protocol import messages as m
from protocol.dialect.layouts import LAYOUTS as _GEN_LAYOUTS
from protocol.errors import DecodeError, EncodeError

__all__ = ["LAYOUTS", "LAYOUTS_BY_ID", "MESSAGE_NAMES"]

_tnew = tuple.__new__
_F32_MAX = 3.4028234663852886e38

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
    m.OperatorHold: {"hold": _BOOL},
    m.LeaderWaypoints: {"count": _COUNT},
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
    m.OperatorHold: _Gen(_GEN_LAYOUTS["OPERATOR_HOLD"]),
    m.LeaderWaypoints: _Gen(_GEN_LAYOUTS["LEADER_WAYPOINTS"]),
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


