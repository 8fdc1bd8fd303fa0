"""Pure: the world's state machine, shared by the in-process run and the world process.

The world is the only holder of true poses. Each step k:

    obs = world.observe()          # measurements of state k (sensor noise drawn here)
    world.advance({id: (v, w)})    # integrate every robot over dt with its command for step k

Random streams come from the scenario (`world.process`, `world.sensor`), drawn in a fixed order
(robots by id, landmarks by id) whether or not a reading is in view, so that one process or several
give bit-identical trajectories for the same seed.

Hot path: a step works on plain Python floats (`poses.tolist()`, the noise draws `.tolist()`), with
everything that depends only on the scenario (roles, leader indices, landmark coordinates, sensor
parameters) resolved once in __init__; numpy is kept for the random draws and for `poses`, the (N, 3)
array others read. On a formation's 3-element poses and 2-element readings numpy's per-call overhead
is most of the cost (benchmarks/bench_world.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from protocol.scenario import Scenario
from protocol.angles import wrap, wrap_f
from world.kinematics import step_exact_rows
from world.sensing import bearing_range, relative_xyt

FloatArray = NDArray[np.float64]

__all__ = ["BearingReading", "RelativeReading", "Observations", "WorldCore"]


@dataclass(frozen=True, slots=True)
class BearingReading:
    landmark_id: int
    bearing_rad: float
    valid: bool


@dataclass(frozen=True, slots=True)
class RelativeReading:
    leader_id: int
    phi_rad: float
    alpha_rad: float
    valid: bool


@dataclass(frozen=True, slots=True)
class Observations:
    step: int
    time_s: float
    bearings: dict[int, tuple[BearingReading, ...]]  # observer robot id -> readings
    relative: dict[int, RelativeReading]  # follower id -> reading of its leader


class WorldCore:
    """True kinematics and sensing for every robot of a scenario."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.dt_s = scenario.clock.dt_s
        self.ids: tuple[int, ...] = tuple(sorted(r.id for r in scenario.robots))
        self._index = {rid: i for i, rid in enumerate(self.ids)}
        self.poses: FloatArray = np.array(
            [[scenario.robot(i).initial.x_m, scenario.robot(i).initial.y_m,
              wrap(scenario.robot(i).initial.theta_rad)] for i in self.ids],
            dtype=np.float64,
        ).reshape(-1, 3)
        self._lm_ids = tuple(lm.id for lm in sorted(scenario.landmarks, key=lambda l: l.id))
        self._lm_xy = np.array(
            [[lm.x_m, lm.y_m] for lm in sorted(scenario.landmarks, key=lambda l: l.id)], dtype=np.float64
        ).reshape(-1, 2)
        self._proc_std = np.asarray(scenario.world.process_std, dtype=np.float64)
        self._rng_process = scenario.rng("world.process")
        self._rng_sensor = scenario.rng("world.sensor")
        self.step = 0
        self._leader_id = scenario.leader_robot.id if scenario.robots else 0
        # -- per-scenario constants of the hot path ------------------------------------------------
        sens = scenario.sensors
        self._lm_list: tuple[tuple[int, float, float], ...] = tuple(
            (lm_id, float(x), float(y)) for lm_id, (x, y) in zip(self._lm_ids, self._lm_xy.tolist())
        )
        self._n_lm = len(self._lm_ids)
        self._bearing_std = sens.bearing_std_rad
        self._phi_std = sens.phi_std_rad
        self._alpha_std = sens.alpha_std_rad
        self._half_fov: float | None = None if sens.fov_rad is None else sens.fov_rad / 2.0
        self._max_range: float | None = sens.range_m
        # In id order (the order of the sensor draws): (id, row, leader's row or -1 for the leader, leader id).
        self._plan: tuple[tuple[int, int, int, int], ...] = tuple(
            (rid, i, -1, 0) if scenario.robot(rid).role == "leader"
            else (rid, i, self._index[scenario.robot(rid).leader_id], scenario.robot(rid).leader_id)
            for i, rid in enumerate(self.ids)
        )
        self._zeros = [0.0] * len(self.ids)
        self._proc_std_f: tuple[float, float, float] = tuple(self._proc_std.tolist())  # type: ignore[assignment]

    def sensed_leader(self, follower_id: int) -> int:
        """Whose bearing and relative orientation ``follower_id``'s sensor reports now."""
        return next(lid for rid, _, _, lid in self._plan if rid == follower_id)

    def retarget(self, follower_id: int, leader_id: int) -> None:
        """Point ``follower_id``'s relative sensor at ``leader_id`` from the next observe() on (the
        heal failsafe: an orphan tracks its lost leader's own leader). Same random draws."""
        if self.scenario.robot(follower_id).role != "follower" or leader_id not in self._index or \
                leader_id == follower_id:
            raise ValueError(f"cannot point robot {follower_id}'s sensor at robot {leader_id}")
        self._plan = tuple((rid, i, self._index[leader_id], leader_id) if rid == follower_id else e
                           for e in self._plan for rid, i, _, _ in (e,))

    @property
    def time_s(self) -> float:
        return self.step * self.dt_s

    def pose(self, robot_id: int) -> FloatArray:
        return self.poses[self._index[robot_id]].copy()

    def observe(self) -> Observations:
        """Noisy measurements of the current state (step k)."""
        rows = self.poses.tolist()
        normal = self._rng_sensor.normal
        half_fov, max_range = self._half_fov, self._max_range
        lms, n_lm, b_std = self._lm_list, self._n_lm, self._bearing_std
        phi_std, alpha_std = self._phi_std, self._alpha_std
        bearings: dict[int, tuple[BearingReading, ...]] = {}
        relative: dict[int, RelativeReading] = {}
        for rid, i, li, leader_id in self._plan:
            x, y, th = rows[i]
            if li < 0:
                if not n_lm:
                    bearings[rid] = ()
                    continue
                noise = normal(0.0, b_std, size=n_lm).tolist()
                readings = []
                for (lm_id, lx, ly), n in zip(lms, noise):
                    b, r = bearing_range(x, y, th, lx, ly)
                    readings.append(BearingReading(  # (landmark_id, bearing_rad, valid)
                        lm_id,
                        wrap_f(b + n),
                        # valid: within the field of view (centred on the heading; half of it precomputed) and range
                        not ((half_fov is not None and abs(b) > half_fov)
                                   or (max_range is not None and r > max_range)),
                    ))
                bearings[rid] = tuple(readings)
            else:
                lx, ly, lth = rows[li]
                rho, phi, alpha = relative_xyt(x, y, th, lx, ly, lth)
                n_phi, n_alpha = normal(0.0, 1.0, size=2).tolist()
                relative[rid] = RelativeReading(  # (leader_id, phi_rad, alpha_rad, valid)
                    leader_id,
                    wrap_f(phi + phi_std * n_phi),
                    wrap_f(alpha + alpha_std * n_alpha),
                    not ((half_fov is not None and abs(phi) > half_fov)
                               or (max_range is not None and rho > max_range)),
                )
        return Observations(step=self.step, time_s=self.step * self.dt_s, bearings=bearings, relative=relative)

    def advance(self, commands: dict[int, tuple[float, float]]) -> None:
        """Integrate every robot over one step. A robot with no command entry stands still."""
        v = self._zeros.copy()
        w = self._zeros.copy()
        index = self._index
        for rid, (vi, wi) in commands.items():
            i = index.get(rid)
            if i is None:
                raise KeyError(f"command for unknown robot id {rid} (known: {list(self.ids)})")
            if not (math.isfinite(vi) and math.isfinite(wi)):
                raise ValueError(f"non-finite command for robot {rid}: v={vi}, w={wi}")
            v[i] = float(vi)
            w[i] = float(wi)
        poses = self.poses
        noise = self._rng_process.normal(0.0, 1.0, size=poses.shape).tolist()
        nxt = step_exact_rows(poses.tolist(), v, w, noise, self._proc_std_f, self.dt_s)
        self.poses = np.array(nxt, dtype=np.float64).reshape(-1, 3)
        self.step += 1
