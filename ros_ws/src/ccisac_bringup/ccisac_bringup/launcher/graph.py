"""The CC-ISAC graph as ``ccisac-launch`` starts it: its nodes, where their executables are, and
which node parameters the launcher's flags set.

This is the one place in the launcher that knows node parameter names (besides the fault
parameters, which live with their ``--fault`` kinds in :mod:`.fault_flags`): the flag table
:data:`FLAG_PARAMS`, what the summary reads back (:data:`SUMMARY_PARAMS`), the recorder's output,
scene_node's start condition and the respawned node's flight clock (:data:`T0_PARAM`).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import yaml
from ament_index_python.packages import PackageNotFoundError, get_package_prefix


def executable(package: str, name: str) -> Path:
    """``<prefix>/lib/<package>/<name>`` (what ``ros2 run <package> <name>`` runs), with the package's
    prefix from the ament index; this interpreter's prefix (``sys.prefix``) only when the index does
    not know the package (or no ``AMENT_PREFIX_PATH`` is set)."""
    try:
        prefix = Path(get_package_prefix(package))
    except (PackageNotFoundError, OSError):
        prefix = Path(sys.prefix)
    return prefix / "lib" / package / name


@dataclass(frozen=True)
class NodeSpec:
    """One node of the graph: ``ros2 run <package> <executable>``; ``module`` for --single-process."""

    name: str
    package: str
    module: str

    @property
    def executable(self) -> Path:
        return executable(self.package, self.name)


#: The CC-ISAC graph in start order (sources last; the recorder is started first, so it is
#: subscribed before anything is published, and stopped last).
GRAPH: tuple[NodeSpec, ...] = (
    NodeSpec("recorder_node", "ccisac_msgs_py", "ccisac_msgs_py.recorder_node"),
    NodeSpec("bs_node", "ccisac_bs", "ccisac_bs.bs_node"),
    NodeSpec("v2eda_node", "ccisac_bs", "ccisac_bs.v2eda_node"),
    NodeSpec("camera_node", "ccisac_camera", "ccisac_camera.camera_node"),
    NodeSpec("scene_node", "ccisac_camera", "ccisac_camera.scene_node"),
)
#: Nodes that --nodes may name besides the graph's (a validating watcher of the topics).
EXTRA_NODES: tuple[NodeSpec, ...] = (NodeSpec("topic_echo_node", "ccisac_msgs_py", "ccisac_msgs_py.topic_echo_node"),)
#: Every node the launcher can start, by name.
NODES: dict[str, NodeSpec] = {s.name: s for s in (*GRAPH, *EXTRA_NODES)}

#: The node whose clean exit means "the flight is over".
FLIGHT_NODE = "scene_node"
#: The node whose clean exit completes the recording (stopped last).
RECORDER_NODE = "recorder_node"
#: Nodes that subscribe to the truth: the flight starts once those of the graph are subscribed.
TRUTH_CONSUMERS = ("camera_node", "bs_node", "recorder_node")

#: Nodes that declare the fault parameters (``fault.t0_ns`` is passed to them on respawn).
FAULT_NODES = ("camera_node", "bs_node")
#: The respawned node gets the flight's frame-0 stamp through this parameter.
T0_PARAM = "fault.t0_ns"

#: Launcher flag (its argparse ``dest``) -> the (node, parameter) pairs it sets.
FLAG_PARAMS: dict[str, list[tuple[str, str]]] = {
    "seed": [("scene_node", "seed"), ("camera_node", "seed")],
    "fps": [("scene_node", "fps")],
    "duration": [("scene_node", "duration_s")],
    "snr_db": [("bs_node", "echo.snr_db")],
    "level": [("bs_node", "codebook.level")],
    "method": [("bs_node", "method")],
}
#: ``summary.json`` key -> the (node, parameter) whose effective value (the node's installed default
#: or the run's override) the summary reports: the BS's configuration of the run.
SUMMARY_PARAMS: dict[str, tuple[str, str]] = {key: FLAG_PARAMS[key][0] for key in ("level", "method", "snr_db")}
#: Parameters the launcher sets itself: the recorder's output file, scene_node's start condition.
RECORDER_OUTPUT_PARAM = "output"
WAIT_FOR_SUBSCRIBERS_PARAM = "wait_for_subscribers"


def select_graph(nodes: str | None) -> tuple[NodeSpec, ...]:
    """The node specs named by ``--nodes`` (in the order given), or the whole graph."""
    if not nodes:
        return GRAPH
    names = [n.strip() for n in nodes.split(",") if n.strip()]
    unknown = [n for n in names if n not in NODES]
    if unknown:
        raise ValueError(f"--nodes: unknown {unknown}; known nodes: {sorted(NODES)}")
    return tuple(NODES[n] for n in names)


def build_params(config: Path | None, flags: dict, out_dir: Path, graph=GRAPH, *, faults: dict | None = None,
                 launcher_truth_subscribers: int = 0) -> dict[str, dict]:
    """Parameter overrides per node of ``graph``: the ``--config`` file, then the flags, then the faults
    (``{node: {parameter: value}}``, :func:`.fault_flags.parse_faults`), then the output path.

    ``flags`` maps keys of :data:`FLAG_PARAMS` to values (None: not given). ``launcher_truth_subscribers``:
    truth subscribers of the launcher itself (the fault supervisor), which scene_node waits for too.
    """
    params: dict[str, dict] = {spec.name: {} for spec in graph}
    if config is not None:
        doc = yaml.safe_load(config.read_text()) or {}
        if not isinstance(doc, dict):
            raise ValueError(f"{config}: expected a ROS parameter YAML (node: ros__parameters: ...)")
        for node, section in doc.items():
            if node not in params:
                raise ValueError(f"{config}: unknown node {node!r}; the graph has {sorted(params)}")
            if not isinstance(section, dict) or "ros__parameters" not in section:
                raise ValueError(f"{config}: node {node!r} needs a 'ros__parameters' mapping")
            params[node].update(section["ros__parameters"] or {})
    for flag, value in flags.items():
        if flag not in FLAG_PARAMS:
            raise ValueError(f"unknown launcher flag {flag!r}; known: {sorted(FLAG_PARAMS)}")
        if value is None:
            continue
        for node, key in FLAG_PARAMS[flag]:
            if node in params:
                params[node][key] = value
    for node, section in (faults or {}).items():
        if node in params:
            params[node].update(section)
    if RECORDER_NODE in params:
        params[RECORDER_NODE][RECORDER_OUTPUT_PARAM] = str(out_dir / "graph.mcap")
    if FLIGHT_NODE in params:  # start the flight when every truth consumer of the graph is subscribed
        consumers = [n for n in TRUTH_CONSUMERS if n in params]
        params[FLIGHT_NODE].setdefault(WAIT_FOR_SUBSCRIBERS_PARAM, len(consumers) + launcher_truth_subscribers)
    return params


def write_params_file(params: dict, path: Path) -> None:
    """``params`` as a ROS parameter YAML (``node: ros__parameters: ...``; nodes without overrides left out)."""
    path.write_text(yaml.safe_dump({n: {"ros__parameters": p} for n, p in params.items() if p}, sort_keys=True))


def summary_params(params: dict[str, dict]) -> dict:
    """The :data:`SUMMARY_PARAMS` of the run: each node's installed defaults overridden by ``params``;
    keys of nodes not in the run are left out."""
    from ccisac_msgs_py.node_runtime import node_defaults

    out: dict = {}
    effective: dict[str, dict] = {}
    for key, (node, param) in SUMMARY_PARAMS.items():
        if node not in params:
            continue
        if node not in effective:
            effective[node] = {**node_defaults(NODES[node].package, node), **params[node]}
        out[key] = effective[node][param]
    return out
