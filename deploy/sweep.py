"""Sweep a grid of scenario parameters: Monte Carlo runs per point, on every core or a cluster.

    python -m deploy.sweep --set sensors.bearing_std_rad=0.02,0.05,0.1 --set control.k1=0.5,0.85 --runs 10
    python -m deploy.sweep --grid grid.toml --out out/sweep --jobs 2
    python -m deploy.sweep --set robots.n=4,8,16 --set robots.formation=echelon,vee --dask local
    python -m deploy.sweep --list-keys

Every run is an in-process lockstep run of the scenario (deploy.sim: the cores the processes run,
no bus), judged with deploy.metrics. --set KEY=V1,V2,... adds an axis (a dotted scenario key, its
values as TOML: numbers, true/false, [lists], {tables}, or bare words); a grid file's [grid] table
adds more, and may set scenario, runs, seed, seeds and duration_s (the command line wins):

    # grid.toml
    scenario = "paper_2lm"
    runs = 10
    [grid]
    "sensors.bearing_std_rad" = [0.02, 0.05]
    control = { k1 = [0.5, 0.85, 1.2] }
    landmarks = [[{id = 1, x_m = 2.0, y_m = 0.0}], [{id = 1, x_m = 0.0, y_m = 3.0}]]   # two layouts

Derived keys: landmarks.count (the first N landmarks), robots.n and robots.formation (N robots
in a generated formation). Run i of a point uses seed + i (--seeds common, the default: every
point the same noise draws) or a stream from (seed, point, i) (--seeds independent); never the
order of execution, so --jobs 1, --jobs N and --dask give the same numbers bit for bit.

Writes to DIR: sweep.json (axes, seeds, per point and metric: n, mean, median, sd, min, max),
sweep.csv (one row per point: mean, median and sd of each metric), runs.csv (one row per run)
and sweep.png (the headline metrics against the first axis, one line per value of the others).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from deploy.grid import (DERIVED, SEED_SCHEMES, Axis, apply_point, check_axes, parse_grid_file, parse_set,
                         point_label, points, run_once, run_seed, scenario_keys, summarise)
from deploy.parallel import EngineError, Runner, add_engine_args, runner_from_args
from protocol.scenario import Scenario, ScenarioError, load, to_dict

__all__ = ["main", "sweep", "PLOT_METRICS"]

# What sweep.png shows by default (those the runs have): leader accuracy, formation keeping,
# settling, the followers' bearing estimate.
PLOT_METRICS = ("leader.rmse_xy_m", "formation.rmse_rho_m", "formation.settle_s_max", "estimation.rmse_phi_rad")


def sweep(base: Scenario, axes: list[Axis], n_runs: int, runner: Runner | None = None, *, seed: int | None = None,
          seeds: str = "common", progress=None) -> dict[str, Any]:
    """Run every point of the grid ``n_runs`` times; the result (JSON-ready) holds the axes, and per
    point its values, seeds, per-run metrics and their summary. Pure apart from the runs."""
    if n_runs < 1:
        raise ScenarioError(f"--runs must be >= 1, got {n_runs}")
    check_axes(axes)
    base_seed = base.seed if seed is None else seed
    grid = points(axes)
    scenarios = [apply_point(base, p) for p in grid]  # every bad value refused before any run
    run_seeds = [[run_seed(base_seed, p, i, seeds) for i in range(n_runs)] for p in grid]
    tasks = [(sc.replace(seed=s),) for sc, ss in zip(scenarios, run_seeds) for s in ss]
    t0 = time.perf_counter()
    flat = (runner or Runner(1)).map(run_once, tasks, progress)
    wall = time.perf_counter() - t0
    out_points = []
    for j, (p, ss) in enumerate(zip(grid, run_seeds)):
        runs = flat[j * n_runs:(j + 1) * n_runs]
        out_points.append({"params": p, "label": point_label(p), "seeds": ss, "summary": summarise(runs),
                           "runs": runs})
    return {
        "scenario": base.name,
        "base": to_dict(base),
        "axes": [{"key": a.key, "values": list(a.values)} for a in axes],
        "runs_per_point": n_runs,
        "seed": base_seed,
        "seeds": seeds,
        "points": out_points,
        "engine": (runner or Runner(1)).describe(),
        "wall_s": wall,
    }


def _json_safe(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return v


def _cell(v: Any) -> Any:
    return json.dumps(v, separators=(",", ":")) if isinstance(v, (list, dict)) else v


def write_outputs(res: dict[str, Any], out: Path, plot_metrics: tuple[str, ...] = PLOT_METRICS) -> list[str]:
    """sweep.json, sweep.csv, runs.csv and sweep.png into ``out``; returns the names written."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep.json").write_text(json.dumps(_json_safe(res), indent=1))
    keys = [a["key"] for a in res["axes"]]
    metrics = sorted({m for p in res["points"] for m in p["summary"]})
    with open(out / "sweep.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(keys + ["runs"] + [f"{m}_{s}" for m in metrics for s in ("mean", "median", "sd")])
        for p in res["points"]:
            s = p["summary"]
            w.writerow([_cell(p["params"][k]) for k in keys] + [res["runs_per_point"]]
                       + [repr(s[m][st]) if m in s else "" for m in metrics for st in ("mean", "median", "sd")])
    with open(out / "runs.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(keys + ["run", "seed"] + metrics)
        for p in res["points"]:
            for i, (seed, r) in enumerate(zip(p["seeds"], p["runs"])):
                w.writerow([_cell(p["params"][k]) for k in keys] + [i, seed] + [repr(r[m]) if m in r else "" for m in metrics])
    names = ["sweep.json", "sweep.csv", "runs.csv"]
    shown = [m for m in plot_metrics if m in metrics]
    if shown:
        plot_sweep(res, shown, out / "sweep.png")
        names.append("sweep.png")
    return names


def plot_sweep(res: dict[str, Any], metrics: list[str], path: Path) -> None:
    """Each metric's mean (error bar: sd over runs) against the first axis, one line per combination
    of the other axes; a non-numeric first axis is spread evenly and labelled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes = res["axes"]
    pts = res["points"]
    ncol = min(len(metrics), 2)
    nrow = math.ceil(len(metrics) / ncol)
    fig, grid = plt.subplots(nrow, ncol, figsize=(6.2 * ncol, 4.2 * nrow), squeeze=False)
    ax = grid.ravel()
    for extra in ax[len(metrics):]:
        extra.set_visible(False)
    if axes:
        xkey, xvals = axes[0]["key"], axes[0]["values"]
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in xvals)
        xpos = {json.dumps(v): (v if numeric else i) for i, v in enumerate(xvals)}
        groups: dict[str, list] = {}
        for p in pts:
            rest = {k: v for k, v in p["params"].items() if k != xkey}
            groups.setdefault(point_label(rest) if rest else "", []).append(p)
    else:
        xkey, xvals, numeric, xpos = "base scenario", [0], True, {"0": 0}
        groups = {"": pts}
    for a, m in zip(ax, metrics):
        for label, ps in groups.items():
            xs = [xpos[json.dumps(p["params"][xkey])] if axes else 0 for p in ps]
            ys = [p["summary"][m]["mean"] if m in p["summary"] else math.nan for p in ps]
            es = [p["summary"][m]["sd"] if m in p["summary"] else math.nan for p in ps]
            es = [e if math.isfinite(e) else 0.0 for e in es]
            a.errorbar(xs, ys, yerr=es, marker="o", capsize=3, label=label or None)
        a.set(title=m, xlabel=xkey)
        if not numeric:
            a.set_xticks(range(len(xvals)), [json.dumps(v)[:24] for v in xvals], rotation=20, fontsize=7)
        a.grid(alpha=0.3)
    if any(groups):
        ax[0].legend(fontsize=7)
    fig.suptitle(f"{res['scenario']}: mean +- sd over {res['runs_per_point']} runs per point ({res['seeds']} seeds)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _print_table(res: dict[str, Any], metrics: tuple[str, ...]) -> None:
    shown = [m for m in metrics if any(m in p["summary"] for p in res["points"])]
    for p in res["points"]:
        s = p["summary"]
        vals = "; ".join(f"{m} {s[m]['mean']:.4g} (median {s[m]['median']:.4g}, sd {s[m]['sd']:.2g})"
                         for m in shown if m in s)
        print(f"{p['label']}: {vals}")


def _key_help(base: Scenario) -> str:
    d = to_dict(base)
    lines = []
    for k in scenario_keys():
        if k in DERIVED:
            lines.append(f"  {k:34s} (derived) {DERIVED[k]}")
            continue
        node: Any = d
        for part in k.split("."):
            node = node[part]
        lines.append(f"  {k:34s} {json.dumps(node)[:70]}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.sweep", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default=None, metavar="NAME|FILE", help="the base scenario (default paper_2lm)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=V1,V2", dest="sets",
                   help="an axis of the grid: a scenario key and the values to try (repeat for more axes; "
                        "--list-keys names every key)")
    p.add_argument("--grid", metavar="FILE", help="a TOML grid file (its [grid] table: more axes; see below)")
    p.add_argument("--runs", type=int, default=None, help="Monte Carlo runs per grid point (default 10)")
    p.add_argument("--seed", type=int, default=None, help="base seed (default: the scenario's)")
    p.add_argument("--seeds", choices=SEED_SCHEMES, default=None,
                   help="common (default): run i of every point uses seed + i; independent: a stream per point")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="each run's duration (default: the scenario's)")
    p.add_argument("--out", default="out/sweep", metavar="DIR", help="output directory (default out/sweep)")
    p.add_argument("--plot-metric", action="append", default=None, metavar="NAME", dest="plot_metrics",
                   help=f"a metric for sweep.png (repeat; default {', '.join(PLOT_METRICS)})")
    p.add_argument("--list-keys", action="store_true", help="print every key --set takes (with the base's value) and exit")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_engine_args(p)
    args = p.parse_args(argv)

    try:
        axes: list[Axis] = []
        opts: dict[str, Any] = {}
        if args.grid:
            try:
                text = Path(args.grid).read_text()
            except OSError as e:
                raise ScenarioError(f"--grid {args.grid}: cannot read it ({e.strerror})") from None
            axes, opts = parse_grid_file(text, args.grid)
        base = load(args.scenario or opts.get("scenario", "paper_2lm"))
        if args.list_keys:
            print(f"keys of {base.name} (--set KEY=V1,V2,...):\n{_key_help(base)}")
            return 0
        axes += [parse_set(s) for s in args.sets]
        check_axes(axes)
        duration = args.duration if args.duration is not None else opts.get("duration_s")
        if duration is not None:
            base = base.with_overrides(duration_s=duration)
        n_runs = args.runs if args.runs is not None else opts.get("runs", 10)
        seed = args.seed if args.seed is not None else opts.get("seed")
        seeds = args.seeds or opts.get("seeds", "common")
        if isinstance(n_runs, bool) or not isinstance(n_runs, int) or n_runs < 1:
            raise ScenarioError(f"--runs must be an integer >= 1, got {n_runs!r}")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
            raise ScenarioError(f"--seed must be a non-negative integer, got {seed!r}")
        if seeds not in SEED_SCHEMES:
            raise ScenarioError(f"seeds must be one of {', '.join(SEED_SCHEMES)}, got {seeds!r}")
        for pt in points(axes):  # refuse a bad value now, not after an hour of runs
            apply_point(base, pt)
        runner = runner_from_args(args)
    except (ScenarioError, EngineError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    n_points = len(points(axes))
    from tqdm import tqdm

    if not args.quiet:
        print(f"{n_points} points x {n_runs} runs of {base.name} ({base.clock.duration_s:g} s each); "
              f"{runner.describe()}", file=sys.stderr)
    try:
        with runner, tqdm(total=n_points * n_runs, unit="run", desc="sweep", disable=args.quiet, file=sys.stderr) as bar:
            res = sweep(base, axes, n_runs, runner, seed=seed, seeds=seeds, progress=bar.update)
    except KeyboardInterrupt:
        print("interrupted: workers stopped, nothing written", file=sys.stderr)
        return 130
    except EngineError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    names = write_outputs(res, out, tuple(args.plot_metrics or PLOT_METRICS))
    _print_table(res, tuple(args.plot_metrics or PLOT_METRICS))
    print(f"wrote {out}/{' '.join(names)} ({res['wall_s']:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
