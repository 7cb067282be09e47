"""Helpers for tests that run real ROS 2 nodes: in-process on an executor thread, or as processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

VENV = Path(sys.prefix)


def wait_for(predicate: Callable[[], bool], timeout_s: float, interval_s: float = 0.02) -> bool:
    """Poll ``predicate`` until it is true or ``timeout_s`` passes; return its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return bool(predicate())


class Spinner:
    """A MultiThreadedExecutor spinning ``nodes`` on a background thread."""

    def __init__(self, context, *nodes):
        from rclpy.executors import MultiThreadedExecutor

        self.executor = MultiThreadedExecutor(num_threads=2, context=context)
        self.nodes = list(nodes)
        for n in nodes:
            self.executor.add_node(n)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from rclpy.executors import ExternalShutdownException

        try:
            self.executor.spin()
        except ExternalShutdownException:
            pass

    def stop(self) -> None:
        self.executor.shutdown(timeout_sec=2.0)
        self._thread.join(timeout=5.0)
        for n in self.nodes:
            n.destroy_node()


class Collector:
    """Subscribe to one topic with its contract QoS and keep what arrives."""

    def __init__(self, node, topic, qos=None):
        self.messages: list = []
        self._lock = threading.Lock()
        node.create_subscription(topic.msg_class, topic.name, self._on, qos or topic.qos.to_rclpy())

    def _on(self, msg) -> None:
        with self._lock:
            self.messages.append(msg)

    def wait(self, count: int, timeout_s: float = 10.0) -> list:
        wait_for(lambda: len(self.messages) >= count, timeout_s)
        with self._lock:
            return list(self.messages)


def wait_for_subscribers(publisher, count: int = 1, timeout_s: float = 10.0) -> bool:
    """Block until ``publisher`` has matched ``count`` subscriptions (DDS discovery done)."""
    return wait_for(lambda: publisher.get_subscription_count() >= count, timeout_s)


class ProcessGroup:
    """Node executables run as subprocesses with their output in files under ``log_dir``."""

    def __init__(self, log_dir: Path):
        self.log_dir = Path(log_dir)
        self.procs: list[tuple[subprocess.Popen, Path]] = []

    def start(self, exe: str | Path, *args: str, env: dict | None = None) -> subprocess.Popen:
        exe = Path(exe)
        log = self.log_dir / f"{exe.name}-{len(self.procs)}.log"
        fh = open(log, "wb")  # noqa: SIM115 - closed by the child's exit
        proc = subprocess.Popen(
            [str(exe), *args],
            stdout=fh,
            stderr=subprocess.STDOUT,
            env={**os.environ, **(env or {})},
            start_new_session=True,
        )
        self.procs.append((proc, log))
        return proc

    def output(self, proc: subprocess.Popen) -> str:
        for p, log in self.procs:
            if p is proc:
                return log.read_text(errors="replace")
        raise KeyError(proc)

    @staticmethod
    def stop(proc: subprocess.Popen, grace_s: float = 5.0) -> int:
        """SIGINT, then SIGKILL after ``grace_s``; return the exit code."""
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        return proc.returncode

    def stop_all(self) -> None:
        for proc, _ in self.procs:
            self.stop(proc)
