"""The Zenoh transport (eclipse-zenoh 1.10): :class:`ZenohTransport` over a ``zenoh.Session``.

* :func:`make_config` builds the project's Zenoh config (a peer on 127.0.0.1, multicast scouting
  off, shared memory off, connect retry);
* a :class:`ZenohReceiver` is a subscriber with a ``zenoh.handlers.RingChannel``: samples wait in
  Zenoh's own ring and are taken on the consumer's thread, with no Python callback thread and no
  hand-over between Python threads per sample. zenoh-python has no receive with a timeout, so a
  deadline is an alarm: one daemon thread per transport puts a session-local wake-up sample (an
  8-byte random token of the receiver, shorter than any MAVLink frame) on the receiver's key when
  the deadline passes.

Zenoh's threads: :data:`ZENOH_RUNTIME_DEFAULT` is put in the environment (unless it already has
``ZENOH_RUNTIME``) when the first session opens, which is when Zenoh starts its runtimes.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import socket
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import zenoh

from protocol import keys as _keys
from protocol.transport.base import Handle, QueryError, Receiver, Sample, Sender, Transport
from protocol.transport.keyexpr import is_concrete

log = logging.getLogger(__name__)

__all__ = ["ZenohTransport", "STREAM_QOS", "StreamQoS", "stream_qos", "make_config", "load_config_file", "open_session", "free_tcp_endpoint", "LOOPBACK_LISTEN", "ZENOH_RUNTIME_DEFAULT"]

LOOPBACK_LISTEN = "tcp/127.0.0.1:0"

ROUTER_WAIT_BEFORE_DROP_US = 50
"""A router's ``congestion_control/drop/wait_before_drop`` (us): :func:`make_config` in router mode."""
ROUTER_LEASE_MS = 2000
"""A router's ``transport/link/tx/lease`` (ms): :func:`make_config` in router mode."""
DATA_QUEUE_BATCHES = 16
"""``transport/link/tx/queue/size/data`` of every session (Zenoh's maximum; its default is 2)."""
"""A router's ``congestion_control/drop/wait_before_drop`` (us): :func:`make_config` in router mode."""

ZENOH_RUNTIME_DEFAULT = "(rx: (handover: net), acc: (handover: net), net: (worker_threads: 1))"
"""Zenoh's runtime layout for this project's processes (RON, read by Zenoh when its runtimes
start). By default Zenoh reads a link's socket on one runtime (``net`` for links this process
opened, ``acc`` for links it accepted) and hands each batch to another (``rx``), so every received
message wakes two or three threads; handing ``rx`` and ``acc`` over to one ``net`` worker lets the
thread woken by the socket deliver the sample (docs/processes.md has the figures). ``tx`` stays
separate: the publisher's thread would otherwise wait for the reader."""

_monotonic = time.monotonic
_tnew = tuple.__new__  # builds a Sample without a Python-level __new__ frame


CONFIG_PATH_KEYS = (
    ("transport", "link", "tls", "root_ca_certificate"),
    ("transport", "link", "tls", "listen_private_key"),
    ("transport", "link", "tls", "listen_certificate"),
    ("transport", "link", "tls", "connect_private_key"),
    ("transport", "link", "tls", "connect_certificate"),
    ("transport", "auth", "usrpwd", "dictionary_file"),
)
"""Keys of a Zenoh config that name files: :func:`load_config_file` resolves a relative path in
them against the config file's folder (Zenoh itself would take it relative to the working
directory), so a folder of configs and certificates can be copied anywhere."""


def load_config_file(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A Zenoh JSON5 config file as a dict, its relative file paths (:data:`CONFIG_PATH_KEYS`)
    made absolute against the file's folder. Raises FileNotFoundError, or ValueError naming the
    file for anything that is not a JSON5 object (Zenoh's YAML form is not read here)."""
    import json5

    p = Path(path)
    if p.suffix.lower() in (".yaml", ".yml"):
        raise ValueError(f"{p}: only JSON5 Zenoh configs are supported (not YAML)")
    text = p.read_text()  # FileNotFoundError for a missing file
    try:
        tree = json5.loads(text)
    except ValueError as e:
        raise ValueError(f"{p}: not valid JSON5: {e}") from None
    if not isinstance(tree, dict):
        raise ValueError(f"{p}: a Zenoh config must be a JSON5 object, got {type(tree).__name__}")
    for path_key in CONFIG_PATH_KEYS:
        node = tree
        for k in path_key[:-1]:
            node = node.get(k) if isinstance(node, dict) else None
        if isinstance(node, dict) and isinstance(node.get(path_key[-1]), str):
            f = Path(node[path_key[-1]]).expanduser()
            node[path_key[-1]] = str(f if f.is_absolute() else (p.parent / f).resolve())
    return tree


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` deep-merged into ``base``: objects merge key by key, anything else replaces."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _has(tree: dict[str, Any], *path: str) -> bool:
    for k in path:
        if not isinstance(tree, dict) or k not in tree:
            return False
        tree = tree[k]
    return True


def make_config(
    *,
    mode: str | None = None,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] = (),
    multicast_scouting: bool = False,
    lease_ms: int | None = None,
    keep_alive: int | None = None,
    config_file: str | os.PathLike[str] | None = None,
    connect_timeout_ms: int | None = 10_000,
    extra: dict[str, Any] | None = None,
    default_listen: Sequence[str] | None = None,
) -> zenoh.Config:
    """A Zenoh config: the project's defaults, then ``config_file``'s keys, then the explicit options.

    Defaults: ``mode`` peer listening on ``tcp/127.0.0.1:0`` (a free port; a client listens on
    nothing; ``default_listen`` replaces that default), multicast scouting off, so nothing leaves
    the machine and runs do not find each other by accident; pass ``connect=["tcp/127.0.0.1:PORT"]``
    to join a peer/router. Zenoh's shared-memory transport is off: it only carries payloads of
    3 KB or more, every frame here is far smaller, and each put still pays for it. With connect
    endpoints, opening keeps retrying them for ``connect_timeout_ms`` (every 50 ms growing to 1 s),
    so a client can start before its router; Zenoh's default for a client is to fail at once.
    None keeps Zenoh's defaults.

    ``config_file``: a Zenoh JSON5 file merged over those defaults (:func:`load_config_file`):
    it wins for the keys it sets (objects merge key by key), the defaults stay for the others.
    The explicit options win over both: ``mode`` (None: the file's, else peer), ``listen`` (None:
    the file's, else the default), ``connect`` (added when non-empty), ``lease_ms``
    (``transport/link/tx/lease``: set it short on processes that others must see disappear quickly
    when hung or partitioned; a killed process's token goes at once), ``keep_alive``, and
    ``extra`` (``"a/b/c" -> value`` pairs).
    """
    if mode is not None and mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router (got {mode!r})")
    if lease_ms is not None and lease_ms < 100:
        raise ValueError(f"lease_ms must be >= 100 (got {lease_ms})")
    user = load_config_file(config_file) if config_file is not None else {}
    mode = mode or user.get("mode") or "peer"
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router (got {mode!r} in {config_file})")
    if default_listen is None:
        default_listen = [] if mode == "client" else [LOOPBACK_LISTEN]
    tree: dict[str, Any] = {
        "mode": mode,
        "listen": {"endpoints": list(default_listen)},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": bool(multicast_scouting)}},
        # 16 batches (Zenoh: 2) in the DATA priority's queue of each link, where every periodic
        # stream goes: a consumer that lags for a moment (a recorder at nice 19) is absorbed
        # before realtime's DROP drops for it (docs/hosts.md, "Streams across hosts")
        "transport": {"shared_memory": {"enabled": False},
                      "link": {"tx": {"queue": {"size": {"data": DATA_QUEUE_BATCHES}}}}},
    }
    if mode == "router":
        # a DROP sample waits this long for room in a full link queue before it is dropped
        # (Zenoh's default 1 ms): a router forwards on one thread per incoming link, so towards a
        # dead host every periodic frame cost the others a millisecond (docs/hosts.md)
        # and a link towards a host that is cut off closes after ROUTER_LEASE_MS (Zenoh: 10 s)
        # rather than holding a full queue and a backed-off TCP stream until the heal, when
        # draining them stalled the router for seconds; the connecting side links again once the
        # host is back, on a fresh connection
        tree["transport"]["link"]["tx"]["lease"] = ROUTER_LEASE_MS
        tree["transport"]["link"]["tx"]["queue"]["congestion_control"] = {"drop": {
            "wait_before_drop": ROUTER_WAIT_BEFORE_DROP_US}}
    connects = bool(connect) or (_has(user, "connect", "endpoints") and bool(user["connect"]["endpoints"]))
    if connects and connect_timeout_ms is not None:
        tree["connect"]["timeout_ms"] = int(connect_timeout_ms)
        tree["connect"]["retry"] = {"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2}
    tree = _merge(tree, user)
    tree["mode"] = mode
    if listen is not None:
        tree["listen"]["endpoints"] = list(listen)
    if connect:
        tree["connect"]["endpoints"] = list(connect)
    try:
        cfg = zenoh.Config.from_json5(json.dumps(tree))
    except Exception as e:  # zenoh.ZError: an unknown key or a bad value in the file
        raise ValueError(f"{config_file}: Zenoh refuses this config: {e}" if config_file else str(e)) from None
    if lease_ms is not None:
        cfg.insert_json5("transport/link/tx/lease", json.dumps(int(lease_ms)))
    if keep_alive is not None:
        cfg.insert_json5("transport/link/tx/keep_alive", json.dumps(int(keep_alive)))
    for k, v in (extra or {}).items():
        cfg.insert_json5(k, json.dumps(v))
    return cfg


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/<host>:<port>`` with a port that was free a moment ago (for tests and local runs)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


_PRIORITIES = {1: "REAL_TIME", 2: "INTERACTIVE_HIGH", 3: "INTERACTIVE_LOW", 4: "DATA_HIGH", 5: "DATA",
               6: "DATA_LOW", 7: "BACKGROUND"}


def _priority(p: int) -> zenoh.Priority:
    if p not in _PRIORITIES:
        raise ValueError(f"priority must be 1 (real time) .. 7 (background), got {p!r}")
    return getattr(zenoh.Priority, _PRIORITIES[p])


def _congestion(block: bool) -> zenoh.CongestionControl:
    return zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP


class StreamQoS(NamedTuple):
    realtime_block: bool
    """Congestion control BLOCK (wait for room in the link's queue) rather than DROP, realtime."""
    lockstep_block: bool
    """The same in lockstep (and when the clock is not known)."""
    priority: int
    """Zenoh priority, 1 (real time) .. 7 (background): each priority has its own queue per link."""


# Why (docs/hosts.md, "Streams across hosts"): a router forwards a sample into each outgoing
# link's queue with the publisher's congestion control. With BLOCK, a full queue towards a host
# whose link is down (a partition: TCP keeps the link until the lease runs out) makes the router
# wait, up to 5 s per sample (Zenoh's block/wait_before_close), and nothing it forwards reaches
# anyone else meanwhile: host B stopped hearing the world while host C was cut off. DROP drops
# for that link only. In realtime every periodic stream drops: a frame that waited behind a dead
# link is stale when it comes. In lockstep they block, as before: the world waits for each
# step's frames, a dropped one is a missed deadline and a changed run, and DROP also drops on a
# healthy link whose queue is momentarily full (measured: a 14 s lockstep run on three hosts
# lost 54 truth frames and missed a deadline with DROP, none with BLOCK). Truth blocks in both
# clocks: only the recorder and monitors read it (never a robot: the ACL denies it), next to the
# world, and a realtime log that lost truth frames to a lagging recorder (33 steps in a 14 s run
# on a loaded VM) fails its verdict. Periodic streams keep
# one priority (Zenoh's default, DATA): Zenoh keeps order within a priority, so frames of
# different streams arrive in the order they were sent, as before. What is rare and must not be
# lost (fault events, operator holds, missions) blocks in both clocks, each at a priority of its
# own: a queue that periodic frames filled towards a dead link never makes them wait.
STREAM_QOS: dict[str, StreamQoS] = {
    _keys.TOPIC_TICK: StreamQoS(False, True, 5),
    _keys.TOPIC_BEARING: StreamQoS(False, True, 5),
    _keys.TOPIC_RELOBS: StreamQoS(False, True, 5),
    _keys.TOPIC_CMD: StreamQoS(False, True, 5),
    _keys.TOPIC_ESTIMATE: StreamQoS(False, True, 5),
    _keys.TOPIC_STATUS: StreamQoS(False, True, 5),
    _keys.TOPIC_HEARTBEAT: StreamQoS(False, False, 5),
    _keys.SEG_TRUTH: StreamQoS(True, True, 5),
    _keys.TOPIC_OPERATOR: StreamQoS(True, True, 3),
    _keys.TOPIC_MISSION: StreamQoS(True, True, 3),
    _keys.TOPIC_FAULT: StreamQoS(True, True, 4),
}
"""The congestion control (per clock) and priority of each of the swarm's streams, by topic (the
last chunk of ``swarm/<s>/<sysid>/<topic>``; ``truth`` for ``swarm/<s>/truth/<id>``)."""


def stream_qos(key: str) -> StreamQoS | None:
    """The :data:`STREAM_QOS` entry of a swarm key, or None (not a swarm stream: the caller's)."""
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != "swarm":
        return None
    return STREAM_QOS.get(parts[2] if parts[2] == _keys.SEG_TRUTH else parts[3])


class _Declared(Handle):
    """A Zenoh declaration (subscriber, token, queryable) behind the Handle interface."""

    __slots__ = ("_z",)

    def __init__(self, z: Any) -> None:
        self._z = z

    def undeclare(self) -> None:
        z, self._z = self._z, None
        if z is not None:
            try:
                z.undeclare()
            except Exception:  # session already closed
                pass


class ZenohSender(Sender):
    def __init__(self, session: zenoh.Session, key: str, block: bool, express: bool, priority: int | None) -> None:
        self.key = key
        kw: dict[str, Any] = {"congestion_control": _congestion(block), "express": express}
        if priority is not None:
            kw["priority"] = _priority(priority)
        self._pub = session.declare_publisher(key, **kw)
        self.put = self._pub.put  # type: ignore[method-assign]  (no Python frame per put)
        self._listener: Any = None

    def put(self, payload: bytes) -> None:  # replaced per instance by the bound Zenoh method
        self._pub.put(payload)

    def matching(self) -> bool:
        return bool(self._pub.matching_status.matching)

    def on_matching(self, callback: Callable[[bool], None]) -> None:
        def on_status(status: Any) -> None:
            callback(bool(status.matching))

        self._listener = self._pub.declare_matching_listener(zenoh.handlers.Callback(on_status, indirect=False))

    def undeclare(self) -> None:
        for z in (self._listener, self._pub):
            if z is not None:
                try:
                    z.undeclare()
                except Exception:
                    pass
        self._listener = None


_WAKE_LEN = 8  # shorter than any MAVLink 2 frame (12 bytes at least)


def _wake_key(key: str) -> str:
    """A concrete key matched by ``key`` (wildcard chunks replaced): where the alarm's wake-up goes."""
    return "/".join("_wake_" if ("*" in c or "$" in c) else c for c in key.split("/"))


class ZenohReceiver(Receiver):
    """A subscriber with a RingChannel; ``recv(deadline)`` ends at the deadline by the alarm's wake-up."""

    def __init__(self, session: zenoh.Session, key: str, maxlen: int, alarm: "_Alarm") -> None:
        if maxlen < 1:
            raise ValueError(f"maxlen must be >= 1 (got {maxlen})")
        self.key = key
        self._concrete = is_concrete(key)
        self._alarm = alarm
        self._deadline: float | None = None
        self._closed = False
        self._token = os.urandom(_WAKE_LEN)
        self._h = session.declare_subscriber(key, zenoh.handlers.RingChannel(maxlen))
        self._wake_pub = session.declare_publisher(_wake_key(key), allowed_destination=zenoh.Locality.SESSION_LOCAL,
                                                   congestion_control=zenoh.CongestionControl.DROP)
        alarm.add(self)

    @property
    def closed(self) -> bool:
        return self._closed

    def _sample(self, s: Any) -> Sample | None:
        p = s.payload
        if len(p) == _WAKE_LEN and p.to_bytes() == self._token:  # the alarm's wake-up
            return None
        return _tnew(Sample, (self.key if self._concrete else str(s.key_expr), p.to_bytes()))

    def try_recv(self) -> Sample | None:
        h = self._h
        while h is not None:
            try:
                s = h.try_recv()
            except zenoh.ZError:  # undeclared
                self._closed = True
                return None
            if s is None:
                return None
            out = self._sample(s)
            if out is not None:
                return out
        return None

    def recv(self, deadline: float | None) -> Sample | None:
        while self._h is not None:
            if deadline is not None:
                if _monotonic() >= deadline:
                    return self.try_recv()
                self._alarm.arm(self, deadline)
            try:
                s = self._h.recv()  # a signal handler's exception (Ctrl-C, SIGTERM) comes out of here
            except zenoh.ZError:  # undeclared
                self._closed = True
                return None
            finally:
                self._deadline = None
            out = self._sample(s)
            if out is not None:
                return out
            # the alarm's wake-up: loop, which returns at the deadline
        return None

    def _wake(self) -> None:
        try:
            self._wake_pub.put(self._token)
        except Exception:  # closing
            pass

    def undeclare(self) -> None:
        if self._h is None:
            return
        self._closed = True
        self._alarm.remove(self)
        for z in (self._h, self._wake_pub):
            try:
                z.undeclare()
            except Exception:
                pass
        self._h = None


class _Alarm:
    """One daemon thread per transport that ends the blocking receives at their deadlines.

    A consumer arms its deadline before it blocks (a store and a comparison under a lock; the
    thread is woken only if this deadline is earlier than the one it sleeps towards) and disarms
    it after. The thread sleeps to the earliest armed deadline and wakes the receivers past theirs.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._receivers: list[ZenohReceiver] = []
        self._next = float("inf")
        self._q: queue.SimpleQueue[None] = queue.SimpleQueue()
        self._stopped = False
        self._thread = threading.Thread(target=self._run, name="receiver-alarm", daemon=True)
        self._thread.start()

    def add(self, r: ZenohReceiver) -> None:
        with self._lock:
            self._receivers.append(r)

    def remove(self, r: ZenohReceiver) -> None:
        with self._lock:
            if r in self._receivers:
                self._receivers.remove(r)

    def arm(self, r: ZenohReceiver, deadline: float) -> None:
        with self._lock:
            r._deadline = deadline
            early = deadline < self._next
            if early:
                self._next = deadline
        if early:
            self._q.put(None)

    def _run(self) -> None:
        while True:
            with self._lock:
                if self._stopped:
                    return
                now = _monotonic()
                nxt = float("inf")
                due = []
                for r in self._receivers:
                    d = r._deadline
                    if d is None:
                        continue
                    if d <= now:
                        r._deadline = None
                        due.append(r)
                    elif d < nxt:
                        nxt = d
                self._next = nxt
            for r in due:
                r._wake()
            try:
                self._q.get(True, None if nxt == float("inf") else max(0.0, nxt - _monotonic()))
            except queue.Empty:
                pass

    def stop(self) -> None:
        with self._lock:
            self._stopped = True
        self._q.put(None)
        self._thread.join(timeout=2.0)


def open_session(config: zenoh.Config) -> zenoh.Session:
    """``zenoh.open(config)`` with :data:`ZENOH_RUNTIME_DEFAULT` in the environment unless it
    already has a ``ZENOH_RUNTIME`` (Zenoh reads it when its runtimes start, at the first open)."""
    os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME_DEFAULT)
    return zenoh.open(config)


class ZenohTransport(Transport):
    """A Zenoh session behind the :class:`Transport` interface. ``session`` is the Zenoh session."""

    name = "zenoh"

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self._alarm: _Alarm | None = None
        self.clock: str | None = None
        """The run's clock (``realtime``/``lockstep``), once the process knows its scenario
        (protocol.cli.set_stream_clock): picks each stream's congestion control in :meth:`sender`."""

    @classmethod
    def open(cls, config: zenoh.Config | None = None, **config_kwargs: Any) -> "ZenohTransport":
        """Open a session from ``config``, or from :func:`make_config` ``(**config_kwargs)``."""
        if config is None:
            config = make_config(**config_kwargs)
        elif config_kwargs:
            raise TypeError("give either a zenoh.Config or make_config keyword arguments, not both")
        return cls(open_session(config))

    # ---- data ----------------------------------------------------------------------------------
    def sender(self, key: str, *, block: bool | None = None, express: bool = True,
               priority: int | None = None) -> Sender:
        """``block`` and ``priority`` None: the stream's (:data:`STREAM_QOS`, for :attr:`clock`),
        else BLOCK and Zenoh's default priority."""
        q = stream_qos(key)
        if block is None:
            block = True if q is None else q.realtime_block if self.clock == "realtime" else q.lockstep_block
        if priority is None and q is not None:
            priority = q.priority
        return ZenohSender(self.session, key, block, express, priority)

    def put(self, key: str, payload: bytes) -> None:
        """One-off put: BLOCK, at the stream's priority (in order with its publishers' frames)."""
        q = stream_qos(key)
        if q is None:
            self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        else:
            self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK, express=True,
                             priority=_priority(q.priority))

    def subscribe(self, key: str, callback: Callable[[Sample], None]) -> Handle:
        concrete = is_concrete(key)

        def on_sample(s: zenoh.Sample) -> None:
            try:
                callback(Sample(key if concrete else str(s.key_expr), s.payload.to_bytes()))
            except Exception as e:  # never let anything escape into Zenoh's thread
                log.exception("subscriber callback on %s failed: %s", key, e)

        return _Declared(self.session.declare_subscriber(key, on_sample))

    def receiver(self, key: str, maxlen: int) -> Receiver:
        if self._alarm is None:
            self._alarm = _Alarm()
        return ZenohReceiver(self.session, key, maxlen, self._alarm)

    # ---- liveliness ----------------------------------------------------------------------------
    def declare_token(self, key: str) -> Handle:
        return _Declared(self.session.liveliness().declare_token(key))

    def watch_tokens(self, key: str, callback: Callable[[str, bool], None], *, history: bool = True) -> Handle:
        def on_sample(s: zenoh.Sample) -> None:
            try:
                callback(str(s.key_expr), s.kind == zenoh.SampleKind.PUT)
            except Exception as e:
                log.exception("liveliness callback on %s failed: %s", key, e)

        return _Declared(self.session.liveliness().declare_subscriber(key, on_sample, history=history))

    def tokens(self, key: str, timeout_s: float = 1.0) -> list[str]:
        return sorted(str(r.ok.key_expr) for r in self.session.liveliness().get(key, timeout=timeout_s)
                      if r.ok is not None)

    # ---- queries -------------------------------------------------------------------------------
    def queryable(self, key: str, reply: Callable[[], bytes]) -> Handle:
        def on_query(query: zenoh.Query) -> None:
            try:
                query.reply(key, reply())
            except Exception as e:
                log.warning("serving %s failed: %s", key, e)
                try:
                    query.reply_err(str(e).encode())
                except Exception:
                    pass

        return _Declared(self.session.declare_queryable(key, on_query, complete=True))

    def query(self, key: str, timeout_s: float) -> bytes:
        err = "no reply"
        for r in self.session.get(key, timeout=timeout_s):
            if r.ok is not None:
                return r.ok.payload.to_bytes()
            err = r.err.payload.to_string() if r.err is not None else "error reply"
        raise QueryError(err)

    # ---- lifecycle -----------------------------------------------------------------------------
    @property
    def is_closed(self) -> bool:
        return bool(self.session.is_closed())

    def close(self) -> None:
        if self._alarm is not None:
            self._alarm.stop()
            self._alarm = None
        try:
            self.session.close()
        except Exception as e:  # pragma: no cover
            log.debug("closing zenoh session: %s", e)
