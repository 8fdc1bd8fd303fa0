"""deploy.sweep: the same grid run serially, on local processes and on a local Dask cluster gives
the same numbers bit for bit; the CLI writes its table and figure, refuses bad input in one line,
and Ctrl-C leaves no worker behind."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from deploy.grid import parse_set
from deploy.parallel import Runner
from deploy.sweep import sweep
from protocol.scenario import load

ROOT = Path(__file__).resolve().parents[2]


def _tiny():
    base = load("paper_2lm").with_overrides(duration_s=5.5)
    axes = [parse_set("sensors.bearing_std_rad=0.02,0.08"), parse_set("control.k1=0.5,1.0")]
    return base, axes


def _numbers(res):
    """Every number of the result as text (repr: exact; NaN equal to NaN)."""
    return repr([(p["params"], p["seeds"], p["runs"], p["summary"]) for p in res["points"]])


def test_serial_parallel_and_dask_give_identical_metrics():
    base, axes = _tiny()
    serial = sweep(base, axes, 3, Runner(1), seeds="independent")
    with Runner(2) as r:
        local = sweep(base, axes, 3, r, seeds="independent")
    assert local["engine"] == "2 local processes"
    assert _numbers(local) == _numbers(serial)
    # the runs differ between points and seeds: equality above is not the trivial kind
    runs = [tuple(sorted(run.items())) for p in serial["points"] for run in p["runs"]]
    assert len(set(runs)) == len(runs) == 12 and "nan" not in repr([p["runs"] for p in serial["points"]])
    pytest.importorskip("distributed", reason="dask.distributed not installed (pip install -e '.[cluster]')")
    with Runner(2, dask="local") as r:
        dask = sweep(base, axes, 3, r, seeds="independent")
    assert dask["engine"] == "dask LocalCluster, 2 workers"
    assert _numbers(dask) == _numbers(serial)


def test_common_seeds_reproduce_the_base_scenarios_runs():
    from deploy.grid import flatten_metrics
    from deploy.metrics import run_metrics
    from deploy.sim import run_in_process

    base = load("paper_2lm").with_overrides(duration_s=5.5)
    res = sweep(base, [parse_set("control.k1=0.85")], 2)  # the base's own k1
    direct = [flatten_metrics(run_metrics(run_in_process(base.replace(seed=base.seed + i)))) for i in range(2)]
    assert repr(res["points"][0]["runs"]) == repr(direct) and res["points"][0]["seeds"] == [base.seed, base.seed + 1]


def _cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "deploy.sweep", *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=timeout)


def test_cli_writes_table_runs_and_figure(tmp_path):
    grid = tmp_path / "grid.toml"
    grid.write_text('runs = 2\nduration_s = 0.6\n[grid]\n"landmarks.count" = [1, 2]\n')
    r = _cli("--grid", str(grid), "--set", "control.k1=0.5,1.0", "--jobs", "2", "--out", str(tmp_path / "o"), "--quiet")
    assert r.returncode == 0, r.stderr
    out = tmp_path / "o"
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert [(row["landmarks.count"], row["control.k1"]) for row in rows] == [("1", "0.5"), ("1", "1.0"), ("2", "0.5"), ("2", "1.0")]
    assert float(rows[0]["leader.rmse_xy_m_mean"]) > 0 and "formation.rmse_rho_m_sd" in rows[0]
    assert len(list(csv.DictReader(open(out / "runs.csv")))) == 8
    res = json.loads((out / "sweep.json").read_text())
    assert res["runs_per_point"] == 2 and res["engine"] == "2 local processes"
    assert (out / "sweep.png").stat().st_size > 10_000
    assert "landmarks.count=1, control.k1=0.5: leader.rmse_xy_m" in r.stdout


def test_cli_refuses_a_bad_key_or_value_in_one_line():
    r = _cli("--set", "sensing.bearing_sd=0.01,0.02")
    assert r.returncode == 2 and "unknown scenario key 'sensing.bearing_sd'" in r.stderr
    assert "sensors.bearing_std_rad" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = _cli("--set", "control.k1=0.5,fast")
    assert r.returncode == 2 and r.stderr.strip() == "error: control.k1=fast: control.k1: expected a number, got 'fast'"
    r = _cli("--set", "control.k1=1", "--jobs", "0")
    assert r.returncode == 2 and "--jobs must be >= 1" in r.stderr


def test_ctrl_c_stops_every_worker():
    # a terminal's Ctrl-C: SIGINT to the whole foreground process group
    p = subprocess.Popen([sys.executable, "-m", "deploy.sweep", "--set", "control.k1=0.5,0.6,0.7,0.8", "--runs", "20",
                          "--jobs", "2", "--out", os.devnull], cwd=ROOT, start_new_session=True,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pgid = os.getpgid(p.pid)

    def group() -> list[psutil.Process]:
        out = []
        for q in psutil.process_iter():
            try:
                if os.getpgid(q.pid) == pgid:
                    out.append(q)
            except (ProcessLookupError, psutil.Error):
                pass
        return out

    deadline = time.monotonic() + 60
    while len(group()) < 4 and time.monotonic() < deadline:  # sweep, fork server, 2 workers
        time.sleep(0.2)
    assert len(group()) >= 4, "the pool never started"
    time.sleep(1.0)
    os.killpg(pgid, signal.SIGINT)
    _, err = p.communicate(timeout=30)
    assert p.returncode == 130, err
    assert "interrupted: workers stopped" in err and "Traceback" not in err
    deadline = time.monotonic() + 10
    while group() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert group() == []
