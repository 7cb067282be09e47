"""``ccisac-launch``: start the CC-ISAC graph, one OS process per node (as ``ros2 launch`` would).

    ccisac-launch [--config FILE] [--duration S] [--seed N] [--snr-db X] [--level S] [--method M]
                  [--fps F] [--out DIR] [--respawn] [--single-process] [--fault KIND=VALUE ...]

1. Writes ``DIR/params.yaml``: every node's parameter overrides (the ``--config`` file, a
   ROS parameter YAML with sections per node, then the flags) and starts each node of
   :data:`GRAPH` as ``<prefix>/lib/<pkg>/<exe> --ros-args --params-file DIR/params.yaml``,
   its output in ``DIR/logs/<node>.log``. The recorder writes ``DIR/graph.mcap``.
2. Waits for discovery (every node visible on the graph), then runs for ``--duration``
   seconds or until ``scene_node`` ends the flight. A node that dies is restarted with
   ``--respawn`` (at most ``MAX_RESPAWNS`` times), otherwise the run fails.
3. Stops the graph sources first and the recorder last (so it records everything): SIGINT,
   then SIGTERM and SIGKILL after grace periods; a node still running when its SIGINT grace
   ends is first asked for its threads' stacks (``STACK_DUMP_SIGNAL``, into its log). Writes
   ``DIR/summary.json`` (``ccisac_msgs_py.summary`` of the recording, plus ``node_exit_codes``,
   ``respawns`` and ``unclean_stops``) and ``DIR/launch.log``, and exits non-zero if the run failed:
   a node died during it, or the recorder did not finish its file (:func:`run_verdict`). A node
   that fails only to stop cleanly after a complete run is a warning, not a failure.

``--single-process`` runs all nodes in this process on one multi-threaded executor
(each node module exposes ``NODE_CLASS``), which is convenient for profiling.

Fault injection (issue 9, docs/reliability.md): ``--fault KIND=VALUE`` (repeatable) sets the
fault parameters of the nodes (:data:`FAULT_FLAGS`), e.g. ``--fault camera-blackout=2:4
--fault echo-loss-burst=3:5 --fault snr-step=4:-60 --fault detector-miss=0.3``; times are
seconds of flight time since frame 0. ``--fault kill=bs_node@5`` SIGKILLs that node at
t = 5 s (needs ``--respawn``): the launcher follows the flight on ``/ccisac/truth``, passes the
flight's frame-0 stamp to the respawned node (``fault.t0_ns``) and records each kill and respawn
on ``/diagnostics`` (``fault.kill.<node>.<i>.start_s`` / ``.end_s``) and in ``summary.json``
(``faults``).
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from ccisac_msgs_py.node_runtime import STACK_DUMP_SIGNAL

#: Grace periods [s] before SIGTERM and then SIGKILL when stopping a node.
SIGINT_GRACE_S = 5.0
SIGTERM_GRACE_S = 2.0
#: Time [s] given to a node that did not stop to write its stacks into its log before SIGTERM.
STACK_DUMP_WAIT_S = 0.5
#: Time [s] the recorder keeps running after the other nodes stopped (drains DDS queues).
RECORDER_DRAIN_S = 0.5
#: Discovery timeout [s]: every node must be on the graph by then.
DISCOVERY_TIMEOUT_S = 30.0
MAX_RESPAWNS = 3
#: Time [s] the graph keeps running after the flight's last frame, so it flows through every node.
FLIGHT_DRAIN_S = 1.0
#: Longest wait [s] for scene_node to start the flight and end it after --duration.
FLIGHT_START_MARGIN_S = 15.0
#: Each node is one process on a small machine: numeric libraries get one thread each, so
#: five processes do not oversubscribe the cores (threaded BLAS stalls tiny products badly).
NODE_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@dataclass(frozen=True)
class NodeSpec:
    """One node of the graph: ``ros2 run <package> <executable>``; ``module`` for --single-process."""

    name: str
    package: str
    module: str

    @property
    def executable(self) -> Path:
        return Path(sys.prefix) / "lib" / self.package / self.name


#: The CC-ISAC graph in start order (sources first; the recorder is started first too, so
#: it is subscribed before anything is published, and stopped last).
GRAPH: tuple[NodeSpec, ...] = (
    NodeSpec("recorder_node", "ccisac_msgs_py", "ccisac_msgs_py.recorder_node"),
    NodeSpec("bs_node", "ccisac_bs", "ccisac_bs.bs_node"),
    NodeSpec("v2eda_node", "ccisac_bs", "ccisac_bs.v2eda_node"),
    NodeSpec("camera_node", "ccisac_camera", "ccisac_camera.camera_node"),
    NodeSpec("scene_node", "ccisac_camera", "ccisac_camera.scene_node"),
)
#: Nodes that --nodes may name besides the graph's (a validating watcher of the topics).
EXTRA_NODES: tuple[NodeSpec, ...] = (NodeSpec("topic_echo_node", "ccisac_msgs_py", "ccisac_msgs_py.topic_echo_node"),)

#: The node whose clean exit means "the flight is over".
FLIGHT_NODE = "scene_node"
#: The node whose clean exit completes the recording (stopped last).
RECORDER_NODE = "recorder_node"

#: Nodes that declare the fault parameters (``fault.t0_ns`` is passed to them on respawn).
FAULT_NODES = ("camera_node", "bs_node")

#: Launcher flag -> (node, parameter) it sets.
FLAG_PARAMS: dict[str, list[tuple[str, str]]] = {
    "seed": [("scene_node", "seed"), ("camera_node", "seed")],
    "fps": [("scene_node", "fps")],
    "duration": [("scene_node", "duration_s")],
    "snr_db": [("bs_node", "echo.snr_db")],
    "level": [("bs_node", "codebook.level")],
    "method": [("bs_node", "method")],
}


#: ``--fault KIND=VALUE`` -> (node, parameter, value syntax). Window kinds append to a list of
#: windows, the others set a value (the last one given wins). ``kill`` is handled by the launcher.
FAULT_FLAGS: dict[str, tuple[str, str, str]] = {
    "camera-blackout": ("camera_node", "fault.camera_blackout", "windows"),
    "camera-blackout-every": ("camera_node", "", "period"),
    "occlusion": ("camera_node", "fault.occlusion", "windows"),
    "detector-miss": ("camera_node", "fault.detector_miss_rate", "rate"),
    "echo-loss-burst": ("bs_node", "fault.echo_loss_bursts", "windows"),
    "echo-loss": ("bs_node", "echo_loss_rate", "rate"),
    "snr-step": ("bs_node", "fault.snr_steps", "steps"),
    "clock-jitter": ("bs_node", "fault.clock_jitter_s", "seconds"),
    "sync-offset": ("bs_node", "", "offset"),
    "kill": ("", "", "kill"),
}
#: Nodes ``--fault kill=`` may not name: the flight's clock and the recording restart from scratch.
UNKILLABLE = ("scene_node", "recorder_node")
#: The respawned node gets the flight's frame-0 stamp through this parameter.
T0_PARAM = "fault.t0_ns"


@dataclass(frozen=True)
class KillFault:
    node: str
    t_s: float


def parse_faults(values: list[str] | None) -> tuple[dict[str, dict], list[KillFault]]:
    """``--fault`` values -> (per-node parameter overrides, kills); errors name the flag and the syntax."""
    from ccisac_msgs_py import faults

    params: dict[str, dict] = {}
    kills: list[KillFault] = []
    for raw in values or []:
        flag = f"--fault {raw}"
        kind, sep, value = raw.partition("=")
        kind, value = kind.strip(), value.strip()
        if not sep or kind not in FAULT_FLAGS:
            raise ValueError(f"{flag}: expected KIND=VALUE with KIND one of {sorted(FAULT_FLAGS)}")
        node, key, syntax = FAULT_FLAGS[kind]
        section = params.setdefault(node, {}) if node else {}
        if syntax in ("windows", "steps"):
            parse = faults.parse_windows if syntax == "windows" else faults.parse_steps
            merged = ",".join(x for x in (section.get(key, ""), value) if x)
            parse(flag, merged)  # validates the value and the union (disjoint windows, increasing steps)
            section[key] = merged
        elif syntax == "rate":
            x = faults.parse_number(flag, value, "a probability, e.g. 0.3")
            if not 0.0 <= x <= 1.0:
                raise ValueError(f"{flag}: expected a probability in [0, 1], got {value!r}")
            section[key] = x
        elif syntax == "seconds":
            x = faults.parse_number(flag, value, "a time [s], e.g. 0.005")
            if not 0.0 <= x <= 1.0:
                raise ValueError(f"{flag}: expected a time in [0, 1] s, got {value!r}")
            section[key] = x
        elif syntax == "period":
            bits = value.split(":")
            if len(bits) != 2:
                raise ValueError(f"{flag}: expected PERIOD:DURATION [s], e.g. camera-blackout-every=5:1")
            period, duration = (faults.parse_number(flag, b, "PERIOD:DURATION [s]") for b in bits)
            if not 0.0 < duration < period:
                raise ValueError(f"{flag}: expected 0 < DURATION < PERIOD, got {value!r}")
            section["fault.camera_blackout_period_s"] = period
            section["fault.camera_blackout_duration_s"] = duration
        elif syntax == "offset":
            from ..tracker import SYNC_OFFSET_MODES

            mode, _, t = value.partition(":")
            if mode not in SYNC_OFFSET_MODES:
                raise ValueError(f"{flag}: expected MODE[:MAX_S] with MODE one of {list(SYNC_OFFSET_MODES)}")
            section["sync_offset_mode"] = mode
            if t:
                x = faults.parse_number(flag, t, "MAX_S [s]")
                if not 0.0 <= x <= 1.0:
                    raise ValueError(f"{flag}: expected MAX_S in [0, 1] s, got {t!r}")
                section["sync_offset_max_s"] = x
        else:  # kill
            name, at, t = value.partition("@")
            if not at or not name:
                raise ValueError(f"{flag}: expected NODE@T (e.g. kill=bs_node@5)")
            known = [s.name for s in GRAPH if s.name not in UNKILLABLE]
            if name not in known:
                raise ValueError(f"{flag}: expected a node of {known} ({', '.join(UNKILLABLE)} cannot be killed)")
            x = faults.parse_number(flag, t, "T [s]")
            if not 0.0 <= x <= faults.MAX_FAULT_TIME_S:
                raise ValueError(f"{flag}: expected 0 <= T <= {faults.MAX_FAULT_TIME_S:g} s, got {t!r}")
            kills.append(KillFault(name, x))
    return params, sorted(kills, key=lambda k: k.t_s)


class FaultSupervisor:
    """Follows the flight on ``/ccisac/truth`` (frame 0's stamp, the latest stamp), SIGKILLs nodes at
    their kill times, and records kills and respawns on ``/diagnostics`` (flight time [s])."""

    def __init__(self, kills: list[KillFault], log=print):
        self.pending = list(kills)
        self.log = log
        self.t0_ns: int | None = None
        self.last_ns: int | None = None
        self.events: list[dict] = []  # {"node", "kill_s", "respawn_s"}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._diag = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def flight_s(self) -> float | None:
        with self._lock:
            if self.t0_ns is None or self.last_ns is None:
                return None
            return (self.last_ns - self.t0_ns) / 1e9

    def due(self) -> list[KillFault]:
        """Kills whose time has come (removed from the pending list)."""
        t = self.flight_s()
        if t is None:
            return []
        out = [k for k in self.pending if k.t_s <= t]
        self.pending = [k for k in self.pending if k.t_s > t]
        return out

    def killed(self, node: str) -> None:
        t = self.flight_s()
        with self._lock:
            self.events.append({"node": node, "kill_s": t, "respawn_s": None})

    def respawned(self, node: str) -> None:
        t = self.flight_s()
        with self._lock:
            for ev in reversed(self.events):
                if ev["node"] == node and ev["respawn_s"] is None:
                    ev["respawn_s"] = t
                    break

    def _record(self) -> None:
        """Kills and respawns into the diagnostics counters (on the spin thread, which also publishes them)."""
        if self._diag is None:
            return
        from ccisac_msgs_py import faults

        with self._lock:
            events = [dict(ev) for ev in self.events]
        per_node: dict[str, int] = {}
        for ev in events:
            i = per_node.get(ev["node"], 0)
            per_node[ev["node"]] = i + 1
            base = f"{faults.KEY_PREFIX}{faults.KILL}.{ev['node']}.{i}"
            if ev["kill_s"] is not None:
                self._diag.counters[f"{base}.start_s"] = round(ev["kill_s"], 6)
            if ev["respawn_s"] is not None:
                self._diag.counters[f"{base}.end_s"] = round(ev["respawn_s"], 6)
        if self.t0_ns is not None:
            self._diag.counters[faults.T0_KEY] = self.t0_ns

    def _run(self) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        from ccisac_msgs_py import convert, topics
        from ccisac_msgs_py.node_runtime import Diagnostics

        ctx = rclpy.context.Context()
        rclpy.init(context=ctx)
        node = Node("ccisac_launch_faults", context=ctx)
        self._diag = Diagnostics(node)

        def on_truth(msg):
            stamp = convert.stamp_from_msg(msg.header.stamp)
            with self._lock:
                if self.t0_ns is None:
                    self.t0_ns = stamp
                self.last_ns = max(stamp, self.last_ns or stamp)

        node.create_subscription(topics.TRUTH.msg_class, topics.TRUTH.name, on_truth, topics.TRUTH.qos.to_rclpy())
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        while not self._stop.is_set():
            ex.spin_once(timeout_sec=0.05)
            self._record()
        self._record()
        self._diag.publish()  # the final record, before the recorder stops
        t_end = time.monotonic() + 0.3
        while time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.05)
        node.destroy_node()
        ctx.try_shutdown()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)


def build_params(config: Path | None, flags: dict, out_dir: Path, graph=GRAPH) -> dict:
    """Parameter overrides per node: the ``--config`` file, then the flags, then the output path."""
    params: dict[str, dict] = {spec.name: {} for spec in graph}
    if config is not None:
        doc = yaml.safe_load(config.read_text()) or {}
        if not isinstance(doc, dict):
            raise ValueError(f"{config}: expected a ROS parameter YAML (node: ros__parameters: ...)")
        for node, section in doc.items():
            if node not in params:
                raise ValueError(f"{config}: unknown node {node!r}; the graph has {sorted(params)}")
            if not isinstance(section, dict) or "ros__parameters" not in section:
                raise ValueError(f"{config}: node {node!r} needs a 'ros__parameters' mapping")
            params[node].update(section["ros__parameters"] or {})
    for flag, value in flags.items():
        if value is None or flag in ("faults", "faults_watch"):
            continue
        for node, key in FLAG_PARAMS[flag]:
            if node in params:
                params[node][key] = value
    for node, section in (flags.get("faults") or {}).items():
        if node in params:
            params[node].update(section)
    if "recorder_node" in params:
        params["recorder_node"]["output"] = str(out_dir / "graph.mcap")
    if "scene_node" in params:  # start the flight when every truth consumer of the graph is subscribed
        consumers = [n for n in ("camera_node", "bs_node", "recorder_node") if n in params]
        watchers = 1 if flags.get("faults_watch") else 0  # the FaultSupervisor must see frame 0 too
        params["scene_node"].setdefault("wait_for_subscribers", len(consumers) + watchers)
    return params


def write_params_file(params: dict, path: Path) -> None:
    path.write_text(yaml.safe_dump({n: {"ros__parameters": p} for n, p in params.items() if p}, sort_keys=True))


@dataclass
class Running:
    spec: NodeSpec
    proc: subprocess.Popen
    log: Path
    respawns: int = 0
    exit_codes: list[int] = field(default_factory=list)
    peak_rss_mb: float = 0.0
    cpu_s: float = 0.0

    def sample(self) -> None:
        """Peak resident memory and CPU time so far, from /proc (Linux), while the process lives."""
        try:
            status = Path(f"/proc/{self.proc.pid}/status").read_text()
            hwm = next(int(ln.split()[1]) for ln in status.splitlines() if ln.startswith("VmHWM:"))
            self.peak_rss_mb = max(self.peak_rss_mb, hwm / 1024.0)
            fields_ = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
            self.cpu_s = (int(fields_[11]) + int(fields_[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, StopIteration, ValueError, IndexError):
            pass


class Launcher:
    """Process supervision of one run of the graph."""

    def __init__(self, out_dir: Path, params_file: Path, graph=GRAPH, respawn: bool = False, log=print,
                 supervisor: FaultSupervisor | None = None):
        self.supervisor = supervisor
        self.out_dir = out_dir
        self.params_file = params_file
        self.graph = graph
        self.respawn = respawn
        self.log = log
        self.running: dict[str, Running] = {}
        #: Nodes that had exited on their own (code != 0) when the stop began: failures of the run.
        self.dead_at_stop: dict[str, int] = {}
        #: Nodes that needed more than SIGINT to stop: the last signal sent.
        self.escalated: dict[str, str] = {}
        (out_dir / "logs").mkdir(parents=True, exist_ok=True)

    def _spawn(self, spec: NodeSpec, extra_params: dict | None = None) -> subprocess.Popen:
        if not os.access(spec.executable, os.X_OK):
            raise FileNotFoundError(f"{spec.executable}: not installed (run 'make setup')")
        log = self.out_dir / "logs" / f"{spec.name}.log"
        fh = open(log, "ab")  # noqa: SIM115 - the child owns it
        args = [str(spec.executable), "--ros-args", "--params-file", str(self.params_file)]
        for k, v in (extra_params or {}).items():
            args += ["-p", f"{k}:={v}"]
        env = {**os.environ, **{k: v for k, v in NODE_ENV.items() if k not in os.environ}}
        return subprocess.Popen(args, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True, env=env)

    def start(self) -> None:
        for spec in self.graph:
            proc = self._spawn(spec)
            self.running[spec.name] = Running(spec, proc, self.out_dir / "logs" / f"{spec.name}.log")
            self.log(f"started {spec.package}/{spec.name} (pid {proc.pid})")

    def poll(self) -> str | None:
        """Check the nodes once: respawn or report a dead one. Returns 'flight_over', 'failed' or None."""
        for name, r in self.running.items():
            code = r.proc.poll()
            if code is None:
                r.sample()
                continue
            if name == FLIGHT_NODE and code == 0:
                self.log(f"{name} finished the flight")
                return "flight_over"
            r.exit_codes.append(code)
            self.log(f"{name} exited with code {code}; see {r.log}")
            if self.respawn and r.respawns < MAX_RESPAWNS:
                r.respawns += 1
                t0 = self.supervisor.t0_ns if self.supervisor is not None else None
                r.proc = self._spawn(r.spec, {T0_PARAM: t0} if t0 and name in FAULT_NODES else None)
                self.log(f"respawned {name} (pid {r.proc.pid}, respawn {r.respawns}/{MAX_RESPAWNS})")
                if self.supervisor is not None:
                    self.supervisor.respawned(name)
                continue
            return "failed"
        return None

    def inject_kills(self) -> None:
        """SIGKILL the nodes whose ``--fault kill=`` time has come (the next poll respawns them)."""
        if self.supervisor is None:
            return
        for k in self.supervisor.due():
            r = self.running.get(k.node)
            if r is None or r.proc.poll() is not None:
                self.log(f"fault: kill={k.node}@{k.t_s:g}: {k.node} is not running")
                continue
            r.proc.send_signal(signal.SIGKILL)
            r.proc.wait()
            self.log(f"fault: SIGKILL {k.node} (pid {r.proc.pid}) at flight time {self.supervisor.flight_s():.2f} s")
            self.supervisor.killed(k.node)

    def stop(self) -> dict[str, int]:
        """Stop all nodes, recorder last; return each node's final exit code."""
        for r in self.running.values():
            r.sample()
        order = [n for n in self.running if n != RECORDER_NODE]
        self._stop_group(order)
        if RECORDER_NODE in self.running:
            time.sleep(RECORDER_DRAIN_S)
            self._stop_group([RECORDER_NODE])
        return {n: r.proc.returncode for n, r in self.running.items()}

    def _stop_group(self, names: list[str]) -> None:
        procs = [self.running[n].proc for n in names]
        for n, p in zip(names, procs):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
            elif p.returncode != 0:
                self.dead_at_stop[n] = p.returncode
        for sig, grace in ((signal.SIGTERM, SIGINT_GRACE_S), (signal.SIGKILL, SIGTERM_GRACE_S)):
            deadline = time.monotonic() + grace
            while time.monotonic() < deadline and any(p.poll() is None for p in procs):
                time.sleep(0.05)
            stuck = [(n, p) for n, p in zip(names, procs) if p.poll() is None]
            if stuck and sig == signal.SIGTERM:  # where each one is, for its log, before escalating
                for n, p in stuck:
                    self.log(f"{n} did not stop; its stacks go to {self.running[n].log}")
                    p.send_signal(STACK_DUMP_SIGNAL)
                time.sleep(STACK_DUMP_WAIT_S)
            for n, p in stuck:
                if p.poll() is None:
                    self.log(f"{n} did not stop; sending {sig.name}")
                    p.send_signal(sig)
                    self.escalated[n] = sig.name
        for p in procs:
            p.wait()


def wait_for_discovery(node_names: list[str], timeout_s: float, alive=lambda: True) -> bool:
    """Wait until every name in ``node_names`` is visible on the ROS graph."""
    import rclpy
    from rclpy.node import Node

    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    probe = Node("ccisac_launch_probe", context=ctx)
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and alive():
            seen = {n for n, _ns in probe.get_node_names_and_namespaces()}
            if set(node_names) <= seen:
                return True
            time.sleep(0.1)
        return False
    finally:
        probe.destroy_node()
        ctx.try_shutdown()


class Progress:
    """A one-line live view (frames, phase, beams per slot) when stdout is a terminal."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self.frames = 0
        self.slots = 0
        self.beams = 0
        self.phase = "-"
        self._stop = threading.Event()
        self._thread = None

    def start(self) -> None:
        if not self.enabled:
            return
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        from ccisac_msgs_py import convert, topics
        from ccisac_msgs_py.types import Phase

        ctx = rclpy.context.Context()
        rclpy.init(context=ctx)
        node = Node("ccisac_launch_progress", context=ctx)

        def on_truth(_msg):
            self.frames += 1

        def on_beam(msg):
            try:
                b = convert.beam_from_msg(msg)
            except ValueError:
                return
            self.slots += 1
            self.beams += b.beams_scanned
            self.phase = Phase(b.phase).name.lower()

        node.create_subscription(topics.TRUTH.msg_class, topics.TRUTH.name, on_truth, topics.TRUTH.qos.to_rclpy())
        node.create_subscription(topics.BEAM.msg_class, topics.BEAM.name, on_beam, topics.BEAM.qos.to_rclpy())
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        last = 0.0
        while not self._stop.is_set():
            ex.spin_once(timeout_sec=0.1)
            if time.monotonic() - last > 0.5:
                last = time.monotonic()
                mean = self.beams / self.slots if self.slots else math.nan
                sys.stdout.write(f"\rframes {self.frames:6d}  phase {self.phase:<6}  beams/slot {mean:5.2f}   ")
                sys.stdout.flush()
        node.destroy_node()
        ctx.try_shutdown()
        sys.stdout.write("\n")

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)


def run_single_process(params: dict, duration_s: float | None, graph=GRAPH, log=print) -> dict[str, int]:
    """All nodes on one MultiThreadedExecutor in this process; returns exit codes (0 = clean)."""
    import rclpy
    from rclpy.executors import MultiThreadedExecutor

    rclpy.init()
    nodes = []
    try:
        for spec in graph:
            cls = importlib.import_module(spec.module).NODE_CLASS
            node = cls(params.get(spec.name, {}))
            if hasattr(node, "exit_when_done"):
                node.exit_when_done = False  # the flight's end stops the loop below, not the process
            nodes.append(node)
            log(f"created {spec.name} in-process")
        ex = MultiThreadedExecutor(num_threads=max(2, len(nodes)))
        for n in nodes:
            ex.add_node(n)
        margin = FLIGHT_START_MARGIN_S if any(s.name == FLIGHT_NODE for s in graph) else 0.0
        t_end = time.monotonic() + (duration_s + margin if duration_s else math.inf)
        try:
            while rclpy.ok() and time.monotonic() < t_end:
                ex.spin_once(timeout_sec=0.1)
                if any(getattr(n, "finished", False) for n in nodes):
                    log("flight over")
                    t_drain = time.monotonic() + FLIGHT_DRAIN_S
                    while time.monotonic() < t_drain:
                        ex.spin_once(timeout_sec=0.05)
                    break
        except KeyboardInterrupt:
            pass
        for n in nodes:
            ex.remove_node(n)
        ex.shutdown(timeout_sec=2.0)
        return {spec.name: 0 for spec in graph}
    finally:
        for n in reversed(nodes):
            close = getattr(n, "close", None)
            if callable(close):
                close()
            n.destroy_node()
        rclpy.try_shutdown()


def _nan_to_none(obj):
    """JSON has no NaN: write null for figures that have no data (e.g. latency with no beam decisions)."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_nan_to_none(v) for v in obj]
    return obj


def parse_args(argv):
    parser = argparse.ArgumentParser(prog="ccisac-launch", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, help="ROS parameter YAML with per-node overrides")
    parser.add_argument("--duration", type=float, default=30.0, help="run time [s] (default 30)")
    parser.add_argument("--seed", type=int, help="scenario seed")
    parser.add_argument("--fps", type=float, help="camera frame rate [1/s]")
    parser.add_argument("--snr-db", type=float, dest="snr_db", help="transmit SNR p/sigma^2 [dB]")
    parser.add_argument("--level", type=int, choices=range(2, 7), help="codebook level s")
    parser.add_argument("--method", choices=["mmfe", "echo-only", "kf", "mmfe-nofuse", "vision-only"])
    parser.add_argument("--out", type=Path, default=Path("runs/latest"), help="output directory")
    parser.add_argument("--respawn", action="store_true", help="restart nodes that die")
    parser.add_argument("--single-process", action="store_true", help="all nodes in this process")
    parser.add_argument(
        "--fault",
        action="append",
        metavar="KIND=VALUE",
        help="inject a fault (repeatable; times in s of flight time): camera-blackout=2:4, "
        "camera-blackout-every=5:1, occlusion=3:4, detector-miss=0.3, echo-loss-burst=3:5, echo-loss=0.2, "
        "snr-step=4:-60, clock-jitter=0.005, sync-offset=random:0.0167, kill=bs_node@5 (needs --respawn); "
        "see docs/reliability.md",
    )
    parser.add_argument(
        "--nodes",
        help="comma-separated subset of nodes to start, e.g. v2eda_node,bs_node,recorder_node to "
        "re-run the BS side on a replayed camera stream (default: the whole graph)",
    )
    return parser.parse_args(argv)


def select_graph(nodes: str | None) -> tuple[NodeSpec, ...]:
    """The node specs named by ``--nodes`` (in graph order), or the whole graph."""
    if not nodes:
        return GRAPH
    known = {s.name: s for s in (*GRAPH, *EXTRA_NODES)}
    names = [n.strip() for n in nodes.split(",") if n.strip()]
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"--nodes: unknown {unknown}; known nodes: {sorted(known)}")
    return tuple(known[n] for n in names)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    log_fh = open(out / "launch.log", "w")  # noqa: SIM115 - closed below

    def log(text: str) -> None:
        line = f"[{time.strftime('%H:%M:%S')}] {text}"
        log_fh.write(line + "\n")
        log_fh.flush()
        if not sys.stdout.isatty():
            print(line, flush=True)

    flags = {
        "seed": args.seed,
        "fps": args.fps,
        "duration": args.duration,
        "snr_db": args.snr_db,
        "level": args.level,
        "method": args.method,
    }
    try:
        graph = select_graph(args.nodes)
        flags["faults"], kills = parse_faults(args.fault)
        if kills and not args.respawn:
            raise ValueError(f"--fault kill={kills[0].node}@{kills[0].t_s:g}: needs --respawn (to recover)")
        if kills and args.single_process:
            raise ValueError("--fault kill=...: not with --single-process (there is no process to kill)")
        missing = sorted({k.node for k in kills} - {s.name for s in graph})
        if missing:
            raise ValueError(f"--fault kill={missing[0]}@...: {missing[0]} is not in the graph (--nodes)")
        flags["faults_watch"] = bool(args.fault or args.respawn) and not args.single_process
        params = build_params(args.config, flags, out.resolve(), graph)
    except (ValueError, OSError) as exc:
        print(f"ccisac-launch: {exc}", file=sys.stderr)
        return 2
    params_file = out / "params.yaml"
    write_params_file(params, params_file)
    faults_summary: dict | None = None
    t0 = time.monotonic()
    dead_at_stop: dict[str, int] = {}
    escalated: dict[str, str] = {}
    if args.single_process:
        codes = run_single_process(params, args.duration, graph, log=log)
        respawns: dict[str, int] = {}
        resources: dict[str, dict] = {}
        failed = False
    else:
        supervisor = FaultSupervisor(kills, log=log) if (args.fault or args.respawn) else None
        launcher = Launcher(out.resolve(), params_file.resolve(), graph, respawn=args.respawn, log=log,
                            supervisor=supervisor)
        if supervisor is not None:
            supervisor.start()  # subscribed before the flight starts: it sees frame 0
        try:
            launcher.start()
        except FileNotFoundError as exc:
            print(f"ccisac-launch: {exc}", file=sys.stderr)
            launcher.stop()
            if supervisor is not None:
                supervisor.stop()
            return 2
        progress = Progress(sys.stdout.isatty())
        failed = False
        try:
            names = [s.name for s in launcher.graph]
            if not wait_for_discovery(names, DISCOVERY_TIMEOUT_S, alive=lambda: launcher.poll() is None):
                log(f"discovery failed: not every node of {names} appeared within {DISCOVERY_TIMEOUT_S} s")
                failed = True
            else:
                log("graph up: every node discovered")
                progress.start()
                # With scene_node in the graph the flight itself lasts --duration (it starts once every
                # truth consumer is subscribed) and its end stops the run; the margin only bounds a hang.
                margin = FLIGHT_START_MARGIN_S if any(s.name == FLIGHT_NODE for s in graph) else 0.0
                t_end = time.monotonic() + args.duration + margin
                while time.monotonic() < t_end:
                    launcher.inject_kills()
                    state = launcher.poll()
                    if state == "failed":
                        failed = True
                        break
                    if state == "flight_over":
                        time.sleep(FLIGHT_DRAIN_S)  # the last frames flow through the graph
                        break
                    time.sleep(0.1)
        except KeyboardInterrupt:
            log("interrupted")
        finally:
            progress.stop()
            if supervisor is not None:
                supervisor.stop()
            codes = launcher.stop()
            dead_at_stop, escalated = launcher.dead_at_stop, launcher.escalated
        respawns = {n: r.respawns for n, r in launcher.running.items() if r.respawns}
        if supervisor is not None and args.fault:
            faults_summary = {"flags": list(args.fault), "kills": supervisor.events, "t0_ns": supervisor.t0_ns}
        resources = {n: {"peak_rss_mb": round(r.peak_rss_mb, 1), "cpu_s": round(r.cpu_s, 2)}
                     for n, r in launcher.running.items()}
        for name, r in launcher.running.items():
            if r.exit_codes and not args.respawn:
                codes[name] = r.exit_codes[0]
    wall = time.monotonic() - t0
    summary: dict = {}
    mcap = out / "graph.mcap"
    if mcap.is_file():
        from ccisac_msgs_py.summary import summarise

        summary = summarise(mcap, allow_partial=True)
    summary.update({"node_exit_codes": codes, "respawns": respawns, "wall_s": wall, "mcap": str(mcap),
                    "node_resources": resources})
    if args.fault:
        summary["faults"] = faults_summary or {"flags": list(args.fault), "kills": [], "t0_ns": None}
    if "bs_node" in params:
        from ccisac_msgs_py.node_runtime import node_defaults

        bs = {**node_defaults("ccisac_bs", "bs_node"), **params["bs_node"]}
        summary.update({"level": bs["codebook.level"], "method": bs["method"], "snr_db": bs["echo.snr_db"]})
    bad, unclean = run_verdict(codes, dead_at_stop, escalated)
    summary["unclean_stops"] = unclean
    (out / "summary.json").write_text(json.dumps(_nan_to_none(summary), indent=2))
    log(f"stopped after {wall:.1f} s; exit codes {codes}")
    for n, u in unclean.items():
        how = f", after {u['escalated_to']}" if u["escalated_to"] else ""
        log(f"WARNING: {n} did not stop cleanly after the run (exit code {u['exit_code']}{how}); "
            f"see {out / 'logs' / f'{n}.log'}")
    log_fh.close()
    if failed or bad:
        print(f"ccisac-launch: the run failed (exit codes {codes}); logs in {out / 'logs'}", file=sys.stderr)
        return 1
    return 0


def run_verdict(codes: dict[str, int | None], dead_at_stop: dict[str, int],
                escalated: dict[str, str]) -> tuple[dict[str, int], dict[str, dict]]:
    """Split non-zero exit codes into failures of the run and unclean stops after it.

    A failure: a node that had died before the stop began (``dead_at_stop``), or the recorder not
    exiting 0 (its exit writes the MCAP's index: the recording may be incomplete). An unclean stop:
    any other node that exited non-zero, or had to be signalled past SIGINT, once asked to stop; the
    run itself, and its recording, are complete, so it is reported (launch.log, ``unclean_stops`` in
    summary.json, the node's log with its stacks) but does not fail the run. Returns (failures,
    unclean stops as ``{node: {"exit_code", "escalated_to"}}``).
    """
    bad, unclean = {}, {}
    for n, c in codes.items():
        if n in dead_at_stop or (n == RECORDER_NODE and (c != 0 or n in escalated)):
            bad[n] = c
        elif c not in (0, None) or n in escalated:
            unclean[n] = {"exit_code": c, "escalated_to": escalated.get(n)}
    return bad, unclean


if __name__ == "__main__":
    raise SystemExit(main())
