#!/usr/bin/env python3
"""Speed of the offline closed-loop engine (``ccisac-closed-loop``, docs/perf.md section 7), per core.

    AMENT_PREFIX_PATH=$PWD/.venv .venv/bin/python bench/engine_bench.py [--flights 2 3] [--level 4]
        [--method mmfe] [--reps 3] [--full] [--torchscript] [--reference] [--batch-beams] [--json]

One process, one thread (torch, OpenMP, OpenBLAS, MKL pinned to 1), CPU time (``time.process_time``), so a
loaded machine moves the figures less than wall time would. Per run: the camera part from the engine's cache
(``runs/cache/closed_loop``; computed and stored on a miss), then each flight's VSIs once (v2eda_node's core,
timed apart: it depends on the camera part alone, as the study computes it), then the BS side
(``engine.closed_loop.ClosedLoop.run``: slot scheduler, slot core, tracker, dwells, predictor) ``--reps`` times.
Printed: flight seconds / CPU seconds ("x real time per core") of the BS side, split into the dwells
(``EchoSimulator.dwell``: eq. (1) synthesis, range-Doppler, CFAR, angle gate, MUSIC), the predictor
(``Predictor.predict_one``) and the rest (tracker, scans, scheduler, records), and of the engine with the
VSIs computed in the loop (V2EDA + BS). The same runs, in the same process, interleaved, on other paths
(:data:`PATHS`): ``--full``: every dwell synthesised (no noise-only shortcut, ``EchoSimulator.noise_shortcut``)
and the predictor's frozen TorchScript program (``Predictor.numpy_forward = False``); ``--torchscript``: only
the latter (the predictor's two forward passes compared: the decisions must agree); ``--reference``: ``--full`` and
the dwell before the BLAS and batching changes (``radar.EchoSimulator(..., reference=True)``);
``--batch-beams``: with the slot core's batches of planned beams (``SlotCore.batch_beams``). Each prints the
slots whose decisions differ from the code as it runs (beam, phase, hit, stage, MSI/ESI validity and method)
and the largest angle difference, and the share of the dwells drawn as noise only. ``--study``: the study's
closed-loop jobs (``ccisac-paper``'s ``paper.closed_loop_job``) of one held-out flight instead, per (case,
level), with the same path options (the metrics compared).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402


class StageClock:
    """CPU seconds [s] spent inside wrapped callables, per stage (re-entrant calls are counted once)."""

    def __init__(self):
        self.seconds = defaultdict(float)
        self.calls = defaultdict(int)

    def wrap(self, stage: str, fn):
        def timed(*args, **kw):
            t0 = time.process_time()
            try:
                return fn(*args, **kw)
            finally:
                self.seconds[stage] += time.process_time() - t0
                self.calls[stage] += 1
        return timed


def run_bs(params, frames, vsis, clock: StageClock | None, path: str = "vectorised"):
    """One BS-side run on ``path`` (:data:`PATHS`); returns (records, CPU seconds)."""
    from ccisac_bringup.engine import closed_loop as engine

    loop = engine.ClosedLoop(params)
    set_path(loop, path)
    pred = loop.bs.tracker.predictor
    if clock is not None:
        for sim in {id(s): s for s in [loop.bs.sim, *loop.bs.faults.sims.values()]}.values():
            sim.dwell = clock.wrap("dwell", sim.dwell)
            sim.dwells = clock.wrap("dwell", sim.dwells)
        loop.bs.tracker.predictor = _Timed(pred, clock)
    try:
        t0 = time.process_time()
        records = loop.run(frames, None, vsis)
        return records, time.process_time() - t0
    finally:
        pred.numpy_forward = None  # the predictor is shared by the runs of this process (engine._MODELS)


def counted_run(params, frames, vsis, path: str) -> tuple[list, int]:
    """One untimed BS-side run on ``path`` (the warm-up): (its records, the dwells drawn as noise only)."""
    from ccisac_bs import radar

    calls = [0]
    real = radar.synthesize_noise_only

    def counted(*a, **kw):
        calls[0] += 1
        return real(*a, **kw)

    radar.synthesize_noise_only = counted
    try:
        records, _ = run_bs(params, frames, vsis, None, path)
    finally:
        radar.synthesize_noise_only = real
    return records, calls[0]


class _Timed:
    """A predictor whose ``predict_one`` is timed (the rest delegated)."""

    def __init__(self, pred, clock: StageClock):
        self._pred = pred
        self.predict_one = clock.wrap("predictor", pred.predict_one)

    def __getattr__(self, name):
        return getattr(self._pred, name)


def compare_records(a: list, b: list) -> tuple[int, float]:
    """(slots whose decisions differ, largest ESI / MSI angle difference [rad]) between two runs' records."""
    differ, angle = 0, 0.0
    for x, y in zip(a, b, strict=True):
        key = lambda r: (r.beam, r.msi.valid, r.msi.method, r.msi.fallback, r.esi.valid)  # noqa: E731
        differ += key(x) != key(y)
        for f in ("theta_rad", "phi_rad"):
            angle = max(angle, abs(getattr(x.esi, f) - getattr(y.esi, f)), abs(getattr(x.msi, f) - getattr(y.msi, f)))
    return differ, angle


#: The paths timed side by side: the code as it runs (``vectorised``), with the slot core's batches of
#: planned beams on (``batched``: ``SlotCore.batch_beams``), with the predictor's TorchScript program
#: (``torchscript``: ``Predictor.numpy_forward`` off), that and every dwell synthesised (``full``:
#: ``EchoSimulator.noise_shortcut`` off too: the code before the two), and the reference before the BLAS and
#: batching changes (``reference``: ``full`` with ``EchoSimulator(reference=True)``).
PATHS = ("vectorised", "batched", "torchscript", "full", "reference")
#: The paths with the noise-only shortcut, and with the numpy forward pass of the predictor.
_SHORTCUT_PATHS = ("vectorised", "batched", "torchscript")
_NUMPY_PATHS = ("vectorised", "batched")


def set_path(loop, path: str) -> None:
    """Switch a ClosedLoop's dwells (every SNR's simulator), slot core and predictor to ``path`` (:data:`PATHS`)."""
    if path not in PATHS:
        raise ValueError(f"path: expected one of {PATHS}, got {path!r}")
    for sim in {id(s): s for s in [loop.bs.sim, *loop.bs.faults.sims.values()]}.values():
        sim.reference = path == "reference"
        sim.noise_shortcut = path in _SHORTCUT_PATHS
    loop.core.batch_beams = path == "batched"
    loop.bs.tracker.predictor.numpy_forward = path in _NUMPY_PATHS


def selected_paths(args) -> list[str]:
    """The paths the flags ask for, the code as it runs first."""
    return ["vectorised"] + [p for p, on in (("batched", args.batch_beams), ("torchscript", args.torchscript),
                                              ("full", args.full), ("reference", args.reference)) if on]


class _StudyPath:
    """``with _StudyPath(path)``: every simulator, slot core and predictor built or run inside on ``path``
    (the class defaults ``EchoSimulator.REFERENCE_DEFAULT`` / ``NOISE_SHORTCUT_DEFAULT``,
    ``SlotCore.batch_beams``, ``Predictor.NUMPY_FORWARD_DEFAULT``), restored after."""

    def __init__(self, path: str):
        self.path = path

    def __enter__(self):
        from ccisac_bs import radar
        from ccisac_bs.models.robust import Predictor
        from ccisac_bs.slot_physics import SlotCore

        p = self.path
        self._saved = (radar.EchoSimulator.REFERENCE_DEFAULT, radar.EchoSimulator.NOISE_SHORTCUT_DEFAULT,
                       SlotCore.batch_beams, Predictor.NUMPY_FORWARD_DEFAULT)
        radar.EchoSimulator.REFERENCE_DEFAULT = p == "reference"
        radar.EchoSimulator.NOISE_SHORTCUT_DEFAULT = p in _SHORTCUT_PATHS
        SlotCore.batch_beams = p == "batched"
        Predictor.NUMPY_FORWARD_DEFAULT = p in _NUMPY_PATHS
        return self

    def __exit__(self, *exc):
        from ccisac_bs import radar
        from ccisac_bs.models.robust import Predictor
        from ccisac_bs.slot_physics import SlotCore

        (radar.EchoSimulator.REFERENCE_DEFAULT, radar.EchoSimulator.NOISE_SHORTCUT_DEFAULT, SlotCore.batch_beams,
         Predictor.NUMPY_FORWARD_DEFAULT) = self._saved
        return False


def study_frames(flight: int, cache_dir: str):
    """The study's closed-loop input of one held-out ``flight`` (``paper.closed_loop_jobs``' frames): its camera
    table from ``cache_dir`` (``ccisac-paper``'s ``DIR/cache``; computed there on a miss), V2EDA on it, the truths."""
    from pathlib import Path

    from ccisac_bringup.study import paper
    from ccisac_bringup.study.simulate import add_vsi
    from ccisac_bs.models.weights import load_weights

    cfg = paper.load_config()
    key = paper.camera_cache_key(cfg["scene_seed"], cfg["frame_stride"])
    job = {"flight": flight, "frame_stride": cfg["frame_stride"], "scene_seed": cfg["scene_seed"],
           "base_snr_db": cfg["base_snr_db"], "cache_path": str(Path(cache_dir) / f"camera_{key}_f{flight:04d}.npz"),
           "echo_keys": [], "max_offset_s": 0.0, "seed": int(cfg["seed"]), "truths": True}
    r = paper.simulate_flight(job)
    add_vsi(r["table"], load_weights("v2eda")[0])
    return cfg, r


def study_main(args) -> int:
    """``--study``: the study's closed-loop jobs (``paper.closed_loop_job``: every method of one (case, level))
    on one held-out flight, CPU time per job and the dwells they ran."""

    from ccisac_bringup.study import paper

    cfg, r = study_frames(args.study_flight, args.study_cache)
    period = cfg["frame_stride"] / 30.0
    cases = [paper.parse_case(c, cfg["base_snr_db"]) for c in args.study_cases]
    jobs = paper.closed_loop_jobs(cases, args.study_levels, [r], r["table"], cfg, 0.5 / 30.0, period)
    methods = tuple(args.study_methods or paper.CLOSED_LOOP_METHODS)
    for job in jobs:
        job["methods"] = methods
    paths = selected_paths(args)
    rows = {p: [] for p in paths}
    results = {p: [] for p in paths}
    warm = dict(jobs[-1], frames={f: (fr[0][:10], fr[1][:10]) for f, fr in jobs[-1]["frames"].items()})
    for p in paths:  # warm-up: every method's models loaded and frozen, the caches filled
        with _StudyPath(p):
            paper.closed_loop_job(warm)
    for k, job in enumerate(jobs):
        for p in (paths if k % 2 == 0 else paths[::-1]):  # the order alternates from job to job
            with _StudyPath(p):
                t0 = time.process_time()
                results[p].append(paper.closed_loop_job(job))
                rows[p].append((job["case"], job["level"], time.process_time() - t0))
    n_slots = len(r["table"]) * len(methods)
    flight_s = n_slots * period
    print(f"study closed loop, flight {args.study_flight}: {len(jobs)} (case, level) jobs x {len(methods)} methods "
          f"({', '.join(methods)}) x {len(r['table'])} slots ({flight_s:.0f} s of flight per job); CPU s per job "
          f"and x real time per core")
    print(f"  {'job':<20}" + "".join(f"{p:>22}" for p in paths))
    for i, job in enumerate(jobs):
        cells = "".join(f"{rows[p][i][2]:12.2f} s {flight_s / rows[p][i][2]:6.1f}x" for p in paths)
        print(f"  {job['case'] + ' s' + str(job['level']):<20}{cells}")
    totals = {p: sum(x[2] for x in rows[p]) for p in paths}
    print("  total".ljust(22) + "".join(f"{totals[p]:12.1f} s {flight_s * len(jobs) / totals[p]:6.1f}x"
                                        for p in paths))
    for p in paths[1:]:
        same = json.dumps(results["vectorised"], sort_keys=True, default=str) == json.dumps(
            results[p], sort_keys=True, default=str)
        print(f"  closed-loop metrics, vectorised vs {p}: "
              + ("identical" if same else f"largest relative difference {max_metric_difference(results, p):.1e}"))
    return 0


def max_metric_difference(results: dict, other: str) -> float:
    """Largest relative difference of any number in the closed-loop metrics of ``vectorised`` and ``other``."""
    worst = 0.0

    def walk(a, b):
        nonlocal worst
        if isinstance(a, dict):
            for k in a:
                walk(a[k], b[k])
        elif isinstance(a, (list, tuple)):
            for x, y in zip(a, b):
                walk(x, y)
        elif isinstance(a, (int, float)) and a is not None and b is not None and not isinstance(a, bool):
            worst = max(worst, abs(a - b) / max(abs(a), abs(b), 1e-300))

    walk(results["vectorised"], results[other])
    return worst


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--flights", type=int, nargs="+", default=[2, 3], help="flights of the scenario (240 frames each)")
    ap.add_argument("--level", type=int, default=4)
    ap.add_argument("--method", default="mmfe")
    ap.add_argument("--snr-db", type=float, default=None, help="bs_node echo.snr_db (default: its YAML)")
    ap.add_argument("--latency-ms", type=float, default=0.0)
    ap.add_argument("--reps", type=int, default=3, help="BS-side runs per flight and path (the median is quoted)")
    ap.add_argument("--full", action="store_true",
                    help="also time the path with every dwell synthesised and the TorchScript predictor, interleaved")
    ap.add_argument("--torchscript", action="store_true",
                    help="also time the code as it runs with the TorchScript predictor, interleaved")
    ap.add_argument("--reference", action="store_true", help="also time the reference path, interleaved")
    ap.add_argument("--batch-beams", action="store_true", help="also time the slot core's beam batches, interleaved")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--study", action="store_true", help="time the study's closed-loop jobs of one flight instead")
    ap.add_argument("--study-flight", type=int, default=3, help="--study: held-out flight (default: the first)")
    ap.add_argument("--study-cache", default="runs/paper_new/cache", help="--study: ccisac-paper's cache directory")
    ap.add_argument("--study-cases", nargs="+", default=["snr0"])
    ap.add_argument("--study-levels", type=int, nargs="+", default=[2, 3, 4, 5, 6])
    ap.add_argument("--study-methods", nargs="+", default=None, help="--study: methods (default: the study's)")
    args = ap.parse_args(argv)
    if args.study:
        return study_main(args)

    import numpy as np
    import torch

    from ccisac_bringup.engine import closed_loop as engine
    from ccisac_bringup.engine.camera_part import CameraCache

    torch.set_num_threads(1)
    cache = CameraCache(engine.DEFAULT_CACHE_DIR)
    paths = selected_paths(args)
    per_path = {p: defaultdict(list) for p in paths}
    flight_s = v2eda_s = 0.0
    differing, max_angle = {p: 0 for p in paths[1:]}, {p: 0.0 for p in paths[1:]}
    noise_only = {p: [0, 0] for p in paths}
    for flight in args.flights:
        bs = {"codebook.level": args.level, "method": args.method, "latency_ms": args.latency_ms}
        if args.snr_db is not None:
            bs["echo.snr_db"] = args.snr_db
        params = engine.engine_parameters({"scene_node": {"start_frame": flight * 240, "duration_s": 8.0},
                                           "bs_node": bs})
        n = engine.run_length(params["scene_node"])
        frames = cache.frames(params["scene_node"], params["camera_node"], n)
        t0 = time.process_time()
        vsis = engine.frame_vsis(frames, params["v2eda_node"])
        v2eda_s += time.process_time() - t0
        flight_s += n / float(params["scene_node"]["fps"])
        records = {}
        for p in paths:  # warm-up: models frozen, caches filled; its noise-only dwells counted
            records[p], k = counted_run(params, frames, vsis, p)
            noise_only[p][0] += k
            noise_only[p][1] += sum(r.beam.beams_scanned for r in records[p])
        for p in paths[1:]:
            d, a = compare_records(records["vectorised"], records[p])
            differing[p] += d
            max_angle[p] = max(max_angle[p], a)
        for _ in range(args.reps):
            for p in paths:
                clock = StageClock()
                recs, total = run_bs(params, frames, vsis, clock, p)
                d = per_path[p]
                d["total"].append(total)
                d["dwell"].append(clock.seconds["dwell"])
                d["predictor"].append(clock.seconds["predictor"])
                d["dwells"].append(sum(r.beam.beams_scanned for r in recs))
    out = {"flights": args.flights, "level": args.level, "method": args.method, "flight_s": flight_s,
           "v2eda_x": flight_s / v2eda_s, "paths": {}}
    if len(paths) > 1:
        out["differing_decisions"] = differing
        out["max_angle_difference_rad"] = max_angle
    n_fl = len(args.flights)
    for p in paths:
        d = per_path[p]
        # per flight, median over reps; then summed over flights
        med = {k: float(np.sum(np.median(np.reshape(d[k], (n_fl, args.reps)), axis=1))) for k in d}
        rest = med["total"] - med["dwell"] - med["predictor"]
        x = lambda s: flight_s / s if s > 0 else float("inf")  # noqa: E731
        out["paths"][p] = {"bs_x": x(med["total"]), "dwell_x": x(med["dwell"]), "predictor_x": x(med["predictor"]),
                           "rest_x": x(rest), "engine_x": x(med["total"] + v2eda_s),
                           "cpu_s": {"bs": med["total"], "dwell": med["dwell"], "predictor": med["predictor"],
                                     "rest": rest, "v2eda": v2eda_s},
                           "dwells_per_slot": med["dwells"] / (flight_s * 30.0),
                           "noise_only_dwells": noise_only[p][0], "dwells": noise_only[p][1]}
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"engine speed, flights {args.flights} ({flight_s:.0f} s of flight), s = {args.level}, {args.method}, "
          f"x real time per core (CPU time, one thread):")
    print(f"  {'path':<11} {'BS side':>8} {'dwell':>8} {'predictor':>10} {'rest':>8} {'V2EDA+BS':>9}  beams/slot"
          f"  noise-only dwells")
    for p, r in out["paths"].items():
        print(f"  {p:<11} {r['bs_x']:8.1f} {r['dwell_x']:8.1f} {r['predictor_x']:10.1f} {r['rest_x']:8.1f} "
              f"{r['engine_x']:9.1f}  {r['dwells_per_slot']:10.2f}  {r['noise_only_dwells']} of {r['dwells']} "
              f"({100.0 * r['noise_only_dwells'] / max(r['dwells'], 1):.0f} %)")
    print(f"  V2EDA alone (batch 1, once per flight): {out['v2eda_x']:.1f}x")
    for p in paths[1:]:
        print(f"  vectorised vs {p}: {differing[p]} slots whose decisions differ (beam, phase, hit, stage, MSI and "
              f"ESI validity and method); largest ESI/MSI angle difference {max_angle[p]:.1e} rad")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
