"""``ccisac-launch``: start the CC-ISAC graph, one OS process per node (as ``ros2 launch`` would).

    ccisac-launch [--config FILE] [--duration S] [--seed N] [--snr-db X] [--level S] [--method M]
                  [--fps F] [--latency-ms L] [--clock wall|lockstep] [--out DIR] [--respawn]
                  [--layout per-node|hosts|single] [--executor single|multi|events] [--single-process]
                  [--nodes NODE,...] [--fault KIND=VALUE ...] [--foxglove]

1. Writes ``DIR/params.yaml``: every node's parameter overrides (the ``--config`` file, a
   ROS parameter YAML with sections per node, then the flags and ``--fault``) and starts each node of
   :data:`.graph.GRAPH` (or of ``--nodes``) as ``<prefix>/lib/<pkg>/<exe> --ros-args --params-file
   DIR/params.yaml``, ``<prefix>`` the package's in the ament index (as ``ros2 run`` finds it), its
   output in ``DIR/logs/<node>.log``. The recorder writes ``DIR/graph.mcap``.
2. Waits for discovery (every node visible on the graph), then runs for ``--duration``
   seconds or until ``scene_node`` ends the flight. A node that dies is restarted with
   ``--respawn`` (at most ``MAX_RESPAWNS`` times), otherwise the run fails.
3. Stops every other node first and the recorder last (so it records everything): SIGINT,
   then SIGTERM and SIGKILL after grace periods; a node still running when its SIGINT grace
   ends is first asked for its threads' stacks (``STACK_DUMP_SIGNAL``, into its log). Writes
   ``DIR/summary.json`` (``ccisac_msgs_py.summary`` of the recording, plus ``node_exit_codes``,
   ``respawns``, ``wall_s``, ``mcap``, ``node_resources``, ``unclean_stops``, the BS's ``level``,
   ``method`` and ``snr_db`` when bs_node ran, and ``faults`` with ``--fault``) and ``DIR/launch.log``,
   and exits 1 if the run failed: a node died during it, or the recorder did not finish its file
   (:func:`.supervisor.run_verdict`). A node that fails only to stop cleanly after a complete run is a
   warning, not a failure. Bad flags, a bad ``--config``, a node parameter the node would refuse
   (:mod:`.validate`: the node, the parameter and what it allows) or a node not installed exit 2 before
   anything is written or started.

``--clock`` (docs/graph.md, "Clocks"): ``wall`` (the default) runs every node on host time; ``lockstep``
makes scene_node the owner of a simulated ``/clock`` that advances a frame once bs_node's decision of the
last frame is out, every other node on ``use_sim_time`` (:func:`.graph.clock_params`): no frame is dropped
at any load, and a run is repeatable bit for bit. A decision that does not come within scene_node's
``lockstep.watchdog_s`` of host time is given up and the clock advances; the run's host-time bound is
then frames x watchdog (:func:`.graph.lockstep_bound_s`). With ``--respawn`` under lockstep every node but
scene_node is restarted (the frames it misses are given up by the watchdog); scene_node's death fails the
run (a new one would start the clock over). ``--latency-ms`` sets bs_node's processing latency L of the
echo physics (``latency_ms``; -1 measures it on the node clock, which is 0 under lockstep).

``--layout`` (docs/graph.md, "Process layout and executors"): ``per-node`` (the default) starts one process per
node; ``hosts`` one process per host of :data:`.graph.HOSTS` (camera host: camera_node + scene_node; BS host:
bs_node + v2eda_node; the recorder and any other node alone), its nodes on one executor
(``ccisac_bringup.container``); ``single`` (``--single-process``) runs all nodes in this process on one executor
(each node module exposes ``NODE_CLASS``, multi-threaded unless ``--executor`` says otherwise), which is
convenient for profiling. Under ``hosts`` ``summary.json``'s ``node_exit_codes``, ``respawns`` and
``unclean_stops`` stay per node (each node of a process gets its process's), ``node_resources`` is per process
(a container's entry keyed by its host, with its ``nodes``), ``layout`` names the processes; ``--respawn``
restarts a whole process (never the one of the recorder or, under lockstep, of scene_node) and ``--fault
kill=NODE@T`` is refused for a node that shares its process. ``--executor`` (``single``, ``multi``, ``events``:
``ccisac_msgs_py.node_runtime.EXECUTORS``) sets the executor of every node process (``CCISAC_EXECUTOR``; default
single-threaded).

Fault injection (docs/reliability.md): ``--fault KIND=VALUE`` (repeatable) sets the fault
parameters of the nodes (:data:`.fault_flags.FAULT_FLAGS`), e.g. ``--fault camera-blackout=2:4
--fault echo-loss-burst=3:5 --fault snr-step=4:-60 --fault detector-miss=0.3``; times are
seconds of flight time since frame 0. ``--fault kill=bs_node@5`` SIGKILLs that node at
t = 5 s (needs ``--respawn``): the launcher follows the flight on ``/ccisac/truth``, passes the
flight's frame-0 stamp to the respawned node (``fault.t0_ns``) and records each kill and respawn
on ``/diagnostics`` (``fault.kill.<node>.<i>.start_s`` / ``.end_s``) and in ``summary.json``
(``faults``).

The launcher's modules: :mod:`.graph` (the nodes, their executables and the flags' parameters),
:mod:`.fault_flags`, :mod:`.validate` (every node's parameters, before the run), :mod:`.supervisor` (processes,
stopping, the verdict), :mod:`.progress`, and
this one (the command line and the run's summary).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from ccisac_msgs_py import cli
from ccisac_msgs_py.node_runtime import DEFAULT_EXECUTOR, EXECUTORS, executor_name
from ccisac_msgs_py.summary import json_safe, summarise
from ccisac_msgs_py.types import LEVEL_MAX, LEVEL_MIN, Method

from . import fault_flags
from .graph import (
    CLOCKS,
    DEFAULT_CLOCK,
    DEFAULT_LAYOUT,
    FLAG_PARAMS,
    LAYOUTS,
    LOCKSTEP_NO_RESPAWN,
    NodeSpec,
    build_params,
    check_executable,
    is_lockstep,
    lockstep_bound_s,
    processes,
    select_graph,
    summary_params,
    with_foxglove,
    write_params_file,
)
from .supervisor import SINGLE_PROCESS_EXECUTOR, RunResult, run_processes, run_single_process, run_verdict
from .validate import validate_run

#: The process of ``--layout single`` in ``summary.json`` (``layout``, ``node_resources``): the launcher's own.
SINGLE_PROCESS_NAME = "ccisac-launch"


def build_parser() -> argparse.ArgumentParser:
    parser = cli.ArgumentParser(prog="ccisac-launch", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, help="ROS parameter YAML with per-node overrides")
    parser.add_argument("--duration", type=cli.number(0.0, lo_open=True), default=30.0,
                        help="run time [s] (default 30)")
    parser.add_argument("--seed", type=int, help="scenario seed")
    parser.add_argument("--fps", type=float, help="camera frame rate [1/s]")
    parser.add_argument("--snr-db", type=float, dest="snr_db", help="transmit SNR p/sigma^2 [dB]")
    parser.add_argument("--level", type=int, choices=range(LEVEL_MIN, LEVEL_MAX + 1), help="codebook level s")
    parser.add_argument("--method", choices=[m.cli_name for m in Method])
    parser.add_argument("--latency-ms", type=float, dest="latency_ms",
                        help="bs_node's processing latency L of the echo physics [ms] (-1: measured on its clock)")
    parser.add_argument("--clock", choices=CLOCKS, default=DEFAULT_CLOCK,
                        help="wall: every node on host time (default); lockstep: scene_node publishes /clock and "
                        "advances a frame once bs_node's decision is out, the others on use_sim_time "
                        "(no drops, repeatable; docs/graph.md, Clocks)")
    parser.add_argument("--out", type=Path, default=Path("runs/latest"), help="output directory")
    parser.add_argument("--respawn", action="store_true", help="restart nodes that die")
    parser.add_argument("--layout", choices=LAYOUTS, default=None,
                        help=f"processes of the run: per-node (one per node), hosts (camera host, BS host, recorder: "
                        f"several nodes on one executor per process), single (all in this process); default "
                        f"{DEFAULT_LAYOUT} (docs/graph.md, Process layout and executors)")
    parser.add_argument("--executor", choices=sorted(EXECUTORS), default=None,
                        help=f"executor of every node process (default {DEFAULT_EXECUTOR}; "
                        f"{SINGLE_PROCESS_EXECUTOR} under --layout single)")
    parser.add_argument("--single-process", action="store_true", help="all nodes in this process (--layout single)")
    parser.add_argument("--foxglove", action="store_true",
                        help="also start foxglove_bridge_node: the topics live on ws://127.0.0.1:8765 "
                             "(layout docs/foxglove/ccisac.json; docs/graph.md, Foxglove)")
    parser.add_argument("--fault", action="append", metavar="KIND=VALUE", help=fault_flags.help_text())
    parser.add_argument(
        "--nodes",
        help="comma-separated subset of nodes to start, e.g. v2eda_node,bs_node,recorder_node to "
        "re-run the BS side on a replayed camera stream (default: the whole graph)",
    )
    return parser


def parse_args(argv) -> argparse.Namespace:
    parser = build_parser()
    args = parser.parse_args(argv)
    resolve_layout(args, parser.error)
    return args


def resolve_layout(args, error) -> None:
    """``args.layout`` from ``--layout`` and ``--single-process`` (its alias for ``single``), ``args.single_process``
    set to match; ``error(message)`` when the two disagree."""
    if args.single_process and args.layout not in (None, "single"):
        error(f"--single-process is --layout single; it contradicts --layout {args.layout}")
    args.layout = "single" if args.single_process else (args.layout or DEFAULT_LAYOUT)
    args.single_process = args.layout == "single"


class RunLog:
    """``launch.log``: timestamped lines, also printed when stdout is not a terminal (a terminal gets
    the live view instead)."""

    def __init__(self, path: Path):
        self._fh = open(path, "w")  # noqa: SIM115 - closed by close() / the with block

    def __call__(self, text: str) -> None:
        line = f"[{time.strftime('%H:%M:%S')}] {text}"
        try:
            self._fh.write(line + "\n")
            self._fh.flush()
        except OSError:  # a full disk must not stop the supervision of the run: the line goes to stderr
            print(line, file=sys.stderr, flush=True)
        if not sys.stdout.isatty():
            print(line, flush=True)

    def close(self) -> None:
        try:
            self._fh.close()
        except OSError:  # what could not be written was printed
            pass

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def watches_faults(args) -> bool:
    """Whether the launcher follows the flight (a FaultSupervisor: kills, respawns with the flight clock)."""
    return bool(args.fault or args.respawn) and not args.single_process


def configure(args) -> tuple[tuple[NodeSpec, ...], dict[str, dict], list[fault_flags.KillFault]]:
    """The run's graph, every node's parameter overrides and the kills; ``ValueError``/``OSError`` on bad input."""
    graph = select_graph(args.nodes)
    if args.foxglove:
        graph = with_foxglove(graph)
    faults, kills = fault_flags.parse_faults(args.fault)
    fault_flags.check_kills(kills, graph, respawn=args.respawn, single_process=args.single_process,
                            layout=getattr(args, "layout", None) or DEFAULT_LAYOUT)
    flags = {flag: getattr(args, flag) for flag in FLAG_PARAMS}
    params = build_params(args.config, flags, args.out.resolve(), graph, faults=faults,
                          launcher_truth_subscribers=int(watches_faults(args)), clock=args.clock)
    return graph, params, kills


def run_graph(args, graph, params: dict, params_file: Path, kills, log) -> RunResult:
    """The run itself: in this process (``--single-process``) or one process per node."""
    bound_s = lockstep_bound_s(params)  # None: the flight's own duration bounds the run
    if args.single_process:
        import resource

        before = resource.getrusage(resource.RUSAGE_SELF)
        codes = run_single_process(params, args.duration, graph, log=log, flight_bound_s=bound_s,
                                   executor=args.executor)
        after = resource.getrusage(resource.RUSAGE_SELF)
        cpu_s = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        # the launcher's own process holds every node: its CPU over the run (user + system, every thread) and
        # peak RSS (ru_maxrss, KiB on Linux), as node_resources of a container (keyed by the process, its nodes)
        resources = {SINGLE_PROCESS_NAME: {"peak_rss_mb": round(after.ru_maxrss / 1024.0, 1),
                                           "cpu_s": round(cpu_s, 2), "nodes": [s.name for s in graph]}}
        return RunResult(codes=codes, resources=resources)
    return run_processes(args.out.resolve(), params_file.resolve(), graph, kills, respawn=args.respawn,
                         watch_faults=watches_faults(args), duration_s=args.duration, log=log,
                         flight_bound_s=bound_s, no_respawn=LOCKSTEP_NO_RESPAWN if is_lockstep(params) else (),
                         layout=args.layout, executor=args.executor)


def layout_summary(args, graph: tuple[NodeSpec, ...]) -> dict:
    """``summary.json``'s ``layout``: the layout, the executor of the node processes, and each process's nodes
    (under ``single`` the launcher's own process holds them all)."""
    if args.single_process:
        procs = {SINGLE_PROCESS_NAME: [s.name for s in graph]}
        executor = args.executor or SINGLE_PROCESS_EXECUTOR
    else:
        procs = {p.name: list(p.node_names) for p in processes(graph, args.layout)}
        executor = args.executor or executor_name()
    return {"name": args.layout, "executor": executor, "processes": procs}


def write_summary(out: Path, result: RunResult, params: dict, faults: list[str] | None,
                  wall_s: float, layout: dict | None = None) -> tuple[dict, dict]:
    """``out/summary.json``: the recording's summary and the run's; returns :func:`run_verdict`'s
    (failures, unclean stops)."""
    summary: dict = {}
    mcap = out / "graph.mcap"
    if mcap.is_file():
        summary = summarise(mcap, allow_partial=True)
    summary.update({"node_exit_codes": result.codes, "respawns": result.respawns, "wall_s": wall_s,
                    "mcap": str(mcap), "node_resources": result.resources})
    if faults:
        summary["faults"] = {"flags": list(faults), "kills": result.kills, "t0_ns": result.t0_ns}
    if result.recovery is not None:  # the recorder left graph.mcap unfinished: the launcher recovered it
        summary["recovery"] = result.recovery
    summary.update(summary_params(params))
    if layout is not None:
        summary["layout"] = layout
    bad, unclean = run_verdict(result.codes, result.dead_at_stop, result.escalated)
    summary["unclean_stops"] = unclean
    (out / "summary.json").write_text(json.dumps(json_safe(summary), indent=2))
    return bad, unclean


def report(log: RunLog, out: Path, result: RunResult, wall_s: float, bad: dict, unclean: dict) -> int:
    """The end of the run in launch.log (unclean stops are warnings); the exit code (1: the run failed)."""
    log(f"stopped after {wall_s:.1f} s; exit codes {result.codes}")
    for n, u in unclean.items():
        how = f", after {u['escalated_to']}" if u["escalated_to"] else ""
        log(f"WARNING: {n} did not stop cleanly after the run (exit code {u['exit_code']}{how}); "
            f"see {out / 'logs' / f'{n}.log'}")
    if result.failed or bad:
        print(f"ccisac-launch: the run failed (exit codes {result.codes}); logs in {out / 'logs'}", file=sys.stderr)
        return 1
    return 0


def check_run(args, graph: tuple[NodeSpec, ...], params: dict) -> None:
    """Everything the run needs, before anything is written or spawned: every node's parameters as the node
    will check them (:func:`.validate.validate_run`), and each node's executable in the ament index (not for
    ``--single-process``). ``ValueError`` / ``FileNotFoundError`` naming the node and the cause."""
    validate_run(params, graph)
    if args.executor is None:
        executor_name()  # a CCISAC_EXECUTOR the node processes would refuse
    if not args.single_process:
        for spec in graph:
            check_executable(spec.package, spec.name)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    out: Path = args.out
    try:  # nothing is written before the run's arguments and parameters are valid
        graph, params, kills = configure(args)
        check_run(args, graph, params)
        out.mkdir(parents=True, exist_ok=True)
    except (ValueError, OSError) as exc:
        print(f"ccisac-launch: {exc}", file=sys.stderr)
        return 2
    with RunLog(out / "launch.log") as log:
        params_file = out / "params.yaml"
        write_params_file(params, params_file)
        t0 = time.monotonic()
        try:
            result = run_graph(args, graph, params, params_file, kills, log)
        except FileNotFoundError as exc:  # a node removed since check_run
            print(f"ccisac-launch: {exc}", file=sys.stderr)
            return 2
        wall_s = time.monotonic() - t0
        try:
            bad, unclean = write_summary(out, result, params, args.fault, wall_s, layout_summary(args, graph))
        except OSError as exc:  # a full disk (docs/reliability.md, "Ways a run ends")
            print(f"ccisac-launch: cannot write {out / 'summary.json'}: {exc}; exit codes {result.codes}",
                  file=sys.stderr)
            return 1
        return report(log, out, result, wall_s, bad, unclean)


if __name__ == "__main__":
    raise SystemExit(main())
