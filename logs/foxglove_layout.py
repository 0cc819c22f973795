"""The Foxglove layout shipped with ddmr-hil (logs/foxglove_layout.json), built with foxglove-sdk's
``foxglove.layouts``: a 3D view of the robot on its paths, the position error, the torques, and the
CAN frames and controller state as they were recorded.

``python -m logs.foxglove_layout`` prints it; the shipped JSON file is that output (a test checks).
In Foxglove: open the run's .mcap, then Layouts -> Import from file... -> logs/foxglove_layout.json
(``python -c "import logs.foxglove_layout as l; print(l.LAYOUT_PATH)"`` prints where it is installed).
"""
from __future__ import annotations

import json
from pathlib import Path

from .topics import (CAN_RAW, CONTROLLER_STATE, DRIVE_STATUS, FOXGLOVE_REFERENCE_POSE, FOXGLOVE_ROBOT_POSE,
                     FOXGLOVE_SCENE, PLANT_STATE, WORLD_FRAME)

__all__ = ["LAYOUT_PATH", "build", "layout_json"]

LAYOUT_PATH = Path(__file__).with_name("foxglove_layout.json")


def build():
    """The layout as a foxglove.layouts.Layout."""
    import foxglove.layouts as fl

    def plot(title: str, *series: tuple[str, str]) -> fl.PlotPanel:
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=path, label=label, enabled=True) for path, label in series],
            show_legend=True))

    three_d = fl.ThreeDeePanel(title="Robot and paths", config=fl.ThreeDeeConfig(
        follow_tf=WORLD_FRAME,
        topics={
            FOXGLOVE_SCENE: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
            FOXGLOVE_ROBOT_POSE: fl.BaseRendererPoseTopicSettings(visible=True, type="arrow", color="#3973e6"),
            FOXGLOVE_REFERENCE_POSE: fl.BaseRendererPoseTopicSettings(visible=True, type="arrow", color="#e64d33"),
        },
        layers={"grid": fl.BaseRendererGridLayerSettings(visible=True, frame_id=WORLD_FRAME)}))
    error = plot("Position error (m)", (f"{CONTROLLER_STATE}.ex", "e_x"), (f"{CONTROLLER_STATE}.ey", "e_y"))
    torque = plot("Torques (N m)", (f"{PLANT_STATE}.tau_L", "applied L"), (f"{PLANT_STATE}.tau_R", "applied R"),
                  (f"{CONTROLLER_STATE}.tau_L", "commanded L"), (f"{CONTROLLER_STATE}.tau_R", "commanded R"))
    sliding = plot("Sliding variables", (f"{CONTROLLER_STATE}.s_v", "s_v"), (f"{CONTROLLER_STATE}.s_w", "s_w"))
    can = fl.RawMessagesPanel(title="CAN frames", config=fl.RawMessagesConfig(topic_path=CAN_RAW))
    state = fl.RawMessagesPanel(title="Controller state", config=fl.RawMessagesConfig(topic_path=CONTROLLER_STATE))
    drive = fl.RawMessagesPanel(title="Drive status", config=fl.RawMessagesConfig(topic_path=DRIVE_STATUS))
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=error), fl.SplitItem(content=torque), fl.SplitItem(content=sliding),
        fl.SplitItem(content=fl.SplitContainer(direction="row", items=[
            fl.SplitItem(content=can), fl.SplitItem(content=state), fl.SplitItem(content=drive)]))])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=1.2, content=three_d), fl.SplitItem(proportion=1, content=right)]))


def layout_json() -> str:
    """The layout as the JSON text of the shipped file (indented, one trailing newline)."""
    return json.dumps(json.loads(build().to_json()), indent=2) + "\n"


if __name__ == "__main__":
    print(layout_json(), end="")
