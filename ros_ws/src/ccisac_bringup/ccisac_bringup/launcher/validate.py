"""Every node's parameters of a run, checked in the launcher's process before anything is spawned.

A node rejects a bad parameter at start-up (``ccisac_msgs_py.node_runtime.declare_parameters``: exit 2,
the cause in its log), but by then the launcher has started the other nodes and waits for discovery. So
:func:`validate_run` checks each node's *effective* parameters (its installed YAML defaults overridden by
the run's ``--config``, flags, clock and faults) the way the node will, and :class:`RunParameterError`
names the node, the parameter and what is allowed:

1. the name: a key the node's YAML file does not have is unknown to the node (``use_sim_time`` is rclpy's);
2. the ROS type: rclpy fixes a parameter's type from its default (``30`` for a double default is refused,
   as is an empty list, which leaves the parameter unset);
3. the node's declared range or choices (its ``Param`` specs, :func:`module_specs` of the node module: the
   same objects the node declares, so the two cannot disagree);
4. the node's own cross-parameter checks, through the cores the node builds from them
   (:data:`CORE_CHECKS`: the physics and slot config of bs_node, the scenario of scene_node, the fault plan
   of camera_node).

The checks 1-3 are pure functions of the values (:func:`check_node`); :func:`node_rules` reads a node's specs
from its module (importing a node module loads rclpy: the launcher is ROS code).
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from ccisac_msgs_py.node_runtime import USE_SIM_TIME, Param, ParameterError, node_defaults

from .graph import NODES, NodeSpec


class RunParameterError(ValueError):
    """A node parameter of the run that the node would refuse: ``<node>: parameter '<name>': <why>``."""


#: Python type of a ROS parameter value -> the ROS type name (rcl_interfaces ParameterType), scalars.
_SCALAR_TYPES = ((bool, "bool"), (int, "integer"), (float, "double"), (str, "string"))


def ros_type(value) -> str:
    """The ROS parameter type rclpy gives ``value`` (``bool``, ``integer``, ``double``, ``string``, or
    ``<scalar>_array``); ``ValueError`` for a value no parameter can hold (None, a mapping, a mixed or empty
    list: rclpy leaves a parameter overridden by ``[]`` unset), its message "<what is expected> (got ...)"."""
    if isinstance(value, (list, tuple)):
        if not value:
            raise ValueError("a non-empty list (rclpy cannot type [] and leaves the parameter unset)")
        kinds = {ros_type(v) for v in value}
        if len(kinds) != 1 or next(iter(kinds)).endswith("_array"):
            raise ValueError(f"a list of one scalar type (got {list(value)!r})")
        return f"{kinds.pop()}_array"
    for py, name in _SCALAR_TYPES:  # bool before int: True is an int in Python, not in ROS
        if type(value) is py:
            return name
    raise ValueError(f"a bool, integer, double, string or a list of one of them (got {value!r})")


@dataclass(frozen=True)
class NodeRules:
    """What a node checks of its parameters: its declared ``Param`` specs (range / choices) and its core
    checks (each takes the effective values by name, raises ``ValueError`` naming the parameter)."""

    specs: tuple[Param, ...] = ()
    checks: tuple[Callable[[dict], None], ...] = ()


def check_node(node: str, defaults: Mapping, overrides: Mapping, rules: NodeRules) -> dict:
    """The effective parameters of ``node`` (``defaults`` overridden by ``overrides``), checked by the points
    1-4 of the module docstring; :class:`RunParameterError` ``<node>: parameter '<name>': ...`` at the first
    bad one."""
    for key, value in overrides.items():
        if key == USE_SIM_TIME:
            if not isinstance(value, bool):
                raise RunParameterError(f"{node}: parameter '{key}': expected true or false, got {value!r}")
            continue
        if key not in defaults:
            close = difflib.get_close_matches(key, list(defaults), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else f"; known: {sorted(defaults)}"
            raise RunParameterError(f"{node}: parameter '{key}': not a parameter of {node}{hint}")
        try:
            want, got = ros_type(defaults[key]), ros_type(value)
        except ValueError as exc:
            raise RunParameterError(f"{node}: parameter '{key}': expected {exc}") from None
        if want != got:
            example = f" (e.g. {float(value)!r})" if want == "double" and got == "integer" else ""
            raise RunParameterError(f"{node}: parameter '{key}': expected a {want}{example} like its default "
                                    f"{defaults[key]!r}, got the {got} {value!r}")
    effective = {**defaults, **{k: v for k, v in overrides.items() if k != USE_SIM_TIME}}
    for spec in rules.specs:
        if spec.name not in effective:
            raise RunParameterError(f"{node}: parameter '{spec.name}': no default in the node's YAML file")
        try:
            spec.check(effective[spec.name])
        except ParameterError as exc:
            raise RunParameterError(f"{node}: {exc}") from None
    for check in rules.checks:
        try:
            check(effective)
        except (ValueError, TypeError) as exc:
            raise RunParameterError(f"{node}: {exc}") from None
    return effective


# --- the cores each node builds from its parameters (the same calls as the node's constructor) -----------------
def _check_bs(p: dict) -> None:
    """bs_node: the physics stages, the slot config and the fault plan (``ccisac_bs.slot_physics``), and that
    ``weights_dir`` is a directory (whether it holds the method's weights, the node finds out: loading them is
    the node's start-up, not a check)."""
    from pathlib import Path

    from ccisac_bs.bs_faults import BsFaults
    from ccisac_bs.physics_config import physics_config_from_parameters
    from ccisac_bs.radar import EchoSimulator
    from ccisac_bs.slot_physics import PHYSICS_PREFIXES, SlotPhysicsConfig

    physics = physics_config_from_parameters({k: v for k, v in p.items() if k.startswith(PHYSICS_PREFIXES)})
    SlotPhysicsConfig.from_parameters(p)
    BsFaults(p, physics, EchoSimulator(physics))
    if p["weights_dir"] and not Path(p["weights_dir"]).is_dir():
        raise ValueError(f"parameter 'weights_dir': expected '' (the shipped weights) or a directory, "
                         f"got {p['weights_dir']!r}")


def _check_scene(p: dict) -> None:
    """scene_node: the scenario (``ccisac_camera.scene.SceneConfig``, e.g. fps > 0)."""
    from ccisac_camera.scene import SceneConfig

    keys = [f.name for f in dataclasses.fields(SceneConfig) if f.name in p]
    SceneConfig(**{k: (tuple(p[k]) if isinstance(p[k], list) else p[k]) for k in keys})


def _check_camera(p: dict) -> None:
    """camera_node: the fault plan (``ccisac_camera.frame_pipeline.CameraFaults``) and that the model files it
    names exist (``weights``; ``onnx.model`` with the onnx backend)."""
    from pathlib import Path

    from ccisac_camera.frame_pipeline import CameraFaults

    CameraFaults(p)
    if p["weights"] and not Path(p["weights"]).is_file():
        raise ValueError(f"parameter 'weights': expected '' (the shipped weights) or a file, got {p['weights']!r}")
    if p["backend"] == "onnx" and not Path(p["onnx.model"]).is_file():
        raise ValueError(f"parameter 'onnx.model': backend 'onnx' needs an ONNX file, got {p['onnx.model']!r}")


def _check_topic_echo(p: dict) -> None:
    """topic_echo_node: the topics it watches are contract topics it can decode (``ccisac_msgs_py.convert``)."""
    from ccisac_msgs_py.convert import DECODERS

    unknown = [t for t in p["topics"] if t and t not in DECODERS]
    if unknown:
        raise ValueError(f"parameter 'topics': not ccisac contract topics: {unknown}; known: {sorted(DECODERS)}")


#: Node -> the core checks of its constructor (the nodes not named build no core from a parameter set).
CORE_CHECKS: dict[str, tuple[Callable[[dict], None], ...]] = {
    "bs_node": (_check_bs,),
    "scene_node": (_check_scene,),
    "camera_node": (_check_camera,),
    "topic_echo_node": (_check_topic_echo,),
}


def module_specs(module) -> tuple[Param, ...]:
    """The ``Param`` specs a node module declares: its ``NODE_PARAMS`` (or ``PARAMS``) and the values of its
    module-level mappings of specs (e.g. bs_node's ranges of physics parameters, ``DYNAMIC_PHYSICS``)."""
    specs = list(getattr(module, "NODE_PARAMS", None) or getattr(module, "PARAMS", ()))
    for value in vars(module).values():
        if isinstance(value, Mapping) and value and all(isinstance(v, Param) for v in value.values()):
            specs.extend(v for v in value.values() if v not in specs)
    return tuple(specs)


def node_rules(spec: NodeSpec) -> NodeRules:
    """The rules of ``spec``'s node: the ``Param`` specs its module declares (:func:`module_specs`) and its
    :data:`CORE_CHECKS`."""
    return NodeRules(module_specs(importlib.import_module(spec.module)), CORE_CHECKS.get(spec.name, ()))


def validate_run(params: Mapping[str, Mapping], graph: Sequence[NodeSpec] | None = None,
                 rules: Mapping[str, NodeRules] | None = None) -> dict[str, dict]:
    """Check the overrides ``params`` (``{node: {parameter: value}}``, as :func:`.graph.build_params` makes them)
    of every node of the run against its installed defaults; returns the effective parameters per node.
    ``rules``: per node (default: :func:`node_rules`). :class:`RunParameterError` naming the first bad one."""
    specs = {s.name: s for s in (graph if graph is not None else [NODES[n] for n in params])}
    out: dict[str, dict] = {}
    for name, overrides in params.items():
        spec = specs[name]
        node_rule = rules[name] if rules is not None else node_rules(spec)
        out[name] = check_node(name, node_defaults(spec.package, name), overrides, node_rule)
    return out
