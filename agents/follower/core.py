"""Pure: one follower's per-step logic (UKF + feedback-linearising controller), no I/O.

Used unchanged by the in-process run (deploy/sim.py) and by the follower process's shell. Step k:

    leader_cmd = leader's command of step k-1 (its broadcast, one tick late; (0, 0) at k = 0)
    first step (0, or the step a restarted robot joins at), or after retarget():
             s^ = [rho_guess, phi_meas, alpha_meas], P = diag(ukf.p0)   (phi, alpha from the
             measurement; if it is not valid, phi_des and 0 stand in; rho_guess is the scenario's
             rho0_guess, or retarget()'s)
    later:   UKF predict from the previous step to k with u1 = leader_cmd, u2 = own command of
             the previous step, over dt (a gap of n steps is n predictions with the same inputs,
             or the ones the shell knows; a guessed leader input grows P: ukf.unknown_input_sd)
    if valid: UKF update with (phi, alpha)
    command(k) = controller(s^, P, U1 = leader_cmd, rho_des, phi_des), or (0, 0) when told to hold

Recovery (the failsafes' way back): after recover() (and retarget()) the controller's range gain
is failsafe.recover_k1 instead of control.k1 until |rho^ - rho_des| < failsafe.recover_within_m has
held for failsafe.recover_dwell_s (a follower whose leader is catching up too is within tolerance
at first, then falls behind as its leader speeds up).

The leader's command of step k is not known at step k; the one of k-1 stands in (the profile is
piecewise constant, so this is exact except on the step where the leader's input changes).

Deterministic: no random numbers are drawn.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agents.control.feedback_linearization import FormationController
from agents.estimation.ukf import RelativeUKF
from protocol.scenario import Scenario

FloatArray = NDArray[np.float64]

__all__ = ["FollowerOutput", "FollowerCore"]


@dataclass(frozen=True, slots=True)
class FollowerOutput:
    """command = (v_mps, w_radps) for step k; s (3,) = [rho_m, phi_rad, alpha_rad] and P (3, 3) the
    UKF estimate after the step-k update (copies)."""

    command: tuple[float, float]
    s: FloatArray
    P: FloatArray


class FollowerCore:
    """Per-step follower logic for `robot_id` of `scenario` (a follower)."""

    def __init__(self, scenario: Scenario, robot_id: int, *, model: str = "exact") -> None:
        spec = scenario.robot(robot_id)
        if spec.role != "follower":
            raise ValueError(f"robot {robot_id} is a {spec.role}, not a follower")
        self.scenario = scenario
        self.robot_id = robot_id
        self.spec = spec
        self.leader_id = spec.leader_id
        self.dt_s = scenario.clock.dt_s
        self.model = model
        self.controller = FormationController(scenario.control, spec.rho_des_m, spec.phi_des_rad)
        self.ukf: RelativeUKF | None = None
        self._last_step: int | None = None
        self._last_cmd: tuple[float, float] = (0.0, 0.0)
        self._rho_guess = spec.rho0_guess_m
        self.phi_des_rad = spec.phi_des_rad  # the set point's bearing (another after retarget())
        self.rho_sigmas = scenario.failsafe.rho_sigmas
        self.recovering = False  # closing a gap with failsafe.recover_k1 (see recover())
        self._within_steps = 0  # consecutive steps within recover_within_m while recovering
        self._dwell_steps = max(1, round(scenario.failsafe.recover_dwell_s / self.dt_s))
        self.unknown_steps = 0  # of the last gap: leader inputs guessed (grew P, see step())

    def retarget(self, rho_des_m: float, phi_des_rad: float,
                 via: tuple[tuple[float, ...], ...] | None = None) -> None:
        """Follow another leader at set point (rho_des_m, phi_des_rad) (the heal failsafe): a new
        controller, and the filter starts again at the next step (its state was relative to the
        old leader). The range guess: with ``via`` (for each robot from the old leader up to just
        below the new one, its estimate (rho, phi, alpha) of its own leader, or its set point
        (rho_des, phi_des) with alpha = 0: headings taken as equal), the current estimate
        composed with them; else the new set point's."""
        guess = float(rho_des_m)
        if via is not None and self.ukf is not None:
            rho, phi, alpha = self.ukf.x_tuple
            x, y = rho * math.cos(phi), rho * math.sin(phi)
            for hop in via:
                r, ph = hop[0], hop[1]
                x += r * math.cos(alpha + ph)
                y += r * math.sin(alpha + ph)
                alpha += hop[2] if len(hop) > 2 else 0.0
            guess = max(math.hypot(x, y), self.scenario.control.rho_min_m)
        self.controller = FormationController(self.scenario.control, rho_des_m, phi_des_rad)
        self.phi_des_rad = float(phi_des_rad)
        self.ukf = None
        self._rho_guess = guess
        self.recover()

    def recover(self) -> None:
        """Close the gap a loss left with range gain failsafe.recover_k1 until the range estimate
        has been within failsafe.recover_within_m of the set point for failsafe.recover_dwell_s
        (then control.k1 again)."""
        self.controller.k1 = self.scenario.failsafe.recover_k1
        self.recovering = True
        self._within_steps = 0

    def resume(self, step: int, s: FloatArray, P: FloatArray) -> None:
        """Continue from a saved estimate (s (3,), P (3, 3)) of ``step`` (a restarted process's warm
        start): the next :meth:`step` predicts across the gap as stopped (a dead robot is stopped
        by the world), which keeps the range the formation had, unobservable while it drives
        straight."""
        self.ukf = RelativeUKF(self.scenario.ukf, np.asarray(s, dtype=np.float64), np.asarray(P, dtype=np.float64),
                               model=self.model)
        self._last_step = int(step)
        self._last_cmd = (0.0, 0.0)

    def hold(self) -> None:
        """The robot was stopped (v = w = 0) outside :meth:`step`: predict with that from now on."""
        self._last_cmd = (0.0, 0.0)

    def step(self, step: int, phi_rad: float, alpha_rad: float, valid: bool,
             leader_cmd: tuple[float, float], hold: bool = False,
             gap_leader_cmds: "Callable[[int], tuple[float, float]] | None" = None,
             own_cmds: "Callable[[int], tuple[float, float] | None] | None" = None) -> FollowerOutput:
        """Advance to step `step` with the measurement (phi_rad, alpha_rad, valid) of that step and
        the leader's command of step-1; returns this step's command and estimate.
        ``gap_leader_cmds``: across a gap of several steps, ``gap_leader_cmds(j)`` is the leader's
        command of step j for the predictions from j to j + 1 (default: ``leader_cmd`` for all; the
        last prediction always uses ``leader_cmd``); None where it is not known: ``leader_cmd``
        stands in and the covariance grows by ``ukf.unknown_input_sd`` (RelativeUKF.predict_gap;
        :attr:`unknown_steps` counts them). ``own_cmds(j)``: this robot's input from j to
        j + 1 as the world applied it (its odometry; None: not known, the last command stands in).
        ``hold``: the
        command is (0, 0) whatever the controller says (a failsafe), and the filter knows it."""
        if not (type(leader_cmd) is tuple and len(leader_cmd) == 2) and np.shape(leader_cmd) != (2,):
            raise ValueError(f"leader_cmd must have shape (2,) (v_mps, w_radps), got {np.shape(leader_cmd)}")
        u1 = (float(leader_cmd[0]), float(leader_cmd[1]))
        meas_ok = bool(valid) and math.isfinite(phi_rad) and math.isfinite(alpha_rad)
        if step < 0:
            raise ValueError(f"steps are >= 0, got {step}")
        if step == 0 or self.ukf is None:
            phi0 = phi_rad if meas_ok else self.phi_des_rad
            alpha0 = alpha_rad if meas_ok else 0.0
            p = self.scenario.ukf
            rho0 = self.spec.rho0_guess_m if step == 0 else self._rho_guess
            self.ukf = RelativeUKF(p, np.array([rho0, phi0, alpha0]), np.diag(p.p0), model=self.model)
            self._last_cmd = (0.0, 0.0)
        else:
            assert self._last_step is not None
            gap = step - self._last_step
            if gap < 1:
                raise ValueError(f"steps must increase: got {step} after {self._last_step}")
            if gap == 1 and own_cmds is None:
                self.ukf.predict(u1, self._last_cmd, self.dt_s)  # the hot path
            else:
                inputs = []
                for j in range(self._last_step, step):
                    u2 = None if own_cmds is None else own_cmds(j)
                    u1j = u1 if gap_leader_cmds is None or j == step - 1 else gap_leader_cmds(j)
                    inputs.append((u1 if u1j is None else u1j, self._last_cmd if u2 is None else u2, u1j is not None))
                u = self.scenario.ukf
                self.unknown_steps = self.ukf.predict_gap(inputs, self.dt_s, u.unknown_input_sd,
                                                          round(u.unknown_input_hold_s / self.dt_s))
        if meas_ok:
            self.ukf.update((float(phi_rad), float(alpha_rad)))
        s = self.ukf.x_tuple  # floats: no array round trip on the hot path
        P = self.ukf.P_tuple
        if self.recovering:
            if abs(s[0] - self.controller.rho_des) < self.scenario.failsafe.recover_within_m:
                self._within_steps += 1
                if self._within_steps >= self._dwell_steps:
                    self.controller.k1 = self.scenario.control.k1
                    self.recovering = False
            else:
                self._within_steps = 0
        cmd = (0.0, 0.0) if hold else self.controller.command(s, u1, self._rho_sd(P))
        self._last_cmd = cmd
        self._last_step = step
        return FollowerOutput(command=cmd, s=np.array(s), P=np.array(P).reshape(3, 3))

    def _rho_sd(self, P: tuple[float, ...]) -> float:
        """The separation guard's margin: failsafe.rho_sigmas standard deviations of rho_hat."""
        var = P[0]
        return self.rho_sigmas * math.sqrt(var) if var > 0.0 else 0.0
