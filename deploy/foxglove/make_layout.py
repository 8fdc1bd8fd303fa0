"""Write the Foxglove layout shipped in the repo: ``deploy/foxglove/formation_layout.json``.

    python -m deploy.foxglove.make_layout            # rewrite it (needs the 'live' extra: foxglove-sdk)
    python -m deploy.foxglove.make_layout --check    # exit 1 if the committed file differs

The layout is built with foxglove-sdk's own layout types (``foxglove.layouts``), so its JSON is
the format the SDK documents: a 3D panel (top, 2D view from above, fixed and display frame
``world``) on ``scene/tf`` + ``scene/entities``; under it a plot of every follower's
``true rho - rho_des`` from ``scene/formation`` (robots 2-4, the paper's followers) and
one of the estimation errors (UKF rho - true rho; the leader's position error). In Foxglove:
Layouts -> Import from file. Topic names are quoted in the plot paths (``"scene/formation".x``):
the log's topics have no leading slash (docs/foxglove.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from deploy.foxglove.scene import ENTITIES_TOPIC, ERRORS_TOPIC, TF_TOPIC, WORLD_FRAME

__all__ = ["LAYOUT", "build", "main"]

LAYOUT = Path(__file__).resolve().parent / "formation_layout.json"
FOLLOWERS = range(2, 5)  # the paper scenarios' followers; add series for larger formations


def build() -> str:
    import foxglove.layouts as fl

    def series(field: str, rid: int) -> "fl.PlotSeries":
        return fl.PlotSeries(value=f'"{ERRORS_TOPIC}".{field}.robot{rid}', label=f"R{rid}",
                             timestamp_method="receiveTime")

    three_d = fl.ThreeDeePanel(
        title="formation (truth solid, estimate translucent)",
        config=fl.ThreeDeeConfig(
            follow_tf=WORLD_FRAME, fixed_frame=WORLD_FRAME, follow_mode="follow-none",
            camera_state=fl.ThreeDeeCameraState(perspective=False, distance=8.0),
            layers={"grid": fl.BaseRendererGridLayerSettings(visible=True, frame_id=WORLD_FRAME, size=10.0,
                                                             divisions=20)},
            topics={ENTITIES_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                    TF_TOPIC: fl.BaseRendererBaseSettings(visible=True)},
        ),
    )
    rho = fl.PlotPanel(title="true rho - rho_des (m)",
                       config=fl.PlotConfig(paths=[series("rho_err_m", r) for r in FOLLOWERS]))
    est = fl.PlotPanel(title="estimation errors (m): UKF rho - true rho, leader position",
                       config=fl.PlotConfig(paths=[series("rho_est_err_m", r) for r in FOLLOWERS]
                                            + [fl.PlotSeries(value=f'"{ERRORS_TOPIC}".leader_pos_err_m.robot1',
                                                             label="leader |PF - truth|",
                                                             timestamp_method="receiveTime")]))
    layout = fl.Layout(content=fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=3, content=three_d),
        fl.SplitItem(proportion=2, content=fl.SplitContainer(direction="row", items=[
            fl.SplitItem(content=rho), fl.SplitItem(content=est)])),
    ]))
    import json

    return json.dumps(json.loads(layout.to_json()), indent=1) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.foxglove.make_layout", description=__doc__.split("\n\n")[0],
                                epilog=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--check", action="store_true", help="compare with the committed layout instead of writing it")
    args = p.parse_args(argv)
    try:
        import foxglove.layouts  # noqa: F401
    except ImportError:
        print("error: foxglove-sdk is not installed: pip install -e '.[live]' (the 'live' extra)", file=sys.stderr)
        return 2
    text = build()
    if args.check:
        if not LAYOUT.is_file() or LAYOUT.read_text() != text:
            print(f"{LAYOUT} differs from what make_layout builds (rerun without --check)", file=sys.stderr)
            return 1
        return 0
    LAYOUT.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
