"""The in-process reproduction writes every artefact and metric the issue names (short runs)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

from deploy.reproduce import reproduce
from protocol.scenario import load

ROOT = Path(__file__).resolve().parents[2]


def _short(name: str, duration_s: float):
    sc = load(name)
    return sc.replace(clock=dataclasses.replace(sc.clock, duration_s=duration_s))


def test_reproduce_writes_figures_tables_and_metrics(tmp_path):
    m = reproduce(2, tmp_path, accuracy=_short("accuracy_2lm", 1.0),
                  paper={k: _short(f"paper_{k}lm", 6.0) for k in (0, 1, 2)}, table=_short("table_2lm", 4.0),
                  accuracy_runs=3)
    for f in ("fig5.png", "fig5_paper_tuning.png", "fig6.png", "accuracy.png", "tables.md", "metrics.json"):
        assert (tmp_path / f).stat().st_size > 1000, f
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    for k in ("0", "1", "2"):
        assert on_disk["leader"][k]["rmse_xy_m"] > 0 and on_disk["leader"][k]["rmse_theta_rad"] > 0
    assert on_disk["bound"]["2"]["rmse_xy_m"] > 0
    assert abs(on_disk["pf_over_bound_xy"] - m["leader"]["2"]["rmse_xy_m"] / m["bound"]["2"]["rmse_xy_m"]) < 1e-12
    lo, hi = on_disk["pf_over_bound_xy_ci95"]
    assert lo <= on_disk["pf_over_bound_xy"] <= hi
    f = on_disk["formation"]
    assert f["rmse_rho_m"] < 0.05 and f["min_v_mps"] >= 0.0 and f["rmse_phi_rad"] > 0
    assert on_disk["scenarios"]["accuracy"]["world"]["process_std"] == [0.005, 0.005, 0.005]
    tables = (tmp_path / "tables.md").read_text()
    assert "Table 1" in tables and "Table 2" in tables and "PF 2 lm" in tables


def test_reproduce_cli_rejects_bad_runs():
    r = subprocess.run([sys.executable, "-m", "deploy.reproduce", "--runs", "0"], capture_output=True, text=True,
                       cwd=ROOT, timeout=60)
    assert r.returncode == 2 and "--runs must be >= 1" in r.stderr


def _strip_timings(d):
    """metrics.json without what a clock measures (runtimes, wall time) or names the engine."""
    if isinstance(d, dict):
        return {k: _strip_timings(v) for k, v in d.items()
                if k not in ("wall_s", "filter_time_s_per_run", "runtime_s", "engine")}
    return d


def test_reproduce_in_parallel_gives_the_serial_numbers(tmp_path):
    from deploy.parallel import Runner

    kw = dict(accuracy=_short("accuracy_2lm", 0.5), paper={k: _short(f"paper_{k}lm", 1.0) for k in (0, 1, 2)},
              table=_short("table_2lm", 2.0), accuracy_runs=3)
    serial = reproduce(2, tmp_path / "serial", **kw)
    with Runner(2) as runner:
        parallel = reproduce(2, tmp_path / "parallel", runner=runner, **kw)
    assert parallel["engine"] == "2 local processes" and serial["engine"] == "serial"
    a, b = (json.loads((tmp_path / d / "metrics.json").read_text()) for d in ("serial", "parallel"))
    assert _strip_timings(a) == _strip_timings(b)
    assert a["accuracy_runs"] == 3 and a["leader"]["2"]["rmse_xy_m"] > 0


def test_reproduce_cli_accuracy_runs_reach_the_leader_experiments(tmp_path):
    r = subprocess.run([sys.executable, "-m", "deploy.reproduce", "--runs", "1", "--accuracy-runs", "2", "--jobs", "2",
                        "--out", str(tmp_path)], capture_output=True, text=True, cwd=ROOT, timeout=240)
    assert r.returncode == 0, r.stderr
    assert "2 accuracy runs per case (--accuracy-runs) x 4 cases, 1 runs (--runs) x 8 cases; 2 local processes" in r.stderr
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["accuracy_runs"] == 2 and m["runs"] == 1 and m["engine"] == "2 local processes"
    assert "reproduce: 100%" in r.stderr and "16/16" in r.stderr  # 2 x 4 accuracy + 1 x 8 runs
