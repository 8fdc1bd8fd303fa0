"""The swarm as a Foxglove 3D scene: decoded bus messages in, well-known-schema JSON messages out.

Pure (no I/O): the recorder (:mod:`deploy.record`) and the live server (:mod:`deploy.live`) feed it
the messages they decode and write or serve what it returns. Topics (no leading slash, like the
log's other topics):

================  ==========================  ==================================================
topic             schema                      content, one message per ``scene_every`` steps
================  ==========================  ==================================================
``scene/tf``      ``foxglove.FrameTransforms``  ``world`` -> ``truth/<id>`` (TRUE_POSES) and
                                              ``world`` -> ``estimate/<id>``: the leader's PF
                                              mean; a follower's pose composed from its leader's
                                              estimate and its own (rho, phi, alpha) estimate
``scene/entities`` ``foxglove.SceneUpdate``   robots (true pose: solid arrow + label; estimate:
                                              translucent arrow; both frame-locked to their
                                              frames), landmarks, bearing rays (the step's
                                              measurements drawn from the true poses), the
                                              formation graph (leader -> follower), the
                                              leader's 2-sigma position ellipse
``scene/formation`` ``formation.scene_errors`` per follower: true rho - rho_des, phi - phi_des,
                                              UKF rho estimate - true rho; leader position error
================  ==========================  ==================================================

Rate: the messages of steps 0, N, 2N, ... (N = ``scene_every``) and of the final state; the
state is still taken in at every step. Foxglove's 3D panel interpolates transforms between
messages, so N = 5 (20 Hz at dt = 0.01 s) moves the robots smoothly at a fifth of the cost.

Timing: step j is emitted when the world's tick j + ``lag_steps`` arrives (truth and estimates
of step j come after tick j: the world sends truth after the robots' sensing, a robot its
estimate after its command, batched: not express), stamped with tick j's receive time, so the
scene sits on the log's timeline where step j happened. The recorder's default, 50 steps (0.5 s
of simulation), leaves a loaded machine time to deliver them (the recorder takes ticks and
estimates from different subscriptions, at a lower priority): at 2, 42 % of the estimates of a
lockstep run on a loaded machine came after their step was emitted and were held from the step
before, at 10, 8 %. The live server uses 10 (what a viewer sees lags less). What a step lacks (a lost frame, a robot that is down) is held
from the newest step before it.

Geometry (docs/conventions.md): a follower f with leader l measures phi = bearing of l in f's
frame and alpha = theta_l - theta_f, so from l's pose and (rho, phi, alpha):
theta_f = theta_l - alpha, p_f = p_l - rho (cos(theta_f + phi), sin(theta_f + phi)).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Iterable, NamedTuple

from protocol.messages import (
    LandmarkBearing,
    PoseEstimate,
    RelativeObservation,
    RelativeStateEstimate,
    Tick,
    TruePose,
    TruePoses,
)

__all__ = [
    "TF_TOPIC",
    "ENTITIES_TOPIC",
    "ERRORS_TOPIC",
    "TOPICS",
    "WORLD_FRAME",
    "Out",
    "SceneBuilder",
    "schema",
    "yaw_quaternion",
    "stamp",
    "compose_follower",
    "relative_state",
    "covariance_ellipse",
    "frame_transform",
]

TF_TOPIC = "scene/tf"
ENTITIES_TOPIC = "scene/entities"
ERRORS_TOPIC = "scene/formation"
WORLD_FRAME = "world"

_SCHEMA_DIR = Path(__file__).resolve().parent / "schemas"
_ERRORS_SCHEMA = {
    "title": "formation.scene_errors",
    "description": "formation errors of one step, per follower (keys robot<id>), from the true poses",
    "type": "object",
    "properties": {
        "step": {"type": "integer"},
        "rho_err_m": {"type": "object", "additionalProperties": {"type": "number"},
                      "description": "true rho - rho_des"},
        "phi_err_rad": {"type": "object", "additionalProperties": {"type": "number"},
                        "description": "wrap(true phi - phi_des)"},
        "rho_est_err_m": {"type": "object", "additionalProperties": {"type": "number"},
                          "description": "UKF rho estimate - true rho"},
        "leader_pos_err_m": {"type": "object", "additionalProperties": {"type": "number"},
                             "description": "|PF mean - true position| per leader"},
    },
    "required": ["step", "rho_err_m", "phi_err_rad", "rho_est_err_m", "leader_pos_err_m"],
}

TOPICS: dict[str, str] = {
    TF_TOPIC: "foxglove.FrameTransforms",
    ENTITIES_TOPIC: "foxglove.SceneUpdate",
    ERRORS_TOPIC: "formation.scene_errors",
}
"""Topic -> schema name of every channel the scene writes."""


def schema(name: str) -> bytes:
    """The JSON schema (bytes) of a scene schema name: Foxglove's from ``schemas/`` (generated from
    foxglove-sdk by :mod:`deploy.foxglove.gen_schemas`), or the project's own errors schema."""
    if name == "formation.scene_errors":
        return json.dumps(_ERRORS_SCHEMA).encode()
    if not name.startswith("foxglove."):
        raise KeyError(name)
    return (_SCHEMA_DIR / f"{name.split('.', 1)[1]}.json").read_bytes()


class Out(NamedTuple):
    """One message to write: its topic, the JSON object, its log time (ns since the Unix epoch)."""

    topic: str
    obj: dict[str, Any]
    log_ns: int


# --------------------------------------------------------------------------- pure conversions


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def stamp(ns: int) -> dict[str, int]:
    """Foxglove ``time`` {sec, nsec} of a time in ns since the Unix epoch."""
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def yaw_quaternion(theta: float) -> dict[str, float]:
    """The quaternion of a rotation by ``theta`` about z."""
    h = 0.5 * theta
    return {"x": 0.0, "y": 0.0, "z": math.sin(h), "w": math.cos(h)}


def compose_follower(leader: tuple[float, float, float], rho: float, phi: float,
                     alpha: float) -> tuple[float, float, float]:
    """A follower's world pose (x, y, theta) from its leader's pose and its relative state."""
    xl, yl, thl = leader
    th = _wrap(thl - alpha)
    b = th + phi
    return xl - rho * math.cos(b), yl - rho * math.sin(b), th


def relative_state(leader: tuple[float, float, float],
                   follower: tuple[float, float, float]) -> tuple[float, float, float]:
    """(rho, phi, alpha) of a follower from the two world poses: the inverse of
    :func:`compose_follower`."""
    dx, dy = leader[0] - follower[0], leader[1] - follower[1]
    return math.hypot(dx, dy), _wrap(math.atan2(dy, dx) - follower[2]), _wrap(leader[2] - follower[2])


def covariance_ellipse(cov6: Iterable[float], n_sigma: float = 2.0) -> tuple[float, float, float]:
    """(semi-axis a, semi-axis b, angle of a) of the ``n_sigma`` ellipse of the (x, y) block of an
    upper-triangle 3x3 covariance (xx, xy, xtheta, yy, ytheta, thetatheta)."""
    c = list(cov6)
    xx, xy, yy = c[0], c[1], c[3]
    tr, det = xx + yy, xx * yy - xy * xy
    disc = math.sqrt(max(0.25 * tr * tr - det, 0.0))
    l1, l2 = 0.5 * tr + disc, max(0.5 * tr - disc, 0.0)
    ang = 0.5 * math.atan2(2.0 * xy, xx - yy)
    return n_sigma * math.sqrt(max(l1, 0.0)), n_sigma * math.sqrt(l2), ang


def frame_transform(ts: dict[str, int], child: str, pose: tuple[float, float, float],
                    parent: str = WORLD_FRAME) -> dict[str, Any]:
    """A ``foxglove.FrameTransform``: ``child``'s pose (x, y, theta) in ``parent``."""
    return {"timestamp": ts, "parent_frame_id": parent, "child_frame_id": child,
            "translation": {"x": pose[0], "y": pose[1], "z": 0.0}, "rotation": yaw_quaternion(pose[2])}


def _pose(x: float, y: float, theta: float = 0.0, z: float = 0.0) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": z}, "orientation": yaw_quaternion(theta)}


def _color(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


_ENTITY = {"timestamp": None, "frame_id": WORLD_FRAME, "id": "", "lifetime": {"sec": 0, "nsec": 0},
           "frame_locked": False, "metadata": [], "arrows": [], "cubes": [], "spheres": [], "cylinders": [],
           "lines": [], "triangles": [], "texts": [], "models": []}
"""Every field a ``foxglove.SceneEntity`` requires; the entities below are copies (the shared empty
lists are only ever serialised, never appended to)."""


def _entity(ts: dict[str, int], eid: str, frame: str = WORLD_FRAME, **prims: list[dict[str, Any]]) -> dict[str, Any]:
    """A scene entity; one drawn in a robot's own frame (``frame`` not the world) follows that
    frame's transforms (``frame_locked``), so it moves with every step's ``scene/tf``."""
    e = _ENTITY.copy()
    e["timestamp"] = ts
    e["id"] = eid
    if frame != WORLD_FRAME:
        e["frame_id"] = frame
        e["frame_locked"] = True
    e.update(prims)
    return e


def _arrow(pose: tuple[float, float, float], color: dict[str, float], scale: float) -> dict[str, Any]:
    return {"pose": _pose(*pose, z=0.02), "shaft_length": 0.6 * scale, "shaft_diameter": 0.12 * scale,
            "head_length": 0.4 * scale, "head_diameter": 0.3 * scale, "color": color}


def _text(x: float, y: float, text: str, color: dict[str, float], z: float = 0.15) -> dict[str, Any]:
    return {"pose": _pose(x, y, z=z), "billboard": True, "font_size": 14.0, "scale_invariant": True,
            "color": color, "text": text}


def _lines(points: list[tuple[float, float]], color: dict[str, float], thickness: float = 2.0) -> dict[str, Any]:
    return {"type": 2, "pose": _pose(0.0, 0.0), "thickness": thickness, "scale_invariant": True,  # LINE_LIST
            "points": [{"x": x, "y": y, "z": 0.01} for x, y in points], "color": color, "colors": [], "indices": []}


_LEADER = _color(0.90, 0.25, 0.20)
_FOLLOWER = _color(0.20, 0.45, 0.90)
_EST_ALPHA = 0.45
_LANDMARK = _color(0.95, 0.75, 0.10)
_RAY = _color(0.95, 0.75, 0.10, 0.6)
_RAY_F = _color(0.55, 0.55, 0.55, 0.7)
_GRAPH = _color(0.15, 0.70, 0.30, 0.9)
_COV = _color(0.90, 0.25, 0.20, 0.25)
_WHITE = _color(1.0, 1.0, 1.0)


# --------------------------------------------------------------------------- the builder

Pose = tuple[float, float, float]


class SceneBuilder:
    """Turns the bus's decoded messages into the scene's messages, step by step (module docstring).

    ``feed(msg, sender, recv_ns)`` takes one decoded message (``sender`` = the frame's sysid) and
    returns the :class:`Out` messages now due; ``flush()`` returns the rest at the end of a run.
    ``scene_every``: emit every N-th step (module docstring). ``scenario`` (optional, also later
    with :meth:`set_scenario`) gives the landmarks and the desired formation; the graph itself
    comes from the messages (each follower names its leader, so a healed formation is drawn as
    it is).
    """

    def __init__(self, scenario: Any = None, *, lag_steps: int = 50, scene_every: int = 1,
                 n_sigma: float = 2.0, arrow_m: float = 0.25) -> None:
        if lag_steps < 1:
            raise ValueError(f"lag_steps must be >= 1, got {lag_steps}")
        if scene_every < 1:
            raise ValueError(f"scene_every must be >= 1, got {scene_every}")
        self.lag = lag_steps
        self.scene_every = scene_every
        self.n_sigma = n_sigma
        self.arrow_m = arrow_m
        origin = (0.0, 0.0, 0.0)
        self._arrows = [_arrow(origin, _LEADER, arrow_m), _arrow(origin, _FOLLOWER, arrow_m),
                        _arrow(origin, {**_LEADER, "a": _EST_ALPHA}, arrow_m),
                        _arrow(origin, {**_FOLLOWER, "a": _EST_ALPHA}, arrow_m)]  # truth/estimate x leader/follower
        self._labels: dict[int, dict[str, Any]] = {}
        self.landmarks: list[tuple[int, float, float]] = []
        self.desired: dict[int, tuple[float, float]] = {}  # follower -> (rho_des, phi_des)
        self.leader_of: dict[int, int] = {}
        if scenario is not None:
            self.set_scenario(scenario)
        # step -> what arrived for it, merged into the held state when the step is emitted
        self._pending: dict[int, dict[str, dict[int, Any]]] = {}
        self._tick_ns: dict[int, int] = {}
        self._next: int | None = None  # the next step to emit
        self._last_tick = -1
        self._dt_ns = 10_000_000
        self._prev_ns: int | None = None
        # the held state: the newest value per robot (with its step)
        self.truth: dict[int, Pose] = {}
        self.pf: dict[int, tuple[float, float, float, tuple[float, ...]]] = {}
        self.rel: dict[int, tuple[float, float, float]] = {}
        self.bearings: dict[int, dict[int, float | None]] = {}
        self.relobs: dict[int, float | None] = {}
        self._held_step: dict[tuple[str, int], int] = {}
        self.emitted = 0

    def _label(self, rid: int) -> dict[str, Any]:
        t = self._labels.get(rid)
        if t is None:
            t = self._labels[rid] = _text(0.0, 0.0, str(rid), _WHITE)
        return t

    def set_scenario(self, sc: Any) -> None:
        self.landmarks = [(lm.id, lm.x_m, lm.y_m) for lm in sc.landmarks]
        self._landmark_prims = {
            "cylinders": [{"pose": _pose(x, y, z=0.1), "size": {"x": 0.08, "y": 0.08, "z": 0.2}, "bottom_scale": 1.0,
                           "top_scale": 1.0, "color": _LANDMARK} for _i, x, y in self.landmarks],
            "texts": [_text(x, y, f"L{i}", _LANDMARK, z=0.3) for i, x, y in self.landmarks]}
        for r in sc.robots:
            if r.role == "follower":
                self.desired[r.id] = (r.rho_des_m, r.phi_des_rad)
                self.leader_of.setdefault(r.id, r.leader_id)
        self._dt_ns = int(round(sc.clock.dt_s * 1e9))

    # ---- input
    def _put(self, kind: str, step: int, rid: int, value: Any) -> None:
        if self._next is not None and step < self._next:
            # late: the step is out already; newer than what is held -> hold it now
            if step >= self._held_step.get((kind, rid), -1):
                self._hold(kind, step, rid, value)
            return
        self._pending.setdefault(step, {}).setdefault(kind, {})[rid] = value

    def _hold(self, kind: str, step: int, rid: int, value: Any) -> None:
        self._held_step[(kind, rid)] = step
        if kind == "truth":
            self.truth[rid] = value
        elif kind == "pf":
            self.pf[rid] = value
        elif kind == "rel":
            self.rel[rid] = value
        elif kind == "bearing":
            self.bearings.setdefault(rid, {}).update(value)
        elif kind == "relobs":
            self.relobs[rid] = value

    def feed(self, msg: Any, sender: int, recv_ns: int) -> list[Out]:
        t = type(msg)
        if t is TruePoses:
            for i in range(msg.count):
                self._put("truth", msg.step, msg.robot_id[i], (msg.x_m[i], msg.y_m[i], msg.theta_rad[i]))
        elif t is PoseEstimate:
            self._put("pf", msg.step, sender, (msg.x_m, msg.y_m, msg.theta_rad, msg.covariance))
        elif t is RelativeStateEstimate:
            self.leader_of[sender] = msg.leader_id
            self._put("rel", msg.step, sender, (msg.rho_m, msg.phi_rad, msg.alpha_rad))
        elif t is LandmarkBearing:
            self._put("bearing", msg.step, msg.target_system,
                      {msg.landmark_id: msg.bearing_rad if msg.valid else None})
        elif t is RelativeObservation:
            self.leader_of.setdefault(msg.target_system, msg.leader_id)
            self._put("relobs", msg.step, msg.target_system, msg.phi_rad if msg.valid else None)
        elif t is TruePose:
            self._put("truth", msg.step, msg.robot_id, (msg.x_m, msg.y_m, msg.theta_rad))
        elif t is Tick:
            self._dt_ns = int(round(msg.dt_s * 1e9)) or self._dt_ns
            self._tick_ns[msg.step] = recv_ns
            self._last_tick = max(self._last_tick, msg.step)
            if self._next is None:
                self._next = msg.step
            return self._emit_until(msg.step - self.lag)
        return []

    def flush(self) -> list[Out]:
        """Everything not yet emitted (the last ``lag_steps`` steps, and the final state the world
        sends after its last tick)."""
        if self._next is None:
            return []
        last = max([self._last_tick, *self._pending]) if self._pending else self._last_tick
        return self._emit_until(last, final=True)

    # ---- output
    def _emit_until(self, until: int, final: bool = False) -> list[Out]:
        out: list[Out] = []
        while self._next is not None and self._next <= until:
            j = self._next
            for s in sorted(k for k in self._pending if k <= j):
                for kind, per in self._pending.pop(s).items():
                    for rid, v in per.items():
                        self._hold(kind, s, rid, v)
            ns = self._tick_ns.pop(j, None)
            if ns is None and self._prev_ns is not None:  # no tick for j (the final state): dt later
                ns = self._prev_ns + self._dt_ns
            if ns is not None:
                self._prev_ns = ns
                if j % self.scene_every == 0 or (final and j == until):
                    out.extend(self.step_messages(j, ns))
            self._next = j + 1
        return out

    def estimates(self) -> dict[int, Pose]:
        """World pose estimates of every robot that has one: a leader's PF mean; a follower's
        composed from its leader's estimate and its relative estimate (down the chain)."""
        est: dict[int, Pose] = {rid: (v[0], v[1], v[2]) for rid, v in self.pf.items()}

        def resolve(rid: int, depth: int = 0) -> Pose | None:
            if rid in est:
                return est[rid]
            if depth > 250 or rid not in self.rel or rid not in self.leader_of:
                return None
            lp = resolve(self.leader_of[rid], depth + 1)
            if lp is None:
                return None
            est[rid] = compose_follower(lp, *self.rel[rid])
            return est[rid]

        for rid in self.rel:
            resolve(rid)
        return est

    def step_messages(self, j: int, ns: int) -> list[Out]:
        """The scene's messages for step ``j`` (held state), stamped ``ns``."""
        ts = stamp(ns)
        est = self.estimates()
        tfs = [frame_transform(ts, f"truth/{rid}", p) for rid, p in sorted(self.truth.items())]
        tfs += [frame_transform(ts, f"estimate/{rid}", p) for rid, p in sorted(est.items())]
        out = [Out(TF_TOPIC, {"transforms": tfs}, ns), Out(ENTITIES_TOPIC, self.scene_update(ts, est), ns),
               Out(ERRORS_TOPIC, self.errors(j, est), ns)]
        self.emitted += 1
        return out

    def errors(self, j: int, est: dict[int, Pose]) -> dict[str, Any]:
        rho_err: dict[str, float] = {}
        phi_err: dict[str, float] = {}
        rho_est_err: dict[str, float] = {}
        for f, lid in sorted(self.leader_of.items()):
            if f not in self.truth or lid not in self.truth:
                continue
            rho, phi, _alpha = relative_state(self.truth[lid], self.truth[f])
            name = f"robot{f}"
            if f in self.desired:
                rho_err[name] = rho - self.desired[f][0]
                phi_err[name] = _wrap(phi - self.desired[f][1])
            if f in self.rel:
                rho_est_err[name] = self.rel[f][0] - rho
        lead_err = {f"robot{rid}": math.hypot(v[0] - self.truth[rid][0], v[1] - self.truth[rid][1])
                    for rid, v in sorted(self.pf.items()) if rid in self.truth}
        return {"step": j, "rho_err_m": rho_err, "phi_err_rad": phi_err, "rho_est_err_m": rho_est_err,
                "leader_pos_err_m": lead_err}

    def scene_update(self, ts: dict[str, int], est: dict[int, Pose]) -> dict[str, Any]:
        """The ``foxglove.SceneUpdate`` of the held state."""
        ents = []
        # robots in their own frames (frame-locked): they move with scene/tf, every step
        for rid in sorted(self.truth):
            ents.append(_entity(ts, f"robot/{rid}", f"truth/{rid}", arrows=[self._arrows[rid in self.leader_of]],
                                texts=[self._label(rid)]))
        for rid in sorted(est):
            ents.append(_entity(ts, f"estimate/{rid}", f"estimate/{rid}",
                                arrows=[self._arrows[2 + (rid in self.leader_of)]]))
        if self.landmarks:
            ents.append(_entity(ts, "landmarks", **self._landmark_prims))
        # bearing rays: each measurement drawn from the true pose it was taken at
        lm_pos = {i: (x, y) for i, x, y in self.landmarks}
        pts: list[tuple[float, float]] = []
        for rid, per in sorted(self.bearings.items()):
            p = self.truth.get(rid)
            if p is None:
                continue
            for lm, b in sorted(per.items()):
                if b is None:
                    continue
                q = lm_pos.get(lm)
                r = math.hypot(q[0] - p[0], q[1] - p[1]) if q is not None else 1.0
                a = p[2] + b
                pts += [(p[0], p[1]), (p[0] + r * math.cos(a), p[1] + r * math.sin(a))]
        fpts: list[tuple[float, float]] = []
        for rid, phi in sorted(self.relobs.items()):
            p, lp = self.truth.get(rid), self.truth.get(self.leader_of.get(rid, -1))
            if phi is None or p is None or lp is None:
                continue
            r = math.hypot(lp[0] - p[0], lp[1] - p[1])
            a = p[2] + phi
            fpts += [(p[0], p[1]), (p[0] + r * math.cos(a), p[1] + r * math.sin(a))]
        lines = ([_lines(pts, _RAY, 1.0)] if pts else []) + ([_lines(fpts, _RAY_F, 1.0)] if fpts else [])
        if lines:
            ents.append(_entity(ts, "bearings", lines=lines))
        gpts: list[tuple[float, float]] = []
        for f, lid in sorted(self.leader_of.items()):
            if f in self.truth and lid in self.truth:
                gpts += [self.truth[lid][:2], self.truth[f][:2]]
        if gpts:
            ents.append(_entity(ts, "formation", lines=[_lines(gpts, _GRAPH, 3.0)]))
        for rid, v in sorted(self.pf.items()):  # in the estimate's frame: the ellipse's angle relative to it
            a, b, ang = covariance_ellipse(v[3], self.n_sigma)
            ents.append(_entity(ts, f"covariance/{rid}", f"estimate/{rid}", spheres=[
                {"pose": _pose(0.0, 0.0, ang - v[2]), "size": {"x": 2 * a, "y": 2 * b, "z": 0.005}, "color": _COV}]))
        return {"deletions": [], "entities": ents}
