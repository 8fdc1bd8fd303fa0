"""Side-by-side A/B of two trees of this repository: the deployed paper scenario, direct peers.

    git worktree add /tmp/old <rev>                      # the tree to compare against
    .venv/bin/python benchmarks/ab_processes.py /tmp/old . [--pairs 3] [--duration 8] [--clock lockstep]

Runs ``run_direct`` of benchmarks/bench_processes.py of each tree in a Python process started in
that tree (world + 4 robots as Zenoh peers, every process from that tree's code, and the tree's
own ``protocol`` package), alternating old, new, old, new...
so that the load of a shared machine weighs on both alike, and prints each run (speed, tick->command
latency from the world's summary, CPU per step of every process) and the medians. Each tree must
have benchmarks/bench_processes.py (any revision since the per-thread CPU figures, 2026-12-13).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


_RUN = ("import json, sys; from pathlib import Path; sys.path.insert(0, 'benchmarks'); "
        "import bench_processes as b; "
        "print(json.dumps(b.run_direct(Path(sys.argv[1]), float(sys.argv[2]), sys.argv[3])))")


def _run_direct(tree: Path, tmp: Path, duration: float, clock: str) -> dict:
    """``run_direct`` of ``tree``'s bench, in a process of its own whose imports are that tree's."""
    r = subprocess.run([sys.executable, "-c", _RUN, str(tmp), str(duration), clock], cwd=tree,
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"error: the run in {tree} failed:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def _probe() -> float:
    """The machine speed probe of benchmarks/bench_processes.py (a fixed Python loop, us; lower =
    faster), taken before each run: this shared VM's speed moves by tens of per cent within minutes."""
    here = str(Path(__file__).resolve().parent)
    if here not in sys.path:
        sys.path.insert(0, here)
    from bench_processes import machine_speed_us

    return machine_speed_us()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("old", type=Path, help="tree A (e.g. a git worktree of an older revision)")
    ap.add_argument("new", type=Path, help="tree B")
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--duration", type=float, default=8.0, help="simulated seconds per run")
    ap.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    args = ap.parse_args()
    trees = {"old": args.old.resolve(), "new": args.new.resolve()}
    for name, t in trees.items():
        if not (t / "world").is_dir():
            raise SystemExit(f"error: {name} tree {t} is not a checkout of this repository")
    res: dict[str, list[dict]] = {"old": [], "new": []}
    with tempfile.TemporaryDirectory() as d:
        for i in range(args.pairs):
            for name in ("old", "new"):
                probe = _probe()
                out = _run_direct(trees[name], Path(d), args.duration, args.clock)
                res[name].append(out)
                cpu = {p: round(sum(v.values())) for p, v in out.get("cpu_us_per_step", {}).items()}
                lat = out["latency_tick_to_cmd_us"]
                print(f"pair {i + 1} {name}: {out['speed_x_realtime']:.2f}x (machine probe {probe:.0f} us), "
                      f"tick->cmd p50 {lat['p50']:.0f} us "
                      f"p99 {lat['p99']:.0f} us, missed {out['missed_deadlines']}, late "
                      f"{100 * out['late_tick_fraction']:.2f} %, CPU per step {cpu}", flush=True)
    med = statistics.median
    m = {name: (med(r["speed_x_realtime"] for r in rs), med(r["latency_tick_to_cmd_us"]["p99"] for r in rs))
         for name, rs in res.items()}
    for name in ("old", "new"):
        print(f"{name} ({trees[name]}): median {m[name][0]:.2f}x, median p99 {m[name][1]:.0f} us")
    print(f"new / old: speed x{m['new'][0] / m['old'][0]:.2f}, p99 x{m['new'][1] / m['old'][1]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
