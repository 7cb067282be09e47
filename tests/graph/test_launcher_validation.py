"""The launcher checks every node's parameters before it starts anything (``ccisac_bringup.launcher.validate``):
names, ROS types, ranges and choices, and the cores each node builds; its verdict is the node's own."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from ccisac_bringup.launcher import fault_flags, graph, validate
from ccisac_bringup.launcher.validate import NodeRules, RunParameterError, check_node, ros_type, validate_run
from ccisac_msgs_py.node_runtime import Param


def run_params(flags: dict | None = None, faults: list[str] | None = None, clock: str = "wall", out=Path("/tmp/o")):
    overrides, _ = fault_flags.parse_faults(faults)
    return graph.build_params(None, flags or {}, out, faults=overrides, clock=clock)


# --- the pure checks --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("value, kind", [
    (True, "bool"), (3, "integer"), (3.0, "double"), ("x", "string"), ([1.0, 2.0], "double_array"),
    (["a"], "string_array"), ([1, 2], "integer_array"), ([True], "bool_array"),
])
def test_ros_types_are_rclpys(value, kind):
    assert ros_type(value) == kind


@pytest.mark.parametrize("value", [[], [1, 2.0], None, {"a": 1}, [[1.0]]])
def test_values_no_parameter_can_hold_are_refused(value):
    with pytest.raises(ValueError):
        ros_type(value)


RULES = NodeRules(specs=(Param("rate", "a rate", lo=0.0, hi=1.0), Param("mode", "a mode", choices=("a", "b"))))
DEFAULTS = {"rate": 0.5, "mode": "a", "count": 3, "names": ["x"]}


@pytest.mark.parametrize("overrides, match", [
    ({"rte": 0.1}, r"n: parameter 'rte': not a parameter of n \(did you mean 'rate'\?\)"),
    ({"zzz": 1}, r"parameter 'zzz': not a parameter of n; known: \['count', 'mode', 'names', 'rate'\]"),
    ({"rate": 1}, r"parameter 'rate': expected a double \(e\.g\. 1\.0\) like its default 0\.5, got the integer 1"),
    ({"count": 3.0}, r"parameter 'count': expected a integer like its default 3, got the double 3\.0"),
    ({"names": []}, r"parameter 'names': expected a non-empty list"),
    ({"rate": 1.5}, r"n: parameter 'rate': expected a value in \[0\.0, 1\.0\], got 1\.5"),
    ({"rate": math.nan}, r"parameter 'rate'"),
    ({"mode": "c"}, r"n: parameter 'mode': expected one of \['a', 'b'\], got 'c'"),
    ({"use_sim_time": "yes"}, r"parameter 'use_sim_time': expected true or false"),
])
def test_a_bad_override_names_the_node_the_parameter_and_what_is_allowed(overrides, match):
    with pytest.raises(RunParameterError, match=match):
        check_node("n", DEFAULTS, overrides, RULES)


def test_good_overrides_give_the_effective_parameters():
    eff = check_node("n", DEFAULTS, {"rate": 1.0, "mode": "b", "use_sim_time": True}, RULES)
    assert eff == {"rate": 1.0, "mode": "b", "count": 3, "names": ["x"]}  # use_sim_time is rclpy's, not ours


def test_core_checks_see_the_effective_parameters_and_name_the_node():
    seen = []

    def check(p):
        seen.append(dict(p))
        if p["count"] > 5:
            raise ValueError("count: expected <= 5")

    rules = NodeRules(checks=(check,))
    check_node("n", DEFAULTS, {"count": 4}, rules)
    assert seen[-1]["count"] == 4
    with pytest.raises(RunParameterError, match="^n: count: expected <= 5$"):
        check_node("n", DEFAULTS, {"count": 6}, rules)


# --- the graph's nodes ------------------------------------------------------------------------------------------
def test_the_rules_are_the_nodes_own_specs():
    """Not a copy: the Param objects the node module declares (they cannot drift apart)."""
    import importlib

    for spec in graph.GRAPH:
        module = importlib.import_module(spec.module)
        own = getattr(module, "NODE_PARAMS", None) or module.PARAMS
        specs = validate.node_rules(spec).specs
        assert specs[:len(own)] == tuple(own), spec.name
        mapped = [v for value in vars(module).values() if isinstance(value, dict) for v in value.values()
                  if isinstance(v, Param)]
        assert all(any(s is m for m in mapped) for s in specs[len(own):]), spec.name  # the module's mappings


def test_a_physics_range_the_bs_declares_is_checked():
    bs = validate.node_rules(graph.NODES["bs_node"])
    (snr,) = [s for s in bs.specs if s.name == "echo.snr_db"]
    assert snr.hi is not None
    with pytest.raises(RunParameterError, match=r"^bs_node: parameter 'echo\.snr_db': expected a value in"):
        validate_run({"bs_node": {"echo.snr_db": snr.hi + 1.0}})


def test_the_default_run_and_every_fault_example_are_valid():
    effective = validate_run(run_params(), graph.GRAPH)
    assert set(effective) == {s.name for s in graph.GRAPH}
    assert effective["scene_node"]["fps"] == 30.0
    examples = [row.example for row in fault_flags.FAULT_FLAGS.values() if row.kind != "kill"]
    validate_run(run_params(faults=examples, clock="lockstep"), graph.GRAPH)


@pytest.mark.parametrize("flags, match", [
    ({"fps": 0.0}, r"^scene_node: SceneConfig: need fps > 0"),
    ({"duration": -1.0}, r"^scene_node: parameter 'duration_s': expected a value in \[0\.0, "),
    ({"seed": -1}, r"^camera_node: parameter 'seed': expected a value in \[0, 2147483647\], got -1"),
    ({"snr_db": math.inf}, r"^bs_node: (parameter ')?echo\.snr_db'?: expected a (finite number|value in)"),
    ({"level": 9}, r"^bs_node: codebook\.level: expected an integer in"),
    ({"method": "bogus"}, r"^bs_node: parameter 'method': expected one of \['mmfe', "),
    ({"latency_ms": 1e6}, r"^bs_node: parameter 'latency_ms': expected a value in \[-1\.0, 10000\.0\]"),
])
def test_every_launcher_flag_with_a_bad_value_is_refused(flags, match):
    assert set(flags) <= set(graph.FLAG_PARAMS)
    with pytest.raises(RunParameterError, match=match):
        validate_run(run_params(flags), graph.GRAPH)


def test_a_config_file_typo_or_wrong_type_is_named(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("bs_node:\n  ros__parameters:\n    echo.snr_dbb: -2.0\n")
    with pytest.raises(RunParameterError, match=r"bs_node: parameter 'echo\.snr_dbb'.*did you mean 'echo\.snr_db'"):
        validate_run(graph.build_params(cfg, {}, tmp_path))
    cfg.write_text("scene_node:\n  ros__parameters:\n    fps: 30\n")
    with pytest.raises(RunParameterError, match=r"scene_node: parameter 'fps': expected a double \(e\.g\. 30\.0\)"):
        validate_run(graph.build_params(cfg, {}, tmp_path))
    cfg.write_text("bs_node:\n  ros__parameters:\n    fault.snr_steps: '5:-60,2:0'\n")
    with pytest.raises(RunParameterError, match=r"bs_node: parameter 'fault\.snr_steps': step times must increase"):
        validate_run(graph.build_params(cfg, {}, tmp_path))


@pytest.mark.parametrize("node, overrides, match", [
    ("bs_node", {"weights_dir": "/nonexistent/w"}, r"^bs_node: parameter 'weights_dir': expected '' .* or a directory"),
    ("camera_node", {"weights": "/nonexistent/d.pt"}, r"^camera_node: parameter 'weights': expected '' .* or a file"),
    ("camera_node", {"backend": "onnx"}, r"^camera_node: parameter 'onnx\.model': backend 'onnx' needs an ONNX file"),
    ("topic_echo_node", {"topics": ["/ccisac/nope"]}, r"^topic_echo_node: parameter 'topics': not ccisac contract"),
])
def test_the_files_and_topics_a_node_needs_are_checked(node, overrides, match):
    with pytest.raises(RunParameterError, match=match):
        validate_run({node: overrides})


# --- the node agrees ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("overrides, valid", [
    ({}, True), ({"fps": 15.0}, True), ({"max_speed_mps": -1.0}, True),  # (SceneConfig takes any speed bound)
    ({"fps": 0.0}, False), ({"fps": 30}, False), ({"duration_s": -1.0}, False), ({"clock": "bogus"}, False),
    ({"family_weights": [1.0, 1.0]}, False), ({"lockstep.watchdog_s": 0.0}, False),
])
def test_scene_node_refuses_exactly_what_the_launcher_refuses(overrides, valid, ros_context):
    """The same overrides as a --params-file gives them (rclpy ``parameter_overrides``): the node's constructor
    raises ParameterError (or rclpy refuses the type) iff the launcher's validation does."""
    from rclpy.parameter import Parameter

    from ccisac_camera.scene_node import SceneNode
    from ccisac_msgs_py.node_runtime import ParameterError

    try:
        validate_run({"scene_node": overrides})
        launcher_ok = True
    except RunParameterError:
        launcher_ok = False
    node = None
    try:
        node = SceneNode(context=ros_context, parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
        node_ok = True
    except ParameterError:
        node_ok = False
    finally:
        if node is not None:
            node.destroy_node()
    assert launcher_ok == node_ok == valid


# --- the executables, before anything is written ----------------------------------------------------------------
@pytest.mark.filterwarnings("ignore:Share directory for:UserWarning")  # fake prefix: no share/, source config
def test_a_node_missing_from_its_prefix_is_named_and_nothing_is_written(tmp_path, monkeypatch, capsys):
    from ccisac_bringup.launcher import cli

    index = tmp_path / "prefix" / "share" / "ament_index" / "resource_index" / "packages"
    index.mkdir(parents=True)
    for spec in graph.GRAPH:
        (index / spec.package).write_text("")
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path / "prefix"))
    with pytest.raises(graph.ExecutableNotFound, match=r"ccisac_bs/bs_node: .*/prefix/lib/ccisac_bs/bs_node is not "
                                                          r"an executable file"):
        graph.check_executable("ccisac_bs", "bs_node")
    out = tmp_path / "run"
    assert cli.main(["--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ccisac-launch: ccisac_msgs_py/recorder_node: ") and len(err.splitlines()) == 1
    assert not out.exists()
    # --single-process runs the node modules in this process: no executable needed, the check is skipped
    args = cli.parse_args(["--single-process", "--out", str(out)])
    g, params, _ = cli.configure(args)
    cli.check_run(args, g, params)


def test_the_real_time_profile_validates_and_builds_its_detector(tmp_path):
    """The shipped real-time profile (ccisac_bringup/config/realtime.yaml, docs/perf.md section 8) is a valid
    --config for every node it names, and camera_node's detector built from it is the profile's: full detections
    in the background, the networks exported to onnxruntime."""
    from ccisac_camera import frame_pipeline
    from ccisac_msgs_py.paths import share_dir

    config = share_dir("ccisac_bringup") / "config" / "realtime.yaml"
    effective = validate_run(graph.build_params(config, {}, tmp_path), graph.GRAPH)
    cam = effective["camera_node"]
    assert cam["track.background"] is True and cam["runtime"] == "onnxruntime"
    tracker = frame_pipeline.build_detector(cam)
    try:
        assert tracker.background and tracker.search_every == cam["track.search_every"]
        assert tracker.detector.model.__dict__["_exported"].runtime == "onnxruntime"
    finally:
        tracker.close()
