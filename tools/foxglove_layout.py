#!/usr/bin/env python3
"""Writes configs/foxglove/rtctl-layout.json with Foxglove's own layout classes.

The layout a recording of rtctl opens with in Foxglove (Layouts → Import from file): the rig
in 3D (the /scene channel), x_c within the track, θ, torque commanded vs actual, x'Px with
the certified set and the ultimate bound, the loop's wake error, and the event log.
Needs `pip install foxglove-sdk` (a design-time tool: the daemon does not).

    python3 tools/foxglove_layout.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import foxglove.layouts as fl

OUT = Path(__file__).resolve().parent.parent / "configs" / "foxglove" / "rtctl-layout.json"
TRACK_HALF_M = 0.15  # the paper's track; the 3D panel draws this rig's own soft/hard limits


def plot(title: str, *series: tuple[str, str], y_min: float | None = None,
         y_max: float | None = None, y_label: str = "") -> fl.SplitItem:
    return fl.SplitItem(content=fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=path, label=label) for path, label in series],
        min_y_value=y_min, max_y_value=y_max, y_axis_label=y_label, show_legend=True)))


def layout() -> fl.Layout:
    plots = fl.SplitContainer(direction="column", items=[
        plot("cart position x_c (m), the track's ends as the axis", ("/state.x_c_m", "x_c (m)"),
             y_min=-TRACK_HALF_M, y_max=TRACK_HALF_M, y_label="m"),
        plot("stick angle theta (rad)", ("/state.theta_rad", "theta (rad)"), y_label="rad"),
        plot("torque (N*m)", ("/command.torque_cmd_Nm", "commanded"),
             ("/command.torque_actual_Nm", "actual (0x6077)"), y_label="N*m"),
        # tau_inv from /status (10 Hz) draws a line; /gains has one message per swap.
        plot("x'Px: the certified set is 1, the ultimate bound tau_inv",
             ("/state.xPx", "x'Px (estimate)"), ("/status.tau_inv", "tau_inv"), y_min=0.0),
        plot("loop wake error (us)", ("/timing.wake_error_us", "wake error (us)"),
             y_label="us"),
    ])
    scene = fl.ThreeDeePanel(config=fl.ThreeDeeConfig(
        fixed_frame="world", follow_tf="platform",
        topics={"/scene": fl.BaseRendererSceneUpdateTopicSettings(visible=True)}))
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=2, content=scene),
        fl.SplitItem(proportion=1, content=fl.LogPanel(
            title="events", config=fl.LogConfig(topic_to_render="/log"))),
    ])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=plots), fl.SplitItem(proportion=2, content=right)]))


def main() -> int:
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(json.loads(layout().to_json()), indent=2) + "\n")
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
