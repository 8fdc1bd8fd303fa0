"""The scenario's semantic checks: every value inside its range (docs/scenario.md), one line per
refusal naming the dotted key, the value and the range. :func:`protocol.scenario.loads` and
:meth:`~protocol.scenario.Scenario.with_overrides` call :func:`validate`."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from protocol.keys import MAX_ROBOT_ID, MIN_ROBOT_ID
from protocol.errors import ScenarioError
from protocol.faultspec import TARGET_ACTIONS, FAULT_ACTIONS, FaultSpec

if TYPE_CHECKING:
    from protocol.scenario import Scenario

__all__ = ["validate"]


def validate(s: Scenario) -> Scenario:
    """Semantic checks after the types: every value inside the range in docs/scenario.md.

    Each refusal is one line naming the dotted key, the value and the allowed range. Comparisons
    are written so that NaN fails them too (the loader already refuses NaN/inf in any float)."""

    def bad(msg: str) -> ScenarioError:
        return ScenarioError(f"scenario {s.name!r}: {msg}")

    def need(ok: bool, key: str, value: Any, allowed: str) -> None:
        if not ok:
            raise bad(f"{key} = {value!r} outside its range: {allowed}")

    def nonneg(key: str, values: tuple[float, ...]) -> None:
        for i, v in enumerate(values):
            need(v >= 0, f"{key}[{i}]", v, ">= 0")

    def positive(key: str, values: tuple[float, ...]) -> None:
        for i, v in enumerate(values):
            need(v > 0, f"{key}[{i}]", v, "> 0")

    need(bool(s.name.strip()), "name", s.name, "a non-empty string")
    need(0 <= s.seed < 2**64, "seed", s.seed, "0 .. 2**64 - 1 (a numpy SeedSequence entropy)")
    # ---- clock
    ck = s.clock
    if not (s.clock.dt_s > 0 and math.isfinite(s.clock.dt_s)):
        raise bad(f"clock.dt_s must be a positive number, got {s.clock.dt_s}")
    if not (s.clock.duration_s > 0 and math.isfinite(s.clock.duration_s)):
        raise bad(f"clock.duration_s must be positive, got {s.clock.duration_s}")
    if s.clock.mode not in ("lockstep", "realtime"):
        raise bad(f"clock.mode must be 'lockstep' or 'realtime', got {s.clock.mode!r}")
    need(1 <= s.n_steps < 2**32, "clock.duration_s", ck.duration_s,
         f">= clock.dt_s = {ck.dt_s} (at least one step) and below 2**32 steps (the wire's uint32 step)")
    need(ck.deadline_s > 0, "clock.deadline_s", ck.deadline_s, "> 0")
    # ---- noise and sensors
    nonneg("world.process_std", s.world.process_std)
    sn = s.sensors
    need(sn.bearing_std_rad >= 0, "sensors.bearing_std_rad", sn.bearing_std_rad, ">= 0")
    need(sn.phi_std_rad >= 0, "sensors.phi_std_rad", sn.phi_std_rad, ">= 0")
    need(sn.alpha_std_rad >= 0, "sensors.alpha_std_rad", sn.alpha_std_rad, ">= 0")
    if sn.fov_rad is not None:
        need(0 < sn.fov_rad <= 2 * math.pi, "sensors.fov_rad", sn.fov_rad, "(0, 2 pi] or absent (unlimited)")
    if sn.range_m is not None:
        need(sn.range_m > 0, "sensors.range_m", sn.range_m, "> 0 or absent (unlimited)")
    # ---- landmarks
    lm_ids = [lm.id for lm in s.landmarks]
    if len(set(lm_ids)) != len(lm_ids):
        raise bad(f"landmarks: duplicate ids {lm_ids}")
    for lm in s.landmarks:
        need(0 <= lm.id <= 255, "landmarks.id", lm.id, "0 .. 255 (LANDMARK_BEARING.landmark_id is a uint8)")
    # ---- leader motion
    if s.leader.mode not in ("profile", "waypoints"):
        raise bad(f"leader.mode must be 'profile' or 'waypoints', got {s.leader.mode!r}")
    prev_end = 0.0
    for i, seg in enumerate(s.leader.profile):
        key = f"leader.profile[{i}]"
        need(seg.t_start_s >= 0, f"{key}.t_start_s", seg.t_start_s, ">= 0")
        need(seg.t_end_s > seg.t_start_s, f"{key}.t_end_s", seg.t_end_s, f"> its t_start_s = {seg.t_start_s}")
        need(seg.t_start_s >= prev_end, f"{key}.t_start_s", seg.t_start_s,
             f">= the previous segment's t_end_s = {prev_end} (segments sorted, not overlapping)")
        prev_end = seg.t_end_s
    ld = s.leader
    if ld.mode == "waypoints":
        need(len(ld.waypoints) > 0, "leader.waypoints", list(ld.waypoints), "at least one waypoint in waypoints mode")
    need(ld.waypoint_speed_mps > 0, "leader.waypoint_speed_mps", ld.waypoint_speed_mps, "> 0")
    need(ld.waypoint_radius_m > 0, "leader.waypoint_radius_m", ld.waypoint_radius_m, "> 0")
    need(ld.waypoint_gain > 0, "leader.waypoint_gain", ld.waypoint_gain, "> 0")
    need(ld.waypoint_slow_sigma_m > 0, "leader.waypoint_slow_sigma_m", ld.waypoint_slow_sigma_m, "> 0")
    need(0 < ld.waypoint_min_speed_ratio <= 1, "leader.waypoint_min_speed_ratio", ld.waypoint_min_speed_ratio,
         "(0, 1]")
    # ---- robots and the formation graph
    need(len(s.robots) > 0, "robots", [], "at least one robot, exactly one of them the leader")
    ids = [r.id for r in s.robots]
    if len(set(ids)) != len(ids):
        raise bad(f"robots: duplicate ids {ids}")
    for r in s.robots:
        if not MIN_ROBOT_ID <= r.id <= MAX_ROBOT_ID:
            raise bad(f"robots: id {r.id} outside the robot system-id range {MIN_ROBOT_ID}..{MAX_ROBOT_ID}")
        if r.role not in ("leader", "follower"):
            raise bad(f"robots[id={r.id}].role must be 'leader' or 'follower', got {r.role!r}")
    leaders = [r for r in s.robots if r.role == "leader"]
    if len(leaders) != 1:
        raise bad(f"exactly one robot must have role 'leader', found {len(leaders)}")
    ct = s.control
    need(0 < ct.cos_phi_min < 1, "control.cos_phi_min", ct.cos_phi_min, "(0, 1)")
    for r in s.robots:
        if r.role == "follower":
            if r.leader_id not in ids or r.leader_id == r.id:
                raise bad(f"robots[id={r.id}].leader_id = {r.leader_id} is not another robot's id")
            if r.rho_des_m <= 0:
                raise bad(f"robots[id={r.id}].rho_des_m must be > 0, got {r.rho_des_m}")
            # The controller refuses a set point in the singular band of M (det M = cos phi).
            need(abs(math.cos(r.phi_des_rad)) >= ct.cos_phi_min, f"robots[id={r.id}].phi_des_rad", r.phi_des_rad,
                 f"|cos(phi_des)| >= control.cos_phi_min = {ct.cos_phi_min} (off the singularity at +-pi/2)")
            need(r.rho0_guess_m > 0, f"robots[id={r.id}].rho0_guess_m", r.rho0_guess_m, "> 0")
    # The leader graph must be a tree rooted at the leader (no cycles).
    by_id = {r.id: r for r in s.robots}
    for r in s.robots:
        seen, cur = set(), r
        while cur.role == "follower":
            if cur.id in seen:
                raise bad(f"robots: leader chain from id {r.id} has a cycle")
            seen.add(cur.id)
            cur = by_id[cur.leader_id]
    # ---- leader filter
    pf = s.pf
    if pf.n_particles < 1:
        raise bad(f"pf.n_particles must be >= 1, got {pf.n_particles}")
    nonneg("pf.process_std", pf.process_std)
    need(pf.bearing_std_rad > 0, "pf.bearing_std_rad", pf.bearing_std_rad, "> 0 (the likelihood divides by it)")
    if not 0 < pf.resample_ess_ratio <= 1:
        raise bad(f"pf.resample_ess_ratio must be in (0, 1], got {pf.resample_ess_ratio}")
    nonneg("pf.init_std", pf.init_std)
    # ---- follower filter
    u = s.ukf
    nonneg("ukf.q", u.q)
    positive("ukf.r", u.r)
    positive("ukf.p0", u.p0)
    nonneg("ukf.unknown_input_sd", u.unknown_input_sd)
    need(u.unknown_input_hold_s >= 0, "ukf.unknown_input_hold_s", u.unknown_input_hold_s, ">= 0 (0: one offset per gap)")
    need(0 < u.alpha <= 1, "ukf.alpha", u.alpha, "(0, 1]")
    need(u.beta >= 0, "ukf.beta", u.beta, ">= 0")
    need(u.kappa > -3, "ukf.kappa", u.kappa, "> -3 (n + kappa > 0 for the 3-state Merwe points)")
    # ---- controller
    need(ct.k1 > 0, "control.k1", ct.k1, "> 0 (rho feedback gain)")
    need(ct.k2 > 0, "control.k2", ct.k2, "> 0 (phi feedback gain)")
    need(ct.v_max_mps > 0, "control.v_max_mps", ct.v_max_mps, "> 0")
    if ct.v_max_mps < ct.v_min_mps:
        raise bad("control.v_max_mps must be >= control.v_min_mps")
    need(ct.w_max_radps > 0, "control.w_max_radps", ct.w_max_radps, "> 0")
    need(ct.rho_min_m >= 0, "control.rho_min_m", ct.rho_min_m, ">= 0")
    need(0 <= ct.yield_speed_ratio < 1, "control.yield_speed_ratio", ct.yield_speed_ratio,
         "[0, 1): slower than the leader, so that it passes")
    # ---- failsafes
    fs = s.failsafe
    need(0 < fs.leader_timeout_s <= 0.5, "failsafe.leader_timeout_s", fs.leader_timeout_s, "(0, 0.5] s")
    need(0 < fs.world_timeout_s <= 0.5, "failsafe.world_timeout_s", fs.world_timeout_s, "(0, 0.5] s")
    need(0 < fs.command_timeout_s <= 0.3, "failsafe.command_timeout_s", fs.command_timeout_s, "(0, 0.3] s")
    need(fs.lost_after_misses >= 1, "failsafe.lost_after_misses", fs.lost_after_misses, ">= 1")
    need(fs.orphan_policy in ("hold", "heal"), "failsafe.orphan_policy", fs.orphan_policy, "'hold' or 'heal'")
    need(fs.rho_sigmas >= 0, "failsafe.rho_sigmas", fs.rho_sigmas, ">= 0")
    need(fs.recover_k1 >= s.control.k1, "failsafe.recover_k1", fs.recover_k1, f">= control.k1 ({s.control.k1})")
    need(fs.recover_within_m > 0, "failsafe.recover_within_m", fs.recover_within_m, "> 0 m")
    need(fs.recover_dwell_s >= 0, "failsafe.recover_dwell_s", fs.recover_dwell_s, ">= 0 s")

    # ---- expect (the verdict's limits)
    ex = s.expect
    need(ex.settle_s >= 0, "expect.settle_s", ex.settle_s, ">= 0")
    need(ex.settle_tol_m > 0, "expect.settle_tol_m", ex.settle_tol_m, "> 0")
    if ex.settle_phi_tol_rad is not None:
        need(0 < ex.settle_phi_tol_rad <= math.pi, "expect.settle_phi_tol_rad", ex.settle_phi_tol_rad,
             "(0, pi] or absent (not judged)")
    if ex.rho_min_m is not None:
        need(ex.rho_min_m >= 0, "expect.rho_min_m", ex.rho_min_m, ">= 0 or absent (control.rho_min_m)")
    need(ex.recover_s > 0, "expect.recover_s", ex.recover_s, "> 0")
    need(ex.recover_tol_m > 0, "expect.recover_tol_m", ex.recover_tol_m, "> 0")
    # ---- fault plan
    for i, f in enumerate(s.faults):
        _validate_fault(s, i, f, bad, need)
    # ---- bus
    if not s.bus.swarm or any(c in s.bus.swarm for c in "/*$?#"):
        raise bad(f"bus.swarm must be a non-empty key chunk without / * $ ? #, got {s.bus.swarm!r}")
    need(type(s.bus.estimate_every_steps) is int and s.bus.estimate_every_steps >= 1, "bus.estimate_every_steps",
         s.bus.estimate_every_steps, "an integer >= 1")
    if s.bus.key_file is not None:
        need(bool(s.bus.key_file), "bus.key_file", s.bus.key_file, "a non-empty path or absent")
    return s


_LINK_ONLY = ("key", "src", "dst", "p", "delay_s", "jitter_s", "groups")


def _validate_fault(s: Scenario, i: int, f: FaultSpec, bad: Any, need: Any) -> None:
    where = f"faults[{i}]"
    need(f.action in FAULT_ACTIONS, f"{where}.action", f.action, "one of " + ", ".join(FAULT_ACTIONS))
    need(f.at_s >= 0, f"{where}.at_s", f.at_s, ">= 0 (simulation seconds)")
    if f.is_link:
        need(f.target == "", f"{where}.target", f.target,
             "empty for a link fault (it selects frames with key, from/src, to/dst, or groups)")
        try:
            f.link_fault()
        except ValueError as e:
            raise bad(f"{where}: {e}") from None
        return
    defaults = FaultSpec(0.0, "kill")
    for name in _LINK_ONLY:
        if getattr(f, name) != getattr(defaults, name):
            raise bad(f"{where}.{name} applies to link faults only (action {f.action!r})")
    kind = f.target_kind()
    allowed = TARGET_ACTIONS.get(kind)
    if allowed is None:
        raise bad(f"{where}.target = {f.target!r} outside its range: world, leader, robot:N, robots:A-B, "
                  "robots:A,B,..., recorder or router")
    try:
        ids = f.robot_ids(s)
    except ValueError as e:
        raise bad(f"{where}.target = {f.target!r}: {e}") from None
    known = {r.id for r in s.robots}
    for rid in ids:
        need(rid in known, f"{where}.target", f.target, f"robots of the scenario (ids {sorted(known)})")
    need(f.action in allowed, f"{where}.action", f.action, f"for target {kind}: one of {', '.join(allowed)}")
    if f.action in ("stop", "restart"):
        need(f.duration_s > 0, f"{where}.duration_s", f.duration_s, f"> 0 (how long {f.action} lasts)")
    elif f.action == "misconfigure":
        need(f.duration_s >= 0, f"{where}.duration_s", f.duration_s, ">= 0 (0: for good; > 0: the right key back after it)")
    else:
        need(f.duration_s == 0, f"{where}.duration_s", f.duration_s, f"0 ({f.action} is instantaneous)")


