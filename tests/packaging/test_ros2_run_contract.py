"""The `ros2 run` contract in the venv, and the same packages built by colcon."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ccisac_bringup.launcher.graph import GRAPH

REPO = Path(__file__).resolve().parents[2]
SRC = REPO / "ros_ws" / "src"
PACKAGES = sorted(p.name for p in SRC.iterdir() if (p / "package.xml").is_file())
sys.path.insert(0, str(REPO / "tools"))
from ament_develop import read_setup  # noqa: E402


def executables(pkg: str) -> list[str]:
    return [
        s.split("=", 1)[0].strip() for s in read_setup(SRC / pkg).get("entry_points", {}).get("console_scripts", [])
    ]


ALL_EXES = [(pkg, exe) for pkg in PACKAGES for exe in executables(pkg)]


def test_layout_of_each_package():
    assert PACKAGES == ["ccisac_bringup", "ccisac_bs", "ccisac_camera", "ccisac_msgs_py"]
    for pkg in PACKAGES:
        d = SRC / pkg
        assert (d / "resource" / pkg).is_file()
        cfg = (d / "setup.cfg").read_text()
        assert f"script_dir=$base/lib/{pkg}" in cfg and f"install_scripts=$base/lib/{pkg}" in cfg
        xml = (d / "package.xml").read_text()
        assert 'format="3"' in xml and "<build_type>ament_python</build_type>" in xml and f"<name>{pkg}</name>" in xml


def test_node_executables_have_ccisac_twins_on_path():
    for pkg in PACKAGES:
        exes = executables(pkg)
        for exe in exes:
            if exe.endswith("_node") or exe == "replay":
                twin = "ccisac-" + exe.replace("_node", "-node").replace("_", "-")
                assert twin in exes or f"ccisac-{exe.removesuffix('_node').replace('_', '-')}" in exes, (
                    f"{pkg}/{exe} has no ccisac-* twin"
                )


@pytest.mark.parametrize("pkg,exe", ALL_EXES, ids=[f"{p}/{e}" for p, e in ALL_EXES])
def test_ros2_run_finds_executable_in_venv(pkg, exe):
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    prefix = Path(get_package_prefix(pkg))
    assert prefix == Path(sys.prefix)
    path = prefix / "lib" / pkg / exe
    assert path.is_file() and os.access(path, os.X_OK)
    assert (Path(get_package_share_directory(pkg)) / "package.xml").is_file()
    r = subprocess.run([str(path), "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "usage" in r.stdout.lower()
    assert (Path(sys.prefix) / "bin" / exe).is_file()


@pytest.mark.slow
def test_colcon_build_gives_the_same_contract(tmp_path):
    """colcon (from PyPI) builds the workspace; the installed layout satisfies `ros2 run`."""
    colcon = Path(sys.prefix) / "bin" / "colcon"
    r = subprocess.run(
        [
            str(colcon),
            "--log-base",
            str(tmp_path / "log"),
            "build",
            "--base-paths",
            str(SRC),
            "--build-base",
            str(tmp_path / "build"),
            "--install-base",
            str(tmp_path / "install"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    install = tmp_path / "install"
    for pkg in PACKAGES:
        assert (install / pkg / "share" / "ament_index" / "resource_index" / "packages" / pkg).is_file()
        assert (install / pkg / "share" / pkg / "package.xml").is_file()
    checks = [
        f"cd {tmp_path}",
        "source install/setup.bash",
        "python -c 'import ccisac_msgs_py, sys; print(ccisac_msgs_py.__file__)'",
    ]
    for pkg, exe in ALL_EXES:
        exe_path = install / pkg / "lib" / pkg / exe
        assert exe_path.is_file() and os.access(exe_path, os.X_OK), exe_path
        checks.append(f"{exe_path} --help > /dev/null")
    env = {k: v for k, v in os.environ.items() if k != "AMENT_PREFIX_PATH"}
    env["AMENT_PREFIX_PATH"] = sys.prefix  # the ROS underlay (the venv's ros-jazzy wheels)
    env["PATH"] = f"{Path(sys.prefix) / 'bin'}:{env['PATH']}"
    r = subprocess.run(["bash", "-c", " && ".join(checks)], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert str(install) in r.stdout, "after sourcing, the colcon-built package must shadow the venv's"
    # ccisac-launch of the install space finds each node through the ament index (the install shadows the venv),
    # and runs it from there; the launch file is installed beside the config
    assert (install / "ccisac_bringup" / "share" / "ccisac_bringup" / "launch" / "ccisac.launch.py").is_file()
    resolve = ("python -c 'from ccisac_bringup.launcher.graph import GRAPH, check_executable; "
               "[print(check_executable(s.package, s.name)) for s in GRAPH]'")
    launcher = install / "ccisac_bringup" / "lib" / "ccisac_bringup" / "ccisac-launch"
    run = f"{launcher} --nodes recorder_node --duration 1 --out {tmp_path / 'run'}"
    r = subprocess.run(["bash", "-c", " && ".join([*checks[:2], resolve, run])], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    found = [Path(line) for line in r.stdout.splitlines() if line.startswith("/")]
    assert found == [install / s.package / "lib" / s.package / s.name for s in GRAPH], found
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["node_exit_codes"] == {"recorder_node": 0}
