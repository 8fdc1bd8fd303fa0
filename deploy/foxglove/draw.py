"""The Foxglove scene of a log drawn from above, as Foxglove's 3D panel would show it.

    python -m deploy.foxglove.draw RUN/bus.mcap --out scene.png [--at 3,9,14]   (simulation seconds)

Reads the ``scene/tf`` (foxglove.FrameTransforms) and ``scene/entities`` (foxglove.SceneUpdate)
channels the recorder wrote (deploy/foxglove/scene.py) and draws, at each requested time, every
entity's primitives in the world frame: arrows (robots: true solid, estimate translucent),
cylinders (landmarks), line lists (bearing rays, the formation graph), flat spheres (the leader's
covariance ellipse) and texts, with the true paths so far as thin lines. Frame-locked entities are
placed with the latest transform of their frame at or before that time. For machines without
Foxglove Studio: what a user would see in its 3D panel, from the same messages.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from deploy.foxglove.scene import ENTITIES_TOPIC, ERRORS_TOPIC, TF_TOPIC

__all__ = ["load_scene", "draw", "main"]


def _yaw(q: dict[str, float]) -> float:
    return 2.0 * math.atan2(q.get("z", 0.0), q.get("w", 1.0))


def load_scene(path: str | Path) -> tuple[list[tuple[int, dict]], list[tuple[int, dict]], list[tuple[int, int]]]:
    """(log_time_ns, message) of every scene/tf and scene/entities message of the log, in order, and
    (log_time_ns, step) of every scene/formation message (the steps the scene was emitted at)."""
    from mcap.reader import make_reader

    tf, ents, steps = [], [], []
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(topics=[TF_TOPIC, ENTITIES_TOPIC, ERRORS_TOPIC]):
            doc = json.loads(message.data)
            if channel.topic == ERRORS_TOPIC:
                steps.append((message.log_time, int(doc.get("step", -1))))
            else:
                (tf if channel.topic == TF_TOPIC else ents).append((message.log_time, doc))
    return tf, ents, steps


def _frames_at(tf: list[tuple[int, dict]], t_ns: int) -> dict[str, tuple[float, float, float]]:
    """Each frame's latest pose (x, y, yaw) in the world at or before ``t_ns``."""
    out: dict[str, tuple[float, float, float]] = {"world": (0.0, 0.0, 0.0)}
    for ts, doc in tf:
        if ts > t_ns:
            break
        for tr in doc.get("transforms", []):
            p = tr["translation"]
            out[tr["child_frame_id"]] = (p["x"], p["y"], _yaw(tr["rotation"]))
    return out


def _to_world(frame: tuple[float, float, float], x: float, y: float) -> tuple[float, float]:
    fx, fy, fth = frame
    c, s = math.cos(fth), math.sin(fth)
    return fx + c * x - s * y, fy + s * x + c * y


def _rgba(c: dict[str, float]) -> tuple[float, float, float, float]:
    return c.get("r", 0.0), c.get("g", 0.0), c.get("b", 0.0), c.get("a", 1.0)


def _draw_update(ax: Any, update: dict, frames: dict[str, tuple[float, float, float]]) -> None:
    from matplotlib.patches import Ellipse, FancyArrow

    for e in update.get("entities", []):
        fr = frames.get(e.get("frame_id", "world"))
        if fr is None:
            continue
        for a in e.get("arrows", []):
            p, q = a["pose"]["position"], a["pose"]["orientation"]
            x, y = _to_world(fr, p["x"], p["y"])
            th = fr[2] + _yaw(q)
            L = a["shaft_length"] + a["head_length"]
            ax.add_patch(FancyArrow(x, y, L * math.cos(th), L * math.sin(th), width=a["shaft_diameter"],
                                    head_width=a["head_diameter"], head_length=a["head_length"],
                                    length_includes_head=True, color=_rgba(a["color"]), zorder=4))
        for c in e.get("cylinders", []):
            p = c["pose"]["position"]
            x, y = _to_world(fr, p["x"], p["y"])
            ax.scatter([x], [y], s=120, marker="^", color=_rgba(c["color"]), edgecolor="k", zorder=5)
        for s in e.get("spheres", []):
            p = s["pose"]["position"]
            x, y = _to_world(fr, p["x"], p["y"])
            ang = math.degrees(fr[2] + _yaw(s["pose"]["orientation"]))
            ax.add_patch(Ellipse((x, y), s["size"]["x"], s["size"]["y"], angle=ang, color=_rgba(s["color"]), zorder=3))
        for ln in e.get("lines", []):
            pts = [_to_world(fr, q["x"], q["y"]) for q in ln["points"]]
            col = _rgba(ln["color"])
            width = 0.6 * ln.get("thickness", 1.0)
            if ln.get("type") == 2:  # LINE_LIST: pairs
                for i in range(0, len(pts) - 1, 2):
                    ax.plot([pts[i][0], pts[i + 1][0]], [pts[i][1], pts[i + 1][1]], color=col, lw=width, zorder=2)
            else:
                ax.plot([p[0] for p in pts], [p[1] for p in pts], color=col, lw=width, zorder=2)
        for tx in e.get("texts", []):
            p = tx["pose"]["position"]
            x, y = _to_world(fr, p["x"], p["y"])
            ax.annotate(tx["text"], (x, y), xytext=(4, 4), textcoords="offset points", fontsize=8,
                        color=_rgba(tx["color"])[:3], zorder=6)


def draw(path: str | Path, out: str | Path, at_s: list[float] | None = None, dt_s: float = 0.01) -> Path:
    """Write ``out`` (PNG): one panel per simulation time of ``at_s`` (default: a quarter, half and
    the end of the scene), at steps of ``dt_s``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tf, ents, steps = load_scene(path)
    if not ents or not tf or not steps:
        raise ValueError(f"{path}: no {ENTITIES_TOPIC} / {TF_TOPIC} messages (recorded with --no-scene, or "
                         "before the scene existed)")
    last = max(s for _, s in steps)
    if not at_s:
        at_s = [round(last * dt_s * f, 2) for f in (0.25, 0.5, 1.0)]
    fig, axes = plt.subplots(1, len(at_s), figsize=(5.2 * len(at_s), 5.2), squeeze=False)
    for ax, t in zip(axes[0], at_s):
        # the log time of the first emitted step at or after t (the scene is stamped with its tick)
        t_ns = next((ns for ns, s in steps if s * dt_s >= t - 1e-9), steps[-1][0])
        upd = next((d for ts, d in reversed(ents) if ts <= t_ns), ents[0][1])
        frames = _frames_at(tf, t_ns)
        # the true paths so far, thin
        paths: dict[str, list[tuple[float, float]]] = {}
        for ts, doc in tf:
            if ts > t_ns:
                break
            for tr in doc.get("transforms", []):
                if tr["child_frame_id"].startswith("truth/"):
                    p = tr["translation"]
                    paths.setdefault(tr["child_frame_id"], []).append((p["x"], p["y"]))
        for pts in paths.values():
            ax.plot([p[0] for p in pts], [p[1] for p in pts], color="0.75", lw=0.8, zorder=1)
        _draw_update(ax, upd, frames)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.set_title(f"t = {t:.1f} s")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.autoscale_view()
    fig.suptitle(f"{Path(path).parent.name}: scene/entities + scene/tf, from above (Foxglove 3D panel's view)")
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.foxglove.draw", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", help="a bus.mcap with the scene channels")
    p.add_argument("--out", default="scene.png", help="the PNG to write (default scene.png)")
    p.add_argument("--at", default="", metavar="S,S,...",
                   help="simulation seconds, one panel each (default: a quarter, half and the end)")
    a = p.parse_args(argv)
    if not Path(a.log).is_file():
        print(f"error: no such log: {a.log}", file=sys.stderr)
        return 2
    try:
        at = [float(x) for x in a.at.split(",") if x.strip()] if a.at else None
    except ValueError:
        print(f"error: --at must be seconds separated by commas (got {a.at!r})", file=sys.stderr)
        return 2
    try:
        from deploy.logread import load_log

        dt = load_log(a.log).scenario().clock.dt_s
    except Exception:  # a log without a readable scenario: the project's default step
        dt = 0.01
    try:
        out = draw(a.log, a.out, at, dt)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
