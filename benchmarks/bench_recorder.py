"""Recorder benchmark: does ``deploy.record`` keep up with a 16-robot realtime run at 100 Hz?

    .venv/bin/python benchmarks/bench_recorder.py                 # 3 reps x (json view, --no-json), 10 s each
    .venv/bin/python benchmarks/bench_recorder.py --reps 5 --seconds 20 --robots 16 --rate 100

Traffic: the generator of tests/integration/_busproc.py (a separate process, signed frames, each
signed by the system that would send it) publishes what a 16-robot run at 100 steps/s carries:
per step 2 TRUE_POSES (robots 1-10 and 11-16) + 2 LANDMARK_BEARING + 15 RELATIVE_OBSERVATION
+ 1 FORMATION_TICK + 16 UNICYCLE_COMMAND + 16 estimates = 52 frames, i.e. 5200 frames/s. (With
one TRUE_POSE per robot, before TRUE_POSES, it was 66 frames per step, 6600 frames/s: figures
measured before that change are of that traffic.) The recorder (a separate process, peer,
listening on 127.0.0.1) verifies, decodes and writes each (raw + JSON view).

Reported per configuration (medians over the repetitions):
- drops: frames sent minus frames in the log (per key counts compared), and the recorder's own
  ring drops (``recorder.summary`` metadata);
- recorder CPU share: CPU seconds of the recorder process (user + sys, psutil) over the traffic
  window / window length (1.0 = one full core; the machine has os.cpu_count() cores);
- generator's achieved rate (steps/s), log size and MB/s.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "integration"))

from _busproc import Procs  # noqa: E402

from deploy.logread import load_log  # noqa: E402
from protocol import keys  # noqa: E402

SWARM = "benchrec"


def one_run(tmp: Path, robots: int, rate: float, seconds: float, json_view: bool,
            recorder_args: tuple[str, ...] = ()) -> dict:
    procs = Procs(tmp)
    out = tmp / "bench.mcap"
    try:
        extra = ([] if json_view else ["--no-json"]) + list(recorder_args)
        rec = procs.module("recorder", "deploy.record", "--out", str(out), "--swarm", SWARM, "--log-level", "WARNING",
                           *extra, listen=True)
        sent_file = tmp / "sent.json"
        steps = int(seconds * rate)
        gen = procs.generator("gen", sent_file, "--swarm", SWARM, "--robots", str(robots), "--landmarks", "2",
                              "--rate", str(rate), "--steps", str(steps), "--wait-for", str(keys.RECORDER_ID),
                              "--linger", "0.5")
        ps = psutil.Process(rec.pid)
        samples: list[tuple[int, float]] = []
        while gen.poll() is None:
            try:
                t = ps.cpu_times()
                samples.append((time.time_ns(), t.user + t.system))
            except psutil.NoSuchProcess:
                break
            time.sleep(0.1)
        if gen.returncode != 0:
            raise RuntimeError(f"generator failed\n{procs.logs()}")
        time.sleep(0.5)
        rec.send_signal(signal.SIGINT)
        rec.wait(60)
        sent = json.loads(sent_file.read_text())
    finally:
        procs.kill_all()
    t_first = min(v[0] for v in sent["sent_ns"].values())
    t_last = max(v[-1] for v in sent["sent_ns"].values())
    win = [(t, c) for t, c in samples if t_first <= t <= t_last]
    cpu_share = (win[-1][1] - win[0][1]) / ((win[-1][0] - win[0][0]) / 1e9) if len(win) >= 2 else float("nan")
    steps = int(seconds * rate)
    log = load_log(out)
    sent_total = sum(sent["counts"].values())
    logged = sum(log.raw_counts.get(k, 0) for k in sent["counts"])
    missing = {k: n - log.raw_counts.get(k, 0) for k, n in sent["counts"].items() if log.raw_counts.get(k, 0) != n}
    summary = log.metadata.get("recorder.summary", {})
    size = out.stat().st_size
    span = (t_last - t_first) / 1e9
    return {
        "json_view": json_view,
        "frames_sent": sent_total,
        "frames_logged": logged,
        "drops": sent_total - logged,
        "missing_by_key": missing,
        "recorder_ring_drops": int(summary.get("dropped", -1)),
        "rejected": sum(sum(v.values()) for v in log.rejected.values()),
        "recorder_cpu_share": cpu_share,
        "traffic_s": span,
        "frames_per_s": sent_total / span if span > 0 else float("nan"),
        "achieved_steps_per_s": int(seconds * rate) / span if span > 0 else float("nan"),
        "steps": steps,
        "recorder_cpu_s": win[-1][1] - win[0][1] if len(win) >= 2 else float("nan"),
        "log_mb": size / 1e6,
        "log_mb_per_s": size / 1e6 / span if span > 0 else float("nan"),
        "complete": log.complete,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", type=int, default=16)
    p.add_argument("--rate", type=float, default=100.0, help="steps per second")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--only", choices=("json", "raw"), help="only one configuration")
    p.add_argument("--out", help="write the raw results as JSON here")
    args = p.parse_args()
    configs = [True, False] if args.only is None else [args.only == "json"]
    results: dict[str, list[dict]] = {}
    for rep in range(args.reps):
        for jv in configs:  # interleaved, so drift of the machine hits both alike
            with tempfile.TemporaryDirectory(prefix="bench_rec_") as d:
                r = one_run(Path(d), args.robots, args.rate, args.seconds, jv)
            name = "raw+json view" if jv else "raw only (--no-json)"
            results.setdefault(name, []).append(r)
            print(f"rep {rep + 1} {name}: sent {r['frames_sent']} logged {r['frames_logged']} drops {r['drops']} "
                  f"(ring {r['recorder_ring_drops']}), recorder CPU {r['recorder_cpu_share']:.2f} core, "
                  f"{r['frames_per_s']:.0f} frames/s ({r['achieved_steps_per_s']:.1f} steps/s) over {r['traffic_s']:.1f} s, log {r['log_mb']:.1f} MB",
                  flush=True)
    print(f"\n{args.robots} robots, {args.rate:g} steps/s, {args.seconds:g} s, {args.reps} reps, "
          f"{os.cpu_count()} cores; medians:")
    print(f"{'configuration':24s} {'frames/s':>9s} {'drops':>6s} {'ring':>5s} {'CPU share':>10s} {'MB/s':>6s}")
    for name, rs in results.items():
        med = lambda k: statistics.median(r[k] for r in rs)  # noqa: E731
        print(f"{name:24s} {med('frames_per_s'):9.0f} {med('drops'):6.0f} {med('recorder_ring_drops'):5.0f} "
              f"{med('recorder_cpu_share'):10.2f} {med('log_mb_per_s'):6.2f}")
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
