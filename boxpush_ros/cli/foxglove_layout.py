"""The Foxglove layout shipped as ``docs/foxglove/layout.json`` (Layouts -> Import from file).

    python -m boxpush_ros.cli.foxglove_layout docs/foxglove/layout.json   # regenerate

The panel configurations are built with the foxglove-sdk's typed layout models
(``foxglove.layouts``: the same keys the app writes) and saved in the app's exported
layout format (``configById`` + the panel arrangement).  A test checks the file against
this module and its topics against a bag and the live bridge.

* 3D panel, top view of the arena in frame ``world``: the scene (arena, goal, obstacles,
  and the box and robots placed by ``/tf``), the box pose, and the robots' sector scans
  (frame ``robot_<i>``, 8 beams of 45 degrees along the box axes).
* Plot of iterations per episode (``/boxpush/episode.data[3]``, against the episode's
  index) and plot of the step reward (``/boxpush/step.data[8]``, against time).
"""

from __future__ import annotations

import json
import sys

from ..team import protocol as P

MAX_ROBOTS = 3
PANEL_3D = "3D!boxpush"
PANEL_ITERATIONS = "Plot!iterations"
PANEL_REWARD = "Plot!reward"


def field_path(topic: str, fields, name: str) -> str:
    """Foxglove message path of a named field of a Float64MultiArray record."""
    return f"{topic}.data[{list(fields).index(name)}]"


def _config(model) -> dict:
    """A foxglove.layouts model as the plain dict the app stores (None fields dropped)."""
    return json.loads(model.to_json())


def build_layout() -> dict:
    import foxglove.layouts as fl
    topics = {
        P.SCENE_TOPIC: fl.BaseRendererRosMarkerTopicSettings(visible=True),
        P.BOX_POSE_TOPIC: fl.BaseRendererPoseTopicSettings(
            visible=True, type="arrow", arrow_scale=(60.0, 8.0, 8.0), color="#f5a623ff"),
    }
    colours = ("#ff4081ff", "#00b8d4ff", "#ffd600ff")
    for i in range(MAX_ROBOTS):
        topics[P.robot_topic(i, "scan")] = fl.BaseRendererLaserScanTopicSettings(
            visible=True, point_size=8.0, point_shape="circle", color_mode="flat",
            flat_color=colours[i], decay_time=0.0)
    three_d = fl.ThreeDeeConfig(
        follow_tf=P.WORLD_FRAME, follow_mode="follow-none",
        camera_state=fl.ThreeDeeCameraState(
            perspective=False, distance=1300.0, phi=0.0, theta_offset=0.0,
            target=(500.0, 350.0, 0.0), target_offset=(0.0, 0.0, 0.0),
            target_orientation=(0.0, 0.0, 0.0, 1.0), fovy=45.0, near=0.5, far=10000.0),
        scene=fl.BaseRendererSceneSettings(
            background_color="#ffffffff",
            transforms=fl.BaseRendererTransforms(show_label=True, axis_size=25.0)),
        transforms={f"frame:{f}": fl.BaseRendererLayerSettingsTransform(visible=True)
                    for f in (P.WORLD_FRAME, P.BOX_FRAME,
                              *(P.robot_frame(i) for i in range(MAX_ROBOTS)))},
        layers={"grid": fl.BaseRendererGridLayerSettings(
            visible=True, layer_id="foxglove.Grid", instance_id="grid", label="Grid",
            frame_id=P.WORLD_FRAME, size=1000.0, divisions=10, line_width=1.0,
            color="#24242440", position=(500.0, 350.0, 0.0), rotation=(0.0, 0.0, 0.0))},
        topics=topics)
    iterations = fl.PlotConfig(
        paths=[fl.PlotSeries(value=field_path(P.EPISODE_TOPIC, P.EPISODE_FIELDS, "iterations"),
                             label="iterations per episode", enabled=True,
                             timestamp_method="receiveTime")],
        x_axis_val="index", x_axis_label="episode (in arrival order)",
        y_axis_label="iterations", show_legend=True, legend_display="floating")
    reward = fl.PlotConfig(
        paths=[fl.PlotSeries(value=field_path(P.STEP_TOPIC, P.STEP_FIELDS, "reward"),
                             label="step reward", enabled=True, timestamp_method="receiveTime")],
        x_axis_val="timestamp", x_axis_label="simulated time",
        y_axis_label="reward", show_legend=True, legend_display="floating")
    return {
        "configById": {PANEL_3D: _config(three_d), PANEL_ITERATIONS: _config(iterations),
                       PANEL_REWARD: _config(reward)},
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1.0},
        "layout": {"direction": "row", "splitPercentage": 60, "first": PANEL_3D,
                   "second": {"direction": "column", "first": PANEL_ITERATIONS,
                              "second": PANEL_REWARD}},
    }


def layout_text() -> str:
    return json.dumps(build_layout(), indent=2, sort_keys=True) + "\n"


def layout_topics(layout: dict) -> set:
    """Every topic a layout refers to: 3D panel topics and the plots' message paths."""
    out = set()
    for config in layout["configById"].values():
        out.update(config.get("topics", {}))
        for series in config.get("paths", []):
            out.add(series["value"].split(".", 1)[0])
    return out


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m boxpush_ros.cli.foxglove_layout OUT.json", file=sys.stderr)
        return 2
    with open(args[0], "w") as f:
        f.write(layout_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
