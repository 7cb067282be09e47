"""package.xml tells the truth: every key exists (a ROS 2 package, or a rosdep key), every dependency is
imported by the package (or its launch file, or by name from its topic table), every library it imports is
declared or named as pip-only in its comment, and the tests' libraries are test_depend.

(test_architecture.py checks the other direction for our packages and the rosdep libraries: what a package
imports is declared.)
"""

from __future__ import annotations

import ast
import functools
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SRC = REPO / "ros_ws" / "src"
sys.path.insert(0, str(REPO / "tools"))
import import_graph  # noqa: E402

sys.path.pop(0)

PACKAGES = sorted(p.name for p in SRC.iterdir() if (p / "package.xml").is_file())
#: Import name -> its rosdep key. Each key is in rosdistro's rosdep/python.yaml (the ``-pip`` ones install
#: through pip); a key not listed here is refused, so a new one is looked up before it is used.
ROSDEP_KEYS = {
    "numpy": "python3-numpy",
    "yaml": "python3-yaml",
    "scipy": "python3-scipy",
    "cv2": "python3-opencv",
    "matplotlib": "python3-matplotlib",
    "mpl_toolkits": "python3-matplotlib",
    "torch": "python3-torch",
    "tqdm": "python3-tqdm",
    "pytest": "python3-pytest",
    "hypothesis": "python3-hypothesis",
    "rosbags": "python3-rosbags-pip",
    "filterpy": "python3-filterpy-pip",
    "websockets": "python3-websockets",
}
#: Import name -> its PyPI name, for the libraries without a rosdep key (pinned in requirements.lock): a package
#: that imports one names it in its "pip-only" comment.
PIP_ONLY = {"mcap": "mcap", "zstandard": "zstandard", "lz4": "lz4", "onnx": "onnx", "onnxruntime": "onnxruntime",
            "foxglove": "foxglove-sdk", "dask": "dask", "distributed": "distributed"}
#: ROS keys a package needs without importing them, with the reason.
NOT_IMPORTED = {
    "ccisac_bringup": {"ros2launch": "the `ros2 launch` command that runs launch/ccisac.launch.py"},
}


def depends(pkg: str) -> dict[str, set[str]]:
    root = ET.parse(SRC / pkg / "package.xml").getroot()
    out: dict[str, set[str]] = {}
    for el in root:
        if el.tag.endswith("depend") and el.text:
            out.setdefault(el.tag, set()).add(el.text.strip())
    return out


def run_depends(pkg: str) -> set[str]:
    d = depends(pkg)
    return d.get("exec_depend", set()) | d.get("depend", set())


def pip_only_comment(pkg: str) -> set[str]:
    """The PyPI names listed in the package.xml comment ``pip-only (...): a, b``."""
    text = (SRC / pkg / "package.xml").read_text()
    found = re.findall(r"<!--\s*pip-only[^:]*:\s*([^>]*?)\s*-->", text)
    return {n.strip() for line in found for n in line.split(",") if n.strip()}


def file_imports(path: Path) -> set[str]:
    """Top-level names a file imports (``import``, ``from ... import``, ``pytest.importorskip("name")``)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "importorskip"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            names.add(node.args[0].value.split(".")[0])
    return names


@functools.cache
def _scan() -> dict:
    return import_graph.scan(REPO)


def topic_message_packages() -> set[str]:
    """The message packages the topic contract names (``Topic.msg_class`` imports them by name)."""
    from ccisac_msgs_py import topics

    return {t.msg_type.split("/")[0] for t in vars(topics).values() if isinstance(t, topics.Topic)}


def imported(pkg: str) -> set[str]:
    """Top-level names a package imports: its modules (static scan), its launch files, its topic table."""
    names = (set(import_graph.external_imports(REPO, imports=_scan())[pkg])
             | set(import_graph.package_imports(REPO, imports=_scan())[pkg]))
    for launch in (SRC / pkg / "launch").glob("*.launch.py"):
        names |= file_imports(launch)
    if pkg == "ccisac_msgs_py":
        names |= topic_message_packages()
    return {n for n in names if not import_graph.is_stdlib(n)}


def key_of(name: str) -> str:
    return ROSDEP_KEYS.get(name, name)


@pytest.mark.parametrize("pkg", PACKAGES)
def test_every_key_is_a_ros_package_ours_or_a_known_rosdep_key(pkg):
    for key in set().union(*depends(pkg).values()):
        ok = key in PACKAGES or key in ROSDEP_KEYS.values() or (import_graph.is_ros(key) or key == "ros2launch")
        assert ok, f"{pkg}/package.xml: {key} is neither a ROS 2 package nor a known rosdep key"


@pytest.mark.parametrize("pkg", PACKAGES)
def test_every_run_dependency_is_used(pkg):
    """No dependency the package does not import (its hosts would install what they never load)."""
    used = {key_of(n) for n in imported(pkg)} | set(NOT_IMPORTED.get(pkg, {}))
    unused = run_depends(pkg) - used
    assert not unused, f"{pkg}/package.xml declares {sorted(unused)}, which nothing of {pkg} imports"


@pytest.mark.parametrize("pkg", PACKAGES)
def test_every_third_party_import_is_declared_or_named_pip_only(pkg):
    names = imported(pkg) - set(PACKAGES)
    undeclared = {n for n in names if not import_graph.is_ros(n) and n not in PIP_ONLY and key_of(n) not in
                  run_depends(pkg)}
    assert not undeclared, f"{pkg} imports {sorted(undeclared)}: declare their rosdep keys or list them as pip-only"
    ros = {n for n in names if import_graph.is_ros(n)} - run_depends(pkg)
    assert not ros, f"{pkg} imports the ROS packages {sorted(ros)} without an <exec_depend>"
    assert pip_only_comment(pkg) == {PIP_ONLY[n] for n in names if n in PIP_ONLY}, (
        f"{pkg}/package.xml: the pip-only comment must list exactly the pip-only libraries it imports")


def test_the_bs_host_installs_no_camera_and_no_vision_stack():
    named = set().union(*depends("ccisac_bs").values())
    assert not named & {"ccisac_camera", "ccisac_bringup", "python3-opencv", "python3-matplotlib"}, named


def test_test_only_libraries_are_test_depends():
    """Every library the tests import that has a rosdep key is a test_depend of some package, and no test key is
    also a run dependency where only the tests use it."""
    test_imports = set()
    for py in (REPO / "tests").rglob("*.py"):
        test_imports |= file_imports(py)
    src_imports = set().union(*(imported(p) for p in PACKAGES))
    test_keys = set().union(*(depends(p).get("test_depend", set()) for p in PACKAGES))
    needed = {ROSDEP_KEYS[n] for n in test_imports - src_imports if n in ROSDEP_KEYS}
    assert needed <= test_keys, f"tests import libraries with rosdep keys {sorted(needed - test_keys)}: test_depend"
    for pkg in PACKAGES:
        extra = depends(pkg).get("test_depend", set()) - {ROSDEP_KEYS[n] for n in test_imports if n in ROSDEP_KEYS}
        assert not extra, f"{pkg}/package.xml: test_depend {sorted(extra)} that no test imports"
        assert not depends(pkg).get("test_depend", set()) & run_depends(pkg) - {"python3-pytest"}
