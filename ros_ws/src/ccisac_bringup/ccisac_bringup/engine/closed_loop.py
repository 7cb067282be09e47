"""The offline closed-loop engine: the cores of the lockstep graph, in its order, without DDS (docs/graph.md,
"The offline engine").

Per frame k of the run (frames ``start_frame`` .. ``start_frame + duration_s * fps - 1`` of scene_node's
scenario), as the lockstep graph runs them (scene_node advances to frame k+1 only once bs_node's decision of
frame k is out, so every frame reaches every node and gets its VSI before its slot):

1. scene + camera (:mod:`.camera_part`, cached per run segment): the truth at the lockstep capture time
   ``ccisac_msgs_py.timing.lockstep_stamp_ns(k, fps)`` (``LOCKSTEP_T0_NS`` + k / fps), as the nodes decode it;
   camera_node's ``FramePipeline`` (render, faults, detect-then-track, crop);
2. V2EDA (``ccisac_bs.vsi.VsiEstimator``: v2eda_node's frozen batch-1 model and validity rules): the VSI of
   every frame, valid or not;
3. the BS: bs_node's slot scheduler (``ccisac_bs.slots.SlotScheduler``: the truth, then the VSI, on a clock
   that stands at the frame's stamp) and its slot core (``ccisac_bs.slot_physics.SlotCore``) with a fixed
   ``latency_ms``; the BS generator seeded with bs_node's ``seed``.

Parameters: each node's YAML defaults (scene_node, camera_node, v2eda_node, bs_node) plus overrides
(``{node: {key: value}}``); ccisac-launch's flags set the same keys (``launcher.graph.FLAG_PARAMS``: ``--seed``
is scene_node's and camera_node's seed, bs_node's ``seed`` stays its own). The output is one
:class:`.records.SlotRecord` per frame, in frame order: ``SlotRecord.frame_index`` is ``UAVTruth.frame_index``
(as ``ccisac-eval`` builds them from a recording), ``truth`` the full truth (both truth topics).

CLI ``ccisac-closed-loop``: one run (flight, duration, seeds, level, method, latency) -> the records as JSON
(:mod:`.record_io`), a summary and its speed; ``--sweep-latency``: hit rate and tracking overhead against the
latency per level (:mod:`.latency_sweep`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from ccisac_msgs_py import cli
from ccisac_msgs_py.config import package_parameters
from ccisac_msgs_py.timing import FakeClock

from .camera_part import CameraCache, CameraFrame, compute_camera_frames
from .records import SlotRecord

#: The nodes whose cores the engine runs, with their packages (their YAML defaults).
NODES = {"scene_node": "ccisac_camera", "camera_node": "ccisac_camera", "v2eda_node": "ccisac_bs",
         "bs_node": "ccisac_bs"}
#: Default directory of the camera cache (runs/ is not tracked).
DEFAULT_CACHE_DIR = Path("runs/cache/closed_loop")
#: The models of this process, loaded once per what builds them (V2EDA and the tracking predictor keep no state
#: between calls, so runs share them; weights files are read when first asked for).
_MODELS: dict = {}


def vsi_estimator(v2eda_params: Mapping):
    """v2eda_node's ``VsiEstimator`` (``model``, ``weights_dir``), loaded once per process."""
    from ccisac_bs.vsi import VsiEstimator

    key = ("v2eda", v2eda_params["model"], v2eda_params["weights_dir"] or None)
    if key not in _MODELS:
        _MODELS[key] = VsiEstimator.from_weights(key[1], key[2])
    return _MODELS[key]


def predictor(bs_params: Mapping):
    """bs_node's tracking predictor (``slot_physics.load_predictor``), loaded once per process."""
    from ccisac_bs.slot_physics import load_predictor

    key = ("predictor", bs_params["method"], bs_params["weights_dir"] or None, float(bs_params["min_vision_score"]))
    if key not in _MODELS:
        _MODELS[key] = load_predictor(bs_params)
    return _MODELS[key]


def frame_vsis(frames: list[CameraFrame], v2eda_params: Mapping) -> list:
    """The VSI of every frame (v2eda_node's core; it depends on the camera part alone, so runs over the same
    frames, e.g. a sweep's, may compute it once)."""
    est = vsi_estimator(v2eda_params)
    return [est.vsi(f.detection, f.crop) for f in frames]


def engine_parameters(overrides: Mapping[str, Mapping] | None = None) -> dict[str, dict]:
    """``{node: parameters}``: each node's YAML defaults with ``overrides`` on top (an unknown node or key is a
    ``ValueError``: a typo must not run the defaults)."""
    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - set(NODES))
    if unknown:
        raise ValueError(f"overrides: unknown nodes {unknown}; the engine runs {sorted(NODES)}")
    out = {}
    for node, package in NODES.items():
        defaults = package_parameters(package, node)
        extra = dict(overrides.get(node) or {})
        bad = sorted(set(extra) - set(defaults))
        if bad:
            raise ValueError(f"overrides of {node}: unknown parameters {bad}")
        out[node] = {**defaults, **extra}
    return out


def run_length(scene_params: Mapping) -> int:
    """Frames of the run: ``duration_s * fps`` (rounded), at least one."""
    n = int(round(float(scene_params["duration_s"]) * float(scene_params["fps"])))
    if n < 1:
        raise ValueError(f"scene_node duration_s: the engine needs a duration of at least one frame, got "
                         f"{scene_params['duration_s']!r} s at {scene_params['fps']} fps")
    return n


@dataclass
class EngineStats:
    """Where a run's time went [s] (wall, per core) and what it counted."""

    frames: int = 0
    fps: float = 30.0
    camera_s: float = 0.0  # the camera part (a cache hit: loading it)
    v2eda_s: float = 0.0
    bs_s: float = 0.0  # slot scheduler + slot core (tracker, dwells, predictor)
    setup_s: float = 0.0  # models and weights
    wall_s: float = 0.0
    camera_cached: bool = False
    counters: Counter = field(default_factory=Counter)

    @property
    def flight_s(self) -> float:
        return self.frames / self.fps

    def realtime(self, seconds: float) -> float:
        """x real time of ``seconds`` of work for the run's flight time."""
        return self.flight_s / seconds if seconds > 0 else float("inf")

    def as_dict(self) -> dict:
        return {"frames": self.frames, "fps": self.fps, "flight_s": self.flight_s, "wall_s": self.wall_s,
                "setup_s": self.setup_s, "camera_s": self.camera_s, "v2eda_s": self.v2eda_s, "bs_s": self.bs_s,
                "camera_cached": self.camera_cached,
                "x_realtime": {"run": self.realtime(self.wall_s - self.setup_s), "camera": self.realtime(self.camera_s),
                               "v2eda": self.realtime(self.v2eda_s), "bs": self.realtime(self.bs_s),
                               "v2eda+bs": self.realtime(self.v2eda_s + self.bs_s)},
                "counters": dict(sorted(self.counters.items()))}


class ClosedLoop:
    """The V2EDA + BS side of one run (built from the engine's parameters); :meth:`run` drives it over frames."""

    def __init__(self, params: Mapping[str, Mapping], counters: Counter | None = None):
        from ccisac_bs.slot_physics import SlotCore, bs_from_parameters
        from ccisac_bs.slots import SlotConfig, SlotScheduler

        v2, bp = params["v2eda_node"], params["bs_node"]
        self.counters = Counter() if counters is None else counters
        self.vsi = vsi_estimator(v2)
        self.bs = bs_from_parameters(bp, predictor(bp))
        if self.bs.config.measured:
            raise ValueError("bs_node latency_ms: the offline engine needs a fixed latency (>= 0 ms), got -1 "
                             "(measured, wall mode)")
        self.core = SlotCore(self.bs, None, self.counters)
        self.clock = FakeClock()
        config = SlotConfig(float(bp["vsi_wait_s"]), float(bp["late_vsi_max_age_s"]), int(bp["truth_buffer"]))
        self.scheduler = SlotScheduler(config, self.clock, self._slot, lambda: self.bs.tracker.phase, self.counters)
        self.records: list[SlotRecord] = []
        self._frames: dict[int, CameraFrame] = {}

    def _slot(self, slot) -> None:
        run = self.core.run(slot)
        out = run.outcome
        frame = self._frames.pop(slot.stamp_ns)
        self.records.append(SlotRecord(slot.stamp_ns, frame.truth.frame_index, frame.truth, slot.vsi, out.esi,
                                       out.msi, out.beam, out.resources))
        if run.echo_lost:
            self.counters["echo_lost"] += 1

    def run(self, frames: list[CameraFrame], stats: EngineStats | None = None, vsis: list | None = None
            ) -> list[SlotRecord]:
        """Every frame in order: its truth to the scheduler, then its VSI (the slot runs); the records.
        ``vsis``: the frames' VSIs already computed (:func:`frame_vsis`), else computed here."""
        if vsis is not None and len(vsis) != len(frames):
            raise ValueError(f"vsis: expected {len(frames)}, got {len(vsis)}")
        t_v2eda = t_bs = 0.0
        for i, frame in enumerate(frames):
            stamp = frame.truth.stamp_ns
            t0 = time.perf_counter()
            self.clock.set(stamp)
            self._frames[stamp] = frame
            self.scheduler.add_truth(frame.bs_truth)
            t1 = time.perf_counter()
            vsi = self.vsi.vsi(frame.detection, frame.crop) if vsis is None else vsis[i]
            t2 = time.perf_counter()
            self.scheduler.add_vsi(vsi)
            t3 = time.perf_counter()
            t_v2eda += t2 - t1
            t_bs += (t1 - t0) + (t3 - t2)
        if stats is not None:
            stats.v2eda_s += t_v2eda
            stats.bs_s += t_bs
        return self.records


def run_closed_loop(overrides: Mapping[str, Mapping] | None = None, *, cache: CameraCache | str | Path | None = None,
                    stats: EngineStats | None = None, camera_frames: list[CameraFrame] | None = None,
                    vsis: list | None = None) -> list[SlotRecord]:
    """One closed-loop run (module docstring): the records of its frames, in frame order.

    ``cache``: a :class:`.camera_part.CameraCache` or its directory (None: the camera part is computed);
    ``camera_frames``: the camera part given (e.g. by a sweep that ran it once) and ``vsis`` their VSIs
    (:func:`frame_vsis` of the same V2EDA parameters); ``stats``: filled in."""
    import torch

    t_start = time.perf_counter()
    torch.set_num_threads(1)  # v2eda_node's and camera_node's threads: bitwise the same arithmetic
    params = engine_parameters(overrides)
    scene_p, camera_p = params["scene_node"], params["camera_node"]
    n = run_length(scene_p)
    stats = stats if stats is not None else EngineStats()
    stats.frames, stats.fps = n, float(scene_p["fps"])
    t0 = time.perf_counter()
    loop = ClosedLoop(params, stats.counters)
    stats.setup_s += time.perf_counter() - t0
    t0 = time.perf_counter()
    if camera_frames is None:
        if cache is not None and not isinstance(cache, CameraCache):
            cache = CameraCache(cache)
        if cache is not None:
            hits = cache.hits
            camera_frames = cache.frames(scene_p, camera_p, n, stats.counters)
            stats.camera_cached = cache.hits > hits
        else:
            camera_frames = compute_camera_frames(scene_p, camera_p, n, stats.counters)
    elif len(camera_frames) != n:
        raise ValueError(f"camera_frames: expected {n} frames, got {len(camera_frames)}")
    stats.camera_s += time.perf_counter() - t0
    records = loop.run(camera_frames, stats, vsis)
    stats.wall_s += time.perf_counter() - t_start
    return records


# ---- CLI --------------------------------------------------------------------------------------
def flight_overrides(args) -> dict[str, dict]:
    """The overrides of the CLI's flags: ccisac-launch's flags (``FLAG_PARAMS``), ``--flight``, ``--latency-ms``,
    ``--bs-seed`` and every ``--set NODE.KEY=VALUE`` (the value read as YAML)."""
    from ..launcher.graph import FLAG_PARAMS

    out: dict[str, dict] = {node: {} for node in NODES}
    for node, _key, value in (s for s in (_parse_set(a) for a in args.set or ())):
        out[node][_key] = value
    for flag in ("seed", "fps", "duration", "snr_db", "level", "method"):
        value = getattr(args, flag, None)
        if value is not None:
            for node, key in FLAG_PARAMS[flag]:
                out.setdefault(node, {})[key] = value
    if args.flight is not None:
        fpf = int(out["scene_node"].get("frames_per_flight",
                                        package_parameters("ccisac_camera", "scene_node")["frames_per_flight"]))
        out["scene_node"]["start_frame"] = int(args.flight) * fpf
        if args.duration is None:
            fps = float(out["scene_node"].get("fps", package_parameters("ccisac_camera", "scene_node")["fps"]))
            out["scene_node"]["duration_s"] = fpf / fps
    if args.latency_ms is not None:
        out["bs_node"]["latency_ms"] = float(args.latency_ms)
    if args.bs_seed is not None:
        out["bs_node"]["seed"] = int(args.bs_seed)
    return {k: v for k, v in out.items() if v}


def _parse_set(text: str) -> tuple[str, str, object]:
    node_key, sep, value = text.partition("=")
    node, dot, key = node_key.partition(".")
    if not sep or not dot or not key:
        raise argparse.ArgumentTypeError(f"--set: expected NODE.KEY=VALUE, got {text!r}")
    if node not in NODES:
        raise argparse.ArgumentTypeError(f"--set {text}: expected NODE one of {sorted(NODES)}")
    return node, key, yaml.safe_load(value)


def summarise(records: list[SlotRecord], stats: EngineStats) -> dict:
    """Counts, phase shares, hits and beams of a run, and its speed."""
    from ccisac_msgs_py.types import Phase

    n = len(records)
    phases = Counter(r.beam.phase.name.lower() for r in records)
    track = [r for r in records if r.beam.phase is Phase.TRACK]
    scanned = [r for r in records if r.beam.beams_scanned > 0]
    return {
        "slots": n,
        "phase_fraction": {p.name.lower(): phases.get(p.name.lower(), 0) / max(n, 1) for p in Phase},
        "hit_fraction": sum(r.beam.hit for r in records) / max(n, 1),
        "hit_rate_scanned": sum(r.beam.hit for r in scanned) / max(len(scanned), 1),
        "track_hit_rate": sum(r.beam.hit for r in track) / len(track) if track else None,
        "beams_per_slot": sum(r.beam.beams_scanned for r in records) / max(n, 1),
        "track_beams": sum(r.beam.beams_scanned for r in track) / len(track) if track else None,
        "vsi_valid_fraction": sum(bool(r.vsi is not None and r.vsi.valid) for r in records) / max(n, 1),
        "esi_valid_fraction": sum(r.esi.valid for r in records) / max(n, 1),
        "speed": stats.as_dict(),
    }


def _print_summary(s: dict, out=sys.stdout) -> None:
    sp = s["speed"]
    x = sp["x_realtime"]
    pf = s["phase_fraction"]
    fmt = lambda v, d=2: "-" if v is None else f"{v:.{d}f}"  # noqa: E731
    print(f"  slots            {s['slots']} ({sp['flight_s']:.1f} s of flight at {sp['fps']:g} fps)", file=out)
    print(f"  phase fraction   idle {pf['idle']:.0%}  search {pf['search']:.0%}  track {pf['track']:.0%}  "
          f"lost {pf['lost']:.0%}", file=out)
    print(f"  hits             {s['hit_fraction']:.1%} of slots, {fmt(s['track_hit_rate'], 3)} of track slots",
          file=out)
    print(f"  beams per slot   {s['beams_per_slot']:.2f} (track {fmt(s['track_beams'])})   VSI valid "
          f"{s['vsi_valid_fraction']:.0%}  ESI valid {s['esi_valid_fraction']:.0%}", file=out)
    cam = "cached" if sp["camera_cached"] else "computed"
    print(f"  speed            {x['run']:.1f}x real time (camera {cam} {sp['camera_s']:.2f} s; v2eda "
          f"{x['v2eda']:.0f}x, bs {x['bs']:.1f}x, v2eda+bs {x['v2eda+bs']:.1f}x; setup {sp['setup_s']:.2f} s)",
          file=out)


def build_parser() -> argparse.ArgumentParser:
    ap = cli.ArgumentParser(prog="ccisac-closed-loop", description=__doc__.split("\n\n")[0])
    ap.add_argument("--flight", type=int, default=None, help="run this flight of the scenario (start_frame = "
                    "flight x frames_per_flight; duration one flight unless --duration)")
    ap.add_argument("--duration", type=cli.number(0.0, lo_open=True), default=None,
                    help="seconds of flight (scene_node duration_s)")
    ap.add_argument("--seed", type=int, default=None,
                    help="scenario seed (scene_node and camera_node, as ccisac-launch)")
    ap.add_argument("--bs-seed", type=int, default=None, help="bs_node's seed (echo noise, BS faults)")
    ap.add_argument("--fps", type=cli.number(0.0, lo_open=True), default=None)
    ap.add_argument("--snr-db", dest="snr_db", type=float, default=None)
    ap.add_argument("--level", type=int, default=None, help="codebook level s (2..6)")
    ap.add_argument("--method", default=None, help="tracking predictor (bs_node method)")
    ap.add_argument("--latency-ms", type=float, default=0.0, help="bs_node latency_ms (>= 0; default 0)")
    ap.add_argument("--set", action="append", metavar="NODE.KEY=VALUE", help="any node parameter (repeatable)")
    ap.add_argument("--out", type=Path, default=None, help="write the records here (.json)")
    ap.add_argument("--cache", type=Path, default=DEFAULT_CACHE_DIR, help="camera cache directory")
    ap.add_argument("--no-cache", action="store_true", help="compute the camera part, do not cache it")
    ap.add_argument("--profile", type=Path, default=None, help="cProfile the run into this file (.prof) and "
                    "print the top functions")
    ap.add_argument("--sweep-latency", action="store_true", help="hit rate and tracking overhead vs latency_ms "
                    "per level on held-out flights (engine/latency_sweep.py; --sweep-* options)")
    ap.add_argument("--sweep-out", type=Path, default=Path("runs/latency_sweep"), help="sweep: output directory")
    ap.add_argument("--sweep-flights", type=int, nargs="+", default=None,
                    help="sweep: flights (default: the first --sweep-n held-out flights of the study)")
    ap.add_argument("--sweep-n", type=int, default=4, help="sweep: held-out flights to use")
    ap.add_argument("--sweep-latencies", type=float, nargs="+", default=None)
    ap.add_argument("--sweep-levels", type=int, nargs="+", default=None)
    return ap


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    cache = None if args.no_cache else CameraCache(args.cache)
    if args.sweep_latency:
        from .latency_sweep import DEFAULT_LATENCIES_MS, DEFAULT_LEVELS, DEFAULT_METHODS, sweep_main

        return sweep_main(args.sweep_out, flights=args.sweep_flights, n_flights=args.sweep_n,
                          latencies_ms=tuple(args.sweep_latencies or DEFAULT_LATENCIES_MS),
                          levels=tuple(args.sweep_levels or DEFAULT_LEVELS),
                          methods=(args.method,) if args.method else DEFAULT_METHODS,
                          cache=cache or CameraCache(DEFAULT_CACHE_DIR), argv=sys.argv[1:] if argv is None else argv)
    try:
        overrides = flight_overrides(args)
    except argparse.ArgumentTypeError as exc:  # a bad --set
        parser.error(str(exc))
    stats = EngineStats()
    try:
        if args.profile is not None:
            import cProfile
            import pstats

            prof = cProfile.Profile()
            records = prof.runcall(run_closed_loop, overrides, cache=cache, stats=stats)
            prof.dump_stats(str(args.profile))
            pstats.Stats(prof).sort_stats("cumulative").print_stats(25)
        else:
            records = run_closed_loop(overrides, cache=cache, stats=stats)
    except ValueError as exc:
        print(f"ccisac-closed-loop: {exc}", file=sys.stderr)
        return 2
    summary = summarise(records, stats)
    _print_summary(summary)
    if args.out is not None:
        from .record_io import write_records

        args.out.parent.mkdir(parents=True, exist_ok=True)
        meta = {"overrides": overrides, "summary": summary}
        write_records(args.out, records, json.loads(json.dumps(meta, default=str)))
        print(f"  records          {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
