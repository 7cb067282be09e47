"""ament_python package ccisac_camera."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "ccisac_camera"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/weights", glob("weights/*")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="ccisac developers",
    maintainer_email="dev@ccisac.invalid",
    description="CC-ISAC Task A: synthetic airspace, camera rendering, UAV detector, DeepSense 6G import, nodes.",
    license="Apache-2.0",
    entry_points={
        # Node executables (ros2 run names) and their ccisac-* twins arrive with the
        # issues that build them.
        "console_scripts": [
            # ros2 run names of the nodes, and their twins on PATH
            "scene_node = ccisac_camera.scene_node:main",
            "camera_node = ccisac_camera.camera_node:main",
            "ccisac-scene-node = ccisac_camera.scene_node:main",
            "ccisac-camera-node = ccisac_camera.camera_node:main",
            # tools
            "ccisac-train-detector = ccisac_camera.detector.train:main",
            "ccisac-eval-detector = ccisac_camera.detector.evaluate:main",
            "ccisac-import-deepsense = ccisac_camera.deepsense:main",
            "ccisac-contact-sheet = ccisac_camera.contact_sheet:main",
        ],
    },
)
