"""Each stream's congestion control and priority on a real Zenoh session (STREAM_QOS in
protocol/transport/zenoh_transport.py): realtime periodic streams drop, lockstep ones block,
fault events, operator holds and missions always block at priorities of their own."""

from __future__ import annotations

import zenoh

from protocol import keys
from protocol.bus import Bus
from protocol.cli import set_stream_clock
from protocol.mavlink import Codec
from protocol.transport.zenoh_transport import STREAM_QOS, ZenohTransport, stream_qos

S = "formation"
PERIODIC = [keys.tick(S), keys.bearing(S, 1), keys.relobs(S, 2), keys.cmd(S, 3), keys.estimate(S, 3),
            keys.status(S, 250)]
RARE = [keys.fault(S), keys.operator(S), keys.mission(S)]


def _qos(t: ZenohTransport, key: str, **kw):
    s = t.sender(key, **kw)
    try:
        return s._pub.congestion_control, s._pub.priority
    finally:
        s.undeclare()


def test_the_table_names_every_stream_and_nothing_else() -> None:
    assert stream_qos(keys.tick(S)) is STREAM_QOS[keys.TOPIC_TICK]
    assert stream_qos(keys.truth(S, 7)) is STREAM_QOS[keys.SEG_TRUTH]
    assert stream_qos("demo/ping") is None and stream_qos(keys.scenario(S)) is None
    assert {q.priority for q in STREAM_QOS.values() if q.lockstep_block and q.priority >= 5} == {5}  # one order
    assert len({STREAM_QOS[k].priority for k in (keys.TOPIC_FAULT, keys.TOPIC_OPERATOR)}) == 2


def test_realtime_drops_lockstep_blocks_rare_streams_always_block() -> None:
    t = ZenohTransport.open(listen=[])
    bus = Bus(Codec(keys.WORLD_ID, 1, None), t)
    try:
        D, B = zenoh.CongestionControl.DROP, zenoh.CongestionControl.BLOCK
        assert all(_qos(t, k)[0] == B for k in PERIODIC)  # clock not known yet: as before
        set_stream_clock(bus, "realtime")
        assert all(_qos(t, k) == (D, zenoh.Priority.DATA) for k in PERIODIC)
        assert [_qos(t, k) for k in RARE] == [(B, zenoh.Priority.DATA_HIGH), (B, zenoh.Priority.INTERACTIVE_LOW),
                                              (B, zenoh.Priority.INTERACTIVE_LOW)]
        assert _qos(t, keys.truth(S, 1))[0] == B  # only the recorder reads it, next to the world
        assert _qos(t, keys.cmd(S, 3), block=True)[0] == B  # the caller's choice wins
        assert _qos(t, "demo/ping")[0] == B
        set_stream_clock(bus, "lockstep")
        assert all(_qos(t, k)[0] == B for k in PERIODIC + RARE)
    finally:
        bus.close()
