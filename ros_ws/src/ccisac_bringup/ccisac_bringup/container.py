"""A process of several CC-ISAC nodes on one executor, as a ROS 2 component container holds components.

    python -m ccisac_bringup.container --nodes camera_node,scene_node [--name camera_host] [--ros-args ...]

``ccisac-launch --layout hosts`` starts one per host of ``ccisac_bringup.launcher.graph.HOSTS`` (docs/graph.md,
"Process layout and executors"). Each node is its module's ``NODE_CLASS`` built with no overrides of its own:
its parameters come from the ROS arguments (``--params-file``: every node reads its own section by its name), as
when it runs alone. The nodes are built in the order given and spun together on the executor of
``ccisac_msgs_py.node_runtime.executor_name`` (``CCISAC_EXECUTOR``), with the life cycle of a node process
(``node_runtime.run_nodes``: SIGINT/SIGTERM, the supervisor's lifeline, the bounded teardown). scene_node ends
the flight by ending this process with exit code 0 (what ccisac-launch reads as the flight's end); a node's bad
parameter is exit code 2, for the whole process. An unknown node: a one-line error, exit 2.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence

from ccisac_msgs_py.cli import ArgumentParser

from .launcher.graph import NODES


def build_parser() -> ArgumentParser:
    parser = ArgumentParser(prog="ccisac-container", description=__doc__.split("\n\n")[0])
    parser.add_argument("--nodes", required=True, help="comma-separated nodes of this process, in build order")
    parser.add_argument("--name", default="container", help="the process's name in its log lines")
    return parser


def node_names(text: str) -> list[str]:
    """The node names of ``--nodes`` (in order); ``ValueError`` naming an unknown or repeated one."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ValueError("--nodes: expected at least one node name")
    unknown = [n for n in names if n not in NODES]
    if unknown:
        raise ValueError(f"--nodes: unknown {unknown}; known nodes: {sorted(NODES)}")
    if len(set(names)) != len(names):
        raise ValueError(f"--nodes: a node named twice in {names}")
    return names


def main(argv: Sequence[str] | None = None) -> int:
    from rclpy.utilities import remove_ros_args

    from ccisac_msgs_py.node_runtime import run_nodes

    argv = list(sys.argv if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(remove_ros_args(argv)[1:])
    try:
        names = node_names(args.nodes)
    except ValueError as exc:
        parser.error(str(exc))
    classes = [importlib.import_module(NODES[n].module).NODE_CLASS for n in names]
    factories = [lambda _rest, cls=cls: cls() for cls in classes]
    try:
        return run_nodes(factories, argv, name=args.name)
    except SystemExit as exc:  # a node ended the process from a callback (scene_node: the flight is over)
        return int(exc.code or 0)


if __name__ == "__main__":
    raise SystemExit(main())
