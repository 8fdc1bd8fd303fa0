"""Pure per-step logic of the leader, shared by the in-process simulation and the leader process.

At step k (time t_k = k dt):

1. if k > 0: the filter predicts with the leader's OWN previous command u_{k-1} over dt;
2. update with the step-k bearings (landmark_id, bearing_rad, valid);
3. command u_k: profile mode, ``scenario.leader_input(k dt)``; waypoints mode, heading
   P-control on the PF estimate toward the current waypoint, slowed while the estimate's
   position sd is above ``leader.waypoint_slow_sigma_m`` (see ``waypoint_command``);
4. online observability index: smallest singular value of the windowed observability matrix over
   the last ``obs_window`` estimated poses and commands (agents/observability.py).

No I/O, no clock, no global RNG: the filter's generator is passed in (scenario.rng('agent', id)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from protocol.angles import wrap
from agents.estimation.registry import LeaderFilterName, make_leader_filter
from agents.observability import windowed_observability_sv
from protocol.scenario import Scenario

FloatArray = NDArray[np.float64]

__all__ = ["LeaderOutput", "LeaderCore", "waypoint_command"]


@dataclass(frozen=True, slots=True)
class LeaderOutput:
    """One step's result. command (v m/s, w rad/s); mean (3,) [m, m, rad]; cov (3, 3);
    n_eff: effective sample size of the PF (1.0 for EKF/EIF); obs_sv: online observability index."""

    command: tuple[float, float]
    mean: FloatArray
    cov: FloatArray
    n_eff: float
    obs_sv: float


def waypoint_command(
    estimate: FloatArray,
    waypoints: Sequence[tuple[float, float]],
    index: int,
    speed_mps: float,
    radius_m: float,
    gain: float,
    w_max_radps: float,
    sigma_xy_m: float = 0.0,
    slow_sigma_m: float = math.inf,
    min_speed_ratio: float = 0.25,
) -> tuple[tuple[float, float], int]:
    """Heading P-control toward waypoints[index] from the estimated pose (3,), slowed while the
    estimate is uncertain.

    Advances the index while the estimate is within radius_m of the current waypoint. Returns
    ((v, w), new_index); after the last waypoint (index == len) the command is (0, 0).
    v = s speed max(0, cos e) (forward only, slows while turning), w = s clip(gain e, +-w_max),
    e = wrap(atan2(dy, dx) - theta_hat). The factor s = clip(slow_sigma_m / sigma_xy_m,
    min_speed_ratio, 1) (s = 1 while sigma_xy_m <= slow_sigma_m, always by default) scales
    v and w together: the leader keeps the path its estimate asks for (same curvature w / v) and
    drives it slower the less it knows where it is, so that a wrong estimate steers it less far
    before the bearings correct it. sigma_xy_m is the position sd sqrt(P_xx + P_yy).
    """
    x, y, th = float(estimate[0]), float(estimate[1]), float(estimate[2])
    while index < len(waypoints) and math.hypot(waypoints[index][0] - x, waypoints[index][1] - y) < radius_m:
        index += 1
    if index >= len(waypoints):
        return (0.0, 0.0), index
    tx, ty = waypoints[index]
    e = wrap(math.atan2(ty - y, tx - x) - th)
    s = 1.0
    if sigma_xy_m > slow_sigma_m:
        s = max(min_speed_ratio, slow_sigma_m / sigma_xy_m)
    v = s * speed_mps * max(0.0, math.cos(e))
    w = s * max(-w_max_radps, min(w_max_radps, gain * e))
    return (float(v), float(w)), index


class LeaderCore:
    """Leader step logic: filter + command + observability index.

    Args:
        scenario: the typed scenario (landmarks, pf params, clock, leader mode/waypoints, control).
        robot_id: the leader's id.
        rng: the filter's generator, normally scenario.rng('agent', robot_id).
        filter_kind: a name of agents/estimation/registry.py: "pf" (default, the paper's choice),
            "ekf" or "eif".
        n_particles: overrides scenario.pf.n_particles.
        obs_window: steps in the online observability window (default 0.5 s worth); the index is
            re-evaluated every 0.1 s of steps and held in between.
        pf_options: keyword options for BearingParticleFilter (proposal, jitter_bandwidth, ...).
    """

    def __init__(
        self,
        scenario: Scenario,
        robot_id: int,
        rng: np.random.Generator,
        *,
        filter_kind: LeaderFilterName = "pf",
        n_particles: int | None = None,
        obs_window: int | None = None,
        pf_options: dict | None = None,
    ) -> None:
        self.scenario = scenario
        self.robot_id = robot_id
        self.dt_s = scenario.clock.dt_s
        lms = sorted(scenario.landmarks, key=lambda l: l.id)
        self.landmark_ids = tuple(lm.id for lm in lms)
        self._lm_index = {lid: j for j, lid in enumerate(self.landmark_ids)}
        self._k = len(self.landmark_ids)
        self.landmarks_xy = np.array([[lm.x_m, lm.y_m] for lm in lms], dtype=np.float64).reshape(-1, 2)
        self.filter_kind = filter_kind
        self.filter = make_leader_filter(filter_kind, scenario.pf, self.landmarks_xy, rng, n_particles=n_particles,
                                         pf_options=pf_options)
        self._last_command: tuple[float, float] = (0.0, 0.0)
        self._last_step: int | None = None
        self._next_step = 0
        self._wp_index = 0
        self.waypoints: tuple[tuple[float, float], ...] = tuple(scenario.leader.waypoints)
        win = obs_window if obs_window is not None else max(3, int(round(0.5 / self.dt_s)))
        # Ring buffers of the last `win` estimates, commands and masks (oldest first when read).
        self._win = win
        self._hist_pose = np.zeros((win, 3))
        self._hist_u = np.zeros((win, 2))
        self._hist_valid = np.zeros((win, len(self.landmark_ids)), dtype=bool)
        self._hist_n = 0
        self._obs_every = max(1, int(round(0.1 / self.dt_s)))
        self._obs_sv: float | None = None
        # ring read-out order (oldest first) once the ring is full, per write position
        self._ring_order = [np.roll(np.arange(win), -(s + 1)) for s in range(win)]
        # a filter with update_lists (the PF) takes the validated Python lists directly
        self._lists_update = hasattr(self.filter, "update_lists")

    @property
    def waypoint_index(self) -> int:
        return self._wp_index

    def planned_command(self, step: int) -> tuple[float, float] | None:
        """The command of step k if it is known before the step's bearings: in profile mode the
        velocity profile at k dt (exactly what :meth:`step` returns for k), in waypoints mode None
        (the command then depends on the step's estimate). A process publishes it first, so its
        world and its followers need not wait for the particle filter."""
        if self.scenario.leader.mode != "profile":
            return None
        c0, c1 = self.scenario.leader_input(step * self.dt_s)
        return (float(c0), float(c1))

    def set_waypoints(self, points: Sequence[tuple[float, float]]) -> None:
        """Waypoints mode: track ``points`` (world frame) from the first, instead of the scenario's
        (a mission uploaded by a ground station). An empty list: the leader stops (as after its last)."""
        if self.scenario.leader.mode != "waypoints":
            raise ValueError(f"the leader flies a velocity profile in scenario {self.scenario.name!r}, not waypoints")
        pts = tuple((float(x), float(y)) for x, y in points)
        if not all(math.isfinite(v) for p in pts for v in p):
            raise ValueError(f"waypoints must be finite, got {pts}")
        self.waypoints = pts
        self._wp_index = 0

    def hold(self) -> None:
        """The robot was stopped (v = w = 0) outside :meth:`step`: predict with that next."""
        self._last_command = (0.0, 0.0)

    def step(self, step: int, bearings: Sequence[tuple[int, float, bool]]) -> LeaderOutput:
        """Run step k: predict (k > 0) with the previous own command, update, command, index."""
        if step != self._next_step:
            raise ValueError(f"steps must run 0, 1, 2, ...: expected step {self._next_step}, got {step}")
        # bearings -> z (K floats) and valid (K bools) in landmark-id order; unseen or non-finite: 0, False
        k = self._k
        z = [0.0] * k
        valid = [False] * k
        index = self._lm_index
        for item in bearings:
            if len(item) != 3:
                raise ValueError(f"each bearing must be (landmark_id, bearing_rad, valid), got {item!r}")
            lid, b, ok = item
            j = index.get(lid)
            if j is None:
                raise ValueError(f"bearing for unknown landmark id {lid} (known: {list(self.landmark_ids)})")
            ok = bool(ok) and math.isfinite(b)
            z[j] = float(b) if ok else 0.0
            valid[j] = ok
        filt = self.filter
        if step > 0:
            v, w = self._last_command
            filt.predict(v, w, self.dt_s)
        if z:
            if self._lists_update:
                filt.update_lists(z, valid)  # the PF's update on already validated lists
            else:
                filt.update(np.array(z, dtype=np.float64), np.array(valid, dtype=bool))
        mean, cov = filt.estimate()
        lead = self.scenario.leader
        if lead.mode == "profile":
            cmd = self.planned_command(step)
        else:
            cmd, self._wp_index = waypoint_command(
                mean, self.waypoints, self._wp_index, lead.waypoint_speed_mps, lead.waypoint_radius_m,
                lead.waypoint_gain, self.scenario.control.w_max_radps,
                math.sqrt(max(0.0, float(cov[0, 0] + cov[1, 1]))), lead.waypoint_slow_sigma_m,
                lead.waypoint_min_speed_ratio,
            )
        win = self._win
        slot = self._hist_n % win
        self._hist_pose[slot] = mean
        hu, hv = self._hist_u, self._hist_valid
        hu[slot, 0], hu[slot, 1] = cmd
        for j in range(k):
            hv[slot, j] = valid[j]
        self._hist_n += 1
        # The index is a 0.5 s window; re-evaluating it every 0.1 s (not every step) keeps the
        # leader's step cheap at 100 Hz. Between evaluations the last value is held.
        if self._obs_sv is None or step % self._obs_every == 0:
            if self._hist_n >= win:
                order = self._ring_order[slot]  # oldest first
            else:
                order = slice(0, self._hist_n)
            self._obs_sv = windowed_observability_sv(
                self._hist_pose[order], self._hist_u[order], self.dt_s, self.landmarks_xy, self._hist_valid[order]
            )
        self._last_command = cmd
        self._last_step = step
        self._next_step = step + 1
        return LeaderOutput(cmd, mean, cov, float(getattr(filt, "n_eff", 1.0)), self._obs_sv)
