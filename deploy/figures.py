"""The paper's figures from runs, shared by the in-process reproduction and the log report.

- `plot_leader` (Fig. 5): A true vs estimated leader path for each landmark count, B position RMSE
  over time (Monte Carlo over the runs given), C heading error, D bearing error.
- `plot_formation` (Fig. 6): A formation paths, B phi estimation error, C alpha estimation error,
  plus the distance error rho - rho_des and the commanded v of every follower.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from deploy.metrics import leader_errors  # noqa: E402
from protocol.angles import wrap  # noqa: E402
from deploy.sim import RunResult  # noqa: E402

__all__ = ["plot_leader", "plot_formation"]

_COLOURS = {"0": "tab:red", "1": "tab:orange", "2": "tab:blue"}


def _label(k: str) -> str:
    return f"{k} landmark" + ("" if k == "1" else "s")


def _finish(fig, ax, title: str, path: str | Path) -> Path:
    for a in ax.flat:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_leader(runs_by_k: Mapping[str, Sequence[RunResult]], path: str | Path, title: str = "") -> Path:
    """Fig. 5 from runs grouped by landmark count ("0", "1", "2"). Returns the written path."""
    fig, ax = plt.subplots(2, 2, figsize=(12, 9))
    for k, runs in sorted(runs_by_k.items()):
        if not runs:
            continue
        c = _COLOURS.get(k, None)
        r0 = runs[0]
        li = r0.ids.index(r0.scenario.leader_robot.id)
        if k == sorted(runs_by_k)[-1]:
            ax[0, 0].plot(r0.poses[:, li, 0], r0.poses[:, li, 1], "k-", lw=2, label="true")
        m = np.isfinite(r0.leader_mean[:, 0])
        ax[0, 0].plot(r0.leader_mean[m, 0], r0.leader_mean[m, 1], "--", color=c, label=f"PF, {_label(k)}")
        errs = [leader_errors(r) for r in runs]
        t = r0.t_s
        rmse = np.sqrt(np.mean([e["xy"] ** 2 for e in errs], axis=0))
        f = np.isfinite(rmse)  # the steps with an estimate (bus.estimate_every_steps)
        ax[0, 1].plot(t[f], rmse[f], color=c, label=f"{_label(k)} ({len(runs)} runs)")
        f0 = np.isfinite(errs[0]["theta"])
        ax[1, 0].plot(t[f0], errs[0]["theta"][f0], color=c, lw=0.8, label=_label(k))
        if errs[0]["bearing"].size:
            ax[1, 1].plot(t[f0], errs[0]["bearing"][f0, 0], color=c, lw=0.8, label=f"{_label(k)}, landmark 1")
    # Landmarks of the case with the most (the others use a subset of them).
    all_lms = max((rs[0].scenario.landmarks for rs in runs_by_k.values() if rs), key=len, default=())
    for lm in all_lms:
        ax[0, 0].plot(lm.x_m, lm.y_m, "k^", ms=10)
        ax[0, 0].annotate(f"L{lm.id}", (lm.x_m, lm.y_m), textcoords="offset points", xytext=(5, 5))
    ax[0, 0].set(title="A  leader path: true and estimated", xlabel="x (m)", ylabel="y (m)")
    ax[0, 0].axis("equal")
    ax[0, 1].set(title="B  position RMSE over time", xlabel="t (s)", ylabel="RMSE (m)")
    ax[1, 0].set(title="C  heading error (first run)", xlabel="t (s)", ylabel="theta error (rad)")
    ax[1, 1].set(title="D  bearing error from the estimate (first run)", xlabel="t (s)", ylabel="gamma error (rad)")
    return _finish(fig, ax, title, path)


def plot_formation(run: RunResult, path: str | Path, title: str = "") -> Path:
    """Fig. 6 of one run. Returns the written path."""
    sc = run.scenario
    fig, ax = plt.subplots(2, 3, figsize=(16, 9))
    for i, rid in enumerate(run.ids):
        role = sc.robot(rid).role
        p = run.poses[:, i]
        ax[0, 0].plot(p[:, 0], p[:, 1], lw=2 if role == "leader" else 1.2, label=f"R{rid} ({role})")
        step = max(1, len(p) // 8)
        for q in p[::step]:
            ax[0, 0].arrow(q[0], q[1], 0.12 * np.cos(q[2]), 0.12 * np.sin(q[2]), head_width=0.04, color="gray", alpha=0.6)
    ax[0, 0].set(title="A  formation paths (true)", xlabel="x (m)", ylabel="y (m)")
    ax[0, 0].axis("equal")
    t = run.t_s
    for j, fid in enumerate(run.follower_ids):
        spec = sc.robot(fid)
        lab = f"R{fid} -> R{spec.leader_id}"
        m = np.isfinite(run.follower_s[:, j, 0])  # the steps with an estimate (bus.estimate_every_steps)
        ax[0, 1].plot(t[m], wrap(run.follower_s[m, j, 1] - run.follower_true[m, j, 1]), lw=0.8, label=lab)
        ax[0, 2].plot(t[m], wrap(run.follower_s[m, j, 2] - run.follower_true[m, j, 2]), lw=0.8, label=lab)
        ax[1, 0].plot(t, run.follower_true[:, j, 0] - spec.rho_des_m, label=lab)
        ax[1, 1].plot(t[m], run.follower_s[m, j, 0] - run.follower_true[m, j, 0], label=lab)
        ax[1, 2].plot(t, run.commands[:, run.ids.index(fid), 0], lw=0.8, label=lab)
    ax[1, 2].plot(t, run.commands[:, run.ids.index(sc.leader_robot.id), 0], "k--", lw=1, label="leader")
    ax[1, 0].axhspan(-0.05, 0.05, color="green", alpha=0.1, label="+-5 cm")
    ax[0, 1].set(title="B  phi estimation error", xlabel="t (s)", ylabel="rad")
    ax[0, 2].set(title="C  alpha estimation error", xlabel="t (s)", ylabel="rad")
    ax[1, 0].set(title="rho - rho_des (true)", xlabel="t (s)", ylabel="m")
    ax[1, 1].set(title="rho estimation error", xlabel="t (s)", ylabel="m")
    ax[1, 2].set(title="commanded v (forward only)", xlabel="t (s)", ylabel="m/s")
    return _finish(fig, ax, title, path)
