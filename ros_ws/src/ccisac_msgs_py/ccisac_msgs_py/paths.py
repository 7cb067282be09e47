"""Where installed package data lives (``share/<pkg>``), with or without a sourced ROS setup.

On a ROS install the ament index answers (``AMENT_PREFIX_PATH`` set by ``setup.bash``). Users
of the venv who run ``ccisac-*`` commands without exporting ``AMENT_PREFIX_PATH`` still get
the venv prefix, which ``make setup`` lays out as an ament prefix.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path


def share_dir(package: str) -> Path:
    """``<prefix>/share/<package>`` from the ament index, else from this interpreter's prefix."""
    if os.environ.get("AMENT_PREFIX_PATH"):
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

        try:
            return Path(get_package_share_directory(package))
        except PackageNotFoundError:
            pass
    candidate = Path(sys.prefix) / "share" / package
    if (Path(sys.prefix) / "share" / "ament_index" / "resource_index" / "packages" / package).exists():
        return candidate
    raise FileNotFoundError(
        f"package {package!r} not found: AMENT_PREFIX_PATH={os.environ.get('AMENT_PREFIX_PATH', '')!r} and no "
        f"ament index entry under {sys.prefix}; run 'make setup' or source your workspace's install/setup.bash"
    )


def config_file(package: str, node_name: str) -> Path:
    """The installed YAML defaults of a node: ``share/<package>/config/<node_name>.yaml``."""
    path = share_dir(package) / "config" / f"{node_name}.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no default parameter file for node {node_name!r} of {package!r}")
    return path
