"""Every key expression is valid for Zenoh and the wildcards cover what they should."""

from __future__ import annotations

import pytest
import zenoh

from protocol import keys


SWARM = "alpha-1"


def _all_concrete(s: str = SWARM) -> list[str]:
    out = [keys.tick(s), keys.scenario(s), keys.fault(s)]
    for rid in (1, 2, 17, keys.MAX_ROBOT_ID):
        out += [keys.bearing(s, rid), keys.relobs(s, rid), keys.cmd(s, rid), keys.estimate(s, rid), keys.truth(s, rid)]
    for sid in (1, 3, keys.WORLD_ID, keys.RECORDER_ID, keys.LAUNCHER_ID, 255):
        out += [keys.status(s, sid), keys.heartbeat(s, sid), keys.alive(s, sid)]
    return out


def _wildcards(s: str = SWARM) -> list[str]:
    return [keys.everything(s), keys.all_alive(s), keys.all_truth(s)] + [keys.all_of_topic(s, t) for t in keys.TOPICS]


def test_every_key_is_a_valid_canonical_keyexpr() -> None:
    for k in _all_concrete() + _wildcards():
        ke = zenoh.KeyExpr(k)
        assert str(ke) == k  # already canonical
        assert zenoh.KeyExpr.autocanonize(k) == ke


def test_concrete_keys_have_no_wildcards_and_are_distinct() -> None:
    ks = _all_concrete()
    assert len(set(ks)) == len(ks)
    assert not any("*" in k for k in ks)


def test_shapes() -> None:
    assert keys.tick("s") == "swarm/s/250/tick"
    assert keys.cmd("s", 3) == "swarm/s/3/cmd"
    assert keys.bearing("s", 3) == "swarm/s/3/bearing"
    assert keys.relobs("s", 3) == "swarm/s/3/relobs"
    assert keys.estimate("s", 3) == "swarm/s/3/estimate"
    assert keys.status("s", 3) == "swarm/s/3/status"
    assert keys.heartbeat("s", 250) == "swarm/s/250/heartbeat"
    assert keys.truth("s", 3) == "swarm/s/truth/3"
    assert keys.alive("s", 3) == "swarm/s/alive/3"
    assert keys.scenario("s") == "swarm/s/scenario"


def test_wildcards_cover() -> None:
    every = zenoh.KeyExpr(keys.everything(SWARM))
    for k in _all_concrete():
        assert every.includes(zenoh.KeyExpr(k)), k
    other = zenoh.KeyExpr(keys.cmd("beta", 3))
    assert not every.intersects(other)
    alive = zenoh.KeyExpr(keys.all_alive(SWARM))
    assert alive.includes(zenoh.KeyExpr(keys.alive(SWARM, 7)))
    assert not alive.intersects(zenoh.KeyExpr(keys.cmd(SWARM, 7)))
    cmds = zenoh.KeyExpr(keys.all_of_topic(SWARM, "cmd"))
    assert cmds.includes(zenoh.KeyExpr(keys.cmd(SWARM, 4)))
    assert not cmds.intersects(zenoh.KeyExpr(keys.truth(SWARM, 4)))
    assert not cmds.intersects(zenoh.KeyExpr(keys.estimate(SWARM, 4)))
    truth = zenoh.KeyExpr(keys.all_truth(SWARM))
    assert truth.includes(zenoh.KeyExpr(keys.truth(SWARM, 2)))
    # no topic wildcard an agent may use matches any truth key
    for t in keys.TOPICS:
        for rid in (1, 2, 17):
            assert not zenoh.KeyExpr(keys.all_of_topic(SWARM, t)).intersects(zenoh.KeyExpr(keys.truth(SWARM, rid)))


def test_parse_roundtrip_and_expected_sender() -> None:
    for k in _all_concrete():
        p = keys.parse(k)
        assert p.swarm == SWARM
    assert keys.parse(keys.cmd(SWARM, 3)) == (SWARM, "cmd", 3)
    assert keys.parse(keys.truth(SWARM, 3)) == (SWARM, "truth", 3)
    assert keys.parse(keys.scenario(SWARM)) == (SWARM, "scenario", None)
    assert keys.expected_sender(keys.cmd(SWARM, 3)) == 3
    assert keys.expected_sender(keys.bearing(SWARM, 3)) == keys.WORLD_ID
    assert keys.expected_sender(keys.tick(SWARM)) == keys.WORLD_ID
    assert keys.expected_sender(keys.truth(SWARM, 3)) == keys.WORLD_ID
    assert keys.expected_sender(keys.heartbeat(SWARM, 251)) == 251
    assert keys.fault(SWARM) == f"swarm/{SWARM}/252/fault"
    assert keys.expected_sender(keys.fault(SWARM)) == keys.LAUNCHER_ID
    assert keys.operator(SWARM) == f"swarm/{SWARM}/253/operator"
    assert keys.expected_sender(keys.operator(SWARM)) == keys.GCS_ID
    assert keys.mission(SWARM) == f"swarm/{SWARM}/253/mission"
    assert keys.expected_sender(keys.mission(SWARM)) == keys.GCS_ID
    with pytest.raises(ValueError):
        keys.parse("swarm/x/3/unknown")
    with pytest.raises(ValueError):
        keys.parse("other/x/3/cmd")


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "a b", "truth", "alive", "**"])
def test_bad_swarm_names_rejected(bad: str) -> None:
    with pytest.raises(ValueError):
        keys.cmd(bad, 1)


@pytest.mark.parametrize("bad", [0, 250, 256, -1, True, 1.0, "3"])
def test_bad_robot_ids_rejected(bad) -> None:
    with pytest.raises(ValueError):
        keys.cmd("s", bad)


def test_infrastructure_ids_distinct_from_robots() -> None:
    infra = {keys.WORLD_ID, keys.RECORDER_ID, keys.LAUNCHER_ID, keys.GCS_ID}
    assert len(infra) == 4
    assert all(i > keys.MAX_ROBOT_ID for i in infra)


def test_role_names_for_log_lines() -> None:
    assert keys.role_name(keys.WORLD_ID) == "world" and keys.role_name(3) == "robot 3"
    assert keys.role_names({keys.RECORDER_ID, 2, keys.LAUNCHER_ID}) == "robot 2, recorder, launcher"
    assert keys.role_names([]) == "nobody"
