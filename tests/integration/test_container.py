"""ccisac-launch --layout hosts: the graph in three processes (camera host, BS host, recorder), two of them
containers of two nodes on one executor, computes what the graph of one process per node computes.

Lockstep (docs/graph.md, "Clocks"): every frame is decided before the next one is captured, so the flight's
/ccisac/bs/msi values are a function of the seed alone, whatever the layout, the executor or the host's load.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from ccisac_msgs_py import mcap_io, topics

LAUNCH = [sys.executable, "-m", "ccisac_bringup.launcher"]
#: A short lockstep flight: 2 s at 10 fps.
FLIGHT = ("--clock", "lockstep", "--duration", "2", "--fps", "10", "--seed", "9001")
FRAMES = 20


def msi_values(mcap: Path) -> list[str]:
    """The decoded /ccisac/bs/msi messages in stamp order, NaN written as 'nan' (CDR padding bytes are not
    part of a message's value, so the serialised bytes are not compared)."""
    rows = []
    for rec in mcap_io.read_messages(mcap, [topics.MSI.name]):
        m = rec.deserialize()
        stamp = int(m.header.stamp.sec) * 10**9 + int(m.header.stamp.nanosec)
        rows.append(repr((stamp, list(m.name), [list(map(float, v)) for v in (m.position, m.velocity, m.effort)])))
    return sorted(rows)


def run(out: Path, *flags: str) -> dict:
    r = subprocess.run([*LAUNCH, *FLIGHT, *flags, "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return json.loads((out / "summary.json").read_text())


@pytest.mark.slow
def test_hosts_layout_on_the_events_executor_computes_what_per_node_does(tmp_path):
    hosts = run(tmp_path / "hosts", "--layout", "hosts", "--executor", "events")
    assert hosts["frames"] == FRAMES and hosts["topics"]["/ccisac/bs/beam"] == FRAMES
    assert hosts["layout"] == {"name": "hosts", "executor": "events", "processes": {
        "recorder_node": ["recorder_node"], "bs_host": ["bs_node", "v2eda_node"],
        "camera_host": ["camera_node", "scene_node"]}}
    # exit codes stay per node; CPU and memory are per process (a container's nodes share its executor thread)
    assert hosts["node_exit_codes"] == {n: 0 for n in ("recorder_node", "bs_node", "v2eda_node", "camera_node",
                                                       "scene_node")}
    assert sorted(hosts["node_resources"]) == ["bs_host", "camera_host", "recorder_node"]
    assert hosts["node_resources"]["camera_host"]["nodes"] == ["camera_node", "scene_node"]
    assert hosts["node_resources"]["camera_host"]["cpu_s"] > 0
    # the recorder's subscriptions take the message info, which the events executor cannot pass: it says so
    # and spins single-threaded (node_runtime.usable_executor); the containers spin on the events executor
    assert "spinning on the single-threaded executor" in (tmp_path / "hosts" / "logs" / "recorder_node.log").read_text()
    per_node = run(tmp_path / "per_node")
    assert per_node["layout"]["name"] == "per-node" and per_node["frames"] == FRAMES
    a, b = msi_values(tmp_path / "hosts" / "graph.mcap"), msi_values(tmp_path / "per_node" / "graph.mcap")
    assert len(a) == FRAMES and a == b
