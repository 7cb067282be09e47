"""ament_python package ccisac_msgs_py: the CC-ISAC topic contract."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "ccisac_msgs_py"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="ccisac developers",
    maintainer_email="dev@ccisac.invalid",
    description="CC-ISAC topic contract, QoS, frames, conversions and MCAP schemas",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            # ros2 run names
            "topic_echo_node = ccisac_msgs_py.topic_echo_node:main",
            "echo_node = ccisac_msgs_py.topic_echo_node:main_old_name",  # old name, until 0.2.0
            "recorder_node = ccisac_msgs_py.recorder_node:main",
            "replay = ccisac_msgs_py.replay:main",
            # the same on PATH for users without a ROS install
            "ccisac-topic-echo = ccisac_msgs_py.topic_echo_node:main",
            "ccisac-echo = ccisac_msgs_py.topic_echo_node:main_old_name",  # old name, until 0.2.0
            "ccisac-recorder = ccisac_msgs_py.recorder_node:main",
            "ccisac-replay = ccisac_msgs_py.replay:main",
            "ccisac-topics = ccisac_msgs_py.topics:main",
            "ccisac-mcap-recover = ccisac_msgs_py.mcap_recover:main",
        ],
    },
)
