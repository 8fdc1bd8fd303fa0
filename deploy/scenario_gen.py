"""Scenarios of N robots in a chosen formation, from a base scenario (default paper_2lm).

    python -m deploy.scenarios make echelon --n 32 > echelon_32.toml
    python -m deploy.scenarios make tree --n 15 --rho 0.6 --jitter 0.05 --seed 3 --out tree_15.toml
    python -m deploy.scenarios list

Formations (R1 is the leader; every follower keeps the base scenario's filters, gains and
failsafes; the set point (rho_des, phi_des) is the leader's range and its bearing in the
follower's body frame, phi_des = +angle: the follower is behind its leader and to its right,
-angle: behind and to its left; see docs/conventions.md):

* ``echelon``: R_i follows R_(i-1), all on the right: one diagonal line (echelon_16's shape).
* ``chain``: R_i follows R_(i-1), sides alternating: a zigzag column (R_(i+2) straight behind R_i).
* ``vee``: two echelons from the leader, R2, R4, ... on the right and R3, R5, ... on the left
  (R_i follows R_(i-2), R2 and R3 follow R1): a wedge.
* ``tree``: a binary tree (R_i follows R_(i // 2)), a node's two followers on its right and left;
  the range doubles at each level up from the bottom (rho at the lowest level), so that no two
  robots of the tree share a place.

Each follower starts at its set point (its leader's pose composed with the formation, equal
headings) moved by ``--jitter`` metres in a random direction (seeded): followers start near,
not in, formation and converge (tests/unit/test_scenario_gen.py runs them in process). The UKF's
range guess is the range the robot starts at (what a deployment measures): bearing-only range is
unobservable while the formation drives straight, so a guess off by the jitter would stay off
until the first turn.

Pure: :func:`formation` and :func:`make` build data; only :func:`main` writes.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from protocol.scenario import Pose2D, RobotSpec, Scenario, ScenarioError, load, to_toml
from protocol.scenario_check import validate

__all__ = ["FORMATIONS", "formation", "make", "main"]

FORMATIONS = ("echelon", "chain", "vee", "tree")
MAX_N = 249  # robot ids are 1..249 (protocol.keys)


def formation(kind: str, n: int, rho_m: float = 0.45, angle_rad: float = math.pi / 4) -> list[tuple[int, int, float, float]]:
    """(id, leader_id, rho_des_m, phi_des_rad) of followers 2..n in formation ``kind``."""
    if kind not in FORMATIONS:
        raise ValueError(f"formation must be one of {', '.join(FORMATIONS)} (got {kind!r})")
    if not 2 <= n <= MAX_N:
        raise ValueError(f"n must be 2..{MAX_N} robots (got {n})")
    if not rho_m > 0:
        raise ValueError(f"rho must be > 0 m (got {rho_m})")
    if not 0 < angle_rad < math.pi / 2:
        raise ValueError(f"angle must be in (0, pi/2): a follower behind its leader (got {angle_rad})")
    out = []
    if kind == "tree":
        depth = int(math.floor(math.log2(n)))  # depth of the lowest level (R1 at 0)
    for i in range(2, n + 1):
        if kind == "echelon":
            out.append((i, i - 1, rho_m, angle_rad))
        elif kind == "chain":
            out.append((i, i - 1, rho_m, angle_rad if i % 2 == 0 else -angle_rad))
        elif kind == "vee":
            out.append((i, 1 if i <= 3 else i - 2, rho_m, angle_rad if i % 2 == 0 else -angle_rad))
        else:
            d = int(math.floor(math.log2(i)))  # this robot's level
            out.append((i, i // 2, rho_m * 2.0 ** (depth - d), angle_rad if i % 2 == 0 else -angle_rad))
    return out


def _place(leader: Pose2D, rho: float, phi: float) -> Pose2D:
    """Where a follower with the leader's heading sees it at (rho, phi): rho behind along phi."""
    th = leader.theta_rad
    return Pose2D(leader.x_m - rho * math.cos(th + phi), leader.y_m - rho * math.sin(th + phi), th)


def make(base: Scenario, kind: str, n: int, *, rho_m: float = 0.45, angle_rad: float = math.pi / 4,
         jitter_m: float = 0.0, rng: np.random.Generator | None = None, name: str | None = None) -> Scenario:
    """``base`` with its robots replaced by a leader (the base's, at its start) and ``n - 1``
    followers in formation ``kind``; validated like a loaded file. ``rng`` draws the jitter."""
    if jitter_m < 0 or not math.isfinite(jitter_m):
        raise ValueError(f"jitter must be >= 0 m (got {jitter_m})")
    if jitter_m > 0 and rng is None:
        raise ValueError("a jitter needs a numpy Generator (rng)")
    lead = base.leader_robot
    robots = [RobotSpec(id=1, role="leader", initial=lead.initial)]
    poses = {1: lead.initial}  # set points (the formation's places)
    started = {1: lead.initial}  # where each robot starts (its place, jittered)
    robots_pose = started.__getitem__
    for rid, lid, rho, phi in formation(kind, n, rho_m, angle_rad):
        p = _place(poses[lid], rho, phi)
        poses[rid] = p
        guess = rho
        if jitter_m > 0:
            a = float(rng.uniform(-math.pi, math.pi))
            p = Pose2D(p.x_m + jitter_m * math.cos(a), p.y_m + jitter_m * math.sin(a), p.theta_rad)
            # the range the deployment measured: bearing-only range is unobservable while the
            # formation drives straight, so a guess 5 cm off stays off until the first turn
            guess = math.hypot(robots_pose(lid).x_m - p.x_m, robots_pose(lid).y_m - p.y_m)
        robots.append(RobotSpec(id=rid, role="follower", initial=p, leader_id=lid, rho_des_m=rho,
                                phi_des_rad=phi, rho0_guess_m=guess))
        started[rid] = p
    sc = replace(base, name=name or f"{kind}_{n}", robots=tuple(robots),
                 description=f"{kind} of {n} robots (rho {rho_m} m, angle {angle_rad:.4f} rad, jitter {jitter_m} m) "
                             f"from {base.name}: python -m deploy.scenarios make {kind} --n {n}")
    validate(sc)
    return sc


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m deploy.scenarios", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make", help="write a scenario of N robots in a formation (TOML, to stdout or --out)")
    m.add_argument("kind", choices=FORMATIONS, help="the formation (see above)")
    m.add_argument("--n", type=int, required=True, help="number of robots, the leader included (2..249)")
    m.add_argument("--base", default="paper_2lm", help="scenario the leader, landmarks, filters and gains come from")
    m.add_argument("--rho", type=float, default=0.45, metavar="M", help="set-point range (m; tree: of the lowest level)")
    m.add_argument("--angle", type=float, default=math.pi / 4, metavar="RAD",
                   help="set-point bearing magnitude in (0, pi/2) (default pi/4)")
    m.add_argument("--jitter", type=float, default=0.0, metavar="M",
                   help="move each follower's start this far from its set point, in a seeded random direction")
    m.add_argument("--seed", type=int, default=None, help="the scenario's seed (default: the base's); also seeds the jitter")
    m.add_argument("--duration", type=float, default=None, metavar="S", help="the run's duration (default: the base's)")
    m.add_argument("--name", default=None, help="the scenario's name (default <kind>_<n>)")
    m.add_argument("--estimate-every", type=int, default=None, metavar="K",
                   help="bus.estimate_every_steps: robots publish their estimates on every K-th step only "
                        "(fewer deliveries at scale; default: the base's, 1)")
    m.add_argument("--out", metavar="FILE", help="write here instead of stdout")
    sub.add_parser("list", help="the shipped scenarios and the formations this can make")
    return p


def main(argv: list[str] | None = None) -> int:
    from protocol.scenario import shipped

    args = build_parser().parse_args(argv)
    if args.cmd == "list":
        print("shipped scenarios: " + ", ".join(shipped()))
        print("formations: " + ", ".join(FORMATIONS))
        return 0
    try:
        base = load(args.base)
        if args.seed is not None:
            base = replace(base, seed=args.seed)
        if args.duration is not None:
            base = base.with_overrides(duration_s=args.duration)
        if args.estimate_every is not None:
            base = replace(base, bus=replace(base.bus, estimate_every_steps=args.estimate_every))
        rng = np.random.default_rng(np.random.SeedSequence(base.seed, spawn_key=(0x5CE,)))
        sc = make(base, args.kind, args.n, rho_m=args.rho, angle_rad=args.angle, jitter_m=args.jitter, rng=rng,
                  name=args.name)
    except (ValueError, ScenarioError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    text = to_toml(sc)
    if args.out:
        try:
            Path(args.out).write_text(text)
        except OSError as e:
            print(f"error: cannot write {args.out}: {e}", file=sys.stderr)
            return 2
        print(f"wrote {args.out} ({args.n} robots, {args.kind})", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
