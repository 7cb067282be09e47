"""The one reader of ROS 2 parameter YAML files (``<node>: ros__parameters: {...}``).

* :func:`read_parameters`: the ``ros__parameters`` of one node in a file, flattened to dotted keys
  (``echo: {snr_db: 0.0}`` and ``echo.snr_db: 0.0`` both give ``{'echo.snr_db': 0.0}``, the names
  ``ros2 param`` uses).
* :func:`package_parameters`: the same for a file of a package's ``config/`` folder, located by
  :func:`ccisac_msgs_py.paths.share_file` (installed share dir, else the source tree).

Every node's defaults (``node_runtime.node_defaults``), the physics config (``bs_node.yaml``), the
scenario (``scene_node.yaml``), the detector recipe (``camera_node.yaml``), the training recipe
(``models.yaml``) and the study (``ccisac_bringup/config/study.yaml``) are read here.
"""

from __future__ import annotations

from pathlib import Path

import yaml

from .paths import config_file, share_file


class ParameterFileError(ValueError):
    """A parameter file without the expected ``<node>: ros__parameters:`` mapping (the path in the message)."""


def read_parameters(path: str | Path, node_name: str) -> dict:
    """The ``ros__parameters`` of ``node_name`` in a ROS parameter YAML file, flattened to dotted keys.

    ``FileNotFoundError`` if the file does not exist; :class:`ParameterFileError` (a ``ValueError``)
    naming the file when it has no ``<node_name>: ros__parameters:`` mapping at the top level.
    """
    with open(path, encoding="utf-8") as fh:
        doc = yaml.safe_load(fh) or {}
    try:
        params = doc[node_name]["ros__parameters"]
    except (KeyError, TypeError, IndexError):
        params = None
    if not isinstance(params, dict):
        raise ParameterFileError(f"{path}: expected '{node_name}: ros__parameters:' at the top level")
    out: dict = {}

    def flatten(prefix: str, d: dict) -> None:
        for k, v in d.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict):
                flatten(key + ".", v)
            else:
                out[key] = v

    flatten("", params)
    return out


def package_parameters(package: str, node_name: str, file_name: str | None = None) -> dict:
    """:func:`read_parameters` of ``config/<file_name>`` of ``package`` (default ``<node_name>.yaml``)."""
    if file_name is None:
        return read_parameters(config_file(package, node_name), node_name)
    return read_parameters(share_file(package, "config", file_name), node_name)
