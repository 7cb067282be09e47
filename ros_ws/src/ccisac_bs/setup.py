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
        "console_scripts": [
            # ros2 run names of the nodes, and their twins on PATH
            "v2eda_node = ccisac_bs.v2eda_node:main",
            "bs_node = ccisac_bs.bs_node:main",
            "ccisac-v2eda-node = ccisac_bs.v2eda_node:main",
            "ccisac-bs-node = ccisac_bs.bs_node:main",
            # tools
            "ccisac-echo-check = ccisac_bs.echo_check:main",
            "ccisac-train = ccisac_bs.training.train:main",
            "ccisac-complexity = ccisac_bs.models.complexity:main",
        ],
    },
)
