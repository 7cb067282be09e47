"""Test-run isolation for ROS 2: a free ROS_DOMAIN_ID per test module, localhost-only discovery.

The run's domain is set before any test imports rclpy (pytest_configure runs first). Every module
that talks ROS (its tests use ``ros_context``, ``spin``, ``processes`` or ``domain_id``, or it lives
in tests/graph, tests/integration or tests/reliability) then gets a domain of its own for its
duration, in ``os.environ`` (inherited by every node subprocess it starts) and in ``domain_id``:
a process or latched publisher an earlier module left behind, still shutting down on a loaded
host, can never match this module's readers or writers. Each domain is held by an flock on a file
in /tmp/ccisac-ros-domains until the run ends, so parallel runs on one machine never share one.
"""

from __future__ import annotations

import fcntl
import os
import sys
from pathlib import Path

import pytest

TESTS_DIR = Path(__file__).resolve().parent
REPO_ROOT = TESTS_DIR.parent
sys.path.insert(0, str(TESTS_DIR))  # makes tests/ros_harness.py importable under importlib mode

_LOCK_DIR = Path("/tmp/ccisac-ros-domains")
_DOMAIN_RANGE = range(11, 101)  # ROS_DOMAIN_ID 0..101 is safe on Linux; leave 0..10 to humans
_lock_fhs: list = []  # every domain this run holds (the locks last as long as the run)


def _claim_domain_id() -> int:
    _LOCK_DIR.mkdir(exist_ok=True)
    start = os.getpid() % len(_DOMAIN_RANGE)
    for i in range(len(_DOMAIN_RANGE)):
        dom = _DOMAIN_RANGE[(start + i) % len(_DOMAIN_RANGE)]
        fh = open(_LOCK_DIR / f"{dom}.lock", "w")  # noqa: SIM115 - held for the whole run
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.close()
            continue
        _lock_fhs.append(fh)
        return dom
    raise RuntimeError(f"no free ROS_DOMAIN_ID in {_DOMAIN_RANGE}")


def pytest_configure(config):
    os.environ["ROS_DOMAIN_ID"] = str(_claim_domain_id())
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)
    os.environ.setdefault("PYTHONUNBUFFERED", "1")


_ROS_FIXTURES = frozenset({"ros_context", "spin", "processes", "domain_id"})
_ROS_DIRS = frozenset({"graph", "integration", "reliability"})


def _module_talks_ros(request) -> bool:
    path = Path(str(request.node.path))
    if path.parent.name in _ROS_DIRS:
        return True
    return any(
        _ROS_FIXTURES & set(getattr(item, "fixturenames", ()))
        for item in request.session.items
        if Path(str(item.path)) == path
    )


@pytest.fixture(scope="module", autouse=True)
def _module_domain(request):
    """A ROS domain of the module's own while it runs (see the module docstring); the run's domain after."""
    if not _module_talks_ros(request):
        yield
        return
    before = os.environ["ROS_DOMAIN_ID"]
    os.environ["ROS_DOMAIN_ID"] = str(_claim_domain_id())
    try:
        yield
    finally:
        os.environ["ROS_DOMAIN_ID"] = before


@pytest.fixture(scope="module")
def domain_id() -> int:
    """This module's ROS domain id."""
    return int(os.environ["ROS_DOMAIN_ID"])



@pytest.fixture
def ros_context(domain_id):
    """A fresh rclpy Context in this run's domain, shut down after the test."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    yield ctx
    ctx.try_shutdown()


@pytest.fixture
def spin(ros_context):
    """Spin nodes on a multi-threaded executor thread: ``spin(node, ...)``; stopped after the test."""
    from ros_harness import Spinner

    spinners = []

    def start(*nodes):
        s = Spinner(ros_context, *nodes)
        spinners.append(s)
        return s

    yield start
    for s in spinners:
        s.stop()


@pytest.fixture
def processes(tmp_path):
    """Start node executables as subprocesses (``processes.start(exe, *args)``); all stopped after the test."""
    from ros_harness import ProcessGroup

    group = ProcessGroup(tmp_path)
    yield group
    group.stop_all()
