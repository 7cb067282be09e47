"""docker/Dockerfile stays consistent with the pins and the ament layout (no Docker engine here)."""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DOCKERFILE = (REPO / "docker" / "Dockerfile").read_text()


def pins() -> dict[str, str]:
    out = {}
    for line in (REPO / "requirements.lock").read_text().splitlines():
        if line and not line.startswith("#"):
            name, _, ver = line.partition("==")
            out[name.lower()] = ver
    return out


def test_base_image_is_stock_jazzy():
    assert re.search(r"^FROM ros:jazzy-[a-z-]+$", DOCKERFILE, re.M)


def test_every_runtime_library_is_pinned_and_torch_is_the_cpu_pin():
    runtime = re.search(r'^ARG PIP_RUNTIME="([^"]+)"', DOCKERFILE, re.M).group(1).split()
    p = pins()
    missing = [r for r in runtime if r.lower() not in p]
    assert not missing, f"not pinned in requirements.lock: {missing}"
    assert p["torch"] == "2.13.0"
    assert "requirements.lock" in DOCKERFILE and "-c /tmp/constraints.txt" in DOCKERFILE


def test_every_third_party_import_of_the_packages_is_installed_by_the_image():
    """Each top-level import in ros_ws/src is ROS (rosdep), stdlib, ours, or in PIP_RUNTIME."""
    import sys

    runtime = {r.lower() for r in re.search(r'^ARG PIP_RUNTIME="([^"]+)"', DOCKERFILE, re.M).group(1).split()}
    import_names = {"cv2": "opencv-python-headless", "yaml": "pyyaml", "mcap": "mcap", "rosbags": "rosbags",
                    "foxglove": "foxglove-sdk", "mpl_toolkits": "matplotlib"}
    ros = ros_keys()  # rosdep installs them from the package.xml files
    ours = {p.name for p in (REPO / "ros_ws" / "src").iterdir()}
    apt_provided = {"yaml", "setuptools"}  # python3-yaml via rosdep key in package.xml; setuptools in the base image
    for py in (REPO / "ros_ws" / "src").rglob("*.py"):
        for mod in top_level_imports(py):
            if mod in sys.stdlib_module_names or mod in ros or mod in ours or mod in apt_provided:
                continue
            assert import_names.get(mod, mod).lower() in runtime, f"{py}: imports {mod}, not installed by the image"


def ros_keys() -> set[str]:
    """The ROS 2 packages the package.xml files depend on (not ours, not a python3-* rosdep key)."""
    import xml.etree.ElementTree as ET

    src = REPO / "ros_ws" / "src"
    ours = {p.name for p in src.iterdir()}
    keys = {el.text.strip() for xml in src.glob("*/package.xml") for el in ET.parse(xml).getroot()
            if el.tag.endswith("depend") and el.text}
    return {k for k in keys if k not in ours and not k.startswith("python3-")}


def test_rosdep_skips_only_python_keys_the_image_pip_installs_or_tests_use():
    skipped = set(re.search(r'--skip-keys "([^"]+)"', DOCKERFILE).group(1).split())
    assert all(k.startswith("python3-") for k in skipped)
    assert "python3-yaml" not in skipped  # from rosdep (apt), not pip


def top_level_imports(path: Path) -> set[str]:
    """Top-level module names imported anywhere in a file (absolute imports only)."""
    import ast

    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names - {"__future__"}


def test_workspace_is_colcon_built_and_sourced():
    assert "colcon build" in DOCKERFILE and "rosdep install --from-paths src" in DOCKERFILE
    assert "source /ws/install/setup.bash" in DOCKERFILE
