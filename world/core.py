"""Pure: the world's state machine, shared by the in-process run and the world process.

The world is the only holder of true poses. Each step k:

    obs = world.observe()          # measurements of state k (sensor noise drawn here)
    world.advance({id: (v, w)})    # integrate every robot over dt with its command for step k

Random streams come from the scenario (`world.process`, `world.sensor`), drawn in a fixed order
(robots by id, landmarks by id) whether or not a reading is in view, so that one process or several
give bit-identical trajectories for the same seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from protocol.scenario import Scenario
from world.kinematics import step_exact_many, wrap
from world.sensing import bearings_to_landmarks, in_view, relative_observation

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

    @property
    def time_s(self) -> float:
        return self.step * self.dt_s

    def pose(self, robot_id: int) -> FloatArray:
        return self.poses[self._index[robot_id]].copy()

    def observe(self) -> Observations:
        """Noisy measurements of the current state (step k)."""
        sc, sens = self.scenario, self.scenario.sensors
        bearings: dict[int, tuple[BearingReading, ...]] = {}
        relative: dict[int, RelativeReading] = {}
        for rid in self.ids:
            spec = sc.robot(rid)
            pose = self.poses[self._index[rid]]
            if spec.role == "leader":
                if not self._lm_ids:
                    bearings[rid] = ()
                    continue
                true_b = bearings_to_landmarks(pose, self._lm_xy)
                noise = self._rng_sensor.normal(0.0, sens.bearing_std_rad, size=len(self._lm_ids))
                ranges = np.hypot(self._lm_xy[:, 0] - pose[0], self._lm_xy[:, 1] - pose[1])
                bearings[rid] = tuple(
                    BearingReading(
                        landmark_id=lm_id,
                        bearing_rad=float(wrap(true_b[j] + noise[j])),
                        valid=in_view(float(true_b[j]), float(ranges[j]), sens.fov_rad, sens.range_m),
                    )
                    for j, lm_id in enumerate(self._lm_ids)
                )
            else:
                leader_pose = self.poses[self._index[spec.leader_id]]
                rho, phi, alpha = relative_observation(pose, leader_pose)
                n_phi, n_alpha = self._rng_sensor.normal(0.0, 1.0, size=2)
                relative[rid] = RelativeReading(
                    leader_id=spec.leader_id,
                    phi_rad=float(wrap(phi + sens.phi_std_rad * n_phi)),
                    alpha_rad=float(wrap(alpha + sens.alpha_std_rad * n_alpha)),
                    valid=in_view(phi, rho, sens.fov_rad, sens.range_m),
                )
        return Observations(step=self.step, time_s=self.time_s, bearings=bearings, relative=relative)

    def advance(self, commands: dict[int, tuple[float, float]]) -> None:
        """Integrate every robot over one step. A robot with no command entry stands still."""
        v = np.zeros(len(self.ids))
        w = np.zeros(len(self.ids))
        for rid, (vi, wi) in commands.items():
            if rid not in self._index:
                raise KeyError(f"command for unknown robot id {rid} (known: {list(self.ids)})")
            if not (math.isfinite(vi) and math.isfinite(wi)):
                raise ValueError(f"non-finite command for robot {rid}: v={vi}, w={wi}")
            v[self._index[rid]] = vi
            w[self._index[rid]] = wi
        nxt = step_exact_many(self.poses, v, w, self.dt_s)
        noise = self._rng_process.normal(0.0, 1.0, size=self.poses.shape) * self._proc_std
        nxt += noise
        nxt[:, 2] = wrap(nxt[:, 2])
        self.poses = nxt
        self.step += 1
