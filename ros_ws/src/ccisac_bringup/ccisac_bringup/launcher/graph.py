"""The CC-ISAC graph as ``ccisac-launch`` starts it: its nodes, where their executables are, and
which node parameters the launcher's flags set.

This is the one place in the launcher that knows node parameter names (besides the fault
parameters, which live with their ``--fault`` kinds in :mod:`.fault_flags`): the flag table
:data:`FLAG_PARAMS`, the clock of the run (``--clock``: :func:`clock_params`, docs/graph.md "Clocks"),
what the summary reads back (:data:`SUMMARY_PARAMS`), the recorder's output, scene_node's start
condition and the respawned node's flight clock (:data:`T0_PARAM`).
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

import yaml
from ament_index_python.packages import PackageNotFoundError, get_package_prefix


class ExecutableNotFound(FileNotFoundError):
    """A node executable the ament index does not lead to (the package, the path and the fix in the message)."""


def executable(package: str, name: str) -> Path:
    """``<prefix>/lib/<package>/<name>`` (what ``ros2 run <package> <name>`` runs), ``<prefix>`` the package's
    in the ament index (``ament_index_python.get_package_prefix``: the first prefix of ``AMENT_PREFIX_PATH``
    whose index lists it). :class:`ExecutableNotFound` when no prefix lists the package; whether the file is
    there is :func:`check_executable`'s."""
    try:
        return Path(get_package_prefix(package)) / "lib" / package / name
    except (PackageNotFoundError, OSError):  # OSError: AMENT_PREFIX_PATH not set
        where = os.environ.get("AMENT_PREFIX_PATH")
        why = f"not in the ament index of AMENT_PREFIX_PATH={where}" if where else "AMENT_PREFIX_PATH is not set"
        raise ExecutableNotFound(
            f"{package}/{name}: {why}; source the install space "
            f"('source install/setup.bash' after colcon build) or export AMENT_PREFIX_PATH=<the venv> "
            f"(make setup)") from None


def check_executable(package: str, name: str) -> Path:
    """:func:`executable`, and :class:`ExecutableNotFound` naming the path when it is not an executable file."""
    path = executable(package, name)
    if not (path.is_file() and os.access(path, os.X_OK)):
        raise ExecutableNotFound(f"{package}/{name}: {path} is not an executable file (the package's prefix "
                                 f"{path.parents[2]} has no such node: rebuild or reinstall {package})")
    return path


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
EXTRA_NODES: tuple[NodeSpec, ...] = (
    NodeSpec("topic_echo_node", "ccisac_msgs_py", "ccisac_msgs_py.topic_echo_node"),
    NodeSpec("foxglove_bridge_node", "ccisac_bringup", "ccisac_bringup.foxglove_bridge_node"),
)
#: The live-view bridge that ``--foxglove`` adds to the run (docs/graph.md, "Foxglove").
FOXGLOVE_NODE = "foxglove_bridge_node"
#: Every node the launcher can start, by name.
NODES: dict[str, NodeSpec] = {s.name: s for s in (*GRAPH, *EXTRA_NODES)}

#: ``--layout`` (docs/graph.md, "Process layout and executors"): ``per-node``, one OS process per node (the default);
#: ``hosts``, one process per host of :data:`HOSTS`, its nodes on one executor (``ccisac_bringup.container``), every
#: other node alone; ``single``, every node in the launcher's own process (``--single-process``).
LAYOUTS = ("per-node", "hosts", "single")
DEFAULT_LAYOUT = "per-node"
#: The hosts of ``--layout hosts``: process name -> its nodes, in the order the container builds them (the
#: consumer before the source: camera_node is subscribed to the truth before scene_node can start the flight).
HOSTS: dict[str, tuple[str, ...]] = {
    "camera_host": ("camera_node", "scene_node"),
    "bs_host": ("bs_node", "v2eda_node"),
}
#: The module a process of several nodes runs (``python -m``): ``ccisac_bringup.container``.
CONTAINER_MODULE = "ccisac_bringup.container"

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
    "latency_ms": [("bs_node", "latency_ms")],
}
#: ``summary.json`` key -> the (node, parameter) whose effective value (the node's installed default
#: or the run's override) the summary reports: the BS's configuration of the run.
SUMMARY_PARAMS: dict[str, tuple[str, str]] = {key: FLAG_PARAMS[key][0] for key in ("level", "method", "snr_db")}
#: Parameters the launcher sets itself: the recorder's output file, scene_node's start condition.
RECORDER_OUTPUT_PARAM = "output"
WAIT_FOR_SUBSCRIBERS_PARAM = "wait_for_subscribers"


#: ``--clock`` (docs/graph.md, "Clocks"): ``wall``, every node on host time (the default), or ``lockstep``: the
#: clock owner publishes ``/clock`` and advances a frame once the decider's decision of the last one is out,
#: every other node of the run follows ``/clock`` (``use_sim_time``).
CLOCKS = ("wall", "lockstep")
DEFAULT_CLOCK = "wall"
#: The node that owns the lockstep clock, and the node whose decisions advance it (both must be in the run).
CLOCK_OWNER = "scene_node"
CLOCK_DECIDER = "bs_node"
#: The clock owner's parameters: its clock, and its wall-clock bound on the wait for one decision [s].
CLOCK_PARAM = "clock"
WATCHDOG_PARAM = "lockstep.watchdog_s"
#: rclpy's parameter that puts a node on ``/clock`` (ccisac_msgs_py.node_runtime.USE_SIM_TIME).
USE_SIM_TIME_PARAM = "use_sim_time"
#: Nodes never respawned under lockstep: a new clock owner would start the clock over at frame 0, behind
#: every stamp the graph has seen (every frame stale); its death fails the run.
LOCKSTEP_NO_RESPAWN = (CLOCK_OWNER,)
#: scene_node's frame rate and flight length, for the wall-clock bound of a lockstep run.
FPS_PARAM, DURATION_PARAM = "fps", "duration_s"


@dataclass(frozen=True)
class ProcessSpec:
    """One OS process of a run: its name (the node's own for a process of one node, else the host's of
    :data:`HOSTS`) and its nodes, in the order they are built."""

    name: str
    nodes: tuple[NodeSpec, ...]

    @property
    def node_names(self) -> tuple[str, ...]:
        return tuple(n.name for n in self.nodes)

    @property
    def shared(self) -> bool:
        """Whether several nodes share this process (a container)."""
        return len(self.nodes) > 1

    @property
    def label(self) -> str:
        """``package/node`` of a process of one node, ``host[node+node]`` of a container (for launch.log)."""
        if not self.shared:
            return f"{self.nodes[0].package}/{self.name}"
        return f"{self.name}[{'+'.join(self.node_names)}]"

    def command(self) -> list[str]:
        """The process's command line before its ROS arguments: the node's executable in the ament index
        (:func:`executable`), or the container module with the node names (``python -m``, this interpreter)."""
        if not self.shared:
            return [str(self.nodes[0].executable)]
        return [sys.executable, "-m", CONTAINER_MODULE, "--name", self.name, "--nodes", ",".join(self.node_names)]


def processes(graph: tuple[NodeSpec, ...], layout: str = DEFAULT_LAYOUT) -> tuple[ProcessSpec, ...]:
    """The OS processes of ``graph`` under ``layout`` (``per-node`` or ``hosts``), ordered by their first node
    in ``graph`` (the recorder first). Under ``hosts`` a host of which only one node is in the run is a
    process of that node alone. ``ValueError`` for ``single`` (no process of its own) or an unknown layout."""
    if layout not in LAYOUTS or layout == "single":
        raise ValueError(f"--layout {layout}: processes exist for {[x for x in LAYOUTS if x != 'single']}")
    names = [s.name for s in graph]
    by_name = {s.name: s for s in graph}
    host_of = {n: h for h, members in HOSTS.items() for n in members} if layout == "hosts" else {}
    out: list[ProcessSpec] = []
    seen: set[str] = set()
    for name in names:
        if name in seen:
            continue
        host = host_of.get(name)
        members = [n for n in HOSTS[host] if n in by_name] if host else [name]
        seen.update(members)
        if len(members) == 1:
            out.append(ProcessSpec(members[0], (by_name[members[0]],)))
        else:
            out.append(ProcessSpec(host, tuple(by_name[n] for n in members)))
    return tuple(out)


def with_foxglove(graph: tuple[NodeSpec, ...]) -> tuple[NodeSpec, ...]:
    """``graph`` with the Foxglove bridge (``--foxglove``), last, unless it is in it already."""
    return graph if any(s.name == FOXGLOVE_NODE for s in graph) else (*graph, NODES[FOXGLOVE_NODE])


def select_graph(nodes: str | None) -> tuple[NodeSpec, ...]:
    """The node specs named by ``--nodes`` (in the order given), or the whole graph."""
    if not nodes:
        return GRAPH
    names = [n.strip() for n in nodes.split(",") if n.strip()]
    unknown = [n for n in names if n not in NODES]
    if unknown:
        raise ValueError(f"--nodes: unknown {unknown}; known nodes: {sorted(NODES)}")
    return tuple(NODES[n] for n in names)


def clock_params(clock: str, graph=GRAPH) -> dict[str, dict]:
    """The parameters ``--clock CLOCK`` sets on the nodes of ``graph`` (``{node: {parameter: value}}``): none for
    ``wall``; for ``lockstep`` the clock owner's :data:`CLOCK_PARAM` and ``use_sim_time`` on every other node.
    ``ValueError`` for an unknown clock, or lockstep without the clock owner and the decider in the run."""
    if clock not in CLOCKS:
        raise ValueError(f"--clock {clock}: expected one of {list(CLOCKS)}")
    if clock == "wall":
        return {}
    names = [spec.name for spec in graph]
    missing = [n for n in (CLOCK_OWNER, CLOCK_DECIDER) if n not in names]
    if missing:
        raise ValueError(f"--clock {clock}: needs {' and '.join(missing)} in the graph (--nodes): {CLOCK_OWNER} "
                         f"publishes /clock and advances it on {CLOCK_DECIDER}'s decisions")
    return {n: ({CLOCK_PARAM: clock} if n == CLOCK_OWNER else {USE_SIM_TIME_PARAM: True}) for n in names}


def is_lockstep(params: dict[str, dict]) -> bool:
    """Whether the run's parameters put the clock owner on the lockstep clock."""
    return params.get(CLOCK_OWNER, {}).get(CLOCK_PARAM) == "lockstep"


def lockstep_bound_s(params: dict[str, dict]) -> float | None:
    """Longest host time [s] the frames of a lockstep flight can take: frames x the owner's watchdog (each frame
    waits at most that long for its decision); None when the run is not lockstep or the flight is unbounded."""
    if not is_lockstep(params):
        return None
    from ccisac_msgs_py.node_runtime import node_defaults

    scene = {**node_defaults(NODES[CLOCK_OWNER].package, CLOCK_OWNER), **params[CLOCK_OWNER]}
    frames = round(float(scene[DURATION_PARAM]) * float(scene[FPS_PARAM]))
    return frames * float(scene[WATCHDOG_PARAM]) if frames > 0 else None


def sim_time_overrides(params: dict) -> tuple[dict, list]:
    """A node's overrides split for a node built in this process: (ours, rclpy's ``parameter_overrides``).
    ``use_sim_time`` is rclpy's own (declared by the node's time source at construction), so in one process
    it must reach the ``Node`` constructor, not the node's parameter declarations."""
    ours = {k: v for k, v in params.items() if k != USE_SIM_TIME_PARAM}
    if USE_SIM_TIME_PARAM not in params:
        return ours, []
    from rclpy.parameter import Parameter

    return ours, [Parameter(USE_SIM_TIME_PARAM, value=bool(params[USE_SIM_TIME_PARAM]))]


def build_params(config: Path | None, flags: dict, out_dir: Path, graph=GRAPH, *, faults: dict | None = None,
                 launcher_truth_subscribers: int = 0, clock: str = DEFAULT_CLOCK) -> dict[str, dict]:
    """Parameter overrides per node of ``graph``: the ``--config`` file, then the flags, then the clock
    (:func:`clock_params`), then the faults (``{node: {parameter: value}}``, :func:`.fault_flags.parse_faults`),
    then the output path.

    ``flags`` maps keys of :data:`FLAG_PARAMS` to values (None: not given). ``launcher_truth_subscribers``:
    truth subscribers of the launcher itself (the fault supervisor), which scene_node waits for too.
    """
    params: dict[str, dict] = {spec.name: {} for spec in graph}
    if config is not None:
        try:
            doc = yaml.safe_load(config.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ValueError(f"{config}: not YAML: {' '.join(str(exc).split())}") from None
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
    for node, section in clock_params(clock, graph).items():
        params[node].update(section)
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
