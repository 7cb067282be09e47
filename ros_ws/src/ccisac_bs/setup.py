"""ament_python package ccisac_bs."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "ccisac_bs"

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
    description="CC-ISAC base station: V2EDA, echo synthesis and processing, beam management, MMFE tracking, BS nodes.",
    license="Apache-2.0",
    entry_points={
        # Node executables (ros2 run names) and their ccisac-* twins arrive with the
        # issues that build them.
        "console_scripts": [],
    },
)
