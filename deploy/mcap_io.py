"""MCAP layout of the project's logs: writing (recorder), reading (report, replay), recovery.

Layout (docs/log.md has the full table):

=============================  ==========  ==============  =========================================
topic                          encoding    schema          content
=============================  ==========  ==============  =========================================
``<key>``                      mavlink2    ``formation``   the frame exactly as it travelled on Zenoh
                                           (mavlink-xml)   key ``<key>`` (one channel per concrete key)
``<key>/json``                 json        jsonschema      the recorder's decoding of that frame:
                                                           message fields, ``_mavlink`` header,
                                                           ``_error`` {reason, detail} if rejected
``swarm/<s>/alive/<id>``       json        jsonschema      liveliness token PUT/DELETE events
``_recorder/rejected``         json        jsonschema      one record per rejected frame (key, index,
                                                           reason, detail)
``_recorder/stats``            json        jsonschema      the recorder's counters, once a second
=============================  ==========  ==============  =========================================

Times: ``log_time`` = receive time at the recorder (ns since the Unix epoch); ``publish_time`` =
the frame's MAVLink signing timestamp converted to Unix ns if it is signed, else the receive
time. ``sequence`` = the recorder's receive index on that key (0, 1, 2, ...), the same on the raw
and the JSON message of a frame, so the two can be paired (the MAVLink sequence number is in the
frame itself).

Metadata records: ``run`` (swarm, start time, host, pid, argv, recorder options), ``versions``
(package versions), ``scenario`` (name, seed, source, ``json`` = the msgpack scenario as JSON),
``launcher`` (``--meta KEY=VALUE`` pairs), ``recorder.summary`` (written at a clean finish),
``recovery`` (written by ``--recover``).
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field, fields
from operator import attrgetter
from pathlib import Path
from typing import Any, Iterator

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from protocol import mavlink as _mav

__all__ = [
    "RAW_ENCODING",
    "DIALECT_SCHEMA_NAME",
    "DIALECT_SCHEMA_ENCODING",
    "JSON_SUFFIX",
    "REJECTED_TOPIC",
    "STATS_TOPIC",
    "LogWriter",
    "LogContents",
    "read_log",
    "recover",
    "message_to_json",
    "is_raw_channel",
]

RAW_ENCODING = "mavlink2"
DIALECT_SCHEMA_NAME = "formation"
DIALECT_SCHEMA_ENCODING = "mavlink-xml"
JSON_SUFFIX = "/json"
REJECTED_TOPIC = "_recorder/rejected"
STATS_TOPIC = "_recorder/stats"
PROFILE = "formation-mavlink"

DEFAULT_CHUNK_SIZE = 256 * 1024
DEFAULT_FLUSH_PERIOD_S = 0.25

MESSAGE_NAME: dict[int, str] = dict(_mav.MESSAGE_NAMES)

_DIALECT_XML = Path(_mav.__file__).resolve().parent / "dialect" / "formation.xml"


# --------------------------------------------------------------------------- JSON schemas


def _json_type(kind: str, count: int, rule: str | None) -> dict[str, Any]:
    if kind == "int":
        t: dict[str, Any] = {"type": "boolean"} if rule == "bool" else {"type": "integer"}
    else:
        t = {"type": "number"}
    if count:
        return {"type": "array", "items": t, "minItems": count, "maxItems": count}
    return t


_HEADER_SCHEMA = {
    "type": "object",
    "description": "MAVLink 2 frame header as received",
    "properties": {
        "sysid": {"type": "integer"},
        "compid": {"type": "integer"},
        "seq": {"type": "integer"},
        "msgid": {"type": "integer"},
        "signed": {"type": "boolean"},
        "link_id": {"type": ["integer", "null"]},
        "timestamp_10us": {"type": ["integer", "null"]},
        "length": {"type": "integer"},
    },
}
_ERROR_SCHEMA = {
    "type": "object",
    "description": "present when the recorder rejected the frame (it is still in the raw channel)",
    "properties": {"reason": {"type": "string"}, "detail": {"type": "string"}},
}


def message_json_schema(msgid: int | None) -> tuple[str, bytes]:
    """(schema name, JSON schema bytes) of the JSON view of a message id (None: unknown frame)."""
    lay = _mav.LAYOUTS_BY_ID.get(msgid) if msgid is not None else None
    props: dict[str, Any] = {"_msg": {"type": "string"}, "_mavlink": _HEADER_SCHEMA, "_error": _ERROR_SCHEMA}
    if lay is None:
        name = f"{DIALECT_SCHEMA_NAME}.frame"
    else:
        name = f"{DIALECT_SCHEMA_NAME}.{lay.name}"
        for f in lay.fields:
            props[f.name] = _json_type(f.kind, f.count, f.rule)
    schema = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": name, "type": "object",
              "properties": props}
    return name, json.dumps(schema).encode()


_ALIVE_SCHEMA = json.dumps({
    "title": "formation.liveliness", "type": "object",
    "properties": {"alive": {"type": "boolean"}, "sysid": {"type": ["integer", "null"]},
                   "key": {"type": "string"}},
}).encode()
_REJECTED_SCHEMA = json.dumps({
    "title": "formation.rejected", "type": "object",
    "properties": {"key": {"type": "string"}, "index": {"type": "integer"}, "reason": {"type": "string"},
                   "detail": {"type": "string"}, "sysid": {"type": ["integer", "null"]}},
}).encode()
_STATS_SCHEMA = json.dumps({"title": "formation.recorder_stats", "type": "object"}).encode()


def _json_plan(cls: type) -> tuple[Any, tuple[str, ...], tuple[int, ...], tuple[int, ...]]:
    names = tuple(f.name for f in fields(cls))
    lay = _mav.LAYOUTS.get(cls)
    by_name = {f.name: f for f in lay.fields} if lay is not None else {}
    lists = tuple(i for i, n in enumerate(names) if n in by_name and by_name[n].count)
    enums = tuple(i for i, n in enumerate(names) if n in by_name and by_name[n].rule == "enum")
    getter = attrgetter(*names) if len(names) > 1 else (lambda m, _g=attrgetter(names[0]): (_g(m),))
    return getter, names, lists, enums


_JSON_PLANS: dict[type, tuple[Any, tuple[str, ...], tuple[int, ...], tuple[int, ...]]] = {}


def message_to_json(msg: Any) -> dict[str, Any]:
    """Plain dict of a protocol dataclass (enums as ints, tuples as lists), fields in their order.

    The recorder calls it for every frame, so the field names and which of them are arrays or
    enums are worked out once per message type (the generated layout says which)."""
    plan = _JSON_PLANS.get(type(msg))
    if plan is None:
        plan = _JSON_PLANS[type(msg)] = _json_plan(type(msg))
    getter, names, lists, enums = plan
    values = getter(msg)
    if not lists and not enums:
        return dict(zip(names, values))
    values = list(values)
    for i in lists:
        values[i] = list(values[i])
    for i in enums:
        values[i] = int(values[i])
    return dict(zip(names, values))


def header_to_json(h: _mav.FrameHeader) -> dict[str, Any]:
    return h._asdict()


def is_raw_channel(ch: Channel) -> bool:
    return ch.message_encoding == RAW_ENCODING


# --------------------------------------------------------------------------- writer


class LogWriter:
    """Thread-safe MCAP writer with one channel per topic, created on first use.

    ``flush_period_s``: :meth:`maybe_flush` finishes the chunk in progress and flushes the file
    when that long has passed since the last flush, so a killed writer loses at most about one
    period of messages. Chunks are zstd-compressed and at most ``chunk_size`` bytes.
    """

    def __init__(self, path: str | Path, *, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 flush_period_s: float = DEFAULT_FLUSH_PERIOD_S, compression: str = "zstd") -> None:
        self.path = Path(path)
        self._f = open(self.path, "wb")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self._w = Writer(self._f, chunk_size=chunk_size, compression=comp)
        self._w.start(profile=PROFILE, library="bearing-formation deploy.record")
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.flush_period_s = flush_period_s
        self._last_flush = time.monotonic()
        self.messages = 0
        self.flushes = 0
        self._finished = False

    # ---- registries
    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._schemas[name] = self._w.register_schema(name, encoding, data)
        return sid

    def _dialect_schema(self) -> int:
        return self._schema(DIALECT_SCHEMA_NAME, DIALECT_SCHEMA_ENCODING, _DIALECT_XML.read_bytes())

    def raw_channel(self, key: str) -> int:
        cid = self._channels.get(key)
        if cid is None:
            with self._lock:
                cid = self._channels.get(key)
                if cid is None:
                    cid = self._channels[key] = self._w.register_channel(
                        key, RAW_ENCODING, self._dialect_schema(), {"zenoh_key": key, "view": key + JSON_SUFFIX})
        return cid

    def json_channel(self, topic: str, schema_name: str, schema_data: bytes, metadata: dict[str, str] | None = None) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            with self._lock:
                cid = self._channels.get(topic)
                if cid is None:
                    sid = self._schema(schema_name, "jsonschema", schema_data)
                    cid = self._channels[topic] = self._w.register_channel(topic, "json", sid, metadata or {})
        return cid

    def view_channel(self, key: str, msgid: int | None) -> int:
        """The ``<key>/json`` channel; its schema is the one of the first frame seen on the key."""
        topic = key + JSON_SUFFIX
        cid = self._channels.get(topic)
        if cid is None:
            name, data = message_json_schema(msgid)
            cid = self.json_channel(topic, name, data, {"zenoh_key": key, "raw": key})
        return cid

    def alive_channel(self, key: str) -> int:
        return self.json_channel(key, "formation.liveliness", _ALIVE_SCHEMA, {"zenoh_key": key, "kind": "liveliness"})

    def rejected_channel(self) -> int:
        return self.json_channel(REJECTED_TOPIC, "formation.rejected", _REJECTED_SCHEMA)

    def stats_channel(self) -> int:
        return self.json_channel(STATS_TOPIC, "formation.recorder_stats", _STATS_SCHEMA)

    # ---- records
    def add(self, channel_id: int, data: bytes, log_ns: int, publish_ns: int, sequence: int = 0) -> None:
        with self._lock:
            self._w.add_message(channel_id, log_ns, data, publish_ns, sequence & 0xFFFFFFFF)
            self.messages += 1

    def add_json(self, channel_id: int, obj: Any, log_ns: int, publish_ns: int | None = None, sequence: int = 0) -> None:
        self.add(channel_id, json.dumps(obj, separators=(",", ":")).encode(), log_ns,
                 log_ns if publish_ns is None else publish_ns, sequence)

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """Metadata record; non-string values are JSON-encoded. Written to disk at once."""
        clean = {str(k): v if isinstance(v, str) else json.dumps(v) for k, v in data.items()}
        with self._lock:
            self._w.add_metadata(name, clean)
            self._w.flush()
            self._last_flush = time.monotonic()

    def flush(self) -> None:
        with self._lock:
            if self._finished:
                return
            self._w.flush()
            self.flushes += 1
            self._last_flush = time.monotonic()

    def maybe_flush(self) -> bool:
        if time.monotonic() - self._last_flush >= self.flush_period_s:
            self.flush()
            return True
        return False

    def finish(self) -> None:
        with self._lock:
            if self._finished:
                return
            self._finished = True
            self._w.finish()
            self._f.flush()
            self._f.close()

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()


# --------------------------------------------------------------------------- reading


@dataclass
class LogContents:
    """Everything in a log, in file order. ``complete``: the file has its summary (clean finish)."""

    path: Path
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: list[Attachment] = field(default_factory=list)
    complete: bool = False
    error: str | None = None

    def topic_of(self, msg: Message) -> str:
        return self.channels[msg.channel_id].topic

    def by_topic(self) -> dict[str, list[Message]]:
        out: dict[str, list[Message]] = {}
        for m in self.messages:
            out.setdefault(self.channels[m.channel_id].topic, []).append(m)
        return out

def iter_records(path: str | Path) -> Iterator[Any]:
    """Records of the file in order (the NonSeekingReader's view). Raises at a cut."""
    with open(path, "rb") as f:
        yield from StreamReader(f, record_size_limit=1 << 30).records


def read_log(path: str | Path) -> LogContents:
    """Read every complete record of a log, finished or cut (a killed recorder).

    A finished file is checked to open with its index (``make_reader(...).get_summary()``);
    a cut one is read record by record until the cut, and ``error`` says where it stopped.
    """
    out = LogContents(Path(path))
    try:
        for rec in iter_records(path):
            if isinstance(rec, Schema):
                out.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                out.channels[rec.id] = rec
            elif isinstance(rec, Message):
                if rec.channel_id in out.channels:
                    out.messages.append(rec)
            elif isinstance(rec, Metadata):
                out.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Attachment):
                out.attachments.append(rec)
            elif isinstance(rec, Footer):
                out.complete = True
    except (McapError, EOFError, ValueError, OSError, Exception) as e:  # a cut file ends in any of these
        out.error = f"{type(e).__name__}: {e}"
        out.complete = False
    if out.complete:
        try:
            with open(path, "rb") as f:
                out.complete = make_reader(f).get_summary() is not None
        except Exception as e:  # pragma: no cover - footer present but summary unreadable
            out.complete = False
            out.error = f"summary unreadable: {e}"
    return out


def recover(cut: str | Path, out_path: str | Path) -> dict[str, Any]:
    """Rewrite a cut log (killed writer) into a finished, indexed file. Returns what was salvaged."""
    log = read_log(cut)
    schema_map: dict[int, int] = {}
    chan_map: dict[int, int] = {}
    with open(out_path, "wb") as f:
        w = Writer(f, chunk_size=1024 * 1024, compression=CompressionType.ZSTD)
        w.start(profile=PROFILE, library="bearing-formation deploy.record --recover")
        for sid, s in sorted(log.schemas.items()):
            schema_map[sid] = w.register_schema(s.name, s.encoding, s.data)
        for cid, c in sorted(log.channels.items()):
            chan_map[cid] = w.register_channel(c.topic, c.message_encoding, schema_map.get(c.schema_id, 0), dict(c.metadata))
        for name, md in log.metadata.items():
            w.add_metadata(name, md)
        for m in log.messages:
            w.add_message(chan_map[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
        for a in log.attachments:
            w.add_attachment(a.log_time, a.create_time, a.name, a.media_type, a.data)
        last = max((m.log_time for m in log.messages), default=0)
        info = {
            "source": str(cut),
            "source_complete": log.complete,
            "stopped_at": log.error or "",
            "messages": len(log.messages),
            "channels": len(log.channels),
            "metadata_records": len(log.metadata),
            "last_log_time_ns": last,
            "recovered_at_ns": time.time_ns(),
        }
        w.add_metadata("recovery", {k: v if isinstance(v, str) else json.dumps(v) for k, v in info.items()})
        w.finish()
    return info
