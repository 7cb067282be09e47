"""``ros2 launch ccisac_bringup ccisac.launch.py``: the launch file's structure, without launch_ros.

launch and launch_ros are not installable from PyPI, so the file is read twice: parsed (``ast``: what it
imports, that it defines ``generate_launch_description``), and imported with small stand-ins of the launch
API it uses (same names and keyword arguments as Jazzy's ``launch`` / ``launch_ros``), its description
generated and its ``OpaqueFunction`` run with the launch arguments a user would give. Every node, package,
executable and parameter file it names must exist in the install space (the ament index of the venv), and
each node's overrides must be those ``ccisac-launch`` gives the same flags.
"""

from __future__ import annotations

import ast
import importlib.util
import inspect
import os
import sys
import types
from pathlib import Path

import pytest
import yaml
from ament_index_python.packages import get_package_prefix, get_package_share_directory

from ccisac_bringup.launcher import cli, graph
from ccisac_bringup.launcher.validate import RunParameterError

REPO = Path(__file__).resolve().parents[2]
SOURCE = REPO / "ros_ws" / "src" / "ccisac_bringup" / "launch" / "ccisac.launch.py"
INSTALLED = Path(get_package_share_directory("ccisac_bringup")) / "launch" / "ccisac.launch.py"
#: Top-level packages the launch file may import (besides the standard library).
ALLOWED_IMPORTS = {"launch", "launch_ros", "ament_index_python", "ccisac_bringup", "os", "pathlib", "__future__"}


# --- stand-ins of the launch API (keyword-only where Jazzy's are) ----------------------------------------------
class Recorded:
    """An action or event that keeps its arguments."""

    def __init__(self, **kwargs):
        self.kwargs = kwargs


class LaunchDescription:
    def __init__(self, initial_entities=None):
        self.entities = list(initial_entities or [])


class DeclareLaunchArgument(Recorded):
    def __init__(self, name, *, default_value=None, description=None, choices=None):
        super().__init__(name=name, default_value=default_value, description=description, choices=choices)


class OpaqueFunction(Recorded):
    def __init__(self, *, function, args=None, kwargs=None):
        super().__init__(function=function, args=args, kwargs=kwargs)


class EmitEvent(Recorded):
    def __init__(self, *, event):
        super().__init__(event=event)


class LogInfo(Recorded):
    def __init__(self, *, msg):
        super().__init__(msg=msg)


class RegisterEventHandler(Recorded):
    def __init__(self, event_handler):
        super().__init__(event_handler=event_handler)


class OnProcessExit(Recorded):
    def __init__(self, *, target_action=None, on_exit):
        super().__init__(target_action=target_action, on_exit=on_exit)


class Shutdown(Recorded):
    def __init__(self, *, reason="reason not given"):
        super().__init__(reason=reason)


class LaunchConfiguration:
    def __init__(self, variable_name, *, default=None):
        self.name, self.default = variable_name, default

    def perform(self, context) -> str:
        return context.launch_configurations[self.name]


class Node(Recorded):
    def __init__(self, *, executable, package=None, name=None, namespace=None, exec_name=None, parameters=None,
                 remappings=None, ros_arguments=None, arguments=None, output="log", respawn=False, **more):
        assert not more, f"Node() got unexpected keyword arguments {sorted(more)}"
        super().__init__(executable=executable, package=package, name=name, parameters=parameters, output=output)


def fake_modules() -> dict[str, types.ModuleType]:
    mods = {}
    for name, members in {
        "launch": {"LaunchDescription": LaunchDescription},
        "launch.actions": {c.__name__: c for c in (DeclareLaunchArgument, OpaqueFunction, EmitEvent, LogInfo,
                                                   RegisterEventHandler)},
        "launch.event_handlers": {"OnProcessExit": OnProcessExit},
        "launch.events": {"Shutdown": Shutdown},
        "launch.substitutions": {"LaunchConfiguration": LaunchConfiguration},
        "launch_ros": {},
        "launch_ros.actions": {"Node": Node},
    }.items():
        mod = types.ModuleType(name)
        mod.__dict__.update(members)
        mods[name] = mod
    return mods


@pytest.fixture
def launch_file(monkeypatch):
    """The installed launch file, imported with the stand-ins in ``sys.modules``."""
    for name, mod in fake_modules().items():
        monkeypatch.setitem(sys.modules, name, mod)
    spec = importlib.util.spec_from_file_location("ccisac_launch_file", INSTALLED)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_launch(module, tmp_path: Path, **given: str) -> tuple[dict, list]:
    """``ros2 launch ... key:=value``: the declared arguments by name, and the actions of the OpaqueFunction
    (run in ``tmp_path``, so a relative ``out`` lands there)."""
    description = module.generate_launch_description()
    declared = {e.kwargs["name"]: e for e in description.entities if isinstance(e, DeclareLaunchArgument)}
    unknown = set(given) - set(declared)
    assert not unknown, f"not launch arguments: {unknown}"
    context = types.SimpleNamespace(launch_configurations={n: d.kwargs["default_value"] for n, d in declared.items()})
    context.launch_configurations.update(given)
    (opaque,) = [e for e in description.entities if isinstance(e, OpaqueFunction)]
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        actions = opaque.kwargs["function"](context)
    finally:
        os.chdir(cwd)
    return declared, actions


def launcher_params(tmp_path: Path, argv: list[str]) -> dict:
    """What ``ccisac-launch ARGV`` sets on each node, run from ``tmp_path``."""
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        return cli.configure(cli.parse_args(argv))[1]
    finally:
        os.chdir(cwd)


# --- the file as text -------------------------------------------------------------------------------------------
def test_the_installed_launch_file_is_the_source_one():
    """setup.py installs it (data_files: share/ccisac_bringup/launch), and the venv's install space has it."""
    sys.path.insert(0, str(REPO / "tools"))
    try:
        from ament_develop import read_setup
    finally:
        sys.path.pop(0)
    data_files = dict(read_setup(SOURCE.parents[1])["data_files"])
    assert "launch/ccisac.launch.py" in data_files["share/ccisac_bringup/launch"]
    assert INSTALLED.resolve() == SOURCE.resolve()


def test_the_launch_file_imports_only_launch_ament_and_ccisac_bringup():
    tree = ast.parse(SOURCE.read_text())
    imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert imported <= ALLOWED_IMPORTS, imported - ALLOWED_IMPORTS
    functions = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    assert "generate_launch_description" in functions


# --- the description --------------------------------------------------------------------------------------------
def test_the_arguments_are_ccisac_launchs_flags_with_its_defaults(launch_file, tmp_path):
    declared, _ = run_launch(launch_file, tmp_path)
    assert {"seed", "fps", "level", "method", "snr_db", "clock", "out"} <= set(declared)
    assert set(graph.FLAG_PARAMS) <= set(declared)  # every flag that sets a node parameter
    defaults = {name: arg.kwargs["default_value"] for name, arg in declared.items()}
    assert {k: defaults[k] for k in ("duration", "clock", "out", "foxglove")} == {
        "duration": "30.0", "clock": "wall", "out": "runs/latest", "foxglove": "false"}
    # the flags without a launcher default leave the node's: empty
    assert all(defaults[k] == "" for k in ("seed", "fps", "level", "method", "snr_db", "latency_ms", "config"))
    assert declared["foxglove"].kwargs["default_value"] == "false"


def test_every_node_package_executable_and_parameter_file_exists(launch_file, tmp_path):
    _, actions = run_launch(launch_file, tmp_path)
    nodes = [a for a in actions if isinstance(a, Node)]
    assert [(n.kwargs["package"], n.kwargs["executable"]) for n in nodes] == [(s.package, s.name) for s in graph.GRAPH]
    for n in nodes:
        pkg, exe = n.kwargs["package"], n.kwargs["executable"]
        assert n.kwargs["name"] == exe
        path = Path(get_package_prefix(pkg)) / "lib" / pkg / exe  # what ros2 launch runs
        assert path.is_file() and os.access(path, os.X_OK), path
        param_file, overrides = n.kwargs["parameters"]
        assert Path(param_file) == Path(get_package_share_directory(pkg)) / "config" / f"{exe}.yaml"
        assert "ros__parameters" in yaml.safe_load(Path(param_file).read_text())[exe], param_file
        assert isinstance(overrides, dict)


def test_the_default_launch_sets_what_ccisac_launch_sets(launch_file, tmp_path):
    _, actions = run_launch(launch_file, tmp_path)
    overrides = {a.kwargs["name"]: a.kwargs["parameters"][1] for a in actions if isinstance(a, Node)}
    assert overrides == launcher_params(tmp_path, [])
    assert overrides["recorder_node"]["output"] == str(tmp_path / "runs" / "latest" / "graph.mcap")
    assert (tmp_path / "runs" / "latest").is_dir()


def test_the_arguments_land_on_the_nodes_as_ccisac_launchs_flags_do(launch_file, tmp_path):
    given = {"seed": "7", "fps": "15", "level": "3", "method": "kf", "snr_db": "-2", "clock": "lockstep",
             "out": str(tmp_path / "run")}
    _, actions = run_launch(launch_file, tmp_path, **given)
    overrides = {a.kwargs["name"]: a.kwargs["parameters"][1] for a in actions if isinstance(a, Node)}
    argv = ["--seed", "7", "--fps", "15", "--level", "3", "--method", "kf", "--snr-db", "-2", "--clock", "lockstep",
            "--out", str(tmp_path / "run")]
    assert overrides == launcher_params(tmp_path, argv)
    assert overrides["scene_node"]["seed"] == 7 and overrides["scene_node"]["fps"] == 15.0  # typed as the YAML
    assert overrides["bs_node"]["codebook.level"] == 3 and overrides["bs_node"]["method"] == "kf"
    assert overrides["scene_node"]["clock"] == "lockstep" and overrides["bs_node"]["use_sim_time"] is True


@pytest.mark.parametrize("on", ["true", "True", "1"])
def test_foxglove_true_adds_the_bridge_as_the_launcher_flag_does(launch_file, tmp_path, on):
    _, actions = run_launch(launch_file, tmp_path, foxglove=on)
    nodes = {a.kwargs["name"]: a for a in actions if isinstance(a, Node)}
    assert list(nodes) == [s.name for s in graph.with_foxglove(graph.GRAPH)]
    bridge = nodes[graph.FOXGLOVE_NODE]
    pkg, exe = bridge.kwargs["package"], bridge.kwargs["executable"]
    assert (Path(get_package_prefix(pkg)) / "lib" / pkg / exe).is_file()
    assert Path(bridge.kwargs["parameters"][0]).is_file()
    overrides = {n: a.kwargs["parameters"][1] for n, a in nodes.items()}
    assert overrides == launcher_params(tmp_path, ["--foxglove"])
    _, actions = run_launch(launch_file, tmp_path, foxglove="false")
    assert graph.FOXGLOVE_NODE not in {a.kwargs["name"] for a in actions if isinstance(a, Node)}


def test_the_end_of_the_flight_shuts_the_launch_down(launch_file, tmp_path):
    _, actions = run_launch(launch_file, tmp_path)
    (handler,) = [a.kwargs["event_handler"] for a in actions if isinstance(a, RegisterEventHandler)]
    assert handler.kwargs["target_action"].kwargs["executable"] == graph.FLIGHT_NODE
    (emit,) = handler.kwargs["on_exit"]
    assert isinstance(emit.kwargs["event"], Shutdown)


@pytest.mark.parametrize("given, match", [
    ({"fps": "0"}, r"scene_node: SceneConfig: need fps > 0"),
    ({"duration": "-1"}, r"--duration: expected a number > 0"),
    ({"method": "bogus"}, r"--method: invalid choice: 'bogus'"),
    ({"seed": "x"}, r"--seed: invalid int value"),
    ({"snr_db": "nan"}, r"bs_node: (parameter ')?echo\.snr_db'?: expected a (finite number|value in)"),
])
def test_a_bad_argument_stops_the_launch_before_any_node_or_folder(launch_file, tmp_path, given, match):
    with pytest.raises((ValueError, RunParameterError), match=match):
        run_launch(launch_file, tmp_path, out=str(tmp_path / "run"), **given)
    assert not (tmp_path / "run").exists()


def test_the_stand_ins_take_the_keywords_the_launch_file_passes():
    """The stand-ins are keyword-only where Jazzy's are: a positional call in the launch file would fail here."""
    tree = ast.parse(SOURCE.read_text())
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)]
    stand_ins = {c.__name__: c for c in (Node, EmitEvent, LogInfo, OnProcessExit, Shutdown, OpaqueFunction,
                                         DeclareLaunchArgument, LaunchConfiguration, RegisterEventHandler)}
    used = {c.func.id for c in calls if c.func.id in stand_ins}
    assert used == set(stand_ins)
    for call in calls:
        if call.func.id in stand_ins:
            sig = inspect.signature(stand_ins[call.func.id])
            sig.bind(*[None] * len(call.args), **{k.arg: None for k in call.keywords if k.arg})
