"""``ros2 launch ccisac_bringup ccisac.launch.py``: the CC-ISAC graph, as ``ccisac-launch`` starts it.

    ros2 launch ccisac_bringup ccisac.launch.py [seed:=N] [fps:=F] [level:=S] [method:=M] [snr_db:=X]
        [duration:=S] [latency_ms:=L] [clock:=wall|lockstep] [out:=DIR] [config:=FILE] [foxglove:=true]

The five nodes of ``ccisac_bringup.launcher.graph.GRAPH`` (recorder, bs, v2eda, camera, scene), each with its
package's ``config/<node>.yaml`` (found with ``get_package_share_directory``) and then the run's overrides.
The launch arguments are ``ccisac-launch``'s flags of the same names (``--seed``, ``--snr-db``, ...): their
values go through ``ccisac-launch``'s own parser, parameter table (``graph.FLAG_PARAMS``), clock
(``graph.clock_params``) and validation (``launcher.validate``), so a bad value stops the launch before any
node starts, with the same message, and a run here sets the same parameters as ``ccisac-launch``. An
argument left empty leaves the node's default. The recording is ``<out>/graph.mcap``; when scene_node ends
the flight (``duration`` seconds of it) the launch shuts down, and the recorder closes its file on the
SIGINT. ``foxglove:=true`` adds the live-view bridge (``ccisac-launch --foxglove``). ``ccisac-launch`` adds
what ``ros2 launch`` has no notion of: faults, respawns, the summary.
"""

from __future__ import annotations

import os
from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, LogInfo, OpaqueFunction, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from ccisac_bringup.launcher import cli, graph
from ccisac_bringup.launcher.validate import validate_run

#: ``ccisac-launch`` options that are launch arguments besides the flags that set node parameters
#: (``FLAG_PARAMS``): the clock, the output folder, the parameter file of per-node overrides, the live view.
OTHER_OPTIONS = ("clock", "out", "config", "foxglove")
#: Launch argument -> its ``ccisac-launch`` option.
ARGUMENTS: dict[str, str] = {
    action.dest: action.option_strings[-1]
    for action in cli.build_parser()._actions
    if action.dest in (*graph.FLAG_PARAMS, *OTHER_OPTIONS)
}
#: Launch arguments whose option takes no value (``--foxglove``): given as ``true`` / ``false``.
SWITCHES = {action.dest for action in cli.build_parser()._actions if action.dest in ARGUMENTS and action.nargs == 0}
#: The spellings of a switch that is on.
TRUE = ("true", "1", "yes", "on")


def parameter_file(spec: graph.NodeSpec) -> str:
    """``share/<package>/config/<node>.yaml`` of the installed package: the node's defaults."""
    return os.path.join(get_package_share_directory(spec.package), "config", f"{spec.name}.yaml")


def launch_argv(values: dict[str, str]) -> list[str]:
    """The ``ccisac-launch`` command line of the launch arguments given (an empty value is not given)."""
    argv: list[str] = []
    for dest, value in values.items():
        if dest in SWITCHES:
            argv += [ARGUMENTS[dest]] if value.strip().lower() in TRUE else []
        elif value != "":
            argv += [ARGUMENTS[dest], value]
    return argv


def _refuse(message: str):
    """The parser's error: an exception for ``ros2 launch`` to report (argparse would exit the launch)."""
    raise ValueError(f"ccisac.launch.py: {message}")


def nodes(context) -> list:
    """The graph's Node actions, from the launch arguments (run at launch time, so their values are known)."""
    values = {dest: LaunchConfiguration(dest).perform(context) for dest in ARGUMENTS}
    parser = cli.build_parser()
    parser.error = _refuse
    args = parser.parse_args(launch_argv(values))
    specs, params, _ = cli.configure(args)  # ValueError / OSError: the launch stops, naming the cause
    validate_run(params, specs)
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    actions: list = [LogInfo(msg=f"ccisac: recording {out / 'graph.mcap'}")]
    for spec in specs:
        node = Node(package=spec.package, executable=spec.name, name=spec.name, output="screen",
                    parameters=[parameter_file(spec), params[spec.name]])
        actions.append(node)
        if spec.name == graph.FLIGHT_NODE:  # the flight is over: stop the graph (the recorder closes its file)
            actions.append(RegisterEventHandler(OnProcessExit(
                target_action=node,
                on_exit=[EmitEvent(event=Shutdown(reason=f"{graph.FLIGHT_NODE} ended the flight"))])))
    return actions


def default_value(dest: str) -> str:
    """The launch argument's default: ``ccisac-launch``'s, as text ("" for none, "false" for a switch)."""
    default = {action.dest: action.default for action in cli.build_parser()._actions}.get(dest)
    if dest in SWITCHES:
        return "true" if default else "false"
    return "" if default is None else str(default)


def generate_launch_description() -> LaunchDescription:
    declared = [DeclareLaunchArgument(dest, default_value=default_value(dest), description=f"ccisac-launch {option}"
                                      + (" (true / false)" if dest in SWITCHES else " (empty: the node's default)"))
                for dest, option in ARGUMENTS.items()]
    return LaunchDescription([*declared, OpaqueFunction(function=nodes)])
