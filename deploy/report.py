"""Report of a run from its MCAP log alone: figures (PNG) and ``metrics.json``.

    python -m deploy.report run.mcap --out DIR

Exit code: 0 if the run passes its verdict, 1 if it fails (the failed checks are named), 2 if the
log file is missing.

The run is rebuilt with :func:`deploy.logread.load_run` (the same RunResult the in-process runner
returns), so :func:`deploy.metrics.run_metrics` and the paper figures (:mod:`deploy.figures`) give
the same numbers as the in-process reproduction of the same seed. The report adds:

- ``bus``: ticks, missed_deadlines (the world's last AGENT_STATUS), frames per key, lost (MAVLink
  sequence gaps), rejected (the recorder's decoder), recorder drops, tick->command latency
  p50/p99 from the recorder's receive times, liveliness events (:func:`deploy.logread.bus_health`);
- ``log``: the file, whether it was finished (summary present), the run/versions metadata;
- ``verdict``: :func:`deploy.verdict.evaluate` of the run against its scenario's ``[expect]``
  (docs/verdict.md); a log without a run fails it. ``python -m deploy.report`` exits 1 on a
  failed verdict, naming the failed checks.

Figures: ``paths.png``, ``leader_errors.png``, ``formation_errors.png``, ``estimation_errors.png``
(follower rho/phi/alpha estimate minus truth), ``observability.png`` (POSE_ESTIMATE.observability_sv),
``bus_health.png`` (latency, frames/losses/rejects per key), the paper's ``fig5_leader.png``
and ``fig6_formation.png``, and with fault events ``faults.png`` (rho error per follower and the
smallest pairwise distance over time, each fault's span shaded and labelled).

With fault events, ``faults`` is one entry per executed fault (:mod:`deploy.faultmetrics`:
detected / safe / recovered after, min separation, max rho error, frames lost), and
``fault_plan`` the events and what the verdict made of them.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from deploy.logread import LogData, LogError, bus_health, fault_events, load_log, run_from_log, sent_ns  # noqa: E402
from deploy.foxglove.draw import draw as draw_scene  # noqa: E402
from deploy.sim import RunResult  # noqa: E402
from deploy.verdict import Check, Series, Verdict, detected_outages, evaluate, faults_from_events  # noqa: E402
from protocol import keys  # noqa: E402
from protocol.angles import wrap  # noqa: E402

log = logging.getLogger("report")

__all__ = ["make_report", "main"]




def _clean(d: Any) -> Any:
    """JSON-ready: NaN/inf as strings, numpy scalars as Python numbers."""
    if isinstance(d, dict):
        return {str(k): _clean(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_clean(v) for v in d]
    if isinstance(d, np.generic):
        d = d.item()
    if isinstance(d, float) and not math.isfinite(d):
        return str(d)
    return d


def _save(fig: Any, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path.name


# --------------------------------------------------------------------------- figures


def fig_paths(run: RunResult, out: Path) -> str:
    sc = run.scenario
    fig, ax = plt.subplots(figsize=(8, 7))
    for i, rid in enumerate(run.ids):
        p = run.poses[:, i]
        ax.plot(p[:, 0], p[:, 1], lw=1.8 if rid == sc.leader_robot.id else 1.2, label=f"R{rid} true")
        ax.plot(p[0, 0], p[0, 1], "o", color=ax.lines[-1].get_color(), ms=4)
    m = np.isfinite(run.leader_mean[:, 0])
    ax.plot(run.leader_mean[m, 0], run.leader_mean[m, 1], "k--", lw=1, label=f"R{sc.leader_robot.id} PF estimate")
    for lm in sc.landmarks:
        ax.plot(lm.x_m, lm.y_m, "k^", ms=9)
        ax.annotate(f"L{lm.id}", (lm.x_m, lm.y_m), textcoords="offset points", xytext=(5, 5))
    ax.set(title=f"Paths ({sc.name}, seed {sc.seed})", xlabel="x (m)", ylabel="y (m)", aspect="equal")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, out / "paths.png")


def fig_leader_errors(run: RunResult, out: Path) -> str:
    li = run.ids.index(run.scenario.leader_robot.id)
    true = run.poses[:-1, li]
    e = run.leader_mean - true
    e[:, 2] = wrap(e[:, 2])
    sd = np.sqrt(np.maximum(np.stack([run.leader_cov[:, i, i] for i in range(3)], axis=1), 0.0))
    fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for i, (name, unit) in enumerate((("x", "m"), ("y", "m"), ("theta", "rad"))):
        ax[i].plot(*_fin(run.t_s, e[:, i]), lw=1, label=f"{name} error")
        tf, sf = _fin(run.t_s, sd[:, i])
        ax[i].fill_between(tf, -3 * sf, 3 * sf, alpha=0.2, label="+-3 sigma (PF)")
        ax[i].set(ylabel=f"{name} ({unit})")
        ax[i].grid(alpha=0.3)
        ax[i].legend(fontsize=8, loc="upper right")
    ax[0].set_title("Leader estimation error (PF mean - truth)")
    ax[-1].set(xlabel="t (s)")
    return _save(fig, out / "leader_errors.png")


def fig_formation_errors(run: RunResult, out: Path) -> str:
    sc = run.scenario
    fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for j, fid in enumerate(run.follower_ids):
        spec = sc.robot(fid)
        ax[0].plot(run.t_s, run.follower_true[:, j, 0] - spec.rho_des_m, lw=1, label=f"R{fid}")
        ax[1].plot(run.t_s, wrap(run.follower_true[:, j, 1] - spec.phi_des_rad), lw=1, label=f"R{fid}")
    ax[0].set(title="Formation error (true - desired)", ylabel="rho - rho_des (m)")
    ax[1].set(xlabel="t (s)", ylabel="phi - phi_des (rad)")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    return _save(fig, out / "formation_errors.png")


def _fin(t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t, y) where y is finite: a line through the steps that have an estimate (all of them, or
    every bus.estimate_every_steps-th), not dots between gaps."""
    m = np.isfinite(y)
    return t[m], y[m]


def fig_estimation_errors(run: RunResult, out: Path) -> str:
    fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    err = run.follower_s - run.follower_true
    err[:, :, 1:] = wrap(err[:, :, 1:])
    for j, fid in enumerate(run.follower_ids):
        for i in range(3):
            ax[i].plot(*_fin(run.t_s, err[:, j, i]), lw=1, label=f"R{fid}")
    for i, name in enumerate(("rho (m)", "phi (rad)", "alpha (rad)")):
        ax[i].set(ylabel=f"{name} error")
        ax[i].grid(alpha=0.3)
        ax[i].legend(fontsize=8)
    ax[0].set_title("Follower UKF estimation error (estimate - truth)")
    ax[-1].set(xlabel="t (s)")
    return _save(fig, out / "estimation_errors.png")


def fig_observability(run: RunResult, out: Path) -> str:
    fig, ax = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    ax[0].plot(*_fin(run.t_s, run.leader_obs_sv), lw=1)
    ax[0].set(title="Leader observability index (POSE_ESTIMATE.observability_sv)", ylabel="smallest sv")
    ax[1].plot(*_fin(run.t_s, run.leader_n_eff), lw=1, color="tab:green")
    ax[1].set(xlabel="t (s)", ylabel="PF effective sample size")
    for a in ax:
        a.grid(alpha=0.3)
    return _save(fig, out / "observability.png")


def fig_bus(logd: LogData, bus: dict[str, Any], out: Path, swarm: str) -> str:
    fig, ax = plt.subplots(1, 2, figsize=(15, 6))
    tick_ns: dict[int, int] = {}
    for f in logd.frames.get(keys.tick(swarm), ()):
        tick_ns.setdefault(getattr(f.msg, "step", -1), sent_ns(f))
    for key, frames in sorted(logd.of_kind(keys.TOPIC_CMD).items()):
        ks, lat = [], []
        for f in frames:
            k = getattr(f.msg, "step", None)
            if k in tick_ns:
                ks.append(k)
                lat.append((sent_ns(f) - tick_ns[k]) / 1e3)
        if ks:
            ax[0].plot(ks, lat, ".", ms=2, label=f"R{keys.parse(key).sysid}")
    lt = bus["latency_tick_to_cmd_us"]
    ax[0].set(title=f"tick -> command latency, send times (p50 {lt['p50']:.0f} us, p99 {lt['p99']:.0f} us)",
              xlabel="step", ylabel="us")
    ax[0].set_yscale("log")
    ax[0].grid(alpha=0.3)
    ax[0].legend(fontsize=8, markerscale=4)
    names = list(bus["frames"])
    y = np.arange(len(names))
    ax[1].barh(y, [bus["frames"][k] for k in names], color="tab:blue", label="frames")
    lost = [bus["lost_by_key"].get(k, {}).get("lost", 0) for k in names]
    rej = [sum(bus["rejected_by_key"].get(k, {}).values()) for k in names]
    ax[1].barh(y, lost, color="tab:red", label="lost (seq gaps)")
    ax[1].barh(y, rej, left=lost, color="tab:orange", label="rejected")
    ax[1].set_yticks(y, [n.split("/", 2)[-1] for n in names], fontsize=7)
    ax[1].set_xscale("symlog")
    ax[1].set(title=f"frames per key: {bus['frames_total']} total, lost {bus['lost']}, rejected {bus['rejected']}, "
                    f"missed deadlines {bus['missed_deadlines']}")
    ax[1].legend(fontsize=8)
    return _save(fig, out / "bus_health.png")


# --------------------------------------------------------------------------- report


def _world_summary(logd: LogData, out: Path) -> dict[str, Any]:
    """The world's --summary JSON next to the log or in the report's folder (a launcher run
    writes world_summary.json there); {} if there is none."""
    for d in (Path(logd.path).parent, out):
        f = d / "world_summary.json"
        if f.is_file():
            try:
                return json.loads(f.read_text())
            except (OSError, ValueError):
                return {}
    return {}


def _fault_section(logd: LogData, run: RunResult, bus: dict[str, Any], events: list[dict[str, Any]],
                   out: Path) -> tuple[list[dict[str, Any]], str]:
    """metrics.json's ``faults`` (deploy.faultmetrics) and the ``faults.png`` figure."""
    from deploy.faultmetrics import fault_metrics, inputs_from_log, set_points

    sc = run.scenario
    series = Series.from_run(run, bus)
    fs_events = _world_summary(logd, out).get("failsafe_events", [])
    modes, gaps = inputs_from_log(logd, sc)
    per = fault_metrics(series, sc, events, fs_events, modes, gaps)
    sp = set_points(sc, series.ids, len(series.t_s), sc.clock.dt_s, fs_events)
    return per, fig_faults(series, sc, events, sp, per, out)


def fig_faults(series: Series, sc: Any, events: list[dict[str, Any]], sp: dict[int, Any],
               per: list[dict[str, Any]], out: Path) -> str:
    """True rho error per follower (against its set point, healed ones after a retarget) and the
    smallest pairwise distance over time; each fault's span shaded and labelled."""
    from deploy.verdict import relative_range_bearing

    t = series.t_s
    col = {rid: i for i, rid in enumerate(series.ids)}
    fig, ax = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    for fid, (lead, rho_des) in sorted(sp.items()):
        if fid not in col:
            continue
        e = np.full(len(t), np.nan)
        for lid in set(lead.tolist()):
            if lid in col:
                rows = np.nonzero(lead == lid)[0]
                rho, _ = relative_range_bearing(series.poses[rows, col[fid]], series.poses[rows, col[lid]])
                e[rows] = rho - rho_des[rows]
        healed = sorted(set(lead.tolist()) - {sc.robot(fid).leader_id})
        ax[0].plot(t, e, lw=1, label=f"R{fid}" + (f" (healed: -> R{healed[0]})" if healed else ""))
    tol = sc.expect.recover_tol_m
    ax[0].axhspan(-tol, tol, color="green", alpha=0.1, label=f"+-{tol * 100:g} cm")
    p = series.poses
    i, j = np.triu_indices(p.shape[1], 1)
    d = np.hypot(p[:, i, 0] - p[:, j, 0], p[:, i, 1] - p[:, j, 1])
    with np.errstate(all="ignore"):
        dmin = np.where(np.isfinite(d).any(axis=1), np.nanmin(np.where(np.isfinite(d), d, np.inf), axis=1), np.nan)
    ax[1].plot(t, dmin, color="tab:purple", lw=1.2, label="smallest distance between two robots")
    rho_min = sc.expect.rho_min_m if sc.expect.rho_min_m is not None else sc.control.rho_min_m
    ax[1].axhline(rho_min, color="red", ls="--", lw=1, label=f"rho_min {rho_min:g} m")
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for n, m in enumerate(per):
        a, b = m["at_s"], max(m["end_s"], m["at_s"] + sc.clock.dt_s)
        c = colours[(n + 3) % len(colours)]
        for x in ax:
            x.axvspan(a, b, color=c, alpha=0.25)
            if m["end_s"] <= m["at_s"]:
                x.axvline(a, color=c, lw=1.5)
        rec = m.get("recovered_after_s")
        ax[0].annotate(f"{m['action']} {m['target']}" + ("" if rec is None else f"\nback in {rec:.2f} s"),
                       (a, 1.0), xycoords=("data", "axes fraction"), xytext=(3, -3), textcoords="offset points",
                       va="top", fontsize=8, color=c)
    ax[0].set(title="Faults: true rho error per follower (its set point)", ylabel="rho - rho_des (m)")
    ax[1].set(xlabel="t (s)", ylabel="m", title="minimum pairwise separation (true)")
    for x in ax:
        x.grid(alpha=0.3)
        x.legend(fontsize=8, loc="upper right")
    return _save(fig, out / "faults.png")


def _verdict(run: RunResult | None, bus: dict[str, Any], run_error: str | None,
             events: list[dict[str, Any]] = (), failsafe_events: list[dict[str, Any]] | None = None) -> Verdict:
    """The run judged against its scenario's [expect], with what its fault plan did (planned
    losses, outages, fault spans: docs/verdict.md), and with ``failsafe_events`` (the world's,
    None: not judged) the outages the world detected outside the plan; a log without a run
    cannot pass."""
    if run is None:
        return Verdict([Check("run_in_log", False, None, None, run_error or "no run in the log")])
    fo = faults_from_events(events, run.scenario)
    detected = None
    if failsafe_events is not None:
        detected = detected_outages(failsafe_events, run.scenario.clock.dt_s, [r.id for r in run.scenario.robots])
    return evaluate(Series.from_run(run, bus), run.scenario, fo.planned_losses, fo.fault_spans, fo.outages,
                    log_cut=fo.log_cut, detected=detected)


def make_report(mcap_path: str | Path, out_dir: str | Path,
                events: list[dict[str, Any]] | None = None, judge_detected: bool = False) -> dict[str, Any]:
    """Rebuild the run from ``mcap_path``, write the figures and ``metrics.json`` in ``out_dir``.

    Returns the metrics dict (JSON-ready): :func:`deploy.metrics.run_metrics` of the rebuilt run,
    plus ``bus``, ``log``, ``fault_plan`` (the fault plan's executed events), ``faults`` (per-fault
    metrics, :mod:`deploy.faultmetrics`) and ``figures``. A log
    without truth or scenario (e.g. a bus capture of something else) still gets the ``bus``
    section; ``run_error`` then says why there is no run. ``events``: the fault events, if the
    caller knows them better than the log (the launcher, when its recorder was cut); default:
    the log's FAULT_EVENTs (:func:`deploy.logread.fault_events`). ``judge_detected``: the
    verdict also judges the outages the world detected outside the fault plan as faults (its
    failsafe events in world_summary.json: a host cut off and back; deploy.verdict.evaluate's
    ``detected``); the launcher of a run across several hosts sets it.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    logd = load_log(mcap_path)
    figs: list[str] = []
    metrics: dict[str, Any] = {}
    run: RunResult | None = None
    try:
        run = run_from_log(logd)
    except (LogError, ValueError, KeyError) as e:
        metrics["run_error"] = str(e)
    sc = run.scenario if run is not None else None
    bus = bus_health(logd, sc)
    swarm = sc.bus.swarm if sc is not None else (logd.swarm() or "formation")
    if run is not None:
        from deploy.metrics import run_metrics

        metrics.update(run_metrics(run))
        for fn in (fig_paths, fig_leader_errors, fig_formation_errors, fig_estimation_errors, fig_observability):
            try:
                figs.append(fn(run, out))
            except Exception as e:  # a figure must not cost the numbers
                log.warning("figure %s failed: %s", fn.__name__, e)
        try:
            from deploy import figures

            figs.append(Path(figures.plot_leader({str(len(sc.landmarks)): [run]}, out / "fig5_leader.png",
                                                 title=f"{sc.name} (from the log)")).name)
            if run.follower_ids:
                figs.append(Path(figures.plot_formation(run, out / "fig6_formation.png",
                                                        title=f"{sc.name} (from the log)")).name)
        except Exception as e:
            log.warning("paper figures failed: %s", e)
    try:
        figs.append(fig_bus(logd, bus, out, swarm))
    except Exception as e:
        log.warning("bus figure failed: %s", e)
    metrics["bus"] = bus
    if events is None:
        events = fault_events(logd, swarm)
    metrics["fault_plan"] = {"events": [{k: v for k, v in e.items() if k not in ("log_ns", "sent_ns")}
                                        for e in events]}
    metrics["faults"] = []
    if run is not None and events:
        fo = faults_from_events(events, run.scenario)
        metrics["fault_plan"].update(planned_losses=sorted(fo.planned_losses),
                                     fault_spans=[list(x) for x in fo.fault_spans],
                                     outages={str(k): [list(x) for x in v] for k, v in fo.outages.items()})
        try:
            metrics["faults"], fig = _fault_section(logd, run, bus, events, out)
            figs.append(fig)
        except Exception as e:  # the per-fault figures must not cost the rest of the report
            log.warning("per-fault metrics failed: %s", e)
            metrics["faults_error"] = str(e)
    # the Foxglove scene drawn from above (deploy/foxglove/draw.py): its 3D panel's view
    try:
        figs.append(str(draw_scene(mcap_path, out / "scene.png", dt_s=run.scenario.clock.dt_s if run else 0.01)))
    except ValueError:
        pass  # no scene in this log (recorded with --no-scene, or before it existed)
    except Exception as e:  # a figure must not cost the rest of the report
        log.warning("scene figure failed: %s", e)
    fs = _world_summary(logd, out).get("failsafe_events", []) if judge_detected else None
    metrics["verdict"] = _verdict(run, bus, metrics.get("run_error"), events, fs).to_dict()
    md = logd.metadata
    metrics["log"] = {
        "path": str(mcap_path),
        "complete": logd.complete,
        "error": logd.error,
        "run": md.get("run", {}),
        "versions": md.get("versions", {}),
        "launcher": md.get("launcher", {}),
        "recovery": md.get("recovery", {}),
        "scenario_source": md.get("scenario", {}).get("source"),
    }
    metrics["figures"] = figs
    metrics = _clean(metrics)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return metrics


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.report", description=__doc__.split("\n\n")[0],
                                epilog=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mcap", help="the run's MCAP log (finished, or cut: then what was written is used)")
    p.add_argument("--out", required=True, metavar="DIR", help="directory for the PNGs and metrics.json")
    p.add_argument("--detected-outages", action="store_true",
                   help="judge the outages the world detected outside the fault plan (a host cut off and back: "
                        "world_summary.json next to the log) as faults, as the launcher of a run across several "
                        "hosts does")
    p.add_argument("--log-level", default="WARNING", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    args = p.parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level), stream=sys.stderr,
                        format="%(asctime)s report %(levelname)s %(message)s")
    if not Path(args.mcap).is_file():
        print(f"error: no such file: {args.mcap}", file=sys.stderr)
        return 2
    m = make_report(args.mcap, args.out, judge_detected=args.detected_outages)
    b = m["bus"]
    print(f"wrote {len(m['figures'])} figures and metrics.json to {args.out}")
    if "run_error" in m:
        print(f"no run in the log: {m['run_error']}")
    else:
        f = m.get("formation", {})
        print(f"leader rmse_xy {m['leader']['rmse_xy_m']} m; formation rmse_rho {f.get('rmse_rho_m')} m, "
              f"rmse_phi {f.get('rmse_phi_rad')} rad")
    print(f"bus: {b['frames_total']} frames, {b['ticks']} ticks, lost {b['lost']}, rejected {b['rejected']}, "
          f"missed deadlines {b['missed_deadlines']}, latency p50 {b['latency_tick_to_cmd_us']['p50']} us "
          f"p99 {b['latency_tick_to_cmd_us']['p99']} us")
    v = Verdict.from_dict(m["verdict"])
    print(v.format())
    if not v.passed:
        print(f"error: verdict failed: {', '.join(v.failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
