"""The Foxglove layout the package ships (ROS-free).

``share/carry_follower/foxglove/carry_follower_layout.json`` is
:func:`layout` written out (``python -m carry_follower.foxglove_layout
--write``; a test checks the shipped file equals it).  It is the layout
format Foxglove exports and imports (Layouts -> Import from file): a 3D
panel with the controller's ``~/markers`` in ``odom``, plots of D against
the band, v and omega against their bounds, the wheel torques, and the
diagnostics.  The plots take the status record's fields by index
(``/follower_controller/status.data[i]``, ``i`` from
:data:`carry_follower.control.status.STATUS_FIELDS`) and use the receive (log)
time, so the same layout serves a live run (``run_scenario --foxglove``)
and a recorded bag.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..control.status import STATUS_FIELDS

STATUS = "/follower_controller/status"
MARKERS = "/follower_controller/markers"
TORQUES = "/follower/wheel_torques"
DIAGNOSTICS = "/diagnostics"
LAYOUT_FILE = "carry_follower_layout.json"
#: Where the file lives in the source tree (installed to share/).
SOURCE_PATH = Path(__file__).resolve().parents[2] / "foxglove" / LAYOUT_FILE

COLORS = {"value": "#1f77b4", "edge": "#d62728", "target": "#2ca02c",
          "ref": "#9467bd", "right": "#ff7f0e", "left": "#17becf"}


def status_path(field: str) -> str:
    """The message path of a status field."""
    return f"{STATUS}.data[{STATUS_FIELDS.index(field)}]"


def _series(value: str, label: str, color: str) -> dict:
    return {"value": value, "enabled": True, "timestampMethod": "receiveTime",
            "label": label, "color": color}


def _plot(title: str, series: list[dict]) -> dict:
    return {"paths": series, "showXAxisLabels": True, "showYAxisLabels": True,
            "showLegend": True, "legendDisplay": "floating",
            "showPlotValuesInLegend": True, "isSynced": True,
            "xAxisVal": "timestamp", "sidebarDimension": 240,
            "foxglovePanelTitle": title}


#: Panel id -> (title, {label: status field or message path}).
PLOTS = {
    "Plot!distance": ("D against the band [m]", [
        ("D", "distance", "value"), ("D_min", "d_min", "edge"),
        ("D_max", "d_max", "edge"), ("D^d", "d_des", "target")]),
    "Plot!v": ("v against its bounds [m/s]", [
        ("v", "v", "value"), ("v_min", "v_min", "edge"),
        ("v_max", "v_max", "edge"), ("v_ref", "v_ref", "ref")]),
    "Plot!omega": ("omega against its bounds [rad/s]", [
        ("omega", "omega", "value"), ("omega_min", "omega_min", "edge"),
        ("omega_max", "omega_max", "edge"), ("omega_ref", "omega_ref",
                                             "ref")]),
    "Plot!torques": ("wheel torques [N m]", [
        ("u_right (status)", "torque_right", "right"),
        ("u_left (status)", "torque_left", "left")]),
}
THREE_D = "3D!markers"
DIAG = "DiagnosticSummary!controller"


def layout(frame: str = "odom") -> dict:
    config = {
        THREE_D: {
            "foxglovePanelTitle": "band, predicted paths, D",
            "followTf": frame, "followMode": "follow-none",
            "scene": {"transforms": {"visible": False}},
            "transforms": {}, "layers": {
                "grid": {"visible": True, "layerId": "foxglove.Grid",
                         "frameId": frame, "size": 10, "divisions": 20,
                         "lineWidth": 1, "color": "#248eff40",
                         "position": [0, 0, 0], "rotation": [0, 0, 0]}},
            "topics": {MARKERS: {"visible": True}},
            "cameraState": {"perspective": False, "distance": 6.0,
                            "phi": 0.0, "thetaOffset": 90.0,
                            "targetOffset": [0, 0, 0], "target": [0, 0, 0],
                            "targetOrientation": [0, 0, 0, 1],
                            "fovy": 45, "near": 0.01, "far": 1000},
            "publish": {"type": "point", "poseTopic": "/move_base_simple/goal",
                        "pointTopic": "/clicked_point",
                        "poseEstimateTopic": "/initialpose"},
            "imageMode": {},
        },
        DIAG: {"foxglovePanelTitle": "diagnostics", "topicToRender":
               DIAGNOSTICS, "sortByLevel": True, "pinnedIds": [],
               "hardwareIdFilter": ""},
    }
    for pid, (title, series) in PLOTS.items():
        config[pid] = _plot(title, [_series(status_path(f), label,
                                            COLORS[c])
                                    for label, f, c in series])
    # The torques as the robot receives them, in wheel_joints order.
    config["Plot!torques"]["paths"] += [
        _series(f"{TORQUES}.data[0]", "wheel_torques[0]", "#7f7f7f"),
        _series(f"{TORQUES}.data[1]", "wheel_torques[1]", "#bcbd22")]
    tree = {
        "direction": "row", "splitPercentage": 45,
        "first": {"direction": "column", "splitPercentage": 75,
                  "first": THREE_D, "second": DIAG},
        "second": {"direction": "column", "splitPercentage": 50,
                   "first": {"direction": "column", "splitPercentage": 50,
                             "first": "Plot!distance", "second": "Plot!v"},
                   "second": {"direction": "column", "splitPercentage": 50,
                              "first": "Plot!omega",
                              "second": "Plot!torques"}},
    }
    return {"configById": config, "globalVariables": {}, "userNodes": {},
            "linkedGlobalVariables": [],
            "playbackConfig": {"speed": 1.0}, "layout": tree}


def layout_text() -> str:
    return json.dumps(layout(), indent=2, sort_keys=True) + "\n"


def plotted_topics(data: dict) -> set[str]:
    """The topics a layout's plots and 3D panel read."""
    out = set()
    for pid, cfg in data["configById"].items():
        for s in cfg.get("paths", []):
            value = s["value"]
            out.add(value[:value.index(".")] if "." in value else value)
        out.update(cfg.get("topics", {}))
        if cfg.get("topicToRender"):
            out.add(cfg["topicToRender"])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description="Print (or --write) the shipped Foxglove layout.")
    ap.add_argument("--write", action="store_true",
                    help=f"write it to {SOURCE_PATH}")
    args = ap.parse_args(argv)
    if args.write:
        SOURCE_PATH.parent.mkdir(parents=True, exist_ok=True)
        SOURCE_PATH.write_text(layout_text())
        print(f"wrote {SOURCE_PATH}")
    else:
        sys.stdout.write(layout_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
