"""The Foxglove scene's pure conversions (deploy/foxglove/scene.py), without a bus.

An in-process run is turned into the messages the bus would carry and fed to the SceneBuilder;
its transforms must be the run's truth and estimates, its errors the run's formation errors, and
every message must validate against Foxglove's JSON schemas.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from deploy.foxglove import gen_schemas
from deploy.foxglove.scene import (
    ENTITIES_TOPIC,
    ERRORS_TOPIC,
    TF_TOPIC,
    TOPICS,
    SceneBuilder,
    compose_follower,
    covariance_ellipse,
    relative_state,
    schema,
    stamp,
    yaw_quaternion,
)
from deploy.sim import run_in_process
from protocol.messages import LandmarkBearing, PoseEstimate, RelativeStateEstimate, Tick, TruePoses
from protocol.scenario import load
from world.sensing import relative_xyt

jsonschema = pytest.importorskip("jsonschema")

N_STEPS = 60
T0_NS = 1_800_000_000_000_000_000


def _validators() -> dict[str, object]:
    return {topic: jsonschema.Draft202012Validator(json.loads(schema(name))) for topic, name in TOPICS.items()}


def _cov6(P: np.ndarray) -> tuple[float, ...]:
    return (P[0, 0], P[0, 1], P[0, 2], P[1, 1], P[1, 2], P[2, 2])


def _bus_messages(run, drop: set[tuple[str, int]] = frozenset()):
    """(msg, sender, recv_ns) per step in the bus's order: tick, truth, leader, followers."""
    sc = run.scenario
    dt = sc.clock.dt_s
    lead = sc.leader_robot.id
    n = len(run.t_s)
    for k in range(n + 1):
        ns = T0_NS + int(k * dt * 1e9)
        if k < n:
            yield Tick(k, k * dt, dt), 250, ns
        ids = list(run.ids) + [0] * (10 - len(run.ids))
        p = run.poses[k]
        pad = [0.0] * (10 - len(run.ids))
        yield TruePoses(k, len(run.ids), tuple(ids), tuple(p[:, 0]) + tuple(pad), tuple(p[:, 1]) + tuple(pad),
                        tuple(p[:, 2]) + tuple(pad)), 250, ns + 1000
        if k == n:
            break
        for i, lm in enumerate(sc.landmarks):
            b = run.leader_bearings[k, i]
            yield LandmarkBearing(k, lead, lm.id, 0.0 if math.isnan(b) else b, 0.0025, not math.isnan(b)), 250, ns + 500
        if ("pf", k) not in drop:
            m = run.leader_mean[k]
            yield PoseEstimate(k, m[0], m[1], m[2], _cov6(run.leader_cov[k]), 100.0, 0.1), lead, ns + 2000
        for j, fid in enumerate(run.follower_ids):
            s = run.follower_s[k, j]
            leader = next(r.leader_id for r in sc.robots if r.id == fid)
            yield RelativeStateEstimate(k, leader, s[0], s[1], s[2], _cov6(run.follower_P[k, j])), fid, ns + 3000


@pytest.fixture(scope="module")
def run():
    sc = load("paper_2lm")
    return run_in_process(sc, n_steps=N_STEPS)


def _feed(builder, msgs):
    out = []
    for m, sender, ns in msgs:
        out += builder.feed(m, sender, ns)
    return out + builder.flush()


def _by_step(out):
    """step -> {topic: obj}; the errors message names the step, the others come with it."""
    steps: dict[int, dict[str, dict]] = {}
    cur: dict[str, dict] = {}
    for o in out:
        cur[o.topic] = o.obj
        if o.topic == ERRORS_TOPIC:
            steps[o.obj["step"]] = cur
            cur = {}
    return steps


def _tf(obj, child):
    t = next(t for t in obj["transforms"] if t["child_frame_id"] == child)
    q = t["rotation"]
    return t["translation"]["x"], t["translation"]["y"], 2 * math.atan2(q["z"], q["w"])


def _expected_estimates(run, k):
    sc = run.scenario
    est = {sc.leader_robot.id: tuple(run.leader_mean[k])}
    leader_of = {r.id: r.leader_id for r in sc.robots if r.role == "follower"}
    while len(est) < len(run.ids):
        for j, fid in enumerate(run.follower_ids):
            if fid not in est and leader_of[fid] in est:
                est[fid] = compose_follower(est[leader_of[fid]], *run.follower_s[k, j])
    return est


def test_compose_follower_inverts_the_worlds_relative_observation():
    rng = np.random.default_rng(7)
    for _ in range(300):
        f = (rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-math.pi, math.pi))
        lp = (rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-math.pi, math.pi))
        rho, phi, alpha = relative_xyt(*f, *lp)  # the world's sensing (world/sensing.py)
        x, y, th = compose_follower(lp, rho, phi, alpha)
        assert (x, y) == pytest.approx(f[:2], abs=1e-9)
        assert math.remainder(th - f[2], 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
        assert relative_state(lp, f) == pytest.approx((rho, phi, alpha), abs=1e-12)


def test_covariance_ellipse_axes_and_angle():
    a, b, ang = covariance_ellipse((4.0, 0.0, 0.0, 1.0, 0.0, 1.0), n_sigma=2.0)
    assert (a, b, ang) == pytest.approx((4.0, 2.0, 0.0))
    c, s = math.cos(0.5), math.sin(0.5)
    R = np.array([[c, -s], [s, c]])
    P = R @ np.diag([9.0, 0.25]) @ R.T
    a, b, ang = covariance_ellipse((P[0, 0], P[0, 1], 0.0, P[1, 1], 0.0, 1.0), n_sigma=1.0)
    assert (a, b, ang) == pytest.approx((3.0, 0.5, 0.5))


def test_time_and_quaternion():
    assert stamp(1_700_000_000_123_456_789) == {"sec": 1_700_000_000, "nsec": 123_456_789}
    q = yaw_quaternion(math.pi / 2)
    assert (q["z"], q["w"]) == pytest.approx((math.sqrt(0.5), math.sqrt(0.5)))
    assert q["x"] == q["y"] == 0.0


def test_scene_of_a_run_is_its_truth_estimates_and_errors(run):
    sc = run.scenario
    out = _feed(SceneBuilder(sc), _bus_messages(run))
    steps = _by_step(out)
    assert sorted(steps) == list(range(N_STEPS + 1))  # every step, and the final state
    lead = sc.leader_robot.id
    for k in range(N_STEPS):
        tf = steps[k][TF_TOPIC]
        for i, rid in enumerate(run.ids):
            x, y, th = _tf(tf, f"truth/{rid}")
            assert (x, y) == pytest.approx(tuple(run.poses[k, i, :2]), abs=1e-12)
            assert math.remainder(th - run.poses[k, i, 2], 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
        for rid, p in _expected_estimates(run, k).items():
            x, y, th = _tf(tf, f"estimate/{rid}")
            assert (x, y) == pytest.approx(p[:2], abs=1e-12), (k, rid)
            assert math.remainder(th - p[2], 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
        err = steps[k][ERRORS_TOPIC]
        for j, fid in enumerate(run.follower_ids):
            spec = next(r for r in sc.robots if r.id == fid)
            assert err["rho_err_m"][f"robot{fid}"] == pytest.approx(run.follower_true[k, j, 0] - spec.rho_des_m,
                                                                     abs=1e-12)
            assert err["rho_est_err_m"][f"robot{fid}"] == pytest.approx(
                run.follower_s[k, j, 0] - run.follower_true[k, j, 0], abs=1e-12)
        assert err["leader_pos_err_m"][f"robot{lead}"] == pytest.approx(
            math.hypot(*(run.leader_mean[k, :2] - run.poses[k, 0, :2])), abs=1e-12)
        ents = {e["id"]: e for e in steps[k][ENTITIES_TOPIC]["entities"]}
        assert {f"robot/{r}" for r in run.ids} | {f"estimate/{r}" for r in run.ids} <= set(ents)
        assert len(ents["landmarks"]["cylinders"]) == len(sc.landmarks)
        assert len(ents["formation"]["lines"][0]["points"]) == 2 * len(run.follower_ids)  # one edge per follower
        assert len(ents[f"covariance/{lead}"]["spheres"]) == 1
    # the final state (TRUE_POSES of step n, after the last tick) comes one dt after step n - 1
    x, y, _ = _tf(steps[N_STEPS][TF_TOPIC], f"truth/{run.ids[-1]}")
    assert (x, y) == pytest.approx(tuple(run.poses[N_STEPS, -1, :2]))


def test_every_scene_message_validates_against_foxglove_schemas(run):
    val = _validators()
    out = _feed(SceneBuilder(run.scenario), _bus_messages(run))
    assert {o.topic for o in out} == set(TOPICS)
    for o in out[::7] + out[-3:]:
        val[o.topic].validate(o.obj)
    bad = json.loads(json.dumps(out[0].obj))
    bad["transforms"][0]["translation"].pop("z")
    with pytest.raises(jsonschema.ValidationError):
        val[TF_TOPIC].validate(bad)


def test_a_missing_estimate_is_held_from_the_step_before(run):
    out = _feed(SceneBuilder(run.scenario), _bus_messages(run, drop={("pf", 10)}))
    steps = _by_step(out)
    lead = run.scenario.leader_robot.id
    assert _tf(steps[10][TF_TOPIC], f"estimate/{lead}")[:2] == pytest.approx(tuple(run.leader_mean[9, :2]))
    assert _tf(steps[11][TF_TOPIC], f"estimate/{lead}")[:2] == pytest.approx(tuple(run.leader_mean[11, :2]))


def test_scene_every_n_steps_keeps_the_state_of_every_step(run):
    out = _feed(SceneBuilder(run.scenario, scene_every=7), _bus_messages(run, drop={("pf", 14)}))
    steps = _by_step(out)
    assert sorted(steps) == list(range(0, N_STEPS, 7)) + [N_STEPS]  # and the final state
    assert len(out) == 3 * len(steps)
    lead = run.scenario.leader_robot.id  # step 14's estimate is missing: 13's, not 7's, is held
    assert _tf(steps[14][TF_TOPIC], f"estimate/{lead}")[:2] == pytest.approx(tuple(run.leader_mean[13, :2]))
    with pytest.raises(ValueError):
        SceneBuilder(scene_every=0)


def test_committed_schemas_are_foxglove_sdks():
    pytest.importorskip("foxglove")
    for name in gen_schemas.SCHEMAS:
        assert (gen_schemas.SCHEMA_DIR / f"{name}.json").read_text() == gen_schemas.render(gen_schemas.generate(name))


def test_shipped_layout_opens_the_scene_and_plots_rho_errors():
    from deploy.foxglove import make_layout

    text = make_layout.LAYOUT.read_text()
    layout = json.loads(text)
    panels = []

    def walk(node):
        if node.get("type") == "panel":
            panels.append(node)
        for it in node.get("items", []):
            walk(it["content"])

    walk(layout["content"])
    three_d = next(p for p in panels if p["panelType"] == "ThreeDee")
    assert set(three_d["config"]["topics"]) == {TF_TOPIC, ENTITIES_TOPIC}
    assert three_d["config"]["followTf"] == three_d["config"]["fixedFrame"] == "world"
    plotted = [s["value"] for p in panels if p["panelType"] == "Plot" for s in p["config"]["paths"]]
    assert f'"{ERRORS_TOPIC}".rho_err_m.robot2' in plotted
    assert all(v.startswith(f'"{ERRORS_TOPIC}".') for v in plotted)  # the topics the log has, quoted
    pytest.importorskip("foxglove")
    assert text == make_layout.build()  # what foxglove-sdk's layout types make
