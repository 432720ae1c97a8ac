"""The shipped Foxglove layout ``config/foxglove-layout.json``, built with ``foxglove.layouts``.

Panels (the topics of a recording, also served live by :mod:`rtctrl.telemetry.foxglove_live`):

* 3D on ``/rtctrl/scene`` (fixed frame ``world``, seen from above) with the ``/rtctrl/tf`` tool frame;
* plot of the tracking error e = y - r (mm, x, y and |e|): a user script over ``/rtctrl/cycle``
  (output topic :data:`ERROR_TOPIC`);
* plot of the four torques ``/rtctrl/cycle.u[i]`` (N m);
* plot of the timing: wake-up lateness, compute and read-to-write durations (s) of ``/rtctrl/cycle``;
* Log on ``/rtctrl/log``.

``python -m rtctrl.recording.layout --write`` regenerates the file (tests/test_recording_layout.py checks
that it is up to date and that every topic and field it names exists).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import foxglove.layouts as fl

from rtctrl.recording.schemas import CYCLE_TOPIC, LOG_TOPIC, SCENE_TOPIC, STATUS_TOPIC, TF_TOPIC

#: where the layout ships: rtctrl/configs (in a checkout the symlink to config/, in the wheel a copy)
LAYOUT_FILE = Path(__file__).resolve().parents[1] / "configs" / "foxglove-layout.json"
#: output topic of the tracking-error user script (Foxglove requires the /studio_script/ prefix)
ERROR_TOPIC = "/studio_script/rtctrl/tracking_error"

_ERROR_SCRIPT = f"""// rtctrl: tracking error e = y - r of every cycle, in mm (y measured, r reference; both m)
import {{ Input }} from "./types";

type Cycle = {{ y: number[]; r: number[] }};
type Output = {{ ex_mm: number; ey_mm: number; norm_mm: number }};

export const inputs = ["{CYCLE_TOPIC}"];
export const output = "{ERROR_TOPIC}";

export default function script(event: Input<"{CYCLE_TOPIC}">): Output {{
  const m = event.message as unknown as Cycle;
  const ex = (m.y[0] - m.r[0]) * 1000;
  const ey = (m.y[1] - m.r[1]) * 1000;
  return {{ ex_mm: ex, ey_mm: ey, norm_mm: Math.hypot(ex, ey) }};
}}
"""


def _plot(title: str, series: list[tuple[str, str]], y_label: str) -> fl.PlotPanel:
    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=v, label=label, enabled=True, timestamp_method="receiveTime")
               for v, label in series],
        show_legend=True, legend_display="floating", y_axis_label=y_label, is_synced=True))


def foxglove_layout() -> fl.Layout:
    """The layout (see the module docstring)."""
    scene = fl.ThreeDeePanel(title="robot", config=fl.ThreeDeeConfig(
        topics={SCENE_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True)},
        fixed_frame="world", follow_mode="follow-none",
        camera_state=fl.ThreeDeeCameraState(distance=1.6, perspective=False, phi=0.0, theta_offset=0.0,
                                            target=(0.0, 0.0, 0.0))))
    error = _plot("tracking error", [(f"{ERROR_TOPIC}.ex_mm", "e_x"), (f"{ERROR_TOPIC}.ey_mm", "e_y"),
                                     (f"{ERROR_TOPIC}.norm_mm", "|e|")], "mm")
    torque = _plot("torque", [(f"{CYCLE_TOPIC}.u[{i}]", f"u{i + 1}") for i in range(4)], "N m")
    timing = _plot("timing", [(f"{CYCLE_TOPIC}.lateness", "lateness"), (f"{CYCLE_TOPIC}.d_compute", "compute"),
                              (f"{CYCLE_TOPIC}.d_total", "read to write")], "s")
    log = fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render=LOG_TOPIC, show_level=True,
                                                          show_name=True, show_time=True))
    plots = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=error), fl.SplitItem(content=torque), fl.SplitItem(content=timing),
        fl.SplitItem(content=log)])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=1.2, content=scene), fl.SplitItem(proportion=1.0, content=plots)]),
        user_scripts={"rtctrl-tracking-error": fl.UserScript(name="rtctrl tracking error", source_code=_ERROR_SCRIPT)})


def layout_text() -> str:
    """The layout file's text: indented JSON, one trailing newline."""
    return json.dumps(json.loads(foxglove_layout().to_json()), indent=2) + "\n"


#: topics the layout names that a recording (or the live server) carries
TOPICS = (SCENE_TOPIC, TF_TOPIC, CYCLE_TOPIC, STATUS_TOPIC, LOG_TOPIC)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="write or check config/foxglove-layout.json")
    ap.add_argument("--write", action="store_true", help=f"write {LAYOUT_FILE}")
    args = ap.parse_args(argv)
    if args.write:
        LAYOUT_FILE.write_text(layout_text())
        return 0
    current = LAYOUT_FILE.read_text() if LAYOUT_FILE.exists() else ""
    print("up to date" if current == layout_text() else f"{LAYOUT_FILE} is out of date: run with --write")
    return 0 if current == layout_text() else 1


if __name__ == "__main__":
    raise SystemExit(main())
