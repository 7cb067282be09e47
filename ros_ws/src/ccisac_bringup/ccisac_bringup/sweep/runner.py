"""``ccisac-sweep SWEEP.yaml --out DIR``: a sweep's (cell, flight) tasks on Dask, resumable (docs/sweeps.md).

Execution: a ``distributed.LocalCluster`` of ``--workers`` processes (one thread each: the engine's arithmetic is
single-threaded, as the nodes'), or the scheduler at ``--scheduler tcp://HOST:PORT`` (its workers: ``dask
worker``, in the same venv or image). Each task (``tasks.run_task``) returns its row; the client writes it as it
arrives to ``DIR/parts/<task id>.json`` (a temporary file, then a rename: a part is whole or absent), so a sweep
stopped anywhere (Ctrl-C, a killed client, ``--max-tasks``) goes on with ``--resume`` from the tasks not yet
written. The camera part and the paper protocol's evaluations are cached under ``DIR/cache`` by the workers
(the same path on every worker: a shared folder, or one cache per machine).

Files: ``DIR/sweep.json`` (the sweep as parsed, its digest: a resume must be the same sweep), ``DIR/parts/``,
``DIR/table.csv`` (one row per cell and flight, :mod:`.report`), ``DIR/report.md`` and ``DIR/figures/``,
``DIR/run.json`` (this session: workers, tasks, wall time, throughput).

Exit status: 0 every task done; 1 some task failed (its error printed; rerun with ``--resume``); 2 a bad sweep
file or option (one line naming it); 3 stopped by ``--max-tasks`` before the end.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
import uuid
from pathlib import Path

from ccisac_msgs_py import cli

from .spec import Sweep, SweepError, load
from .tasks import _write_json, run_task


def _fmt_s(s: float) -> str:
    s = int(max(0.0, s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class Progress:
    """Cells and flights done, the rate and the ETA, on one line (rewritten on a terminal, else every ~5 %)."""

    def __init__(self, sweep: Sweep, tasks: list[dict], done: set, stream=sys.stderr, enabled: bool = True):
        self.stream, self.enabled = stream, enabled
        self.total = len(tasks)
        self.per_cell: dict[int, int] = {}
        self.left: dict[int, int] = {}
        for t in tasks:
            self.per_cell[t["cell"]] = self.per_cell.get(t["cell"], 0) + 1
            if t["id"] not in done:
                self.left[t["cell"]] = self.left.get(t["cell"], 0) + 1
        self.done = self.total - sum(self.left.values())
        self.start_done, self.t0 = self.done, time.perf_counter()
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self.every = max(1, self.total // 20)

    @property
    def cells_done(self) -> int:
        return len(self.per_cell) - sum(1 for v in self.left.values() if v > 0)

    def rate_per_min(self) -> float:
        dt = time.perf_counter() - self.t0
        return (self.done - self.start_done) / dt * 60.0 if dt > 0 else 0.0

    def line(self) -> str:
        rate = self.rate_per_min()
        left = self.total - self.done
        eta = _fmt_s(left / rate * 60.0) if rate > 0 else "-"
        return (f"ccisac-sweep: cells {self.cells_done}/{len(self.per_cell)}, flights {self.done}/{self.total} "
                f"(cell x flight tasks), {rate:.1f}/min, elapsed {_fmt_s(time.perf_counter() - self.t0)}, ETA {eta}")

    def update(self, task: dict) -> None:
        self.left[task["cell"]] -= 1
        self.done += 1
        if not self.enabled:
            return
        if self.tty:
            print("\r" + self.line(), end="", file=self.stream, flush=True)
        elif (self.done - self.start_done) % self.every == 0 or self.done == self.total:
            print(self.line(), file=self.stream, flush=True)

    def close(self) -> None:
        if self.enabled and self.tty:
            print(file=self.stream)


def read_parts(parts: Path, ids: set) -> dict[str, dict]:
    """The finished tasks' part files of this sweep (task id -> part)."""
    out = {}
    if parts.is_dir():
        for p in parts.glob("*.json"):
            if p.stem in ids:
                out[p.stem] = json.loads(p.read_text())
    return out


def _check_out(sweep: Sweep, out: Path, ids: set, resume: bool) -> dict[str, dict]:
    meta = out / "sweep.json"
    if meta.is_file():
        old = json.loads(meta.read_text()).get("digest")
        if old != sweep.digest():
            raise SweepError(f"--out: {out} holds another sweep (digest {old}, this one {sweep.digest()}); "
                             "use a new --out")
    done = read_parts(out / "parts", ids)
    if done and not resume:
        raise SweepError(f"--out: {out} holds {len(done)} finished tasks of this sweep; --resume to go on, or a "
                         "new --out")
    return done


def _cluster(scheduler: str | None, workers: int, dashboard: str | None):
    """(client, cluster or None): the scheduler's client, or a new LocalCluster's."""
    from distributed import Client, LocalCluster

    if scheduler:
        return Client(scheduler), None
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, silence_logs=logging.ERROR,
                           dashboard_address=dashboard)
    return Client(cluster), cluster


def run_sweep(sweep: Sweep, out: str | Path, *, scheduler: str | None = None, workers: int | None = None,
              client=None, resume: bool = False, max_tasks: int | None = None, progress: bool = True,
              dashboard: str | None = ":8787", stream=sys.stderr) -> dict:
    """Run ``sweep`` into ``out`` (module docstring); ``client``: an existing ``distributed.Client`` (else one of
    ``scheduler`` or a LocalCluster of ``workers`` processes). Returns this session's ``run.json``."""
    from distributed import as_completed

    from .report import write_outputs

    out = Path(out)
    tasks = sweep.tasks()
    ids = {t["id"] for t in tasks}
    done = _check_out(sweep, out, ids, resume)
    out.mkdir(parents=True, exist_ok=True)
    _write_json(out / "sweep.json", {**sweep.summary(), "source": sweep.source})
    todo = [t for t in tasks if t["id"] not in done]
    prog = Progress(sweep, tasks, set(done), stream, progress)
    workers = int(workers or os.cpu_count() or 1)
    info = {"tasks": len(tasks), "cells": len(sweep.cells()), "flights": len(sweep.flights),
            "done_before": len(done), "done_now": 0, "failed": [], "stopped": False}
    t0 = time.perf_counter()
    if todo and (max_tasks is None or max_tasks > 0):
        own = client is None
        cluster = None
        if own:
            client, cluster = _cluster(scheduler, workers, dashboard)
        try:
            n_workers = len(client.scheduler_info().get("workers", {}))
            info["workers"] = n_workers
            print(f"ccisac-sweep: {sweep.name}: {len(sweep.cells())} cells x {len(sweep.flights)} flights = "
                  f"{len(tasks)} tasks, {len(done)} done before, {len(todo)} to run on {n_workers} "
                  f"worker{'' if n_workers == 1 else 's'}; "
                  f"dashboard {client.dashboard_link}", file=stream, flush=True)
            by_id = {t["id"]: t for t in todo}
            t_submit = time.perf_counter()
            session = uuid.uuid4().hex[:12]  # a stopped session's cancelled keys never meet a resumed one's
            info["startup_s"] = round(t_submit - t0, 3)
            futures = client.map(run_task, todo, cache_dir=str((out / "cache").resolve()),
                                 key=[f"ccisac-sweep-{session}-{t['id']}" for t in todo])
            key_to_id = {f.key: t["id"] for f, t in zip(futures, todo)}
            pending = set(futures)
            for fut in as_completed(futures):
                pending.discard(fut)
                task = by_id[key_to_id[fut.key]]
                try:
                    res = fut.result()
                except Exception as exc:  # a task's failure is reported, the others go on
                    msg = " ".join(f"{type(exc).__name__}: {exc}".split())
                    info["failed"].append({"id": task["id"], "error": msg})
                    print(f"ccisac-sweep: task {task['id']} ({task['labels']}, flight {task['flight']}) failed: "
                          f"{msg}", file=stream, flush=True)
                    continue
                part = {"id": task["id"], "cell": task["cell"], "cell_id": task["cell_id"], "labels": task["labels"],
                        "flight": task["flight"], "seed": task["seed"], "row": res["row"], "wall_s": res["wall_s"],
                        "cpu_s": res["cpu_s"], "worker": res["worker"]}
                _write_json(out / "parts" / f"{task['id']}.json", part)
                done[task["id"]] = part
                info["done_now"] += 1
                prog.update(task)
                if max_tasks is not None and info["done_now"] >= max_tasks and pending:
                    client.cancel(list(pending))
                    info["stopped"] = True
                    break
            info["tasks_wall_s"] = round(time.perf_counter() - t_submit, 3)
        finally:
            prog.close()
            if own:
                client.close()
                if cluster is not None:
                    cluster.close()
    else:
        info["workers"] = 0
        info["stopped"] = bool(todo)
    wall = time.perf_counter() - t0
    todo_ids = {t["id"] for t in todo}
    info.update({"wall_s": round(wall, 3), "cpu_s": round(sum(p["cpu_s"] for p in done.values()
                                                               if p["id"] in todo_ids), 3),
                 "tasks_per_min": (round(info["done_now"] / info["tasks_wall_s"] * 60.0, 3)
                                   if info.get("tasks_wall_s") and info["done_now"] else None),
                 "complete": len(done) == len(tasks)})
    write_outputs(sweep, tasks, done, out, info)
    _write_json(out / "run.json", info)
    return info


def build_parser() -> argparse.ArgumentParser:
    ap = cli.ArgumentParser(prog="ccisac-sweep", description=__doc__.split("\n\n")[0])
    ap.add_argument("sweep", help="the sweep file (YAML, docs/sweeps.md), or a shipped one by name: paper, "
                    "latency_level")
    ap.add_argument("--out", type=Path, required=True, help="output directory (parts, cache, table, report)")
    ap.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="a running dask scheduler (tcp://HOST:PORT) instead of a LocalCluster")
    ap.add_argument("--workers", type=int, default=None,
                    help="LocalCluster worker processes (default: this machine's cores)")
    ap.add_argument("--resume", action="store_true", help="go on with the tasks not yet in DIR/parts")
    ap.add_argument("--max-tasks", type=int, default=None, metavar="N",
                    help="stop after N tasks of this session (the rest: --resume); exit 3")
    ap.add_argument("--dashboard", default=":8787", metavar="ADDRESS",
                    help="LocalCluster dashboard address (default :8787; :0 picks a free port)")
    ap.add_argument("--quiet", action="store_true", help="no progress lines")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    name = "ccisac-sweep"
    try:
        if args.workers is not None and args.workers < 1:
            raise SweepError(f"--workers: expected >= 1, got {args.workers}")
        if args.max_tasks is not None and args.max_tasks < 0:
            raise SweepError(f"--max-tasks: expected >= 0, got {args.max_tasks}")
        if args.scheduler and args.workers is not None:
            raise SweepError("--workers: the scheduler's workers run the tasks; drop --workers with --scheduler")
        sweep = load(args.sweep)
        info = run_sweep(sweep, args.out, scheduler=args.scheduler, workers=args.workers, resume=args.resume,
                         max_tasks=args.max_tasks, progress=not args.quiet, dashboard=args.dashboard)
    except SweepError as exc:
        return cli.fail(name, f"{args.sweep}: {exc}")
    except KeyboardInterrupt:
        print(f"{name}: interrupted; the finished tasks are in {args.out}/parts, --resume goes on", file=sys.stderr)
        return 130
    done = info["done_before"] + info["done_now"]
    rate = f"{info['tasks_per_min']:.1f} tasks/min" if info["tasks_per_min"] else "no task run"
    print(f"{name}: {done}/{info['tasks']} tasks ({info['done_now']} now in {info['wall_s']:.0f} s, {rate}) -> "
          f"{args.out}/table.csv, report.md")
    if info["failed"]:
        print(f"{name}: {len(info['failed'])} tasks failed; --resume reruns them", file=sys.stderr)
        return 1
    if not info["complete"]:
        print(f"{name}: stopped before the end; --resume to go on", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
