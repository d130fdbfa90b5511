"""The Foxglove layout shipped as ``docs/foxglove_layout.json``: the panels that show a run,
built with the Foxglove SDK's typed layouts (``foxglove.layouts``), for a live view
(``safeform run --live``) and a ``run.mcap`` alike.

- a 3D panel on ``/viz/scene`` (the robots, safety discs, formation and reference), seen from
  above in the frame ``world``, centred where the paper scenarios run (``VIEW_CENTRE_M``; pan
  and zoom for others);
- a plot of the distances: the smallest pair distance over each step and the formation error
  (m), with the scenario's ``d_min`` to read them against in the parameters panel;
- a plot of the steps: the largest ADMM round count, the step latency (ms), the controls
  braking and those the sim did not apply as committed;
- the run's log (``/run/events``: joins, losses, crashes, faults, commands) and the run's
  parameters.

``python -m coordinator.record.layout`` prints it; a test keeps the shipped file equal to it.
"""

from __future__ import annotations

import json

import foxglove.layouts as fl

from coordinator.record.channels import TOPIC_EVENTS, TOPIC_METRICS
from coordinator.record.foxglove import FRAME_ID, TOPIC_SCENE

VIEW_CENTRE_M = (5.0, 5.0, 0.0)
VIEW_DISTANCE_M = 30.0


def _series(field: str, label: str) -> fl.PlotSeries:
    # Plotted against the message's log time: the tick's receive time, as in a recording.
    return fl.PlotSeries(value=f"{TOPIC_METRICS}.{field}", label=label, enabled=True,
                         timestamp_method="receiveTime")


def run_layout() -> fl.Layout:
    scene = fl.ThreeDeePanel(
        title="formation",
        config=fl.ThreeDeeConfig(
            follow_tf=FRAME_ID, follow_mode="follow-none",
            topics={TOPIC_SCENE: fl.BaseRendererSceneUpdateTopicSettings(visible=True)},
            camera_state=fl.ThreeDeeCameraState(perspective=False, distance=VIEW_DISTANCE_M,
                                                phi=0.0, target=VIEW_CENTRE_M)))
    distances = fl.PlotPanel(title="distances (m)", config=fl.PlotConfig(paths=[
        _series("min_pair_distance_m", "min pair distance (m)"),
        _series("formation_error_m", "formation error (m)")]))
    steps = fl.PlotPanel(title="steps", config=fl.PlotConfig(paths=[
        _series("max_rounds", "ADMM rounds (max)"),
        _series("step_latency_ms", "step latency (ms)"),
        _series("braking_controls", "braking controls"),
        _series("overridden_controls", "controls not applied as committed")]))
    log = fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render=TOPIC_EVENTS))
    side = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=distances), fl.SplitItem(content=steps),
        fl.SplitItem(content=log), fl.SplitItem(proportion=0.6, content=fl.ParametersPanel())])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=scene), fl.SplitItem(proportion=2, content=side)]))


def layout_json() -> str:
    """The layout as the shipped file holds it (indented, one newline at the end)."""
    return json.dumps(json.loads(run_layout().to_json()), indent=2) + "\n"


if __name__ == "__main__":
    print(layout_json(), end="")
