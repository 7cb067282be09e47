"""What every CC-ISAC node shares: YAML defaults, validated parameters, diagnostics, main().

* Parameters: each node declares a list of :class:`Param` (name, default from its YAML
  file in ``share/<pkg>/config/<node>.yaml``, allowed range or choices, description).
  :func:`declare_parameters` declares them with ROS descriptors (so ranges show in
  ``ros2 param describe``) and validates the values actually given (YAML, ``--ros-args
  -p``); a bad value raises :class:`ParameterError` naming the parameter and the
  allowed range, and :func:`run_node` turns that into a clear message and exit code 2. A parameter
  is ``read_only`` unless its :class:`Param` is ``dynamic`` (``ccisac_msgs_py.params``); the dynamic ones
  go through :class:`DynamicParameters`, validated, and the node applies them at its next slot or frame.
  ``use_sim_time`` is not among them: rclpy declares it on every node (its time source, from the
  ``--params-file`` / ``-p`` overrides at construction) and :func:`declare_parameters` leaves it alone
  (:data:`USE_SIM_TIME`; in one process it is a ``parameter_overrides`` entry of the node's constructor).
* Diagnostics: :class:`Diagnostics` keeps counters (received, published, rejected,
  fallbacks, ...) and per-stage latencies and publishes a
  ``diagnostic_msgs/DiagnosticArray`` on ``/diagnostics`` once a second of the host's steady clock
  (a heartbeat for whoever watches), stamped with the node's ROS clock.
* :class:`RateLimitedLog`: one log line per key per interval, with the count of what
  was suppressed, so hostile input cannot flood the log. Its interval is monotonic host time on
  purpose: it bounds the log's volume, it is no part of the physics.
* Time (docs/graph.md, "Clocks"): :class:`RosClock`, the node's ROS clock (system time, or simulated
  time from ``/clock`` with ``use_sim_time``) as a ``ccisac_msgs_py.timing.Clock`` for the node cores,
  the clock of every stamp, wait and deadline; :class:`DeadlineTimer`, the one deadline timer of a
  node (re-armed, never cancelled) on that same clock, so it follows ``/clock`` under simulated time;
  :func:`steady_clock` for the timers that are about the host, not the physics (diagnostics, the
  recorder's flush, the lockstep watchdog).
* Executors (docs/graph.md, "Process layout and executors"): :func:`make_executor` builds the executor a
  node process spins on, by name (:data:`EXECUTORS`: ``single``, rclpy's SingleThreadedExecutor, the
  default; ``multi``, MultiThreadedExecutor; ``events``, rclpy.experimental.EventsExecutor), chosen for
  every node process in one place, the environment variable :data:`EXECUTOR_ENV` (ccisac-launch
  ``--executor`` sets it): :func:`executor_name`.
* :func:`run_nodes`: several nodes of one process (a container, ``ccisac_bringup.container``) on one
  executor, with the life cycle of :func:`run_node`.
* :func:`run_node`: init, construct, spin, clean shutdown on SIGINT/SIGTERM; SIGUSR1 writes
  every thread's Python stack to stderr (the node's log), so a node that does not stop can be
  asked where it is (ccisac-launch does so before it escalates), and a teardown that hangs ends
  after ``TEARDOWN_TIMEOUT_S`` with the stacks and exit code 1;
  :func:`node_main`: the whole ``main()`` of a node without flags of its own.
* Stopping with the supervisor (docs/reliability.md, "Ways a run ends"): a node started by ccisac-launch
  gets the read end of a pipe whose only write end the launcher holds (``SUPERVISOR_FD_ENV``) and the
  launcher's pid (``SUPERVISOR_PID_ENV``); :func:`watch_supervisor` stops the node as on SIGTERM when the
  pipe reaches end-of-file (the launcher is gone, however it died: any POSIX system) or, on Linux, when
  ``PR_SET_PDEATHSIG`` delivers SIGTERM.
"""

from __future__ import annotations

import faulthandler
import math
import os
import signal
import sys
import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable, Sequence
from pathlib import Path

from . import topics
from .config import ParameterFileError, read_parameters
from .params import Param, ParameterChanges, ParameterError, read_only_reason  # noqa: F401 - re-exported
from .paths import config_file
from .timing import seconds_to_ns

#: Signal on which a node writes all its threads' Python stacks to stderr (faulthandler, C-level: works
#: while the main thread is blocked in C code, where a Python signal handler would never run).
STACK_DUMP_SIGNAL = signal.SIGUSR1
#: Longest time [s] a stopping node may spend in DDS teardown and interpreter exit (after its own
#: ``close()``); past it, faulthandler writes every thread's stack to stderr and the process exits
#: with code 1. Below ccisac-launch's SIGINT grace (5 s), so the launcher sees an exit, not a hang.
TEARDOWN_TIMEOUT_S = 3.0
#: Shortest period [s] a :class:`DeadlineTimer` is armed with (a deadline already due fires this soon). The
#: timer fires at the next deadline, not periodically: a periodic 2 ms timer cost ~40 % of a core (idle
#: bs_node) in executor wake-ups on the 2-core host, the deadline timer ~2 % (docs/perf.md).
MIN_TIMER_S = 0.0005
#: Period [s] of a :class:`DeadlineTimer` while nothing waits. It is never cancelled: a cancel from one
#: callback can meet the executor taking the same timer as ready ("timer is canceled", RCLError), which a
#: multi-threaded executor (ccisac-launch --single-process) hit; an idle wake-up per second costs nothing.
IDLE_TIMER_S = 1.0
#: rclpy's own parameter that switches a node's ROS clock to ``/clock`` (declared by rclpy, never by us).
USE_SIM_TIME = "use_sim_time"
#: Environment variable with the number of an inherited file descriptor: the read end of a pipe whose
#: write end only the supervisor (ccisac-launch) holds. End-of-file on it means the supervisor is gone.
SUPERVISOR_FD_ENV = "CCISAC_SUPERVISOR_FD"
#: Environment variable with the supervisor's pid: the parent whose death ``PR_SET_PDEATHSIG`` reports (Linux).
SUPERVISOR_PID_ENV = "CCISAC_SUPERVISOR_PID"
#: ``prctl`` option that makes the kernel send a signal when the parent dies (linux/prctl.h).
PR_SET_PDEATHSIG = 1
#: Environment variable naming the executor every node process spins on (one of :data:`EXECUTORS`; unset or
#: empty: :data:`DEFAULT_EXECUTOR`). ccisac-launch ``--executor`` sets it for the processes it starts.
EXECUTOR_ENV = "CCISAC_EXECUTOR"
#: The executors a node process can spin on (docs/graph.md, "Process layout and executors"): name -> rclpy class.
EXECUTORS = {
    "single": "rclpy.executors.SingleThreadedExecutor",
    "multi": "rclpy.executors.MultiThreadedExecutor",
    "events": "rclpy.experimental.EventsExecutor",
}
#: The executor of a node process unless :data:`EXECUTOR_ENV` names another (what ``rclpy.spin`` uses).
DEFAULT_EXECUTOR = "single"


def load_defaults(path: str | Path, node_name: str) -> dict:
    """The ``ros__parameters`` of ``node_name`` in a ROS parameter YAML file, flattened to dotted keys
    (:func:`ccisac_msgs_py.config.read_parameters`; a file without that mapping: :class:`ParameterError`)."""
    try:
        return read_parameters(path, node_name)
    except ParameterFileError as exc:
        raise ParameterError(str(exc)) from None


def node_defaults(package: str, node_name: str) -> dict:
    """The defaults of a node, ``config/<node_name>.yaml`` of ``package`` (installed, else the source tree)."""
    return load_defaults(config_file(package, node_name), node_name)


def declare_parameters(node, specs: Sequence[Param], defaults: dict) -> dict:
    """Declare ``specs`` on an rclpy node with ``defaults``; return the validated values by name."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    values = {}
    for spec in specs:
        if spec.name == USE_SIM_TIME:
            raise ParameterError(f"parameter '{USE_SIM_TIME}': declared by rclpy itself, not a node parameter")
        if spec.name not in defaults:
            raise ParameterError(f"parameter '{spec.name}': no default in the node's YAML file")
        default = defaults[spec.name]
        # not dynamic: read_only, so rclpy refuses a set with a reason (DynamicParameters: the dynamic ones)
        desc = ParameterDescriptor(description=spec.description, read_only=not spec.dynamic,
                                   additional_constraints=spec.constraints())
        if isinstance(default, int) and not isinstance(default, bool) and spec.lo is not None and spec.hi is not None:
            desc.integer_range = [IntegerRange(from_value=int(spec.lo), to_value=int(spec.hi), step=0)]
        if isinstance(default, float) and spec.lo is not None and spec.hi is not None:
            desc.floating_point_range = [FloatingPointRange(from_value=float(spec.lo), to_value=float(spec.hi))]
        try:
            node.declare_parameter(spec.name, default, desc)
        except Exception as exc:  # rclpy raises InvalidParameterValueException for out-of-range overrides
            raise ParameterError(f"parameter '{spec.name}': {exc}") from None
        values[spec.name] = spec.check(node.get_parameter(spec.name).value)
    return values


class DynamicParameters:
    """The set-parameters callback of a node whose ``specs`` include dynamic ones (docs/graph.md, "Run-time
    parameters"): a request is validated by :class:`ccisac_msgs_py.params.ParameterChanges` (each value
    against its :class:`Param`, then the whole set through ``validate``) and accepted or refused as a whole
    with the reason; the node applies :meth:`take` at its next slot or frame. Create it after
    :func:`declare_parameters` (rclpy calls the callbacks at declaration too)."""

    def __init__(self, node, specs: Sequence[Param], values: dict,
                 validate: Callable[[dict, frozenset], None] | None = None):
        self.changes = ParameterChanges(specs, values, validate)
        self._logger = node.get_logger()
        node.add_on_set_parameters_callback(self._on_set)

    def _on_set(self, parameters):
        from rcl_interfaces.msg import SetParametersResult

        reason = self.changes.propose({p.name: p.value for p in parameters})
        if reason is not None:
            self._logger.warning(f"set_parameters refused: {reason}")
            return SetParametersResult(successful=False, reason=reason)
        names = [p.name for p in parameters if p.name in self.changes.specs]
        if names:
            self._logger.info(f"set_parameters: {', '.join(names)} from the next slot/frame")
        return SetParametersResult(successful=True)

    def take(self) -> dict:
        """The accepted changes since the last call (name -> value)."""
        return self.changes.take()


def deadline_period_ns(deadline_ns: int | None, now_ns: int) -> int:
    """Period [ns] that makes a timer armed at ``now_ns`` [ns] fire at ``deadline_ns`` [ns]: at least
    ``MIN_TIMER_S`` (a deadline already due), ``IDLE_TIMER_S`` without a deadline (None)."""
    if deadline_ns is None:
        return seconds_to_ns(IDLE_TIMER_S)
    return max(int(deadline_ns) - int(now_ns), seconds_to_ns(MIN_TIMER_S))


class DeadlineTimer:
    """One rclpy timer of ``node`` that calls ``callback`` at the next deadline of the node's cores.

    :meth:`arm` sets the period from the deadline (:func:`deadline_period_ns`) and restarts the timer; the
    timer is never cancelled (``IDLE_TIMER_S``: why). ``deadline_ns`` and ``now_ns`` come from the cores'
    clock, which must be the node's clock (:class:`RosClock`): the timer runs on it, so under
    ``use_sim_time`` it fires when ``/clock`` reaches the deadline, however long that takes on the wall.
    """

    def __init__(self, node, callback: Callable[[], None]):
        self._timer = node.create_timer(IDLE_TIMER_S, callback)

    def arm(self, deadline_ns: int | None, now_ns: int) -> None:
        """Fire at ``deadline_ns`` [ns] (None: idle period), counted from ``now_ns`` [ns]."""
        self._timer.timer_period_ns = deadline_period_ns(deadline_ns, now_ns)
        self._timer.reset()


class RosClock:
    """The clock of an rclpy node (``node.get_clock()``: ROS time, simulated time with ``use_sim_time``) as
    a ``ccisac_msgs_py.timing.Clock`` [ns].

    Under simulated time a message's arrival (``ccisac_msgs_py.timing.arrival_ns``) is never before its stamp:
    ``/clock`` and the data are different topics, so a node can take frame k before the ``/clock`` tick of
    frame k, and a wait counted from the old tick would be cut short by a whole frame period. Before the
    first ``/clock`` message the simulated clock reads 0 (ROS: "not set").
    """

    def __init__(self, node):
        self._clock = node.get_clock()

    def now_ns(self) -> int:
        return int(self._clock.now().nanoseconds)

    @property
    def simulated(self) -> bool:
        """True while the node's clock follows ``/clock`` (``use_sim_time``)."""
        return bool(getattr(self._clock, "ros_time_is_active", False))

    def arrival_ns(self, stamp_ns: int) -> int:
        """Arrival [ns] of a message stamped ``stamp_ns`` taken now: now; simulated, not before the stamp."""
        now = self.now_ns()
        return max(now, int(stamp_ns)) if self.simulated else now


def steady_clock():
    """A host-steady rclpy clock, for timers about the host rather than the physics (they keep their wall
    pace under ``use_sim_time``: ``node.create_timer(period, callback, clock=steady_clock())``)."""
    from rclpy.clock import Clock, ClockType

    return Clock(clock_type=ClockType.STEADY_TIME)


class RateLimitedLog:
    """Log at most one line per key per ``interval_s``; report how many were suppressed (on the next line of that
    key: a burst's last suppressed lines are only counted by the caller's diagnostics). One thread per instance:
    its tables are not locked."""

    def __init__(self, logger, interval_s: float = 5.0):
        self._logger = logger
        self._interval = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = defaultdict(int)

    def warn(self, key: str, text: str) -> None:
        self._log(self._logger.warning, key, text)

    def error(self, key: str, text: str) -> None:
        self._log(self._logger.error, key, text)

    def _log(self, emit, key: str, text: str) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -math.inf) >= self._interval:
            n = self._suppressed.pop(key, 0)
            suffix = f" ({n} similar suppressed)" if n else ""
            emit(f"{text}{suffix}")
            self._last[key] = now
        else:
            self._suppressed[key] += 1


class InputGuard:
    """Every input of a node goes through here: decoded by its topic's contract decoder
    (``convert.DECODERS``), counted in ``received``; a message that violates the contract is
    counted in ``rejected`` with a rate-limited log line naming the topic and the problem, and
    ``None`` is returned: one bad message never stops the node."""

    def __init__(self, diag: Diagnostics, logger, interval_s: float = 5.0):
        self.diag = diag
        self.rlog = RateLimitedLog(logger, interval_s)

    def decode(self, topic: topics.Topic, msg, counter: str = "received"):
        from .convert import DECODERS
        from .types import ContractError

        self.diag.count(counter)
        try:
            return DECODERS[topic.name](msg)
        except ContractError as exc:
            self.diag.count("rejected")
            self.rlog.warn(topic.name, f"{topic.name}: rejected: {exc}")
            return None


class Diagnostics:
    """Counters and stage latencies of one node, published on ``/diagnostics`` at 1 Hz of host time (steady),
    stamped with the node's ROS clock (simulated time under ``use_sim_time``). Thread-safe: a node may count from a
    thread of its own (recorder_node's take thread) while the executor's timer publishes.

    ``info``: configuration facts (key -> text, keys under ``topics.CONFIG_KEY_PREFIX``) published first in every
    status; a node sets them once, after its parameters are read."""

    WINDOW = 512  # latency samples kept per stage

    def __init__(self, node, period_s: float = 1.0):
        from diagnostic_msgs.msg import DiagnosticArray

        self._node = node
        self.counters: dict[str, int] = defaultdict(int)
        self._lat: dict[str, deque] = defaultdict(lambda: deque(maxlen=self.WINDOW))
        self._lock = threading.Lock()
        self._pub = node.create_publisher(DiagnosticArray, topics.DIAGNOSTICS_TOPIC.name, topics.DIAGNOSTICS.to_rclpy())
        self._timer = node.create_timer(period_s, self.publish, clock=steady_clock())  # a heartbeat: host time
        self.level_override: int | None = None
        self.message = "ok"
        self.info: dict[str, str] = {}

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] += n

    def latency(self, stage: str, seconds: float) -> None:
        with self._lock:
            self._lat[stage].append(seconds * 1e3)

    def stage_ms(self, stage: str) -> tuple[float, float]:
        """(median, p99) [ms] of the recent latencies of ``stage``; NaN if none."""
        with self._lock:
            vals = sorted(self._lat.get(stage, ()))
        if not vals:
            return math.nan, math.nan
        return vals[len(vals) // 2], vals[min(len(vals) - 1, int(0.99 * len(vals)))]

    def status(self):
        from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

        st = DiagnosticStatus()
        st.name = self._node.get_fully_qualified_name()
        st.hardware_id = "ccisac"
        st.level = DiagnosticStatus.OK if self.level_override is None else bytes([self.level_override])
        if self.level_override is None and self.counters.get("rejected", 0):
            st.level = DiagnosticStatus.WARN
        st.message = self.message
        with self._lock:
            counters, stages = sorted(self.counters.items()), sorted(self._lat)
        st.values = [KeyValue(key=k, value=str(v)) for k, v in (*self.info.items(), *counters)]
        for stage in stages:
            med, p99 = self.stage_ms(stage)
            st.values.append(KeyValue(key=f"latency_ms.{stage}.p50", value=f"{med:.3f}"))
            st.values.append(KeyValue(key=f"latency_ms.{stage}.p99", value=f"{p99:.3f}"))
        return st

    def publish(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray

        arr = DiagnosticArray()
        arr.header.stamp = self._node.get_clock().now().to_msg()
        arr.status = [self.status()]
        self._pub.publish(arr)


def _set_parent_death_signal(sig: int) -> bool:
    """Linux: ask the kernel for ``sig`` when this process's parent exits (``prctl(PR_SET_PDEATHSIG)``);
    False where that is not available (then the pipe of :func:`watch_supervisor` alone tells)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def watch_supervisor(on_gone: Callable[[str], None], environ=None) -> threading.Thread | None:
    """Call ``on_gone(reason)`` once the supervisor that started this process is gone.

    Enabled by the supervisor through the environment (ccisac-launch sets both): ``SUPERVISOR_FD_ENV``, the
    read end of a pipe only the supervisor can write to; a daemon thread blocks reading it and calls
    ``on_gone`` at end-of-file, which the kernel delivers when the supervisor's last descriptor closes, i.e.
    when it exits for any reason, SIGKILL included (any POSIX system). ``SUPERVISOR_PID_ENV``: on Linux
    ``PR_SET_PDEATHSIG`` with SIGTERM as well (the caller's SIGTERM handler stops the node); it is set here,
    after the fork, so a parent that died before is caught by comparing ``os.getppid()`` with that pid.
    Returns the watching thread (None without ``SUPERVISOR_FD_ENV``). Both variables are removed from
    ``environ`` (default ``os.environ``), so a process this one starts does not inherit them.
    """
    env = os.environ if environ is None else environ
    fd_text, pid_text = env.pop(SUPERVISOR_FD_ENV, None), env.pop(SUPERVISOR_PID_ENV, None)
    if pid_text:
        try:
            pid = int(pid_text)
        except ValueError:
            pid = None
        if pid is not None and _set_parent_death_signal(signal.SIGTERM) and os.getppid() != pid:
            on_gone(f"supervisor (pid {pid}) exited before this node was up")
    if not fd_text:
        return None
    try:
        fd = int(fd_text)
        os.fstat(fd)
    except (ValueError, OSError) as exc:
        print(f"{SUPERVISOR_FD_ENV}={fd_text!r}: expected an open file descriptor ({exc}); not watched",
              file=sys.stderr)
        return None

    def watch() -> None:
        try:
            while os.read(fd, 4096):  # nothing is ever written: only end-of-file (or an error) returns
                pass
        except OSError:
            pass
        on_gone("supervisor gone (its pipe closed)")

    thread = threading.Thread(target=watch, name="supervisor-watch", daemon=True)
    thread.start()
    return thread


def executor_name(environ=None) -> str:
    """The executor named by :data:`EXECUTOR_ENV` in ``environ`` (default ``os.environ``), :data:`DEFAULT_EXECUTOR`
    when unset or empty; ``ValueError`` naming the variable and the choices for anything else."""
    env = os.environ if environ is None else environ
    name = env.get(EXECUTOR_ENV, "").strip() or DEFAULT_EXECUTOR
    if name not in EXECUTORS:
        raise ValueError(f"{EXECUTOR_ENV}={name!r}: expected one of {sorted(EXECUTORS)}")
    return name


def make_executor(name: str, context=None, num_threads: int | None = None):
    """A new rclpy executor of kind ``name`` (:data:`EXECUTORS`) on ``context`` (None: the default context);
    ``num_threads`` only for ``multi`` (None: rclpy's default). ``ValueError`` for an unknown name."""
    if name not in EXECUTORS:
        raise ValueError(f"executor {name!r}: expected one of {sorted(EXECUTORS)}")
    if name == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor(context=context)
    from rclpy import executors

    if name == "multi":
        return _exiting_multi_threaded(executors.MultiThreadedExecutor)(num_threads=num_threads, context=context)
    return executors.SingleThreadedExecutor(context=context)


class _ExitingPool:
    """The worker pool of a MultiThreadedExecutor that hands a callback's ``SystemExit`` to ``on_exit`` (a
    BaseException raised in a worker thread is otherwise lost: rclpy's Task keeps only ``Exception``)."""

    def __init__(self, pool, on_exit: Callable[[SystemExit], None]):
        self._pool, self._on_exit = pool, on_exit

    def _run(self, fn, *args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except SystemExit as exc:
            self._on_exit(exc)

    def submit(self, fn, *args, **kwargs):
        return self._pool.submit(self._run, fn, *args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._pool, name)


def _exiting_multi_threaded(base):
    """``base`` (rclpy's MultiThreadedExecutor) whose spin ends with the ``SystemExit`` a callback raised, re-raised
    on the spinning thread, as the single-threaded executor does (scene_node ends its process at the flight's end:
    under the plain MultiThreadedExecutor that exit was lost and the process spun on)."""

    class ExitingMultiThreadedExecutor(base):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self._exit: SystemExit | None = None
            self._executor = _ExitingPool(self._executor, self._callback_exit)

        def _callback_exit(self, exc: SystemExit) -> None:
            if self._exit is None:
                self._exit = exc
            self.wake()

        def spin_once(self, timeout_sec: float | None = None) -> None:
            if self._exit is not None:
                raise self._exit
            super().spin_once(timeout_sec)
            if self._exit is not None:
                raise self._exit

    return ExitingMultiThreadedExecutor


#: Longest wait [s] of one ``spin_once`` of the events executor in :func:`spin`: the loop's re-check of the context
#: (a shutdown wakes it at once: ``context.on_shutdown(executor.wake)``).
EVENTS_SPIN_ONCE_S = 1.0


def takes_message_info(node) -> bool:
    """Whether a subscription of ``node`` has a callback that takes the message's info (``(msg, info)``, the
    recorder's receive stamps), which the events executor of this rclpy (7.1.6) cannot call (``SystemError: null
    argument to internal routine`` from its ``spin_once``)."""
    from rclpy.subscription import Subscription

    return any(getattr(sub, "_callback_type", None) == Subscription.CallbackType.WithMessageInfo
               for sub in getattr(node, "subscriptions", ()))


def usable_executor(name: str, nodes: Sequence) -> tuple[str, str | None]:
    """The executor ``nodes`` can spin on when ``name`` is asked for, and why it differs (None: it does not):
    ``events`` falls back to ``single`` where a node's subscription takes the message info
    (:func:`takes_message_info`)."""
    if name == "events":
        needing = [n.get_name() for n in nodes if takes_message_info(n)]
        if needing:
            return "single", (f"the events executor cannot pass the message info that {', '.join(needing)} "
                              f"subscribes with; spinning on the single-threaded executor")
    return name, None


def spin(executor, name: str) -> None:
    """Spin ``executor`` (made by :func:`make_executor` as ``name``) until its context shuts down. The events
    executor is spun by ``spin_once`` in a loop: its ``spin()`` in this rclpy (7.1.6) never ran a callback and
    held the GIL (docs/graph.md, "Process layout and executors"); ``spin_once`` runs them, and returns on
    shutdown (``ExternalShutdownException``)."""
    if name != "events":
        executor.spin()
        return
    import rclpy

    context = getattr(executor, "context", None) or rclpy.get_default_context()
    while context.ok():
        executor.spin_once(timeout_sec=EVENTS_SPIN_ONCE_S)


def _stopper(stop_requested: threading.Event, spun_out: threading.Event) -> None:
    """The one thread that shuts rclpy down on a stop request (SIGTERM, the supervisor gone), while spinning."""
    import rclpy

    stop_requested.wait()
    if not spun_out.is_set():
        rclpy.try_shutdown()


def run_node(factory: Callable[..., object], argv: Sequence[str] | None = None, *, name: str = "node") -> int:
    """Init rclpy, build the node with ``factory(args)``, spin until SIGINT/SIGTERM, shut down cleanly.

    ``factory`` receives the command line without ROS arguments. A :class:`ParameterError`
    during construction prints ``<name>: <error>`` and returns 2. Stopping (docs/reliability.md,
    "Stopping"): final diagnostics, the node's ``close()``, then teardown bounded by
    ``TEARDOWN_TIMEOUT_S``; ``STACK_DUMP_SIGNAL`` dumps the stacks at any time. Started by a supervisor
    (:func:`watch_supervisor`), the node stops the same way when the supervisor dies. The executor:
    :func:`executor_name` (:data:`EXECUTOR_ENV`).
    """
    return run_nodes([factory], argv, name=name)


def run_nodes(factories: Sequence[Callable[..., object]], argv: Sequence[str] | None = None, *,
              name: str = "node", executor: str | None = None) -> int:
    """:func:`run_node` for several nodes in one process, all on one executor (``executor``, None:
    :func:`executor_name`): built in the order of ``factories`` (each gets the command line without ROS
    arguments; a :class:`ParameterError` of any one: ``<name>: <error>`` and 2, the ones built before destroyed),
    spun together; at the stop each node's final diagnostics and ``close()`` in reverse order, then teardown. A
    callback that raises ``SystemExit`` (scene_node at the end of the flight) ends the spin of every node of the
    process; the exception propagates after the stop, as from :func:`run_node`."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.impl.implementation_singleton import rclpy_implementation

    RCLError = rclpy_implementation.RCLError

    argv = list(sys.argv if argv is None else argv)
    try:
        kind = executor_name() if executor is None else executor
    except ValueError as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        return 2
    faulthandler.register(STACK_DUMP_SIGNAL, all_threads=True)
    rclpy.init(args=argv)
    nodes: list = []
    ex = None
    stop_requested, spun_out = threading.Event(), threading.Event()
    try:
        rest = rclpy.utilities.remove_ros_args(argv)[1:]
        try:
            for factory in factories:
                nodes.append(factory(rest))
        except ParameterError as exc:
            print(f"{name}: invalid configuration: {exc}", file=sys.stderr)
            return 2
        # SIGTERM and the supervisor's death only ask for the stop; one thread performs it. rclpy.try_shutdown
        # takes a plain lock: called from a Python signal handler it deadlocked the main thread when the signal
        # landed while that thread held the lock (a second shutdown request during the first: camera_node hung,
        # stacks in docs/reliability.md, "Ways a run ends").
        term_line = f"{name}: SIGTERM received; stopping\n".encode()

        def on_sigterm(*_) -> None:
            os.write(2, term_line)  # not print(): the handler may land inside a print of the main thread
            stop_requested.set()

        signal.signal(signal.SIGTERM, on_sigterm)

        def supervisor_gone(reason: str) -> None:
            print(f"{name}: {reason}; stopping as on SIGTERM", file=sys.stderr, flush=True)
            stop_requested.set()

        threading.Thread(target=_stopper, args=(stop_requested, spun_out), name="stopper", daemon=True).start()
        watch_supervisor(supervisor_gone)
        kind, why = usable_executor(kind, nodes)
        if why:
            print(f"{name}: {why}", file=sys.stderr, flush=True)
        if kind != DEFAULT_EXECUTOR or len(nodes) > 1:  # else rclpy's own spin (its global single-threaded executor)
            ex = make_executor(kind, num_threads=max(2, len(nodes)) if kind == "multi" else None)
            for node in nodes:
                ex.add_node(node)
        try:
            if ex is None:
                rclpy.spin(nodes[0])
            else:
                spin(ex, kind)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except RCLError:
            # A signal's shutdown can land between the executor's check of the context and its next
            # rcl call ("failed to initialize wait set: the given context is not valid"): a clean stop.
            if rclpy.ok():
                raise
        return 0
    finally:
        spun_out.set()  # the stopper thread ends without a shutdown of its own: the one below follows
        stop_requested.set()
        for node in reversed(nodes):
            diag = getattr(node, "diag", None)
            if isinstance(diag, Diagnostics):  # the final counters, so a recording has them all
                try:
                    diag.publish()
                except Exception:  # noqa: BLE001 - the context may already be shutting down
                    pass
        for node in reversed(nodes):
            close = getattr(node, "close", None)
            if callable(close):
                close()  # the node's own last work (the recorder finishes its file): never cut short
        # From here on only rcl/DDS teardown and interpreter exit remain; bounded, with the stacks in the log.
        faulthandler.dump_traceback_later(TEARDOWN_TIMEOUT_S, exit=True)
        if ex is not None:
            try:
                ex.shutdown(timeout_sec=1.0)
            except Exception:  # noqa: BLE001 - the context may already be shut down
                pass
        for node in reversed(nodes):
            node.destroy_node()
        rclpy.try_shutdown()


def node_main(node_class, name: str, description: str, argv: Sequence[str] | None = None) -> int:
    """``main()`` of a node configured only by ROS parameters: ``--help``, then :func:`run_node`.

    A node that ends its own run raises ``SystemExit(code)`` from a callback; that code is returned.
    """
    from rclpy.utilities import remove_ros_args

    from .cli import ArgumentParser  # one-line errors, exit 2

    argv = list(sys.argv if argv is None else argv)
    ArgumentParser(
        prog=name,
        description=f"{description} Parameters: share/<package>/config/{name}.yaml, overridden with "
        "--ros-args -p name:=value or --params-file FILE.",
    ).parse_args(remove_ros_args(argv)[1:])
    try:
        return run_node(lambda _rest: node_class(), argv, name=name)
    except SystemExit as exc:
        return int(exc.code or 0)
