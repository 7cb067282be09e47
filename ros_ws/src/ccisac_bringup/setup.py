"""ament_python package ccisac_bringup: the CC-ISAC system (launcher, demo, offline study and evaluation)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "ccisac_bringup"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/config/sweeps", glob("config/sweeps/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="ccisac developers",
    maintainer_email="dev@ccisac.invalid",
    description="CC-ISAC system: the graph spec and launcher, the demo, the offline study of Sec. VI, "
    "the evaluation of recordings, the simulator of training tables, figures.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "ccisac-launch = ccisac_bringup.launcher.cli:main",
            "ccisac-demo = ccisac_bringup.demo:main",
            "ccisac-paper = ccisac_bringup.study.paper:main",
            "ccisac-eval = ccisac_bringup.study.recording:main",
            "ccisac-simulate-data = ccisac_bringup.study.simulate:main",
            "ccisac-echo-plots = ccisac_bringup.figures.echo_plots:main",
            "ccisac-coherence = ccisac_bringup.figures.coherence:main",
            "ccisac-closed-loop = ccisac_bringup.engine.closed_loop:main",
            "foxglove_bridge_node = ccisac_bringup.foxglove_bridge_node:main",
            "ccisac-foxglove-bridge = ccisac_bringup.foxglove_bridge_node:main",
            "ccisac-scene3d = ccisac_bringup.figures.scene3d:main",
            "ccisac-sweep = ccisac_bringup.sweep.runner:main",
        ],
    },
)
