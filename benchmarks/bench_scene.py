"""What the Foxglove scene costs the recorder: CPU per step and bus.mcap size, with and without it.

    .venv/bin/python benchmarks/bench_scene.py                          # 3 reps, 4 and 16 robots, 5 s at 100 Hz
    .venv/bin/python benchmarks/bench_scene.py --reps 5 --robots 4 --seconds 10

Two measurements:

1. In-process, the scene alone (deploy/foxglove/scene.py): the messages of a paper_2lm
   in-process run (4 robots, 2 landmarks) fed to a SceneBuilder, plus the JSON encoding the
   recorder does; microseconds per step, median of ``--reps`` passes over 800 steps.
2. The recorder process (deploy.record) under the traffic of benchmarks/bench_recorder.py (the
   generator of tests/integration/_busproc.py: per step a tick, truth, bearings, relative
   observations, a command and an estimate per robot, signed), interleaved configurations:
   default (JSON view + the scene of every 5th step), ``--scene-every 1``, ``--no-scene``. Reported: recorder
   CPU microseconds per simulation step (user + sys over the traffic window / steps), the log's
   size per step, drops. Medians over the repetitions.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "tests" / "unit"))

from bench_recorder import one_run  # noqa: E402

CONFIGS = {
    "scene every 5 steps (default)": (),
    "scene every step (--scene-every 1)": ("--scene-every", "1"),
    "no scene (--no-scene)": ("--no-scene",),
}


def in_process(reps: int, scene_every: int) -> dict[str, float]:
    from deploy.foxglove.scene import SceneBuilder
    from deploy.sim import run_in_process
    from protocol.scenario import load
    from test_scene import _bus_messages  # the same conversion the unit test uses

    sc = load("paper_2lm")
    run = run_in_process(sc, n_steps=800)
    msgs = list(_bus_messages(run))
    build, enc = [], []
    for _ in range(reps):
        b = SceneBuilder(sc, scene_every=scene_every)
        t0 = time.perf_counter()
        out = [o for m, s, ns in msgs for o in b.feed(m, s, ns)] + b.flush()
        t1 = time.perf_counter()
        sizes = [len(json.dumps(o.obj, separators=(",", ":"))) for o in out]
        t2 = time.perf_counter()
        build.append((t1 - t0) / 800 * 1e6)
        enc.append((t2 - t1) / 800 * 1e6)
    per_topic: dict[str, int] = {}
    for o, n in zip(out, sizes):
        per_topic[o.topic] = per_topic.get(o.topic, 0) + n
    return {"build_us_per_step": statistics.median(build), "json_us_per_step": statistics.median(enc),
            **{f"json_bytes_per_step[{t}]": n / 800 for t, n in per_topic.items()}}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", type=int, nargs="+", default=[4, 16])
    p.add_argument("--rate", type=float, default=100.0, help="steps per second")
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--skip-recorder", action="store_true", help="only the in-process measurement")
    p.add_argument("--out", help="write the raw results as JSON here")
    args = p.parse_args()
    ip = {}
    for every in (1, 5):
        ip[every] = in_process(max(args.reps, 3), every)
        print(f"in-process scene, paper_2lm (4 robots), scene every {every} steps, per step:",
              ", ".join(f"{k} {v:.1f}" for k, v in ip[every].items()), flush=True)
    results: dict[str, dict[str, list[dict]]] = {}
    if not args.skip_recorder:
        for rep in range(args.reps):
            for robots in args.robots:
                for name, extra in CONFIGS.items():  # interleaved: drift of the machine hits all alike
                    with tempfile.TemporaryDirectory(prefix="bench_scene_") as d:
                        r = one_run(Path(d), robots, args.rate, args.seconds, True, extra)
                    results.setdefault(str(robots), {}).setdefault(name, []).append(r)
                    print(f"rep {rep + 1} {robots} robots, {name}: recorder {r['recorder_cpu_s'] / r['steps'] * 1e6:.0f} "
                          f"us/step, log {r['log_mb'] * 1e6 / r['steps']:.0f} B/step, drops {r['drops']}", flush=True)
        print(f"\n{args.rate:g} steps/s, {args.seconds:g} s, {args.reps} reps; medians:")
        print(f"{'robots':>6s}  {'configuration':38s} {'recorder us/step':>17s} {'log B/step':>11s} {'drops':>6s}")
        for robots, per in results.items():
            for name, rs in per.items():
                us = statistics.median(r["recorder_cpu_s"] / r["steps"] * 1e6 for r in rs)
                b = statistics.median(r["log_mb"] * 1e6 / r["steps"] for r in rs)
                print(f"{robots:>6s}  {name:38s} {us:17.0f} {b:11.0f} {statistics.median(r['drops'] for r in rs):6.0f}")
    if args.out:
        Path(args.out).write_text(json.dumps({"in_process": ip, "recorder": results}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
