"""The Foxglove layout of the graph (docs/foxglove/ccisac.json): camera, 3-D scene, angle and beam plots.

``python -m ccisac_bringup.foxglove_layout --write docs/foxglove/ccisac.json`` writes it (the file is checked
against this module by tests/integration/test_foxglove_bridge.py); in the Foxglove app: Layout > Import from file.

The file is the app's layout export format (``configById``: each panel's settings by ``Type!id``, ``layout``:
the split tree, ``userNodes``: user scripts); each panel's settings are built with ``foxglove.layouts``, the
foxglove-sdk's typed panel configs, so their keys are the app's. Panels (docs/graph.md, "Foxglove"):

* **camera**: ``/ccisac/camera/image/compressed`` with its ``camera_info`` and the detection's box
  (``/ccisac/camera/detection_box``);
* **scene**: the 3-D panel in ``bs_enu``: the transforms (BS, camera, UAV), the camera frustum and the BS's
  markers of each slot (scanned beams, chosen beam, VSI / ESI / MSI rays);
* **theta** and **phi**: the BS azimuth and elevation [rad] of the truth (a user script from
  ``/ccisac/truth``: ``frames.enu_to_bs_polar`` in TypeScript), the VSI, the ESI and the MSI (a record that is
  not valid reads 0);
* **beams**: beams illuminated per slot, the phase (0 idle, 1 search, 2 track, 3 lost) and the hit flag.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ccisac_msgs_py import frames, topics
from ccisac_msgs_py.convert import RECORD_FIELDS
from ccisac_msgs_py.types import Phase

#: Output topic of the truth-angles user script (the app's user scripts publish under /studio_script/).
TRUTH_ANGLES_TOPIC = "/studio_script/ccisac_truth_angles"
#: The user script: BS polar angles of the truth (ccisac_msgs_py.frames: theta = atan2(E, N) in [0, 2 pi),
#: phi = asin(U / d)), stamped with the truth's header.
TRUTH_ANGLES_SCRIPT = f"""// BS polar coordinates of the UAV truth (ccisac_msgs_py.frames, paper eqs. (4)-(6)).
import {{ Input }} from "./types";

export const inputs = ["{topics.TRUTH.name}"];
export const output = "{TRUTH_ANGLES_TOPIC}";

type Output = {{
  header: {{ stamp: {{ sec: number; nanosec: number }}; frame_id: string }};
  theta_rad: number;
  phi_rad: number;
  range_m: number;
}};

export default function script(event: Input<"{topics.TRUTH.name}">): Output {{
  const p = event.message.pose.pose.position;
  const d = Math.hypot(p.x, p.y, p.z);
  let theta = Math.atan2(p.x, p.y);
  if (theta < 0) {{
    theta += 2 * Math.PI;
  }}
  return {{ header: event.message.header, theta_rad: theta, phi_rad: d > 0 ? Math.asin(p.z / d) : 0, range_m: d }};
}}
"""
#: Series colours (the marker colours of ccisac_msgs_py.spatial.COLOURS for VSI / ESI / MSI).
SERIES_COLOURS = {"truth": "#e0e0e0", "vsi": "#3380ff", "esi": "#ff9919", "msi": "#cc40e6"}


def field(topic: topics.Topic, kind: str, name: str) -> str:
    """Message path of a named field of a JointState record: ``/topic.position[i]`` (convert.RECORD_FIELDS)."""
    return f"{topic.name}.position[{RECORD_FIELDS[kind].index(name)}]"


def _config(obj) -> dict:
    return json.loads(obj.to_json())


def panels() -> dict[str, dict]:
    """``configById``: each panel's settings."""
    import foxglove.layouts as fl

    camera = fl.ImageConfig(
        image_mode=fl.ImageModeConfig(
            image_topic=topics.IMAGE_COMPRESSED.name,
            calibration_topic=topics.CAMERA_INFO.name,
            annotations={topics.DETECTION_BOX.name: fl.ImageAnnotationSettings(visible=True)},
        ),
    )
    scene = fl.ThreeDeeConfig(
        follow_tf=frames.BS_FRAME,
        follow_mode="follow-none",
        camera_state=fl.ThreeDeeCameraState(distance=320.0, perspective=True, phi=55.0, theta_offset=135.0,
                                            target=(0.0, 0.0, 0.0), target_offset=(40.0, -40.0, 30.0),
                                            target_orientation=(0.0, 0.0, 0.0, 1.0), fovy=45.0, near=0.5, far=5000.0),
        scene=fl.BaseRendererSceneSettings(
            transforms=fl.BaseRendererTransforms(show_label=True, label_size=3.0, axis_size=8.0)),
        layers={"grid": fl.BaseRendererGridLayerSettings(
            visible=True, instance_id="grid", layer_id="foxglove.Grid", label="Grid (10 m)", frame_id=frames.BS_FRAME,
            size=300.0, divisions=30, line_width=1.0, color="#248eff40", position=(0.0, 0.0, 0.0),
            rotation=(0.0, 0.0, 0.0), order=1)},
        topics={
            topics.BS_MARKERS.name: fl.BaseRendererRosMarkerTopicSettings(visible=True),
            topics.CAMERA_FRUSTUM.name: fl.BaseRendererRosMarkerTopicSettings(visible=True),
            topics.TF_CAMERA.name: fl.BaseRendererRosMarkerTopicSettings(visible=True),
            topics.TF_UAV.name: fl.BaseRendererRosMarkerTopicSettings(visible=True),
        },
    )

    def angle_plot(name: str, axis: str, vsi: str, esi: str, msi: str) -> dict:
        series = [
            fl.PlotSeries(value=f"{TRUTH_ANGLES_TOPIC}.{name}", label=f"truth {name}", color=SERIES_COLOURS["truth"],
                          timestamp_method="headerStamp", enabled=True),
            fl.PlotSeries(value=field(topics.VSI, "vsi", vsi), label=f"VSI {name}", color=SERIES_COLOURS["vsi"],
                          timestamp_method="headerStamp", enabled=True),
            fl.PlotSeries(value=field(topics.ESI, "esi", esi), label=f"ESI {name}", color=SERIES_COLOURS["esi"],
                          timestamp_method="headerStamp", enabled=True),
            fl.PlotSeries(value=field(topics.MSI, "msi", msi), label=f"MSI {name}", color=SERIES_COLOURS["msi"],
                          timestamp_method="headerStamp", enabled=True),
        ]
        return _config(fl.PlotConfig(paths=series, show_legend=True, legend_display="floating", is_synced=True,
                                     x_axis_val="timestamp", y_axis_label=f"{axis} [rad]"))

    phases = ", ".join(f"{int(p)} {p.name.lower()}" for p in Phase)
    beams = fl.PlotConfig(
        paths=[fl.PlotSeries(value=field(topics.BEAM, "beam", "beams_scanned"), label="beams scanned",
                             timestamp_method="headerStamp", enabled=True),
               fl.PlotSeries(value=field(topics.BEAM, "beam", "phase"), label=f"phase ({phases})",
                             timestamp_method="headerStamp", enabled=True),
               fl.PlotSeries(value=field(topics.BEAM, "beam", "hit"), label="hit",
                             timestamp_method="headerStamp", enabled=True)],
        show_legend=True, legend_display="floating", is_synced=True, x_axis_val="timestamp",
        y_axis_label="beams per slot / phase")
    return {
        "Image!ccisac-camera": _config(camera),
        "3D!ccisac-scene": _config(scene),
        "Plot!ccisac-theta": angle_plot("theta_rad", "BS azimuth theta", "theta_rad", "theta_rad", "theta_rad"),
        "Plot!ccisac-phi": angle_plot("phi_rad", "BS elevation phi", "phi_rad", "phi_rad", "phi_rad"),
        "Plot!ccisac-beams": _config(beams),
    }


def layout() -> dict:
    """The whole layout file (module docstring)."""
    return {
        "configById": panels(),
        "globalVariables": {},
        "userNodes": {"ccisac-truth-angles": {"name": "ccisac truth angles", "sourceCode": TRUTH_ANGLES_SCRIPT}},
        "linkedGlobalVariables": [],
        "playbackConfig": {"speed": 1},
        "layout": {
            "direction": "row",
            "splitPercentage": 58,
            "first": {"direction": "column", "splitPercentage": 42, "first": "Image!ccisac-camera",
                      "second": "3D!ccisac-scene"},
            "second": {"direction": "column", "splitPercentage": 34, "first": "Plot!ccisac-theta",
                       "second": {"direction": "column", "splitPercentage": 50, "first": "Plot!ccisac-phi",
                                  "second": "Plot!ccisac-beams"}},
        },
    }


def render() -> str:
    return json.dumps(layout(), indent=2) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ccisac_bringup.foxglove_layout", description=__doc__.split("\n")[0])
    p.add_argument("--write", type=Path, help="write the layout here (default: print it)")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if args.write is None:
        sys.stdout.write(render())
        return 0
    args.write.parent.mkdir(parents=True, exist_ok=True)
    args.write.write_text(render())
    print(f"wrote {args.write}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
