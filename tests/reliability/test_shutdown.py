"""Stopping: a node stops cleanly on SIGINT, or tells where it is stuck; the launcher asks before it escalates.

* rclpy's signal handler shuts the context down from another thread, so ``rclpy.spin`` can fail in
  an rcl call on the now-invalid context (``RCLError: failed to initialize wait set``) instead of
  raising ``ExternalShutdownException``: :func:`node_runtime.run_node` counts that as a clean stop
  (seen as exit code 1 of camera_node and recorder_node in 2 of 15 launcher runs).
* A node that does not stop is asked for its Python stacks (``STACK_DUMP_SIGNAL``, faulthandler) so
  its log says where it hangs; a teardown (DDS, interpreter exit) that hangs ends by itself after
  ``TEARDOWN_TIMEOUT_S`` with the stacks and exit code 1.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ccisac_bringup.launcher import graph, supervisor
from ccisac_msgs_py import node_runtime
from ros_harness import wait_for

pytestmark = pytest.mark.reliability

LIB = Path(sys.prefix) / "lib"


@pytest.fixture
def no_sigterm_handler(monkeypatch):
    """run_node in this process: keep pytest's SIGTERM handler, and disarm its teardown watchdog after."""
    import faulthandler

    monkeypatch.setattr(node_runtime.signal, "signal", lambda *_a: None)
    yield
    faulthandler.cancel_dump_traceback_later()


def _racing_spin(rclpy, context_ok: bool):
    from rclpy.impl.implementation_singleton import rclpy_implementation

    def spin(node):
        if not context_ok:
            rclpy.try_shutdown()  # what the signal handler's thread does, just before the executor's rcl call
        raise rclpy_implementation.RCLError("failed to initialize wait set: the given context is not valid")

    return spin


def test_a_shutdown_racing_the_executor_is_a_clean_stop(monkeypatch, no_sigterm_handler):
    import rclpy
    from rclpy.node import Node

    monkeypatch.setattr(rclpy, "spin", _racing_spin(rclpy, context_ok=False))
    assert node_runtime.run_node(lambda _rest: Node("racer"), ["racer"], name="racer") == 0
    assert not rclpy.ok()


def test_an_rcl_error_while_the_context_is_valid_is_not_hidden(monkeypatch, no_sigterm_handler):
    import rclpy
    from rclpy.impl.implementation_singleton import rclpy_implementation
    from rclpy.node import Node

    monkeypatch.setattr(rclpy, "spin", _racing_spin(rclpy, context_ok=True))
    with pytest.raises(rclpy_implementation.RCLError, match="wait set"):
        node_runtime.run_node(lambda _rest: Node("racer"), ["racer"], name="racer")
    assert not rclpy.ok()  # shut down all the same


def test_a_node_writes_its_stacks_on_the_dump_signal_and_keeps_running(processes):
    # scene_node waiting for 5 subscribers that never come: spinning, nothing else to do
    proc = processes.start(LIB / "ccisac_camera" / "scene_node", "--ros-args", "-p", "wait_for_subscribers:=5")
    assert wait_for(lambda: "scene seed" in processes.output(proc), 30.0), processes.output(proc)
    # "scene seed" is logged in the constructor: on a loaded host the first dump can still show __init__, so ask
    # again, one dump at a time (each one awaited), until the node is in its spin (a hang fails at the bound)
    dumps, last = 0, ""
    while dumps < 30 and not ("in spin" in last and "run_node" in last):
        text = processes.output(proc)
        before, seen = len(text), text.count("most recent call first")  # a line per thread in each dump
        proc.send_signal(node_runtime.STACK_DUMP_SIGNAL)
        dumps += 1
        assert wait_for(lambda seen=seen: processes.output(proc).count("most recent call first") > seen, 10.0), \
            processes.output(proc)
        last = processes.output(proc)[before:]
    assert "in spin" in last and "run_node" in last, processes.output(proc)
    assert proc.poll() is None  # still running
    assert processes.stop(proc) == 0, processes.output(proc)


#: A process that ignores SIGINT and sits in a function named after what it models.
STUCK_NODE = """
import faulthandler, signal, sys, time
faulthandler.register(signal.SIGUSR1, all_threads=True)
signal.signal(signal.SIGINT, signal.SIG_IGN)
def stuck_in_shutdown():
    time.sleep(60)
print("up", flush=True)
stuck_in_shutdown()
"""


def test_stop_asks_a_node_that_does_not_stop_for_its_stacks(tmp_path, monkeypatch):
    assert node_runtime.STACK_DUMP_SIGNAL == signal.SIGUSR1  # what STUCK_NODE registers
    monkeypatch.setattr(supervisor, "SIGINT_GRACE_S", 0.3)
    monkeypatch.setattr(supervisor, "SIGTERM_GRACE_S", 2.0)
    log = tmp_path / "stuck.log"
    with open(log, "wb") as fh:
        stuck = subprocess.Popen([sys.executable, "-c", STUCK_NODE], stdout=fh, stderr=subprocess.STDOUT,
                                 start_new_session=True)
    assert wait_for(lambda: "up" in log.read_text(), 10.0)
    said: list[str] = []
    lau = supervisor.Launcher(tmp_path, tmp_path / "p.yaml", graph=(), log=said.append)
    lau.running["stuck"] = supervisor.Running(graph.NodeSpec("stuck", "x", "x"), stuck, log)
    t0 = time.monotonic()
    codes = lau.stop()
    assert codes["stuck"] == -signal.SIGTERM  # SIGTERM (default action) ended it; no SIGKILL needed
    assert time.monotonic() - t0 < 10.0
    text = log.read_text()
    assert "stuck_in_shutdown" in text, text
    assert any("its stacks go to" in s and str(log) in s for s in said), said


#: A node whose DDS teardown hangs: it ends its own spin after 0.2 s, then destroy_node never returns.
HANGING_TEARDOWN = """
import time, rclpy
from rclpy.node import Node
from ccisac_msgs_py import node_runtime

class HangsInTeardown(Node):
    def __init__(self):
        super().__init__("hangs_in_teardown")
        self.create_timer(0.2, rclpy.try_shutdown)
    def destroy_node(self):
        time.sleep(60)

raise SystemExit(node_runtime.run_node(lambda _rest: HangsInTeardown(), ["x"], name="hangs_in_teardown"))
"""


def test_a_teardown_that_hangs_ends_with_the_stacks_and_exit_code_1():
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", HANGING_TEARDOWN], capture_output=True, text=True, timeout=60)
    elapsed = time.monotonic() - t0
    assert r.returncode == 1, r.stderr
    assert "Timeout" in r.stderr and "in destroy_node" in r.stderr, r.stderr
    assert elapsed < node_runtime.TEARDOWN_TIMEOUT_S + 20.0  # bounded (start-up is most of it), not 60 s
    assert node_runtime.TEARDOWN_TIMEOUT_S < supervisor.SIGINT_GRACE_S  # the launcher sees an exit, not a hang
