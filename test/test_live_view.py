"""The live view and what a drive leaves for the viewers: a plain
WebSocket client speaking the Foxglove protocol (not the server's library)
connects to ``run_scenario --foxglove`` while the demo's drive plays,
subscribes to the markers and the status and decodes them; the bag of the
same run holds the markers (right frame, the three kinds) for an
independent reader, ``analyze_bag`` ignores them, and the shipped Foxglove
layout plots topics that are in the bag."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from carry_follower.io import foxglove_layout as fl
from carry_follower.io import markers as mk
from carry_follower.params import load_config
from carry_follower.control import status as st
from carry_follower.tools.run_scenario import TOPICS

from domains import next_domain_id
from foxglove_client import collect
from test_orchestrator import reap, rosbags_messages, run_tool

pytestmark = pytest.mark.ros

WATCHED = ["/follower_controller/markers", "/follower_controller/status"]


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """The demo's drive (lockstep s_curve, band [0.45, 0.55]), its first
    8 s (two arcs: 80 marker arrays at 10 Hz for a client that takes 40),
    recorded and served live on a free port; a client collects while it
    plays."""
    d = tmp_path_factory.mktemp("live")
    env = os.environ.copy()
    env["ROS_DOMAIN_ID"] = str(next_domain_id())
    err_path = d / "run_scenario.stderr"
    with open(err_path, "w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "carry_follower.tools.run_scenario",
             "--scenario", "s_curve", "--dmin", "0.45", "--dmax", "0.55",
             "--duration", "8",
             "--record", str(d / "bag"), "--foxglove", "0",
             "--foxglove-wait", "30", "--quiet"],
            env=env, stdout=subprocess.PIPE, stderr=err, text=True)
    url = None
    try:
        deadline = time.monotonic() + 60.0
        while url is None and time.monotonic() < deadline \
                and proc.poll() is None:
            m = re.search(r"live view on (ws://127\.0\.0\.1:\d+)",
                          err_path.read_text())
            url = m.group(1) if m else None
            time.sleep(0.05)
        assert url, err_path.read_text()
        info, channels, got, proto = collect(url, WATCHED, want=40,
                                             timeout_s=60.0)
        out, _ = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            reap(proc)
    assert proc.returncode == 0, err_path.read_text()
    return {"dir": d, "info": info, "channels": channels, "got": got,
            "proto": proto, "stdout": out}


def test_a_foxglove_client_decodes_markers_and_status_live(live_run):
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray
    from visualization_msgs.msg import Marker, MarkerArray

    r = live_run
    assert r["proto"] in ("foxglove.sdk.v1", "foxglove.websocket.v1")
    assert r["info"] and r["info"]["name"] == "carry_follower"
    # Every recorded topic is advertised as ROS 2 CDR with its .msg schema.
    for topic, type_name in TOPICS.items():
        ch = r["channels"][topic]
        assert ch["encoding"] == "cdr"
        assert ch["schemaEncoding"] == "ros2msg"
        assert ch["schemaName"] == type_name
    assert "MSG: visualization_msgs/Marker" in \
        r["channels"]["/follower_controller/markers"]["schema"]
    got = r["got"]
    assert len(got["/follower_controller/markers"]) == 40
    assert len(got["/follower_controller/status"]) == 40
    for _, payload in got["/follower_controller/markers"]:
        msg = deserialize_message(payload, MarkerArray)
        kinds = {m.ns for m in msg.markers if m.action == Marker.ADD}
        assert kinds == set(mk.KINDS)
        assert {m.header.frame_id for m in msg.markers} == {"odom"}
    rows = []
    for _, payload in got["/follower_controller/status"]:
        msg = deserialize_message(payload, Float64MultiArray)
        assert msg.layout.dim[0].label == st.STATUS_LABEL
        rows.append(list(msg.data))
    cols = st.decode_many(st.STATUS_LABEL, rows)
    assert np.all(cols["lifecycle_state"] == 3)
    engaged = cols["readiness"] == st.ENGAGED
    assert np.all((cols["distance"][engaged] > 0.45)
                  & (cols["distance"][engaged] < 0.55))
    times = [t for t, _ in got["/follower_controller/status"]]
    assert times == sorted(times)


def test_the_bag_holds_the_markers_for_an_independent_reader(live_run):
    from visualization_msgs.msg import Marker
    by_topic = {}
    for topic, msgtype, t, msg in rosbags_messages(live_run["dir"] / "bag"):
        by_topic.setdefault(topic, []).append((msgtype, msg))
    marks = by_topic["/follower_controller/markers"]
    status = by_topic["/follower_controller/status"]
    # 10 Hz markers of the default 100 Hz loop: every tenth step.
    every = round(0.1 / load_config().controller.ts)
    assert len(marks) == (len(status) + every - 1) // every
    assert marks[0][0] == "visualization_msgs/msg/MarkerArray"
    for _, msg in marks:
        adds = [m for m in msg.markers if m.action == Marker.ADD]
        assert {m.ns for m in adds} == set(mk.KINDS)
        assert {m.header.frame_id for m in msg.markers} == {"odom"}
        rings = sorted((m for m in adds if m.ns == mk.NS_BAND),
                       key=lambda m: m.id)
        radii = [float(np.hypot(m.points[0].x, m.points[0].y))
                 for m in rings]
        np.testing.assert_allclose(radii, [0.45, 0.5, 0.55], atol=1e-12)


def test_analyze_bag_ignores_the_markers(live_run, tmp_path):
    res = run_tool("analyze_bag", [live_run["dir"] / "bag",
                                   "--summary-json", tmp_path / "a.json"])
    assert res.returncode == 0, res.stderr
    summary = json.loads((tmp_path / "a.json").read_text())
    assert summary["violations"] == 0
    assert summary["steps"] > 200


# It reads the installed layout, but no timing decides it: in the parallel
# pass, with the other tests of the recorded live run (which ran again in
# the wall-clock pass for this test alone).
@pytest.mark.timing_independent
def test_the_shipped_layout_loads_and_plots_topics_of_the_bag(live_run,
                                                            workspace):
    from carry_follower.io.bag import BagReader
    shipped = fl.SOURCE_PATH.read_text()
    assert shipped == fl.layout_text(), \
        "regenerate: python -m carry_follower.foxglove_layout --write"
    data = json.loads(shipped)
    panels = data["configById"]
    kinds = {pid.split("!")[0] for pid in panels}
    assert {"3D", "Plot", "DiagnosticSummary"} <= kinds
    for pid, cfg in panels.items():
        assert cfg["foxglovePanelTitle"], pid
    titles = {cfg["foxglovePanelTitle"] for cfg in panels.values()}
    assert {"D against the band [m]", "v against its bounds [m/s]",
            "omega against its bounds [rad/s]",
            "wheel torques [N m]"} <= titles
    assert panels[fl.THREE_D]["topics"] == {
        "/follower_controller/markers": {"visible": True}}
    # Every panel named in the tree has a config and vice versa.
    names = set(re.findall(r'"([A-Za-z0-9 ]+![A-Za-z0-9_]+)"',
                           json.dumps(data["layout"])))
    assert names == set(panels)
    # The plotted status fields are the ones the labels say.
    for label, field in (("D", "distance"), ("D_max", "d_max"),
                         ("v_min", "v_min"), ("omega", "omega"),
                         ("u_left (status)", "torque_left")):
        paths = [s["value"] for cfg in panels.values()
                 for s in cfg.get("paths", []) if s["label"] == label]
        assert paths == [f"/follower_controller/status.data"
                         f"[{st.STATUS_FIELDS.index(field)}]"]
    topics = BagReader(live_run["dir"] / "bag").topics()
    assert fl.plotted_topics(data) <= set(topics)
    # Installed where the docs say.
    installed = (Path(workspace) / "share" / "carry_follower" / "foxglove"
                 / fl.LAYOUT_FILE)
    assert json.loads(installed.read_text()) == data


def test_lifecycle_and_live_view_tools_on_a_controller_process(tmp_path,
                                                              ws_env):
    """``lifecycle`` drives a managed controller process; ``live_view``
    serves what it publishes (its /diagnostics while inactive) to a
    Foxglove client."""
    from rclpy.serialization import deserialize_message
    from diagnostic_msgs.msg import DiagnosticArray

    from carry_follower.ros.processes import NodeProcess, resolve_executable

    ctrl = NodeProcess("follower_controller", "follower_controller", [
        "-p", "autostart:=false", "-p", "diagnostics_period:=0.1"], ws_env,
        tmp_path)
    err_path = tmp_path / "live_view.stderr"
    with open(err_path, "w") as err:
        live = subprocess.Popen(
            [str(resolve_executable("live_view", ws_env)), "--port", "0",
             "--duration", "60"], env=ws_env, stdout=subprocess.DEVNULL,
            stderr=err)

    def tool(*args):
        return subprocess.run(
            [str(resolve_executable("lifecycle", ws_env)),
             "/follower_controller", *args, "--timeout", "20"],
            env=ws_env, capture_output=True, text=True, timeout=60)
    try:
        res = tool("get")
        assert res.returncode == 0, res.stderr
        assert res.stdout.strip() == "unconfigured [1]"
        res = tool("activate")
        assert res.returncode == 1
        assert "refused or failed in state unconfigured" in res.stderr
        res = tool("configure")
        assert res.returncode == 0, res.stderr
        assert res.stdout.strip() == "configure: done, now inactive [2]"
        assert ctrl.alive
        deadline = time.monotonic() + 30.0
        url = None
        while url is None and time.monotonic() < deadline:
            m = re.search(r"on (ws://127\.0\.0\.1:\d+)", err_path.read_text())
            url = m.group(1) if m else None
            time.sleep(0.05)
        assert url, err_path.read_text()
        _, channels, got, _ = collect(url, ["/diagnostics"], want=3,
                                      timeout_s=30.0)
        assert channels["/diagnostics"]["schemaName"] == \
            "diagnostic_msgs/msg/DiagnosticArray"
        assert len(got["/diagnostics"]) == 3
        for _, payload in got["/diagnostics"]:
            msg = deserialize_message(payload, DiagnosticArray)
            kv = {v.key: v.value for v in msg.status[0].values}
            assert kv["lifecycle_state"] == "inactive"
    finally:
        live.send_signal(2)
        try:
            live.wait(10)
        except subprocess.TimeoutExpired:
            live.kill()
            live.wait()
        ctrl.stop()
    assert live.returncode == 0, err_path.read_text()
    assert ctrl.returncode == 0, ctrl.tail()
