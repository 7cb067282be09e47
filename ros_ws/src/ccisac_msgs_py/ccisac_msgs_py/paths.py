"""Where package data lives: ``share/<pkg>`` of an install, else the package's source tree.

:func:`share_file` is the one locator of package data (config YAML, weights, ``.msg`` files): the
installed prefix first, then the source tree, with an error that names what was looked for and where.

* Installed prefix (:func:`share_dir`): on a ROS install the ament index answers (``AMENT_PREFIX_PATH``
  set by ``setup.bash``). Users of the venv who run ``ccisac-*`` commands without exporting
  ``AMENT_PREFIX_PATH`` still get the venv prefix, which ``make setup`` lays out as an ament prefix.
* Source tree (:func:`source_dirs`): ``ros_ws/src/<pkg>`` of a checkout without an install, found next
  to the package's module (an editable install or ``PYTHONPATH`` pointing into ``ros_ws/src/<pkg>``)
  and next to this module (``ros_ws/src/ccisac_msgs_py``); a folder counts only if it holds the
  package's ``package.xml``.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

#: ``ros_ws/src`` of the checkout this module lives in (this file is ``ros_ws/src/ccisac_msgs_py/ccisac_msgs_py/``).
SOURCE_ROOT = Path(__file__).resolve().parents[2]


def _ament_marker(prefix: Path, package: str) -> Path:
    return prefix / "share" / "ament_index" / "resource_index" / "packages" / package


def share_dir(package: str) -> Path:
    """``<prefix>/share/<package>`` from the ament index, else from this interpreter's prefix."""
    if os.environ.get("AMENT_PREFIX_PATH"):
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

        try:
            return Path(get_package_share_directory(package))
        except PackageNotFoundError:
            pass
    if _ament_marker(Path(sys.prefix), package).exists():
        return Path(sys.prefix) / "share" / package
    raise FileNotFoundError(
        f"package {package!r} not found: AMENT_PREFIX_PATH={os.environ.get('AMENT_PREFIX_PATH', '')!r} and no "
        f"ament index entry under {sys.prefix}; run 'make setup' or source your workspace's install/setup.bash"
    )


def source_dirs(package: str) -> list[Path]:
    """Source folders ``ros_ws/src/<package>`` (each holding ``package.xml``): beside the package's
    module, then beside this module; empty when there is no source tree."""
    candidates: list[Path] = []
    try:
        spec = importlib.util.find_spec(package)
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.origin and spec.origin not in ("built-in", "frozen"):
        candidates.append(Path(spec.origin).resolve().parent.parent)
    candidates.append(SOURCE_ROOT / package)
    out: list[Path] = []
    for d in candidates:
        if d not in out and (d / "package.xml").is_file():
            out.append(d)
    return out


def share_file(package: str, *relpath: str) -> Path:
    """``share/<package>/<relpath>`` of the installed package if it exists there, else
    ``ros_ws/src/<package>/<relpath>`` of the source tree (a file or a folder).

    Raises ``FileNotFoundError`` naming the package, ``relpath`` and every place looked at.
    """
    if not relpath:
        raise ValueError("share_file: expected a path inside the package, e.g. share_file(pkg, 'config', 'x.yaml')")
    rel = Path(*relpath)
    looked: list[str] = []
    try:
        installed = share_dir(package) / rel
    except FileNotFoundError as exc:
        looked.append(f"no installed package ({exc})")
    else:
        if installed.exists():
            return installed
        looked.append(str(installed))
    sources = source_dirs(package)
    for d in sources:
        if (d / rel).exists():
            return d / rel
        looked.append(str(d / rel))
    if not sources:
        looked.append(f"no source tree ({SOURCE_ROOT / package}/package.xml does not exist and the module "
                      f"{package!r} is not in one)")
    raise FileNotFoundError(f"{package}/{rel.as_posix()}: not found; looked at: " + "; ".join(looked))


def config_file(package: str, node_name: str) -> Path:
    """The YAML defaults of a node: ``share/<package>/config/<node_name>.yaml`` (installed, else source)."""
    try:
        return share_file(package, "config", f"{node_name}.yaml")
    except FileNotFoundError as exc:
        raise FileNotFoundError(f"no default parameter file for node {node_name!r} of {package!r}: {exc}") from None
