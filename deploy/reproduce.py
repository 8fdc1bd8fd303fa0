"""Reproduce the paper's figures and tables: in-process lockstep runs, seeded, Monte Carlo, on every core.

    python -m deploy.reproduce --runs 20 --out out/reproduce

Writes to DIR:
  fig5.png      leader: true vs estimated path for 0/1/2 landmarks, RMSE over time, theta error,
                bearing error (accuracy scenario: true process noise = what the PF assumes)
  fig5_paper_tuning.png  the same from paper_0lm/1lm/2lm with the paper's PF settings
  fig6.png      formation paths; phi and alpha estimation errors (paper_2lm, first run)
  accuracy.png  PF RMSE over time against the trajectory-conditional and averaged bounds
                (accuracy_2lm: true process noise equal to what the PF assumes)
  tables.md     Table 1 (runtime PF vs EIF vs EKF) and Table 2 (max/min errors), Tc = 0.2 s, 14 s
  metrics.json  leader[K], bound[K], pf_over_bound_xy (+ 95 % bootstrap interval, and the EKF's on the
                same runs), formation, tables, scenario parameters

Run i of every Monte Carlo uses seed = scenario seed + i, so the whole output is reproducible, and
the same whether the runs go one after another (--jobs 1), to every local core (the default) or
to a Dask cluster (--dask): only the measured runtimes differ. The accuracy runs (--accuracy-runs,
default 150 per case) are separate from --runs (paper figures and tables): a quick look is
--runs 3 --accuracy-runs 10.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from importlib import metadata
from pathlib import Path

import numpy as np

from deploy.experiments_leader import leader_accuracy_mc, table_runtime_and_errors, with_landmarks
from deploy.figures import plot_formation, plot_leader
from deploy.metrics import run_metrics
from deploy.parallel import EngineError, Runner, add_engine_args, runner_from_args
from deploy.sim import run_in_process
from protocol.scenario import Scenario, ScenarioError, load, to_dict

__all__ = ["main", "reproduce"]


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("numpy", "scipy", "filterpy", "eclipse-zenoh", "pymavlink", "mcap"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "missing"
    return out


def _mean_metrics(ms: list[dict]) -> dict:
    """Monte Carlo mean of the numeric leaves of several run_metrics dicts (min for min_*, max for max_*)."""
    out: dict = {}
    for k, v in ms[0].items():
        vals = [m[k] for m in ms]
        if isinstance(v, dict):
            out[k] = _mean_metrics(vals)
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            arr = np.array(vals, dtype=float)
            if k.startswith("min_"):
                out[k] = float(arr.min())
            elif k.startswith("max") or k.startswith("settle"):
                out[k] = float(arr.max())
            elif k in ("seed", "steps", "n_landmarks", "leader_id"):
                out[k] = v
            else:
                out[k] = float(arr.mean())
        elif isinstance(v, str) and all(x == v for x in vals):
            out[k] = v
        else:
            out[k] = [m[k] for m in ms]
    return out


def _table_md(tab: dict) -> str:
    res, paper = tab["results"], tab["paper"]
    ks = sorted({k for (_, k) in res})
    fs = [f for f in ("pf", "eif", "ekf") if any((f, k) in res for k in ks)]
    cols = [(f, k) for f in fs for k in ks]
    head = "| | " + " | ".join(f"{f.upper()} {k} lm" for f, k in cols) + " |"
    sep = "|---" * (len(cols) + 1) + "|"
    lines = [
        f"# Tables 1 and 2: PF vs EIF vs EKF (Tc = {tab['dt_s']} s, {tab['duration_s']:.0f} s, "
        f"mean over {tab['n_runs']} runs)",
        "",
        "Each run simulates the truth once and feeds the same bearings to every filter. Our figures are",
        "the first value of each cell; the paper's (where it has one) follows in parentheses.",
        "",
        "## Table 1: runtime of one 14 s run (filter only: predict + update + estimate)",
        "",
        head,
        sep,
    ]

    def cell(f: str, k: int, key: str, fmt: str) -> str:
        v = res[(f, k)][key]
        p = paper.get((f, k), {}).get(key)
        return (fmt % v) + (f" ({p:g})" if p is not None else "")

    lines.append("| runtime (s) | " + " | ".join(cell(f, k, "runtime_s", "%.4f") for f, k in cols) + " |")
    lines += ["", "## Table 2: maximum and minimum absolute errors over a run", "", head, sep]
    for key, name in (("gamma", "gamma (rad)"), ("theta", "theta (rad)"), ("x", "X (m)"), ("y", "Y (m)")):
        for which in ("max", "min"):
            lines.append(f"| {name} {which} | " + " | ".join(cell(f, k, f"{key}_{which}", "%.3f") for f, k in cols) + " |")
    lines += [
        "",
        "Notes:",
        "- The EIF is the EKF in information form: implemented right it equals the EKF (tested to 1e-9),",
        "  so the paper's large EIF errors (gamma and theta max about 0.5) most likely come from its",
        "  tuning or initialisation, not from the method.",
        "- The paper prints each error row twice as 'Max Error'; the second row is read as the minimum.",
        "- Runtimes are this machine's (Python + numpy), not the paper's (Matlab); compare ratios.",
        "",
    ]
    return "\n".join(lines)


def _ratio_ci(r: dict, n_boot: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95 % bootstrap interval (over runs) of RMSE_xy / bound_xy: the per-run ratios are heavy-tailed,
    so a ratio from a few runs says little; this says how little."""
    err2 = np.mean(r["err_xy"] ** 2, axis=1)
    b2 = np.mean(r["bound_cov"][..., 0, 0] + r["bound_cov"][..., 1, 1], axis=1)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(err2), size=(n_boot, len(err2)))
    ratios = np.sqrt(err2[idx].mean(axis=1) / b2[idx].mean(axis=1))
    lo, hi = np.quantile(ratios, [0.025, 0.975])
    return float(lo), float(hi)


def reproduce(n_runs: int, out: Path, n_particles: int = 500, progress=None,
              accuracy: Scenario | None = None, paper: dict[int, Scenario] | None = None,
              table: Scenario | None = None, accuracy_runs: int | None = None,
              runner: Runner | None = None) -> dict:
    """Every figure, table and metric into ``out``; ``runner`` (default serial) runs the independent
    runs, on local cores or a cluster, without changing a number (each run's seed is its index)."""
    runner = runner or Runner(1)
    out.mkdir(parents=True, exist_ok=True)
    accuracy = accuracy or load("accuracy_2lm")
    paper = paper or {k: load(f"paper_{k}lm") for k in (0, 1, 2)}
    table = table or load("table_2lm")
    tick = progress or (lambda n: None)
    t0 = time.perf_counter()

    # 1. Leader accuracy against the bound (matched process noise).
    n_acc = accuracy_runs or n_runs
    leader: dict = {}
    bound: dict = {}
    acc = {}
    for k in (0, 1, 2):
        r = leader_accuracy_mc(accuracy, n_acc, k, n_particles=n_particles, progress=tick, runner=runner)
        acc[str(k)] = r
        leader[str(k)] = {"rmse_xy_m": r["rmse_xy_m"], "rmse_theta_rad": r["rmse_theta_rad"],
                          "filter_time_s_per_run": float(np.mean(r["filter_time_s"]))}
        bound[str(k)] = {"rmse_xy_m": r["bound_rmse_xy_m"], "rmse_theta_rad": r["bound_rmse_theta_rad"],
                         "averaged_rmse_xy_m": r["avg_bound_rmse_xy_m"]}
    _plot_accuracy(acc, out / "accuracy.png")
    ekf = leader_accuracy_mc(accuracy, n_acc, 2, filter_kind="ekf", progress=tick, runner=runner)

    # 2. Paper scenarios: Fig. 5 (0/1/2 landmarks) and Fig. 6 (formation, 2 landmarks), and the
    # accuracy scenario's runs for Fig. 5 proper: all of them one batch of independent runs.
    cases = [("paper", str(k), sc) for k, sc in paper.items()]
    cases += [("acc", str(k), with_landmarks(accuracy, k)) for k in (0, 1, 2)]
    results = runner.map(run_in_process, [(sc.replace(seed=sc.seed + i),) for _, _, sc in cases for i in range(n_runs)],
                         tick)
    batch = {(kind, k): results[j * n_runs:(j + 1) * n_runs] for j, (kind, k, _) in enumerate(cases)}
    runs_by_k: dict[str, list] = {k: batch[("paper", k)] for k in (str(k) for k in paper)}
    # Fig. 5 proper comes from the accuracy scenario (true process noise = what the PF assumes): the
    # paper's PF tuning (0.05 per step, 250x the paper scenario's true 0.0002) makes landmark
    # bearings pull a nearly perfect dead-reckoning estimate away, so there 0 landmarks "wins";
    # that figure is kept as fig5_paper_tuning.png (docs/results.md).
    acc_runs: dict[str, list] = {str(k): batch[("acc", str(k))] for k in (0, 1, 2)}
    plot_leader(acc_runs, out / "fig5.png",
                title=f"Fig. 5: leader, matched noise (accuracy scenario), {n_runs} runs per landmark count")
    plot_leader(runs_by_k, out / "fig5_paper_tuning.png",
                title=f"Leader with the paper's PF tuning (0.05 per step) in the paper scenario ({n_runs} runs)")
    plot_formation(runs_by_k["2"][0], out / "fig6.png", title="Fig. 6: formation, paper scenario, 2 landmarks")
    per_run = [run_metrics(r) for r in runs_by_k["2"]]
    mean = _mean_metrics(per_run)
    paper_leader = {str(k): _mean_metrics([run_metrics(r) for r in rs])["leader"] for k, rs in runs_by_k.items()}

    # 3. Tables 1-2 (Tc = 0.2 s, 14 s).
    tab = table_runtime_and_errors(table, n_runs, progress=tick, runner=runner)
    (out / "tables.md").write_text(_table_md(tab))

    metrics = {
        "runs": n_runs,
        "accuracy_runs": n_acc,
        "n_particles": n_particles,
        "leader": leader,
        "bound": bound,
        "pf_over_bound_xy": leader["2"]["rmse_xy_m"] / bound["2"]["rmse_xy_m"],
        "pf_over_bound_theta": leader["2"]["rmse_theta_rad"] / bound["2"]["rmse_theta_rad"],
        "pf_over_bound_xy_ci95": _ratio_ci(acc["2"]),
        "ekf_over_bound_xy": ekf["ratio_xy"],
        "ekf_over_bound_xy_ci95": _ratio_ci(ekf),
        "formation": mean["formation"],
        "estimation": mean["estimation"],
        "paper_leader": paper_leader,
        "tables": {f"{f}_{k}": {kk: vv for kk, vv in row.items() if not kk.endswith("_runs")}
                   for (f, k), row in tab["results"].items()},
        "scenarios": {"accuracy": to_dict(accuracy), "paper_2lm": to_dict(paper[2]), "table": to_dict(table)},
        "versions": _versions(),
        "engine": runner.describe(),
        "wall_s": time.perf_counter() - t0,
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1, default=float))
    return metrics


def _plot_accuracy(acc: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(13, 4.8))
    colours = {"0": "tab:red", "1": "tab:orange", "2": "tab:blue"}
    for k, r in acc.items():
        c = colours[k]
        ax[0].plot(r["t_s"], r["rmse_xy_t"], color=c, label=f"PF, {k} landmarks")
        ax[0].plot(r["t_s"], r["bound_xy_t"], "--", color=c, label=f"trajectory bound, {k}")
        ax[1].plot(r["t_s"], r["rmse_theta_t"], color=c, label=f"PF, {k} landmarks")
        ax[1].plot(r["t_s"], r["bound_theta_t"], "--", color=c, label=f"trajectory bound, {k}")
    n = next(iter(acc.values()))["n_runs"]
    ax[0].set(title=f"position RMSE vs bound ({n} runs, matched noise)", xlabel="t (s)", ylabel="m", yscale="log")
    ax[1].set(title="heading RMSE vs bound", xlabel="t (s)", ylabel="rad", yscale="log")
    for a in ax:
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.reproduce", description=__doc__.split("\n\n")[0],
                                epilog=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=20,
                   help="Monte Carlo runs per case of the paper figures and tables (default 20; the accuracy "
                        "runs have their own --accuracy-runs)")
    p.add_argument("--out", default="out/reproduce", metavar="DIR", help="output directory (default out/reproduce)")
    p.add_argument("--particles", type=int, default=500, help="PF particles in the accuracy runs (default 500)")
    p.add_argument("--accuracy-runs", type=int, default=150, metavar="N",
                   help="Monte Carlo runs for the accuracy-vs-bound figures (default 150: per-run ratios are "
                        "heavy-tailed, 20 runs put the ratio anywhere in 0.9-1.3)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_engine_args(p)
    args = p.parse_args(argv)
    if args.runs < 1:
        print(f"error: --runs must be >= 1, got {args.runs}", file=sys.stderr)
        return 2
    if args.accuracy_runs < 1:
        print(f"error: --accuracy-runs must be >= 1, got {args.accuracy_runs}", file=sys.stderr)
        return 2
    if args.particles < 1:
        print(f"error: --particles must be >= 1, got {args.particles}", file=sys.stderr)
        return 2
    try:
        scenarios = {"accuracy": load("accuracy_2lm"), "table": load("table_2lm"),
                     "paper": {k: load(f"paper_{k}lm") for k in (0, 1, 2)}}
    except ScenarioError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        runner = runner_from_args(args)
    except EngineError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    total = args.accuracy_runs * 4 + args.runs * (3 + 3 + 2)
    from tqdm import tqdm

    if not args.quiet:
        print(f"{args.accuracy_runs} accuracy runs per case (--accuracy-runs) x 4 cases, {args.runs} runs "
              f"(--runs) x 8 cases; {runner.describe()}", file=sys.stderr)
    try:
        with runner, tqdm(total=total, unit="run", desc="reproduce", disable=args.quiet, file=sys.stderr) as bar:
            m = reproduce(args.runs, out, args.particles, progress=bar.update, accuracy=scenarios["accuracy"],
                          paper=scenarios["paper"], table=scenarios["table"], accuracy_runs=args.accuracy_runs,
                          runner=runner)
    except KeyboardInterrupt:
        print("interrupted: workers stopped, nothing written for the unfinished stages", file=sys.stderr)
        return 130
    except EngineError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"leader RMSE xy (m), accuracy scenario: 0 lm {m['leader']['0']['rmse_xy_m']:.3f}, "
          f"1 lm {m['leader']['1']['rmse_xy_m']:.3f}, 2 lm {m['leader']['2']['rmse_xy_m']:.4f}; "
          f"bound (2 lm) {m['bound']['2']['rmse_xy_m']:.4f}; PF/bound {m['pf_over_bound_xy']:.3f} "
          f"(95% CI {m['pf_over_bound_xy_ci95'][0]:.3f}-{m['pf_over_bound_xy_ci95'][1]:.3f}, "
          f"{m['accuracy_runs']} runs; EKF {m['ekf_over_bound_xy']:.3f})")
    f = m["formation"]
    print(f"formation after 5 s: rho RMSE {f['rmse_rho_m']:.3f} m, phi RMSE {f['rmse_phi_rad']:.3f} rad, "
          f"min v {f['min_v_mps']:.3f} m/s, worst settle {f['settle_s_max']} s")
    print(f"wrote {out}/fig5.png fig6.png accuracy.png tables.md metrics.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
