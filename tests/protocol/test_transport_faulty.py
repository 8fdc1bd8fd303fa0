"""Link faults (protocol/transport/faulty.py) through the real Bus: signed frames of a world bus
received by robot 3 through a FaultyTransport on one in-memory hub, and once over Zenoh.

The faults act on the receiving side at the receiver's clock, so each phase sets the clock,
sends, and lets the receiver take the frames (an inbox drains in the test's thread; a
subscription is waited for) before the clock moves on."""

from __future__ import annotations

import time
import tomllib
from collections.abc import Callable

import numpy as np
import pytest

from protocol import keys
from protocol import messages as m
from protocol.bus import Bus
from protocol.mavlink import Codec
from protocol.transport import MemoryHub
from protocol.transport.faulty import (
    REORDER_MAX_HOLD_S,
    FaultyTransport,
    LinkFault,
    SimClock,
    parse_link_faults,
    with_link_faults,
)

KEY = bytes(range(32))
S = "ft"
ME = 3
BEARING = keys.bearing(S, ME)


def _until(cond: Callable[[], bool], timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


def _bearing(step: int) -> m.LandmarkBearing:
    return m.LandmarkBearing(step, ME, 1, 0.25, 1e-4)


class Rig:
    """A world bus and robot ``ME``'s bus behind a FaultyTransport, on one memory hub."""

    def __init__(self, rules: list[LinkFault], seed: int = 1, *, signing_key: bytes | None = KEY,
                 on_event: Callable[[LinkFault, str, str], None] | None = None) -> None:
        self.hub = MemoryHub()
        self.clock = SimClock()
        self.world = Bus(Codec(keys.WORLD_ID, 1, signing_key), self.hub.session())
        self.ft = FaultyTransport(self.hub.session(), rules, np.random.default_rng(seed), self.clock, ME, on_event)
        self.robot = Bus(Codec(ME, 1, signing_key), self.ft)
        self.others: list[Bus] = []
        self.pub = self.world.publisher(BEARING)
        self.step = 0

    def join(self, sysid: int) -> Bus:
        b = Bus(Codec(sysid, 1, KEY), self.hub.session())
        self.others.append(b)
        return b

    def send(self, n: int) -> list[int]:
        steps = list(range(self.step, self.step + n))
        for k in steps:
            self.pub.put(_bearing(k))
        self.step += n
        return steps

    def through(self, inbox, n: int) -> list[int]:
        """Steps taken by ``inbox`` of ``n`` frames sent at t = 1 s and one more at t = 10 s, after
        the window of the rules using it: that last frame closes any gap left at the end."""
        self.clock.see(1.0)
        self.send(n)
        got = _steps(inbox.drain())
        self.clock.see(10.0)
        self.send(1)
        return got + _steps(inbox.drain())

    def link(self, key: str = BEARING) -> dict:
        return self.robot.counters()["links"][key]

    def close(self) -> None:
        for b in (self.robot, *self.others, self.world):
            b.close()


@pytest.fixture
def rig():
    made: list[Rig] = []

    def make(rules: list[LinkFault], **kw) -> Rig:
        r = Rig(rules, **kw)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def _steps(items) -> list[int]:
    return [x.msg.step for x in items]


# --------------------------------------------------------------------------- drop


def test_drop_p1_drops_everything_in_the_window_and_nothing_outside(rig) -> None:
    r = rig([LinkFault("drop", at_s=1.0, duration_s=1.0)])
    inbox = r.robot.inbox(BEARING)
    got: dict[float, list[int]] = {}
    for t in (0.0, 0.99, 1.0, 1.5, 1.99, 2.0, 3.0):
        r.clock.see(t)
        sent = r.send(20)
        got[t] = _steps(inbox.drain())
        assert got[t] == ([] if 1.0 <= t < 2.0 else sent), t
    assert r.ft.counters()[0]["dropped"] == 60
    c = r.link()
    assert (c["rx"], c["lost"], c["rejected"]) == (80, 60, 0)


def test_drop_p03_drops_about_30_percent_and_the_bus_counts_them_lost(rig) -> None:
    r = rig([LinkFault("drop", at_s=0.0, duration_s=10.0, p=0.3)], seed=11)
    kept = r.through(r.robot.inbox(BEARING, maxlen=4096), 1000)
    dropped = r.ft.counters()[0]["dropped"]
    assert 250 <= dropped <= 350
    assert len(kept) == 1001 - dropped and kept == sorted(kept)
    assert r.link()["lost"] == dropped


def test_drop_on_a_subscription_and_selection_by_key_sender_and_receiver(rig) -> None:
    r = rig([
        LinkFault("drop", at_s=0.0, duration_s=5.0, src=frozenset({keys.WORLD_ID})),  # world's frames
        LinkFault("drop", at_s=0.0, duration_s=5.0, key=keys.all_of_topic(S, "status")),  # anyone's status
        LinkFault("drop", at_s=0.0, duration_s=5.0, dst=frozenset({5})),  # not for robot 3
    ])
    four = r.join(4)
    cmds = r.robot.subscribe(keys.cmd(S, 4), maxlen=100)
    stats = r.robot.subscribe(keys.status(S, 4), maxlen=100)
    bearings = r.robot.subscribe(BEARING, maxlen=100)
    cpub, spub = four.publisher(keys.cmd(S, 4)), four.publisher(keys.status(S, 4))
    r.clock.see(1.0)
    for k in range(10):
        cpub.put(m.UnicycleCommand(k, 4, 0.1, 0.0))
        spub.put(m.AgentStatus(m.FormationMode.OK, 0, 0, 0, 0, 0, k))
    r.send(10)
    assert _until(lambda: len(cmds) == 10)
    time.sleep(0.1)
    assert len(stats) == 0 and len(bearings) == 0
    c = r.ft.counters()
    assert (c[0]["dropped"], c[1]["dropped"], c[2]["dropped"]) == (10, 10, 0)
    r.clock.see(5.0)
    r.send(5)
    assert _until(lambda: len(bearings) == 5)


# --------------------------------------------------------------------------- delay


def test_delay_on_a_subscription_is_delay_plus_minus_jitter(rig) -> None:
    d, j = 0.2, 0.05
    r = rig([LinkFault("delay", at_s=0.0, duration_s=10.0, delay_s=d, jitter_s=j)], seed=3)
    sub = r.robot.subscribe(BEARING, maxlen=100)
    r.clock.see(1.0)
    sent_ns = []
    for k in range(20):
        sent_ns.append(time.time_ns())
        r.pub.put(_bearing(k))
        time.sleep(0.01)
    assert _until(lambda: len(sub) == 20)
    lat = {x.msg.step: (x.recv_ns - sent_ns[x.msg.step]) / 1e9 for x in sub.drain()}
    assert sorted(lat) == list(range(20))
    assert min(lat.values()) >= d - j - 0.002
    assert max(lat.values()) <= d + j + 0.15  # the upper bound allows for a loaded machine
    assert max(lat.values()) - min(lat.values()) > 0.02  # jitter is applied
    assert r.ft.counters()[0]["delayed"] == 20


def test_delay_on_an_inbox_holds_the_frame_until_due(rig) -> None:
    r = rig([LinkFault("delay", at_s=0.0, duration_s=10.0, delay_s=0.3)])
    inbox = r.robot.inbox(BEARING)
    r.clock.see(1.0)
    t0 = time.monotonic()
    r.send(3)
    assert inbox.get(timeout=0.1) is None
    assert inbox.wait(timeout=2.0, min_items=3)
    assert time.monotonic() - t0 >= 0.3
    assert _steps(inbox.drain()) == [0, 1, 2]


# --------------------------------------------------------------------------- duplicate / reorder


def test_duplicate_signed_copies_are_rejected_as_replays(rig) -> None:
    r = rig([LinkFault("duplicate", at_s=0.0, duration_s=10.0)])
    inbox = r.robot.inbox(BEARING)
    r.clock.see(1.0)
    assert _steps(inbox.drain() if r.send(30) else []) == list(range(30))
    c = r.link()
    assert (c["rx"], c["rejected_by_reason"], c["duplicated"]) == (30, {"replay": 30}, 0)
    assert r.ft.counters()[0]["duplicated"] == 30


def test_duplicate_unsigned_shows_in_the_duplicated_counter(rig) -> None:
    r = rig([LinkFault("duplicate", at_s=0.0, duration_s=10.0, p=0.5)], signing_key=None, seed=5)
    inbox = r.robot.inbox(BEARING)
    r.clock.see(1.0)
    r.send(100)
    got = inbox.drain()
    n = r.ft.counters()[0]["duplicated"]
    assert 30 <= n <= 70
    assert len(got) == 100 + n
    assert r.link()["duplicated"] == n


def test_reorder_swaps_frames_and_the_bus_counts_them_reordered(rig) -> None:
    r = rig([LinkFault("reorder", at_s=0.0, duration_s=10.0, p=0.3)], seed=9)
    got = r.through(r.robot.inbox(BEARING, maxlen=1024), 300)
    n = r.ft.counters()[0]["reordered"]
    assert 40 <= n <= 110
    assert sorted(got) == list(range(301)) and got != sorted(got)
    swapped = sum(1 for a, b in zip(got, got[1:]) if b < a)
    assert swapped == n
    c = r.link()
    assert (c["reordered"], c["lost"], c["rejected"]) == (n, 0, 0)


def test_reorder_releases_a_held_frame_when_no_next_one_comes(rig) -> None:
    r = rig([LinkFault("reorder", at_s=0.0, duration_s=10.0)])
    sub = r.robot.subscribe(BEARING)
    r.clock.see(1.0)
    t0 = time.monotonic()
    r.send(1)
    assert sub.get(timeout=REORDER_MAX_HOLD_S / 2) is None
    got = sub.get(timeout=3.0)
    assert got is not None and got.msg.step == 0
    assert time.monotonic() - t0 >= REORDER_MAX_HOLD_S


# --------------------------------------------------------------------------- corrupt


@pytest.mark.parametrize("path", ["inbox", "subscribe"])
def test_corrupt_frames_are_rejected_and_counted_never_raised(rig, path) -> None:
    r = rig([LinkFault("corrupt", at_s=0.0, duration_s=10.0)], seed=2)
    rx = r.robot.inbox(BEARING, maxlen=1024) if path == "inbox" else r.robot.subscribe(BEARING, maxlen=1024)
    r.clock.see(1.0)
    r.send(300)
    assert _until(lambda: len(rx) == 0 and r.link()["rejected"] == 300)  # len() makes an inbox take them
    reasons = r.link()["rejected_by_reason"]
    assert len(reasons) >= 3, reasons  # bytes of the header, payload, CRC and signature were hit
    assert r.ft.counters()[0]["corrupted"] == 300
    r.clock.see(10.0)
    sent = r.send(5)
    assert _until(lambda: len(rx) == 5)
    assert _steps(rx.drain()) == sent


# --------------------------------------------------------------------------- partition


def test_partition_hides_frames_and_tokens_of_the_cut_group_for_the_window(rig) -> None:
    r = rig([LinkFault("partition", at_s=1.0, duration_s=1.0,
                       groups=(frozenset({keys.WORLD_ID, keys.RECORDER_ID}), frozenset({ME, 4})))])
    four, rec = r.join(4), r.join(keys.RECORDER_ID)
    watch = r.robot.watch_alive(keys.all_alive(S))
    inbox = r.robot.inbox(BEARING)
    cmds = r.robot.inbox(keys.cmd(S, 4))
    cpub = four.publisher(keys.cmd(S, 4))
    r.world.alive(keys.alive(S, keys.WORLD_ID))
    four.alive(keys.alive(S, 4))
    rec_token = rec.alive(keys.alive(S, keys.RECORDER_ID))
    ids = lambda: sorted(int(k.rsplit("/", 1)[1]) for k in r.robot.alive_now(keys.all_alive(S)))  # noqa: E731

    def events() -> list[tuple[int, bool]]:
        time.sleep(0.15)  # the timer thread looks at the clock every few tens of ms
        return [(e.sysid, e.alive) for e in watch.drain()]

    assert sorted(events()) == [(4, True), (250, True), (251, True)]
    assert _steps(inbox.drain() if r.send(5) else []) == [0, 1, 2, 3, 4]

    r.clock.see(1.0)
    assert sorted(events()) == [(250, False), (251, False)]
    assert ids() == [4]
    r.send(5)
    cpub.put(m.UnicycleCommand(1, 4, 0.0, 0.0))
    assert inbox.drain() == [] and len(cmds.drain()) == 1
    rec_token.undeclare()  # gone during the partition: not reported again, and not back after it
    assert events() == []

    r.clock.see(2.0)
    assert events() == [(250, True)]
    assert ids() == [4, 250]
    assert _steps(inbox.drain() if r.send(5) else []) == [10, 11, 12, 13, 14]
    c = r.ft.counters()[0]
    assert (c["partitioned"], c["tokens_hidden"]) == (5, 2)


# --------------------------------------------------------------------------- determinism, events


def _run(seed: int, interleave: bool) -> tuple[dict[str, list[int]], dict]:
    """Frames on two keys through every random action; ``interleave``: the keys' frames sent and
    taken alternately rather than one key after the other."""
    rules = [LinkFault("drop", 0.0, 10.0, p=0.3), LinkFault("duplicate", 0.0, 10.0, p=0.2),
             LinkFault("reorder", 0.0, 10.0, p=0.2), LinkFault("corrupt", 0.0, 10.0, p=0.1)]
    r = Rig(rules, seed, signing_key=None)
    try:
        k2 = keys.relobs(S, ME)
        pub2 = r.world.publisher(k2)
        boxes = {"a": r.robot.inbox(BEARING, maxlen=1024), "b": r.robot.inbox(k2, maxlen=1024)}
        got: dict[str, list[int]] = {"a": [], "b": []}
        r.clock.see(1.0)

        def obs(k: int) -> m.RelativeObservation:
            return m.RelativeObservation(k, ME, 1, 0.1, 0.2, 1e-3, 1e-3)

        if interleave:
            for k in range(200):
                r.pub.put(_bearing(k))
                pub2.put(obs(k))
                name = "a" if k % 2 else "b"
                got[name] += _steps(boxes[name].drain())
        else:
            for k in range(200):
                pub2.put(obs(k))
            got["b"] += _steps(boxes["b"].drain())
            for k in range(200):
                r.pub.put(_bearing(k))
        for name, box in boxes.items():
            got[name] += _steps(box.drain())
        return got, r.ft.counters()
    finally:
        r.close()


def test_same_seed_same_faults_whatever_the_interleaving() -> None:
    g1, c1 = _run(7, interleave=False)
    assert all(c1[i][what] > 0 for i, what in enumerate(("dropped", "duplicated", "reordered", "corrupted")))
    assert len(set(g1["a"])) < 200 and g1["a"] != sorted(g1["a"])
    g2, c2 = _run(7, interleave=True)
    assert (g2, c2) == (g1, c1)
    g3, _ = _run(8, interleave=False)
    assert g3 != g1


def test_on_event_reports_every_fault(rig) -> None:
    seen: list[tuple[str, str, str]] = []
    rule = LinkFault("drop", at_s=0.0, duration_s=1.0)
    r = rig([rule], on_event=lambda ru, what, key: seen.append((ru.action, what, key)))
    inbox = r.robot.inbox(BEARING)
    r.clock.see(0.5)
    r.send(3)
    inbox.drain()
    assert seen == [("drop", "dropped", BEARING)] * 3


def test_rules_not_concerning_this_process_leave_the_transport_unwrapped() -> None:
    hub = MemoryHub()
    inner = hub.session()
    rng = np.random.default_rng(0)
    rules = [LinkFault("drop", 0.0, 1.0, dst=frozenset({5})),
             LinkFault("partition", 0.0, 1.0, groups=(frozenset({1}), frozenset({2})))]
    assert with_link_faults(inner, rules, rng, SimClock(), ME) is inner
    assert isinstance(with_link_faults(inner, rules, rng, SimClock(), 1), FaultyTransport)
    inner.close()


# --------------------------------------------------------------------------- validation, parsing


@pytest.mark.parametrize("kw,field", [
    ({"action": "explode"}, "action"),
    ({"at_s": -1.0}, "at_s"),
    ({"duration_s": 0.0}, "duration_s"),
    ({"p": 1.5}, "p"),
    ({"p": -0.1}, "p"),
    ({"action": "delay", "delay_s": -0.1}, "delay_s"),
    ({"action": "delay", "delay_s": 0.1, "jitter_s": 0.2}, "jitter_s"),
    ({"delay_s": 0.1}, "delay_s"),
    ({"key": "swarm//x"}, "key"),
    ({"src": frozenset({0})}, "src"),
    ({"dst": frozenset()}, "dst"),
    ({"action": "partition", "groups": (frozenset({1}),)}, "groups"),
    ({"action": "partition", "groups": (frozenset({1, 2}), frozenset({2, 3}))}, "groups"),
    ({"action": "partition", "groups": (frozenset({1}), frozenset({2})), "src": frozenset({1})}, "src"),
    ({"groups": (frozenset({1}), frozenset({2}))}, "groups"),
])
def test_bad_rules_raise_a_value_error_naming_the_field(kw, field) -> None:
    args = {"action": "drop", "at_s": 0.0, "duration_s": 1.0} | kw
    with pytest.raises(ValueError, match=field) as e:
        LinkFault(**args)
    assert "\n" not in str(e.value)


TOML = """
[[faults]]
at_s = 5.0
action = "kill"
target = 3

[[faults]]
at_s = 1.0
action = "drop"
duration_s = 2.0
key = "swarm/x/*/cmd"
from = [1, 2]
to = 3
p = 0.25

[[faults]]
at_s = 2
action = "partition"
duration_s = 3
groups = [[1, 2], [3, 4]]

[[faults]]
at_s = 0.5
action = "delay"
duration_s = 1.0
delay_s = 0.1
jitter_s = 0.02
"""


def test_parse_link_faults_reads_the_toml_form_and_skips_process_faults() -> None:
    rules = parse_link_faults(tomllib.loads(TOML)["faults"])
    assert rules == [
        LinkFault("drop", 1.0, 2.0, key="swarm/x/*/cmd", src=frozenset({1, 2}), dst=frozenset({3}), p=0.25),
        LinkFault("partition", 2.0, 3.0, groups=(frozenset({1, 2}), frozenset({3, 4}))),
        LinkFault("delay", 0.5, 1.0, delay_s=0.1, jitter_s=0.02),
    ]


@pytest.mark.parametrize("entry,match", [
    ({"action": "explode", "at_s": 0, "duration_s": 1}, r"faults\[1\]\.action"),
    ({"action": "drop", "at_s": 0, "duration_s": 1, "bogus": 1}, r"faults\[1\]: unknown key 'bogus'"),
    ({"action": "drop", "at_s": 0}, r"faults\[1\]\.duration_s is required"),
    ({"action": "drop", "at_s": 0, "duration_s": 1, "p": 2}, r"faults\[1\]: p must be in \[0, 1\]"),
    ({"action": "drop", "at_s": 0, "duration_s": 1, "from": "world"}, r"faults\[1\]\.from"),
])
def test_parse_link_faults_refuses_bad_entries_in_one_line(entry, match) -> None:
    with pytest.raises(ValueError, match=match) as e:
        parse_link_faults([{"action": "restart", "at_s": 1.0, "whatever": True}, entry])
    assert "\n" not in str(e.value)


# --------------------------------------------------------------------------- over Zenoh


def test_over_zenoh_drops_in_the_window_and_passes_outside() -> None:
    from protocol.transport.zenoh_transport import ZenohTransport, free_tcp_endpoint

    ep = free_tcp_endpoint()
    clock = SimClock()
    world = Bus.open(Codec(keys.WORLD_ID, 1, KEY), listen=[ep])
    ft = FaultyTransport(ZenohTransport.open(listen=[], connect=[ep]),
                         [LinkFault("drop", at_s=1.0, duration_s=1.0)], np.random.default_rng(0), clock, ME)
    robot = Bus(Codec(ME, 1, KEY), ft)
    try:
        sub = robot.subscribe(BEARING, maxlen=1000)
        # a wildcard: two mailboxes of one Bus on the identical key would share anti-replay state
        inbox = robot.inbox(keys.all_of_topic(S, "bearing"), maxlen=1000)
        pub = world.publisher(BEARING)
        assert _until(lambda: (pub.put(_bearing(0)), sub.wait(0.05))[1]), "never connected"
        time.sleep(0.2)
        sub.drain(), inbox.drain()
        clock.see(1.0)
        for k in range(1, 21):
            pub.put(_bearing(k))
        time.sleep(0.3)
        assert len(sub) == 0 and inbox.drain() == []
        clock.see(2.0)
        for k in range(21, 41):
            pub.put(_bearing(k))
        assert _until(lambda: len(sub) == 20)
        assert _steps(sub.drain()) == list(range(21, 41))
        assert _until(lambda: inbox.wait(0.05, 20))
        assert _steps(inbox.drain()) == list(range(21, 41))
        assert ft.counters()[0]["dropped"] == 40
    finally:
        robot.close()
        world.close()


def test_sim_clock_follows_steps_and_runs_on_without_them() -> None:
    """A process cut off from the world's steps still sees its fault windows end: between steps
    the clock runs on at the recent steps' pace; it never goes back."""
    from protocol.transport.link_faults import SimClock

    wall = [100.0]
    c = SimClock(wall=lambda: wall[0])
    assert c() == 0.0
    for k in range(1, 50):  # steps of 10 ms every 2 ms of wall time: 5x real time
        wall[0] += 0.002
        c.see(k * 0.01)
    assert c() == pytest.approx(0.49)
    wall[0] += 0.04  # within the grace after the last step: no extrapolation yet
    assert c() == pytest.approx(0.49)
    wall[0] += 1.0  # no steps for a second: the clock ran on at about 5x
    assert 4.0 < c() < 6.0
    t = c()
    c.see(0.6)  # a late step older than what the clock said: never back
    assert c() >= t


def test_the_worlds_sim_clock_does_not_run_on() -> None:
    """The world owns the clock: a stall of the world (a lockstep wait on a loaded machine) must
    not start its fault windows early, so its clock is exactly its newest step's time."""
    from protocol.transport.link_faults import SimClock

    wall = [100.0]
    c = SimClock(wall=lambda: wall[0], extrapolate=False)
    for k in range(1, 50):
        wall[0] += 0.002
        c.see(k * 0.01)
    wall[0] += 1.0
    assert c() == pytest.approx(0.49)
    c.see(0.5)
    assert c() == pytest.approx(0.5)
