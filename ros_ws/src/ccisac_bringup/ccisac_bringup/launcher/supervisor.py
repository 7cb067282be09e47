"""Process supervision of one ``ccisac-launch`` run: start the nodes, watch them (respawn, ``--fault
kill=``), stop them in order with escalating signals, and judge the run (:func:`run_verdict`).

Stopping (docs/reliability.md, "Stopping"): every node but the recorder gets SIGINT at once; one
still running after ``SIGINT_GRACE_S`` is asked for its threads' stacks (``STACK_DUMP_SIGNAL``, into
its log), then gets SIGTERM, and SIGKILL after ``SIGTERM_GRACE_S``; the recorder follows, after
``RECORDER_DRAIN_S``, the same way. SIGTERM and SIGHUP of the launcher stop the run the same way as
Ctrl-C (SIGINT); if the launcher itself dies (SIGKILL), every node stops on its own (its lifeline pipe,
``ccisac_msgs_py.node_runtime.watch_supervisor``). A recorder that did not finish its file (killed, crashed)
has it rewritten into a complete one (``ccisac_msgs_py.mcap_recover``: ``graph.recovered.mcap``), said in
launch.log and ``RunResult.recovery``. A node that dies while the graph starts has the tail of its log
(``LOG_TAIL_LINES``) printed to stderr.
"""

from __future__ import annotations

import importlib
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from ccisac_msgs_py.node_runtime import EXECUTOR_ENV, STACK_DUMP_SIGNAL, SUPERVISOR_FD_ENV, SUPERVISOR_PID_ENV

from .fault_flags import KillFault
from .graph import (
    DEFAULT_LAYOUT,
    FAULT_NODES,
    FLIGHT_NODE,
    GRAPH,
    RECORDER_NODE,
    T0_PARAM,
    NodeSpec,
    ProcessSpec,
    processes,
    sim_time_overrides,
)
from .progress import Progress

#: Grace periods [s] when stopping a node: after SIGINT before SIGTERM, then after SIGTERM before SIGKILL.
SIGINT_GRACE_S = 5.0
SIGTERM_GRACE_S = 2.0
#: Time [s] given to a node that did not stop to write its stacks into its log before SIGTERM.
STACK_DUMP_WAIT_S = 0.5
#: Time [s] the recorder keeps running after the other nodes stopped (drains DDS queues).
RECORDER_DRAIN_S = 0.5
#: Discovery timeout [s]: every node must be on the graph by then.
DISCOVERY_TIMEOUT_S = 30.0
#: Restarts per node with --respawn; a node that dies once more fails the run.
MAX_RESPAWNS = 3
#: Time [s] the graph keeps running after the flight's last frame, so it flows through every node.
FLIGHT_DRAIN_S = 1.0
#: Longest wait [s] for scene_node to start the flight and end it after --duration.
FLIGHT_START_MARGIN_S = 15.0
#: Each node is one process on a small machine: numeric libraries get one thread each, so
#: five processes do not oversubscribe the cores (threaded BLAS stalls tiny products badly).
NODE_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
#: Lines of a failed node's log printed to stderr when it dies while the graph starts.
LOG_TAIL_LINES = 20
#: Signals of the launcher that stop the run as Ctrl-C does (a terminal closed, ``kill``, a service manager).
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


@dataclass
class Running:
    """A process while the launcher runs it (one node's, or a container's: ``nodes``): its log, respawns,
    earlier exit codes, resources."""

    spec: NodeSpec | ProcessSpec
    proc: subprocess.Popen
    log: Path
    respawns: int = 0
    exit_codes: list[int] = field(default_factory=list)
    peak_rss_mb: float = 0.0
    cpu_s: float = 0.0
    #: The nodes the process holds (default: the one of ``spec``).
    nodes: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.nodes:
            self.nodes = tuple(getattr(self.spec, "node_names", (self.spec.name,)))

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


class Launcher:
    """Process supervision of one run of the graph: start (:meth:`start`), watch (:meth:`poll`: respawn
    or report a dead node, :meth:`inject_kills`), stop with escalation, recorder last (:meth:`stop`)."""

    def __init__(self, out_dir: Path, params_file: Path, graph=GRAPH, respawn: bool = False, log=print,
                 supervisor: FaultSupervisor | None = None, no_respawn: tuple[str, ...] = (),
                 layout: str = DEFAULT_LAYOUT, executor: str | None = None):
        self.supervisor = supervisor
        #: The run's processes (``--layout``: :func:`.graph.processes`); ``running`` is keyed by their names.
        self.procs: tuple[ProcessSpec, ...] = processes(graph, layout)
        #: The executor every process spins on (``EXECUTOR_ENV``; None: the environment's, else the default).
        self.executor = executor
        #: Nodes not restarted even with ``respawn`` (the lockstep clock's owner): their death fails the run.
        self.no_respawn = tuple(no_respawn)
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
        #: The node whose death failed the run, and its exit code (None while none did).
        self.failure: tuple[str, int] | None = None
        (out_dir / "logs").mkdir(parents=True, exist_ok=True)
        #: The nodes' lifeline (node_runtime.watch_supervisor): every node inherits the read end; the write
        #: end stays in this process alone (not inheritable), so its exit, SIGKILL included, closes it and
        #: every node reads end-of-file and stops as on SIGTERM.
        self._lifeline_r, self._lifeline_w = os.pipe()

    def _spawn(self, spec: ProcessSpec, extra_params: dict | None = None) -> subprocess.Popen:
        command = spec.command()
        if not os.access(command[0], os.X_OK):
            raise FileNotFoundError(f"{command[0]}: not installed (run 'make setup')")
        log = self.out_dir / "logs" / f"{spec.name}.log"
        fh = open(log, "ab")  # noqa: SIM115 - the child owns it
        args = [*command, "--ros-args", "--params-file", str(self.params_file)]
        for k, v in (extra_params or {}).items():
            args += ["-p", f"{k}:={v}"]
        env = {**os.environ, **{k: v for k, v in NODE_ENV.items() if k not in os.environ},
               SUPERVISOR_FD_ENV: str(self._lifeline_r), SUPERVISOR_PID_ENV: str(os.getpid())}
        if self.executor is not None:
            env[EXECUTOR_ENV] = self.executor
        return subprocess.Popen(args, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True, env=env,
                                pass_fds=(self._lifeline_r,))

    def start(self, names=None) -> None:
        """Start the processes named in ``names`` (default: every one not running yet), in graph order."""
        for spec in self.procs:
            if spec.name in self.running or (names is not None and spec.name not in names):
                continue
            proc = self._spawn(spec)
            self.running[spec.name] = Running(spec, proc, self.out_dir / "logs" / f"{spec.name}.log")
            self.log(f"started {spec.label} (pid {proc.pid})")

    def process_of(self, node: str) -> str | None:
        """The name of the process that holds ``node`` (None: not in the run)."""
        return next((p.name for p in self.procs if node in p.node_names), None)

    def poll(self) -> str | None:
        """Check the nodes once: respawn or report a dead one. Returns 'flight_over', 'failed' or None."""
        for name, r in self.running.items():
            code = r.proc.poll()
            if code is None:
                r.sample()
                continue
            if FLIGHT_NODE in r.nodes and code == 0:
                self.log(f"{FLIGHT_NODE} finished the flight" + (f" (process {name})" if name != FLIGHT_NODE else ""))
                return "flight_over"
            r.exit_codes.append(code)
            self.log(f"{name} exited with code {code}; see {r.log}")
            if self.respawn and RECORDER_NODE in r.nodes:  # a new recorder would open graph.mcap anew: the run's lost
                self.log(f"{name} is not respawned (a new one would overwrite the recording); the run fails")
            elif self.respawn and set(r.nodes) & set(self.no_respawn):
                self.log(f"{name} is not respawned (it owns the lockstep clock); the run fails")
            elif self.respawn and r.respawns < MAX_RESPAWNS:
                r.respawns += 1
                t0 = self.supervisor.t0_ns if self.supervisor is not None else None
                r.proc = self._spawn(r.spec, {T0_PARAM: t0} if t0 and set(r.nodes) & set(FAULT_NODES) else None)
                self.log(f"respawned {name} (pid {r.proc.pid}, respawn {r.respawns}/{MAX_RESPAWNS})")
                if self.supervisor is not None:
                    self.supervisor.respawned(name)
                continue
            self.failure = (name, code)
            return "failed"
        return None

    def inject_kills(self) -> None:
        """SIGKILL the nodes whose ``--fault kill=`` time has come (the next poll respawns them)."""
        if self.supervisor is None:
            return
        for k in self.supervisor.due():
            r = self.running.get(self.process_of(k.node) or k.node)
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
        recorder = [n for n, r in self.running.items() if RECORDER_NODE in r.nodes]
        order = [n for n in self.running if n not in recorder]
        self._stop_group(order)
        if recorder:
            time.sleep(RECORDER_DRAIN_S)
            self._stop_group(recorder)
        self._close_lifeline()  # every node has exited
        return {n: r.proc.returncode for n, r in self.running.items()}

    def _close_lifeline(self) -> None:
        for fd in (self._lifeline_w, self._lifeline_r):
            if fd >= 0:
                os.close(fd)
        self._lifeline_w = self._lifeline_r = -1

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


def wait_until_spinning(node_names: list[str], timeout_s: float, alive=lambda: True) -> bool:
    """Wait until every node in ``node_names`` has published its ``/diagnostics``: its first status comes from
    its executor (``node_runtime.Diagnostics``' timer), so the node's constructor is done, every subscription
    of it exists and it takes messages. A node is on the graph (:func:`wait_for_discovery`) long before that
    while it loads its weights."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from ccisac_msgs_py import topics

    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    probe = Node("ccisac_launch_ready", context=ctx)
    seen: set[str] = set()

    def on_diag(msg) -> None:
        seen.update(st.name.rsplit("/", 1)[-1] for st in msg.status)

    probe.create_subscription(topics.DIAGNOSTICS_TOPIC.msg_class, topics.DIAGNOSTICS_TOPIC.name, on_diag,
                              topics.DIAGNOSTICS.to_rclpy())
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(probe)
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and alive():
            if set(node_names) <= seen:
                return True
            ex.spin_once(timeout_sec=0.1)
        return set(node_names) <= seen
    finally:
        ex.shutdown()
        probe.destroy_node()
        ctx.try_shutdown()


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


#: The executor of ``--layout single`` unless ``--executor`` names another (five nodes, one process).
SINGLE_PROCESS_EXECUTOR = "multi"


def run_single_process(params: dict, duration_s: float | None, graph=GRAPH, log=print,
                       flight_bound_s: float | None = None, executor: str | None = None) -> dict[str, int]:
    """All nodes on one executor in this process (``executor``, None: :data:`SINGLE_PROCESS_EXECUTOR`); returns
    exit codes (0 = clean).

    ``use_sim_time`` reaches each node's constructor (:func:`.graph.sim_time_overrides`); ``flight_bound_s``: the
    host-time bound of a flight that is not paced by the wall (lockstep), instead of ``duration_s``."""
    import rclpy

    from ccisac_msgs_py.node_runtime import make_executor, usable_executor

    rclpy.init()
    nodes = []
    try:
        for spec in graph:
            cls = importlib.import_module(spec.module).NODE_CLASS
            ours, ros_overrides = sim_time_overrides(params.get(spec.name, {}))
            node = cls(ours, parameter_overrides=ros_overrides) if ros_overrides else cls(ours)
            if hasattr(node, "exit_when_done"):
                node.exit_when_done = False  # the flight's end stops the loop below, not the process
            nodes.append(node)
            log(f"created {spec.name} in-process")
        kind, why = usable_executor(executor or SINGLE_PROCESS_EXECUTOR, nodes)
        if why:
            log(why)
        ex = make_executor(kind, num_threads=max(2, len(nodes)) if kind == "multi" else None)
        for n in nodes:
            ex.add_node(n)
        margin = FLIGHT_START_MARGIN_S if any(s.name == FLIGHT_NODE for s in graph) else 0.0
        flight_s = flight_bound_s if flight_bound_s is not None else duration_s
        t_end = time.monotonic() + (flight_s + margin if flight_s else math.inf)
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


@dataclass
class RunResult:
    """What one run of the graph left: each node's exit code, whether the run failed while it ran, the
    respawns, peak memory and CPU time per node, the stop's findings (:func:`run_verdict`), and the
    kills of ``--fault kill=`` with the flight's frame-0 stamp."""

    codes: dict[str, int | None]
    failed: bool = False
    respawns: dict[str, int] = field(default_factory=dict)
    resources: dict[str, dict] = field(default_factory=dict)
    dead_at_stop: dict[str, int] = field(default_factory=dict)
    escalated: dict[str, str] = field(default_factory=dict)
    kills: list[dict] = field(default_factory=list)  # FaultSupervisor.events
    t0_ns: int | None = None
    #: The recording's recovery (``mcap_recover.RecoveryReport.to_dict``) when the recorder left it unfinished.
    recovery: dict | None = None


def log_tail(path: Path, lines: int = LOG_TAIL_LINES) -> list[str]:
    """The last ``lines`` lines of a node's log ([] if it cannot be read)."""
    try:
        return path.read_text(errors="replace").splitlines()[-lines:]
    except OSError:
        return []


def report_failed_node(launcher: Launcher, at_start: bool, log=print) -> None:
    """The node whose death failed the run, named on stderr with the tail of its log (and in launch.log)."""
    if launcher.failure is None:
        return
    name, code = launcher.failure
    path = launcher.running[name].log
    when = "while the graph started" if at_start else "during the run"
    tail = log_tail(path)
    print(f"ccisac-launch: {name} died {when} (exit code {code}); the last {len(tail)} lines of {path}:",
          file=sys.stderr)
    for line in tail:
        print(f"  | {line}", file=sys.stderr)
    sys.stderr.flush()
    log(f"{name} died {when} (exit code {code}); its log's tail went to stderr")


def recover_recording(mcap: Path, log=print) -> dict | None:
    """Rewrite the recording into ``<name>.recovered.mcap`` when the recorder left it unfinished (no footer or
    summary); the report as a dict (None when the file is complete or missing). Said in launch.log."""
    from ccisac_msgs_py import mcap_recover

    if not mcap.is_file() or mcap_recover.is_complete(mcap):
        return None
    out = mcap_recover.default_output(mcap)
    try:
        rep = mcap_recover.recover(mcap, out, force=True)
    except (mcap_recover.RecoverError, OSError) as exc:
        log(f"recording {mcap} is incomplete and could not be recovered: {exc}")
        return {"input": str(mcap), "output": None, "error": str(exc)}
    lost = ", ".join(f"{t} {n}" for t, n in rep.lost_messages.items()) or "none counted"
    log(f"recording {mcap} was not finished by the recorder: recovered into {out} (ccisac-mcap-recover): "
        f"{rep.total_messages} messages, {rep.lost_bytes} bytes lost, messages lost: {lost}")
    return rep.to_dict()


class _StopSignals:
    """While active (main thread only), ``STOP_SIGNALS`` raise KeyboardInterrupt once: the run stops as on Ctrl-C."""

    def __init__(self):
        self._old: dict = {}
        #: Set once the stop has begun: a stop signal then changes nothing (the stop is under way).
        self.stopping = False

    def _raise(self, signum, _frame):
        if self.stopping:
            return
        for sig in STOP_SIGNALS:  # once: a second one must not cut the orderly stop short
            signal.signal(sig, signal.SIG_IGN)
        raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                self._old[sig] = signal.signal(sig, self._raise)
        return self

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)


def per_node(procs: tuple[ProcessSpec, ...], by_process: dict) -> dict:
    """A mapping keyed by process name re-keyed by node: each node of a process gets the process's value (its
    exit code, the signal it needed, its respawns); processes not in ``by_process`` are left out."""
    return {n: by_process[p.name] for p in procs if p.name in by_process for n in p.node_names}


def process_resources(launcher: Launcher) -> dict[str, dict]:
    """``node_resources`` of the summary: peak RSS [MB] and CPU [s] per process, keyed by the node's name for a
    process of one node; a container's entry is keyed by its host's name and lists its ``nodes`` (its CPU is
    the process's: the nodes share one executor thread, so it is not split between them)."""
    out = {}
    for n, r in launcher.running.items():
        entry = {"peak_rss_mb": round(r.peak_rss_mb, 1), "cpu_s": round(r.cpu_s, 2)}
        if len(r.nodes) > 1:
            entry["nodes"] = list(r.nodes)
        out[n] = entry
    return out


def run_processes(out_dir: Path, params_file: Path, graph: tuple[NodeSpec, ...], kills: list[KillFault], *,
                  respawn: bool, watch_faults: bool, duration_s: float, log=print,
                  flight_bound_s: float | None = None, no_respawn: tuple[str, ...] = (),
                  layout: str = DEFAULT_LAYOUT, executor: str | None = None) -> RunResult:
    """Run ``graph`` as processes: start it, wait for discovery, run until the flight ends (or ``duration_s``
    plus a margin without scene_node), a node fails, or Ctrl-C; then stop it (recorder last).

    ``watch_faults``: follow the flight with a :class:`FaultSupervisor` (kills, respawns with ``fault.t0_ns``).
    ``flight_bound_s``: the host-time bound of a flight not paced by the wall (lockstep: frames x watchdog),
    instead of ``duration_s``; ``no_respawn``: nodes whose death fails the run even with ``respawn``.
    ``layout`` (``per-node`` or ``hosts``: :func:`.graph.processes`) and ``executor`` (``EXECUTOR_ENV`` of every
    process; None: inherited). Under ``hosts`` a process holds several nodes: the exit codes, respawns and stop
    findings of the result are per node (each node of a process gets the process's), the resources per process
    (:func:`process_resources`). Raises ``FileNotFoundError`` (after stopping what had started) when an
    executable is not installed.
    """
    supervisor = FaultSupervisor(kills, log=log) if watch_faults else None
    launcher = Launcher(out_dir, params_file, graph, respawn=respawn, log=log, supervisor=supervisor,
                        no_respawn=no_respawn, layout=layout, executor=executor)
    if supervisor is not None:
        supervisor.start()  # subscribed before the flight starts: it sees frame 0
    names = [s.name for s in launcher.graph]
    # the flight's source last, once every other node spins: scene_node starts the flight as soon as the truth's
    # consumers subscribe, while a node further down the chain (v2eda_node, loading its weights) may not take
    # messages yet; it missed frame 0's detection, and under lockstep the clock then waited a whole watchdog
    # (under --layout hosts the flight's process holds camera_node too: the container builds it first)
    last = launcher.process_of(FLIGHT_NODE)
    first_procs = [p for p in launcher.procs if p.name != last]
    first = [p.name for p in first_procs]
    first_nodes = [n for p in first_procs for n in p.node_names]
    try:
        launcher.start(first)
    except FileNotFoundError:
        launcher.stop()
        if supervisor is not None:
            supervisor.stop()
        raise
    progress = Progress(sys.stdout.isatty())
    failed = False
    up = False
    with _StopSignals() as stop_signals:
        try:
            flight = {"over": False}

            def alive() -> bool:
                state = launcher.poll()
                flight["over"] = flight["over"] or state == "flight_over"
                return state is None

            if last is not None:
                if wait_until_spinning(first_nodes, DISCOVERY_TIMEOUT_S, alive=alive):
                    log(f"{', '.join(first_nodes)} spinning; starting {FLIGHT_NODE}")
                    launcher.start([last])
                elif launcher.failure is None:
                    log(f"not every node of {first_nodes} spun within {DISCOVERY_TIMEOUT_S} s; starting {FLIGHT_NODE}")
                    launcher.start([last])  # discovery below decides; the flight may then miss frames
            # a short flight (lockstep runs as fast as the host allows) may end before the probe has seen
            # scene_node: its clean exit is the flight's end, not a discovery failure
            discovered = launcher.failure is None and (
                wait_for_discovery(names, DISCOVERY_TIMEOUT_S, alive=alive) or flight["over"])
            if not discovered:
                if launcher.failure is None:
                    log(f"discovery failed: not every node of {names} appeared within {DISCOVERY_TIMEOUT_S} s")
                failed = True
            else:
                up = True
                log("graph up: every node discovered")
                progress.start()
                failed = _watch(launcher, duration_s if flight_bound_s is None else flight_bound_s)
        except KeyboardInterrupt as exc:
            log(f"interrupted ({exc})" if str(exc) else "interrupted")
        finally:
            stop_signals.stopping = True
            progress.stop()
            if supervisor is not None:
                supervisor.stop()
            codes = launcher.stop()
    if failed:
        report_failed_node(launcher, at_start=not up, log=log)
    recorded = any(RECORDER_NODE in r.nodes for r in launcher.running.values())
    recovery = recover_recording(out_dir / "graph.mcap", log=log) if recorded else None
    if not respawn:  # the first death is the run's exit code (not the SIGINT exit of the stop)
        for name, r in launcher.running.items():
            if r.exit_codes:
                codes[name] = r.exit_codes[0]
    return RunResult(
        codes=per_node(launcher.procs, codes),
        failed=failed,
        respawns=per_node(launcher.procs, {n: r.respawns for n, r in launcher.running.items() if r.respawns}),
        resources=process_resources(launcher),
        dead_at_stop=per_node(launcher.procs, launcher.dead_at_stop),
        escalated=per_node(launcher.procs, launcher.escalated),
        kills=supervisor.events if supervisor is not None else [],
        t0_ns=supervisor.t0_ns if supervisor is not None else None,
        recovery=recovery,
    )


def _watch(launcher: Launcher, duration_s: float) -> bool:
    """Poll the running graph until the flight is over or the time is up; True when the run failed.

    With scene_node in the graph the flight itself lasts ``duration_s`` of host time (it starts once every
    truth consumer is subscribed; under lockstep the caller passes the flight's bound instead) and its end
    stops the run; the margin only bounds a hang.
    """
    margin = FLIGHT_START_MARGIN_S if any(s.name == FLIGHT_NODE for s in launcher.graph) else 0.0
    t_end = time.monotonic() + duration_s + margin
    while time.monotonic() < t_end:
        launcher.inject_kills()
        state = launcher.poll()
        if state == "failed":
            return True
        if state == "flight_over":
            time.sleep(FLIGHT_DRAIN_S)  # the last frames flow through the graph
            return False
        time.sleep(0.1)
    return False
