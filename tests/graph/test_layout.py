"""ccisac-launch --layout / --executor: the processes of a layout, what a shared process refuses, the executor
choice of node_runtime, the container's command line and the supervisor's per-process bookkeeping (no graph
runs here: test_launcher.py and tests/integration/test_container.py run the graph)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from ccisac_bringup import container
from ccisac_bringup.launcher import cli, fault_flags, graph, supervisor
from ccisac_msgs_py import node_runtime


def names(procs):
    return [(p.name, p.node_names) for p in procs]


def test_per_node_is_one_process_per_node_in_graph_order():
    procs = graph.processes(graph.GRAPH, "per-node")
    assert names(procs) == [(s.name, (s.name,)) for s in graph.GRAPH]
    assert not any(p.shared for p in procs)
    assert procs[0].command() == [str(graph.GRAPH[0].executable)]  # the node's own executable, as ros2 run
    assert procs[0].label == "ccisac_msgs_py/recorder_node"


def test_hosts_groups_the_camera_and_the_bs_side_and_leaves_the_recorder_alone():
    procs = graph.processes(graph.GRAPH, "hosts")
    assert names(procs) == [("recorder_node", ("recorder_node",)), ("bs_host", ("bs_node", "v2eda_node")),
                            ("camera_host", ("camera_node", "scene_node"))]
    cam = procs[2]
    # camera_node is built before scene_node: subscribed to the truth before the flight can start
    assert cam.command() == [sys.executable, "-m", graph.CONTAINER_MODULE, "--name", "camera_host",
                             "--nodes", "camera_node,scene_node"]
    assert cam.label == "camera_host[camera_node+scene_node]"
    # every node of the graph is in exactly one process
    held = [n for p in procs for n in p.node_names]
    assert sorted(held) == sorted(s.name for s in graph.GRAPH)


def test_a_host_with_one_node_in_the_run_is_that_node_alone():
    procs = graph.processes(graph.select_graph("recorder_node,bs_node,topic_echo_node"), "hosts")
    assert names(procs) == [("recorder_node", ("recorder_node",)), ("bs_node", ("bs_node",)),
                            ("topic_echo_node", ("topic_echo_node",))]


def test_single_and_unknown_layouts_have_no_processes():
    for layout in ("single", "racks"):
        with pytest.raises(ValueError, match="--layout"):
            graph.processes(graph.GRAPH, layout)


def test_kill_faults_are_refused_for_a_node_that_shares_its_process():
    faults, kills = fault_flags.parse_faults(["kill=bs_node@5"])
    fault_flags.check_kills(kills, graph.GRAPH, respawn=True, single_process=False, layout="per-node")
    with pytest.raises(ValueError, match="bs_node shares the process bs_host with v2eda_node"):
        fault_flags.check_kills(kills, graph.GRAPH, respawn=True, single_process=False, layout="hosts")
    with pytest.raises(ValueError, match="not with --single-process"):
        fault_flags.check_kills(kills, graph.GRAPH, respawn=True, single_process=False, layout="single")
    # bs_node alone in its process (v2eda_node not in the run): it can be killed
    fault_flags.check_kills(kills, graph.select_graph("recorder_node,bs_node"), respawn=True, single_process=False,
                            layout="hosts")


def test_layout_flags(capsys):
    assert cli.parse_args([]).layout == graph.DEFAULT_LAYOUT
    a = cli.parse_args(["--single-process"])
    assert (a.layout, a.single_process) == ("single", True)
    a = cli.parse_args(["--layout", "single"])
    assert (a.layout, a.single_process) == ("single", True)
    a = cli.parse_args(["--layout", "hosts", "--executor", "events"])
    assert (a.layout, a.single_process, a.executor) == ("hosts", False, "events")
    with pytest.raises(SystemExit) as exc:
        cli.parse_args(["--single-process", "--layout", "hosts"])
    assert exc.value.code == 2 and "contradicts --layout hosts" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        cli.parse_args(["--executor", "threads"])
    assert exc.value.code == 2


def test_layout_summary_names_every_process():
    g = graph.GRAPH
    s = cli.layout_summary(cli.parse_args(["--layout", "hosts", "--executor", "events"]), g)
    assert s == {"name": "hosts", "executor": "events", "processes": {
        "recorder_node": ["recorder_node"], "bs_host": ["bs_node", "v2eda_node"],
        "camera_host": ["camera_node", "scene_node"]}}
    s = cli.layout_summary(cli.parse_args(["--single-process"]), g)
    assert s["executor"] == supervisor.SINGLE_PROCESS_EXECUTOR and s["processes"] == {
        "ccisac-launch": [x.name for x in g]}


def test_executor_name_comes_from_one_environment_variable():
    env = node_runtime.EXECUTOR_ENV
    assert node_runtime.executor_name({}) == node_runtime.DEFAULT_EXECUTOR == "single"
    assert node_runtime.executor_name({env: ""}) == "single"
    for name in node_runtime.EXECUTORS:
        assert node_runtime.executor_name({env: name}) == name
    with pytest.raises(ValueError, match=f"{env}='threads': expected one of"):
        node_runtime.executor_name({env: "threads"})


def test_make_executor_builds_each_kind_and_events_falls_back_for_message_info_callbacks(ros_context):
    from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import String

    assert isinstance(node_runtime.make_executor("single", ros_context), SingleThreadedExecutor)
    multi = node_runtime.make_executor("multi", ros_context, num_threads=3)
    assert isinstance(multi, MultiThreadedExecutor) and multi._executor._max_workers == 3
    events = node_runtime.make_executor("events", ros_context)
    assert type(events).__name__ == "EventsExecutor"
    with pytest.raises(ValueError, match="executor 'threads'"):
        node_runtime.make_executor("threads", ros_context)
    plain = Node("layout_plain", context=ros_context)
    plain.create_subscription(String, "/layout_test", lambda msg: None, 1)
    with_info = Node("layout_info", context=ros_context)
    with_info.create_subscription(String, "/layout_test", lambda msg, info: None, 1)
    assert node_runtime.usable_executor("events", [plain]) == ("events", None)
    kind, why = node_runtime.usable_executor("events", [plain, with_info])
    assert kind == "single" and "layout_info" in why and "layout_plain" not in why
    assert node_runtime.usable_executor("multi", [with_info]) == ("multi", None)
    for n in (plain, with_info):
        n.destroy_node()


def test_container_node_names_and_its_bad_command_line():
    assert container.node_names("camera_node, scene_node") == ["camera_node", "scene_node"]
    for text, message in (("", "at least one"), ("camera_node,nope", "unknown ['nope']"),
                          ("bs_node,bs_node", "named twice")):
        with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
            container.node_names(text)
    r = subprocess.run([sys.executable, "-m", graph.CONTAINER_MODULE, "--nodes", "nope"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "unknown ['nope']" in r.stderr and len(r.stderr.strip().splitlines()) <= 2


def exits_with(code: int) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", f"raise SystemExit({code})"])
    p.wait()
    return p


def launcher_with(tmp_path, procs, **kw) -> supervisor.Launcher:
    lau = supervisor.Launcher(tmp_path, tmp_path / "p.yaml", graph=graph.GRAPH, log=lambda s: None,
                              layout="hosts", **kw)
    for p, code in procs:
        lau.running[p.name] = supervisor.Running(p, exits_with(code), tmp_path / f"{p.name}.log")
    return lau


def test_the_flight_ends_when_the_process_that_holds_scene_node_exits_cleanly(tmp_path):
    procs = {p.name: p for p in graph.processes(graph.GRAPH, "hosts")}
    lau = launcher_with(tmp_path, [(procs["camera_host"], 0)])
    assert lau.running["camera_host"].nodes == ("camera_node", "scene_node")
    assert lau.poll() == "flight_over"
    assert lau.process_of("v2eda_node") == "bs_host" and lau.process_of("nope") is None


def test_a_shared_process_is_respawned_whole_but_never_the_lockstep_owners(tmp_path, monkeypatch):
    procs = {p.name: p for p in graph.processes(graph.GRAPH, "hosts")}
    spawned = []
    monkeypatch.setattr(supervisor.Launcher, "_spawn",
                        lambda self, spec, extra=None: spawned.append((spec.name, extra)) or exits_with(0))
    lau = launcher_with(tmp_path, [(procs["bs_host"], -9)], respawn=True)
    assert lau.poll() is None and spawned == [("bs_host", None)] and lau.running["bs_host"].respawns == 1
    lau = launcher_with(tmp_path, [(procs["camera_host"], 1)], respawn=True, no_respawn=graph.LOCKSTEP_NO_RESPAWN)
    assert lau.poll() == "failed" and lau.failure == ("camera_host", 1)


def test_results_are_per_node_and_resources_per_process(tmp_path):
    procs = graph.processes(graph.GRAPH, "hosts")
    assert supervisor.per_node(procs, {"bs_host": -2, "recorder_node": 0}) == {
        "recorder_node": 0, "bs_node": -2, "v2eda_node": -2}
    lau = launcher_with(tmp_path, [(procs[0], 0), (procs[1], 0)])
    lau.running["bs_host"].cpu_s = 1.234
    res = supervisor.process_resources(lau)
    assert res["bs_host"] == {"peak_rss_mb": 0.0, "cpu_s": 1.23, "nodes": ["bs_node", "v2eda_node"]}
    assert "nodes" not in res["recorder_node"]


@pytest.mark.parametrize("kind", sorted(node_runtime.EXECUTORS))
def test_a_callbacks_system_exit_ends_the_spin_on_every_executor(ros_context, kind):
    # scene_node ends its process at the flight's end by SystemExit from its timer: rclpy's MultiThreadedExecutor
    # alone would lose it in a worker thread (the process spun on); every executor of make_executor re-raises it
    from rclpy.node import Node

    node = Node(f"layout_exit_{kind}", context=ros_context)
    ticks = []

    def tick():
        ticks.append(1)
        if len(ticks) == 3:
            raise SystemExit(4)

    node.create_timer(0.001, tick)
    ex = node_runtime.make_executor(kind, ros_context, num_threads=2 if kind == "multi" else None)
    ex.add_node(node)
    with pytest.raises(SystemExit) as exc:
        node_runtime.spin(ex, kind)
    assert exc.value.code == 4 and len(ticks) == 3
    ex.shutdown(timeout_sec=1.0) if kind != "events" else ex.shutdown()
    node.destroy_node()
