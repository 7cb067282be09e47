#!/usr/bin/env python3
"""`make bench`: per-stage costs and end-to-end runs of the graph, printed beside their budgets.

Writes ``bench/results.json``:

* ``stage_ms`` -> stage -> {median, p99} [ms], batch 1, one thread, after warm-up:
  scene_truth (scene_node's per-frame truth: UAV sprite + visible box), render, detect (the full
  two-stage detection), detect_tracked (camera_node's tracked frame: stage 2 alone at the held centre), crop,
  jpeg_publish (camera_node's compressed full frame), v2eda, dwell (echo synthesis +
  range-Doppler + CFAR + angle gate + MUSIC of an on-target beam), dwell_synth_cfar (synthesis +
  range-Doppler + CFAR alone: the "one dwell" target of docs/perf.md section 3), dwell_miss (an off-target
  beam), music, mmfe, echo_only, kf, slot_track (tracking slot, predicted beam right), slot_search_s6 (a full
  diffusive search of 25 beams + hierarchical fallback at s = 6, UAV not found), mcap_write.
  OpenCV runs on one thread, as in camera_node and scene_node (docs/perf.md);
* ``e2e`` -> fps30 / fps60 -> {p50_ms, p99_ms, max_ms, dropped_frames, camera_dropped,
  peak_rss_mb_total, cpu_s per node, cpu_ms_per_frame, cpu_ms_per_frame_total} from a run of the whole graph as
  processes; ``cpu_ms_per_frame`` [ms] is each process's CPU time (``summary.json`` ``node_resources`` cpu_s,
  from /proc: user + system, every thread) per frame of the flight (``frames``), keyed like ``node_resources``:
  by node for a process of one node, by host for a process of several (``--layout hosts``, its ``nodes`` listed
  in ``layout``): CPU is measured per process, the nodes of one process share its executor thread;
* ``e2e_realtime`` -> fps30 / fps60 -> the same, of the real-time profile (:data:`REALTIME_ARGS`: ccisac_bringup's
  config/realtime.yaml, ``--layout hosts --executor events``; docs/perf.md section 8), run after the defaults;
* ``e2e[_realtime]`` -> ``startup`` -> {frames, cpu_s_total}: a 1-s run of the same graph (start-up: imports, model
  loading, discovery, plus its few frames), and per fps ``cpu_ms_per_frame_total_steady``: the run's CPU less that
  start-up, per frame beyond the start-up run's (a long run's cost per frame; ``cpu_ms_per_frame_total`` keeps the
  start-up in, over the run's frames);
* ``cpu_ms_per_frame`` -> node -> [ms]: the fps30 run's, at the top level (the figure of docs/perf.md);
* ``machine``: cores and CPU model.

Timings on a shared machine are noisy: each stage is measured over many calls and the
median quoted; compare figures only within one run of this script.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
#: Budgets [ms] (docs/perf.md section 3: the paper's Table 1 halved for the models; a dwell and MUSIC <= 1 ms;
#: a slot inside one frame period at 30 fps).
BUDGET_MS = {
    "scene_truth": None, "render": None, "detect": None, "detect_tracked": None, "crop": None, "jpeg_publish": None,
    "v2eda": 0.45,
    "dwell": 1.0, "dwell_synth_cfar": 1.0, "dwell_miss": 1.0, "music": 1.0, "mmfe": 0.35, "echo_only": None,
    "kf": None, "slot_track": None, "slot_search_s6": 1000.0 / 30.0, "mcap_write": None,
}
#: Frames of the bench scenario (seed 9000) searched for in-view frames to time the camera stages on.
BENCH_FRAMES_SEARCHED = 2400
#: OpenCV threads of the camera-side stages: what camera_node and scene_node set (CV2_THREADS there).
CV2_THREADS = 1


def timeit(fn, n: int, warmup: int = 5) -> dict:
    for _ in range(warmup):
        fn()
    t = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    t = np.array(t) * 1e3
    return {"median": float(np.median(t)), "p99": float(np.percentile(t, 99)), "calls": n}


def stage_timings(n: int) -> dict:
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(CV2_THREADS)
    from ccisac_bs.codebook import Beam
    from ccisac_bs.echo import EchoTarget
    from ccisac_bs.models.robust import Predictor, Window
    from ccisac_bs.models.weights import load_weights
    from ccisac_bs.physics_config import load_physics_config, replace
    from ccisac_bs.radar import EchoSimulator
    from ccisac_bs.scanning import scan_around_angles
    from ccisac_camera.crops import make_crop
    from ccisac_camera.detector.infer import Detector
    from ccisac_camera.render import Renderer
    from ccisac_camera.scene import Scene, SceneConfig
    from ccisac_msgs_py import convert, mcap_io, topics
    from ccisac_msgs_py.types import ESI, VSI, Method

    out = {}
    scene = Scene(SceneConfig.from_yaml(seed=9000))
    renderer = Renderer(scene)
    # 60 frames with the UAV in view (the first ones of the scenario; frames without it cost less to detect)
    truths = [t for t in (scene.truth(k) for k in range(BENCH_FRAMES_SEARCHED)) if t.in_view][:60]
    if len(truths) < 10:
        raise RuntimeError(f"scenario seed 9000: fewer than 10 in-view frames in the first {BENCH_FRAMES_SEARCHED}")
    # scene_node's truth: a scene of its own, no renderer attached (a renderer makes the scene draw the sprite's
    # colour too, for the render to reuse: Scene.share_sprites)
    truth_scene = Scene(SceneConfig.from_yaml(seed=9000))
    setup = truth_scene.flight_setup(truths[0].flight_id)
    h = iter(range(10**9))
    out["scene_truth"] = timeit(lambda: truth_scene._truth_of(setup, next(h) % setup.n_frames), n)  # uncached
    renderer.render(truths[0])
    i = iter(range(10**9))
    out["render"] = timeit(lambda: renderer.render(truths[next(i) % len(truths)]), n)
    frames_ = [renderer.render(t) for t in truths[:10]]
    from ccisac_msgs_py.node_runtime import node_defaults

    jpeg_quality = int(node_defaults("ccisac_camera", "camera_node")["jpeg_quality"])  # what camera_node publishes
    m = iter(range(10**9))
    out["jpeg_publish"] = timeit(lambda: cv2.imencode(".jpg", cv2.cvtColor(frames_[next(m) % 10], cv2.COLOR_RGB2BGR),
                                                      [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])[1].tobytes(), n)
    det = Detector(num_threads=1)
    j = iter(range(10**9))
    out["detect"] = timeit(lambda: det.detect(frames_[next(j) % 10], 0), n)
    # camera_node's tracked frames: stage 2 alone at the centre of the previous detection (TrackedDetector)
    held = [(f, d) for f, d in ((f, det.detect(f, 0)[0]) for f in frames_) if d.detected]
    W, H = frames_[0].shape[1], frames_[0].shape[0]
    q = iter(range(10**9))

    def tracked():
        f, d = held[next(q) % len(held)]
        return det.model.detect_at(f, d.x_c * W, d.y_c * H, refine_passes=1)

    out["detect_tracked"] = timeit(tracked, n)
    d0 = held[0][1]
    out["crop"] = timeit(lambda: make_crop(frames_[0], d0), n)
    from ccisac_bs.models.inference import FrozenV2EDA

    v2eda_model, _ = load_weights("v2eda")
    v2eda = FrozenV2EDA(v2eda_model.eval(), "v2eda")  # what v2eda_node runs
    crop = make_crop(frames_[0], d0)
    box = np.array([d0.box_xywh])
    out["v2eda"] = timeit(lambda: v2eda.predict_angles(box, crop.image[None]), n)

    cfg = load_physics_config()
    sim = EchoSimulator(cfg)
    rng = np.random.default_rng(0)
    theta, phi = math.radians(130.0), math.radians(40.0)
    target = EchoTarget.from_angles(theta, phi, 150.0, 3.0)
    beam = Beam.from_angles(theta, phi, cfg.codebook.level)
    out["dwell"] = timeit(lambda: sim.dwell(target, beam, rng), n)
    from ccisac_bs.radar import cfar_detect

    out["dwell_synth_cfar"] = timeit(lambda: cfar_detect(sim.rd_data(target, beam, rng), cfg), n)
    far = Beam(beam.level, 1, 1)
    out["dwell_miss"] = timeit(lambda: sim.dwell(target, far, rng), n)
    rd = sim.rd_data(target, beam, rng)
    peak = cfar_detect(rd, cfg)
    snaps = rd.snapshots(peak.k)
    out["music"] = timeit(lambda: sim.music.estimate(snaps, init_psi=beam.center_psi), n)

    vh = [VSI(k, True, theta, phi, 0.9) for k in range(6)]
    eh = [ESI(k, True, theta, phi, 3.0, 150.0, 20.0) for k in range(6)]
    now = VSI(6, True, theta, phi, 0.9)
    for name, method in (("mmfe", Method.MMFE), ("echo_only", Method.ECHO_ONLY), ("kf", Method.KF)):
        pred = Predictor.from_weights(method)
        w = Window.from_messages(vh, eh, now)
        out[name] = timeit(lambda pred=pred, w=w: pred.predict(w), n)
    out["slot_track"] = timeit(
        lambda: scan_around_angles(theta, phi, cfg.codebook.level, lambda b: sim.dwell(target, b, rng)), max(10, n // 5)
    )
    cfg6 = replace(cfg, codebook={"level": 6})
    sim6 = EchoSimulator(cfg6)
    gone = EchoTarget.from_angles(math.radians(95.0), math.radians(85.0), 150.0, 0.0)  # nowhere near the VSI's beam
    out["slot_search_s6"] = timeit(
        lambda: scan_around_angles(theta, phi, 6, lambda b: sim6.dwell(gone, b, rng)), max(5, n // 20), warmup=1
    )
    with tempfile.TemporaryDirectory() as tmp, mcap_io.McapWriter(Path(tmp) / "b.mcap") as wr:
        msg = convert.vsi_to_msg(now)
        k = iter(range(10**9))
        out["mcap_write"] = timeit(lambda: wr.write(topics.VSI, msg, next(k)), n * 10)
    return out


def e2e(fps: float, seconds: float, out_dir: Path, extra_args: tuple[str, ...] = (), name: str | None = None,
        timeout_s: float | None = None) -> dict:
    """One run of the whole graph as processes (``ccisac-launch``; ``extra_args`` passed on), bounded by
    ``timeout_s`` [s] of host time (None: the flight plus 120 s; a lockstep flight may take longer than its own
    length on a loaded host)."""
    run = out_dir / (name or f"fps{int(fps)}")
    cmd = [sys.executable, "-m", "ccisac_bringup.launcher", "--duration", str(seconds), "--fps", str(fps),
           "--out", str(run), *extra_args]
    subprocess.run(cmd, check=False, capture_output=True, timeout=seconds + 120 if timeout_s is None else timeout_s)
    s = json.loads((run / "summary.json").read_text())
    from ccisac_msgs_py import mcap_io, topics

    camera: dict[str, float] = {}
    for rec in mcap_io.read_messages(run / "graph.mcap", [topics.DIAGNOSTICS_TOPIC.name]):
        for st in rec.deserialize().status:
            if st.name.endswith("camera_node"):
                camera.update({kv.key: kv.value for kv in st.values})  # the last report holds the totals
    camera_dropped = int(float(camera.get("dropped_frames", 0)))
    res = s.get("node_resources", {})
    per_frame = cpu_ms_per_frame(res, s["frames"])
    return {
        "p50_ms": s["latency_ms"]["p50"], "p99_ms": s["latency_ms"]["p99"], "max_ms": s["latency_ms"]["max"],
        "frames": s["frames"], "dropped_frames": s["dropped_frames"], "camera_dropped": camera_dropped,
        "detections": s["detections"], "peak_rss_mb_total": round(sum(r["peak_rss_mb"] for r in res.values()), 1),
        "nodes": res, "exit_codes": s["node_exit_codes"], "layout": s.get("layout"),
        "cpu_ms_per_frame": per_frame,
        "cpu_ms_per_frame_total": None if not per_frame else round(sum(per_frame.values()), 2),
        "camera": {k: v for k, v in camera.items() if k.startswith(("detect_", "latency_ms.", "published"))},
    }


#: ccisac-launch flags of the real-time profile (docs/perf.md section 8): the detection policy and the process
#: layout that are not the defaults (the offline figures are runs of the synchronous detector).
REALTIME_ARGS = ("--config", str(HERE.parent / "ros_ws" / "src" / "ccisac_bringup" / "config" / "realtime.yaml"),
                 "--layout", "hosts", "--executor", "events")


#: Length [s] of the run whose CPU is taken as the graph's start-up (``e2e.startup``).
STARTUP_RUN_S = 1.0


def cpu_s_total(run: dict) -> float | None:
    """CPU [s] of every process of an :func:`e2e` run (``nodes``: summary.json's node_resources); None without any."""
    cpu = [float(v["cpu_s"]) for v in run.get("nodes", {}).values() if v.get("cpu_s") is not None]
    return sum(cpu) if cpu else None


def steady_cpu_ms_per_frame(run: dict, startup: dict) -> float | None:
    """CPU [ms] per frame of the whole graph beyond its start-up: (the run's CPU s - the start-up run's) / (its
    frames - the start-up run's); None when either lacks CPU or the run is not longer."""
    total, frames = cpu_s_total(run), run.get("frames", 0) - startup.get("frames", 0)
    if total is None or frames <= 0 or startup.get("cpu_s_total") is None:
        return None
    return round(1e3 * (total - startup["cpu_s_total"]) / frames, 2)


def cpu_ms_per_frame(resources: dict[str, dict], frames: int) -> dict[str, float]:
    """CPU [ms] per frame of each process of ``summary.json``'s ``node_resources`` (cpu_s over ``frames``); {} when
    the run had no frames or no resources (a failed run)."""
    if not frames:
        return {}
    return {n: round(1e3 * float(r["cpu_s"]) / frames, 2) for n, r in resources.items() if r.get("cpu_s") is not None}


def offline(workers: int = 1, cases: tuple[str, ...] = ()) -> dict:
    """``ccisac-paper --quick`` into a fresh directory (no camera cache): simulated flight seconds per
    core-second of its simulation + evaluation (``x_realtime``), and of the whole run (``x_realtime_total``:
    figures, Table 1 timing and Fig. 4 included)."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "ccisac_bringup.study.paper", "--quick", "--quiet", "--workers", str(workers),
               "--out", tmp, *(["--cases", *cases] if cases else [])]
        subprocess.run(cmd, check=True, capture_output=True, timeout=7200)
        run = json.loads((Path(tmp) / "run.json").read_text())
    flight_s = run["frames"] * run["frame_stride"] / run["fps"]
    sec = run["seconds"]
    work = (sec["simulate"] + sec["evaluate"]) * workers
    return {"x_realtime": round(flight_s / work, 2), "x_realtime_total": round(flight_s / (sec["total"] * workers), 2),
            "flight_s": round(flight_s, 1), "seconds": sec, "workers": workers, "flights": run["flights"],
            "cases": run["cases"]}


def machine() -> dict:
    cpu = "unknown"
    try:
        cpu = next(ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                   if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cores": os.cpu_count(), "cpu": cpu, "python": platform.python_version(),
            "load_avg_at_start": os.getloadavg()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=200, help="calls per stage (default 200)")
    ap.add_argument("--e2e-seconds", type=float, default=60.0, help="length of each end-to-end run (default 60)")
    ap.add_argument("--skip-e2e", action="store_true")
    ap.add_argument("--offline", action="store_true",
                    help="also time ccisac-paper --quick on one worker (offline_x_realtime; minutes)")
    ap.add_argument("--out", type=Path, default=HERE / "results.json")
    args = ap.parse_args(argv)
    results = {"machine": machine(), "stage_ms": stage_timings(args.calls), "e2e": {}}
    print(f"machine: {results['machine']}")
    print(f"{'stage':<16}{'median ms':>10}{'p99 ms':>10}{'budget ms':>11}")
    for k, v in results["stage_ms"].items():
        b = BUDGET_MS.get(k)
        print(f"{k:<16}{v['median']:>10.3f}{v['p99']:>10.3f}{('-' if b is None else f'{b:.2f}'):>11}")
    if not args.skip_e2e:
        results["e2e_realtime"] = {}
        with tempfile.TemporaryDirectory() as tmp:
            for key, label, flags in (("e2e", "defaults", ()), ("e2e_realtime", "real-time profile", REALTIME_ARGS)):
                up = e2e(30.0, STARTUP_RUN_S, Path(tmp), flags, name=f"{key}_startup")
                cpu = cpu_s_total(up)
                start = {"frames": up["frames"], "cpu_s_total": None if cpu is None else round(cpu, 2)}
                results[key]["startup"] = start
                print(f"e2e {label} start-up ({STARTUP_RUN_S:.0f} s run): {start['cpu_s_total']} CPU s, "
                      f"{start['frames']} frames")
                for fps in (30.0, 60.0):
                    r = e2e(fps, args.e2e_seconds, Path(tmp), flags, name=f"{key}_fps{int(fps)}")
                    r["cpu_ms_per_frame_total_steady"] = steady_cpu_ms_per_frame(r, start)
                    results[key][f"fps{int(fps)}"] = r
                    budget = 1000.0 / fps
                    print(f"e2e {label} {fps:.0f} fps: p50 {r['p50_ms']:.1f} ms, p99 {r['p99_ms']:.1f} ms (budget "
                          f"{budget:.1f}), max {r['max_ms']:.1f} ms, dropped {r['dropped_frames']} slots / "
                          f"{r['camera_dropped']} camera frames of {r['frames']}, peak RSS "
                          f"{r['peak_rss_mb_total']:.0f} MB (budget 2048)")
                    print(f"  CPU per frame {r['cpu_ms_per_frame_total']} ms (one core: {budget:.1f}; less the "
                          f"start-up: {r['cpu_ms_per_frame_total_steady']}): "
                          + ", ".join(f"{n} {v:.1f}" for n, v in r["cpu_ms_per_frame"].items()))
    # a part not measured this time (--skip-e2e, no --offline) is carried over from the previous results file,
    # marked as such, so that the file always holds every figure
    prev = json.loads(args.out.read_text()) if args.out.is_file() else {}
    for key in ("e2e", "e2e_realtime"):
        if args.skip_e2e and prev.get(key):
            results[key] = {**prev[key], "carried_over": True}
    results["cpu_ms_per_frame"] = results["e2e"].get("fps30", {}).get("cpu_ms_per_frame")
    results["offline_x_realtime"] = None
    if not args.offline and prev.get("offline"):
        results["offline_x_realtime"] = prev.get("offline_x_realtime")
        results["offline"] = {**prev["offline"], "carried_over": True}
    if args.offline:
        off = offline()
        results["offline_x_realtime"] = off["x_realtime"]
        results["offline"] = off
        print(f"ccisac-paper --quick: {off['flight_s']:.0f} s of flight, {off['x_realtime']:.1f}x real time per "
              f"core-second of simulation + evaluation ({off['x_realtime_total']:.1f}x for the whole run; "
              "target 50x)")
    args.out.write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
