#!/usr/bin/env python3
"""camera_node's detector policies side by side on held-out frame sequences (docs/camera.md, "The full
detection off the critical path").

    AMENT_PREFIX_PATH=$PWD/.venv .venv/bin/python bench/detector_bench.py [--seeds 9000:9009] [--frames 200]
        [--fps 30] [--policy NAME=FULL_EVERY,SEARCH_EVERY,BACKGROUND ...] [--runtime R] [--no-pace] [--json]

For each seed the consecutive frames ``0 .. frames-1`` of the default scenario are rendered first (not timed),
then every policy (a :class:`ccisac_camera.detector.infer.TrackedDetector`, reset at every new flight, as in
camera_node) runs over them, paced at ``--fps`` on the wall clock (each frame starts at its slot, as frames
arrive at camera_node; ``--no-pace``: back to back). Torch and OpenCV run on one thread. Printed per policy:

* CPU [ms] per frame: ``time.process_time`` of the process over the policy's run (the worker thread of a
  background policy included), divided by the frames;
* how many frames waited for a full detection: a synchronous full pass answers its own frame, so each one
  is a wait; a background policy waits only when the pass of the previous frame has not landed at the next
  frame (``full_waits``);
* the per-frame figures of the sequence, as ``ccisac-eval-detector`` computes them (recall, precision,
  mAP@0.5 and FP/frame at the score threshold of camera_node.yaml; IoU >= 0.5 with the truth box), and the
  mean acquisition delay [frames]: from the first frame of a run of frames with a UAV to find to its first
  true positive (runs never found count as their length).

Also printed: the CPU time [ms] of one tracked pass (``TwoStageDetector.detect_at``, camera_node's
``track.passes``; folded, unfolded and in onnxruntime) and of one full detection (torch and onnxruntime), median
of interleaved blocks, on frames with the UAV in view, and two parts of the full detection (stage 1; the re-centred
pass on the patch and its flips) in both. ``--runtime``: the policies' networks (camera_node's ``runtime``).
Default policies: ``old`` (full_every 10, synchronous, a full pass on every frame with no track),
``new`` (camera_node.yaml's ``track.*``), ``full`` (a full detection on every frame: the evaluation protocol).

``--base REV``: instead of the policies, the detector's ``model.py`` of git revision REV against this tree's, on the
same weights, side by side: CPU [ms] of the tracked pass (folded and unfolded stage 2) per call, median of
interleaved blocks, over the frames with the UAV in view (the tracked pass at the box centre moved by a few
pixels, as a track predicts it); and how many tracked passes (1 and 2 passes) and full detections give other
outputs than REV's (exact equality of the score and box floats).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402


def parse_policy(text: str) -> tuple[str, dict]:
    """``NAME=FULL_EVERY,SEARCH_EVERY,BACKGROUND`` (BACKGROUND 0 or 1) -> (name, TrackedDetector kwargs)."""
    try:
        name, spec = text.split("=")
        full_every, search_every, background = (int(v) for v in spec.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--policy: expected NAME=FULL_EVERY,SEARCH_EVERY,BACKGROUND (e.g. new=10,3,1), got {text!r}") from None
    if full_every < 1 or search_every < 1 or background not in (0, 1):
        raise argparse.ArgumentTypeError(f"--policy: expected counts >= 1 and BACKGROUND 0 or 1, got {text!r}")
    return name, {"full_every": full_every, "search_every": search_every, "background": bool(background)}


def run_policy(detector, kwargs: dict, track: dict, seqs, fps: float, pace: bool) -> dict:
    """One policy over every sequence: CPU, waits, and the evaluation rows of each frame. ``track``: the
    other TrackedDetector arguments (camera_node.yaml)."""
    from ccisac_camera.detector.infer import TrackedDetector

    tracker = TrackedDetector(detector, **track, **kwargs)
    rows, n = [], 0
    cpu0 = time.process_time()
    period = 1.0 / fps
    for frames in seqs:
        flight = -1
        tracker.reset()
        t_next = time.perf_counter()
        for truth, rgb, gt, difficult in frames:
            if pace:
                delay = t_next - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                t_next += period
            if truth.flight_id != flight:
                tracker.reset()
                flight = truth.flight_id
            det = tracker.detect(rgb, truth.stamp_ns)[0]
            score, box, _mode = tracker.last_raw
            rows.append(row(det, score, box, gt, difficult, truth, rgb.shape))
            n += 1
    tracker.close()
    cpu = time.process_time() - cpu0
    waits = tracker.counts["full_waits"] if kwargs["background"] else tracker.counts["full"]
    return {"cpu_ms_per_frame": 1e3 * cpu / n, "frames": n, "waits": waits, "counts": dict(tracker.counts),
            "rows": rows}


def row(det, score, box, gt, difficult, truth, shape) -> dict:
    """The evaluation row of one frame (``ccisac_camera.detector.evaluate.summarise``'s fields)."""
    from ccisac_camera.detector.evaluate import frame_row

    h, w = shape[:2]
    return {**frame_row(det, score, box, gt, difficult, truth, w, h), "cats": ["all"], "short_px": None,
            "visible": None}


def acquisition_delay(rows: list[dict], frames_per_seq: list[int]) -> float:
    """Mean frames from the start of a run of frames with a UAV to find to its first true positive."""
    from ccisac_camera.detector.evaluate import IOU_TP

    delays, i = [], 0
    for n in frames_per_seq:
        seq, i = rows[i:i + n], i + n
        k = 0
        while k < n:
            if not seq[k]["gt"]:
                k += 1
                continue
            start = k
            found = None
            while k < n and seq[k]["gt"]:
                if found is None and seq[k]["det"] and seq[k]["det_iou"] >= IOU_TP:
                    found = k - start
                k += 1
            delays.append(found if found is not None else k - start)
    return statistics.fmean(delays) if delays else float("nan")


def pass_cpu_ms(detector, frames, passes: int, blocks: int = 7, reps: int = 20) -> dict:
    """CPU [ms] of one tracked pass (with the folded stage 2 of ``TwoStageDetector.fold_tracked_pass``, without it,
    and in each runtime of ``exported.RUNTIMES``) and of one full detection (torch and each runtime): each on its
    own copy of the weights, whatever ``--runtime`` the policies use; median over blocks of ``reps`` calls, the
    variants interleaved."""
    from ccisac_camera.detector.exported import RUNTIMES

    sample = [(rgb, gt) for seq in frames for _t, rgb, gt, _d in seq if gt is not None][:reps]
    if not sample:
        raise SystemExit(NO_UAV)

    def copy_with(runtime: str | None):
        m = type(detector.model)()
        m.load_state_dict(detector.model.state_dict())
        m.eval()
        if runtime is not None:
            m.compile_runtime(runtime)  # "torch": the folded torch pass
        return m

    def tracked(m):
        return lambda rgb, gt: m.detect_at(rgb, (gt[0] + gt[2]) / 2, (gt[1] + gt[3]) / 2, refine_passes=passes,
                                           flips=detector.flips)

    def full(m):
        return lambda rgb, gt: m.detect_boxes(rgb, detector.top_k, flips=detector.flips)

    def stage1(m):  # the full detection's stage 1 alone (its input made as there)
        exported = m.__dict__.get("_exported")
        if exported is None:
            return lambda rgb, gt: m.coarse(m.coarse_input(rgb))
        return lambda rgb, gt: exported.coarse(m.coarse_input(rgb).numpy())

    def flip_pass(m):  # the full detection's re-centred pass on the patch and its 3 flips, at the truth's centre
        return lambda rgb, gt: m._recentred_pass(rgb, (gt[0] + gt[2]) / 2, (gt[1] + gt[3]) / 2, True)

    models = {r: copy_with(r) for r in RUNTIMES}
    fns = {"tracked_pass": tracked(models["torch"]), "tracked_pass_unfolded": tracked(copy_with(None)),
           **{f"tracked_pass_{r}": tracked(models[r]) for r in RUNTIMES[1:]},
           "full_detection": full(models["torch"]), **{f"full_detection_{r}": full(models[r]) for r in RUNTIMES[1:]},
           **{f"{part.__name__}_{r}": part(models[r]) for part in (stage1, flip_pass) for r in RUNTIMES}}
    times = {k: [] for k in fns}
    for fn in fns.values():
        for rgb, gt in sample[:3]:
            fn(rgb, gt)
    for _ in range(blocks):
        for name, fn in fns.items():
            t0 = time.process_time()
            for rgb, gt in sample:
                fn(rgb, gt)
            times[name].append(1e3 * (time.process_time() - t0) / len(sample))
    return {k: statistics.median(v) for k, v in times.items()}


#: The message of a run whose frames never show the UAV (nothing to time a tracked pass on).
NO_UAV = "detector_bench: no frame of --seeds / --frames shows the UAV (expected some: more --frames)"
#: Offset [px] of the tracked pass's centre from the truth box centre in ``--base`` (a track's prediction error).
BASE_CENTRE_OFFSET_PX = (3.3, -2.1)


def load_model_at(rev: str):
    """``ccisac_camera.detector.model`` as of git revision ``rev`` (its source run as a module of the installed
    package, so that its relative imports resolve); SystemExit naming ``rev`` if git cannot show it."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from at_revision import module_at

    return module_at(rev, "ros_ws/src/ccisac_camera/ccisac_camera/detector/model.py",
                     "ccisac_camera.detector._model_at_base", "ccisac_camera.detector")


def base_comparison(rev: str, detector, seqs, blocks: int = 7) -> dict:
    """``--base`` (module docstring)."""
    import torch

    old_mod = load_model_at(rev)
    models = {}
    for tag, cls in (("base", old_mod.TwoStageDetector), ("this tree", type(detector.model))):
        for folded in (True, False):
            m = cls()
            m.load_state_dict(torch.load(detector.weights_path, map_location="cpu", weights_only=True))
            m.eval()
            if folded:
                m.fold_tracked_pass()
            models[(tag, folded)] = m
    dx, dy = BASE_CENTRE_OFFSET_PX
    sample = [(rgb, ((gt[0] + gt[2]) / 2 + dx, (gt[1] + gt[3]) / 2 + dy)) for seq in seqs for _t, rgb, gt, _d in seq
              if gt is not None]
    if not sample:
        raise SystemExit(NO_UAV)
    differ = {}
    for folded in (True, False):
        a, b = models[("base", folded)], models[("this tree", folded)]
        for passes in (1, 2):
            differ[f"tracked_{passes}pass{'_folded' if folded else ''}"] = sum(
                a.detect_at(rgb, cx, cy, passes, detector.flips) != b.detect_at(rgb, cx, cy, passes, detector.flips)
                for rgb, (cx, cy) in sample)
    full = sample[::5]
    a, b = models[("base", False)], models[("this tree", False)]
    differ["full_detection"] = sum(a.detect_boxes(rgb, detector.top_k, flips=detector.flips)
                                   != b.detect_boxes(rgb, detector.top_k, flips=detector.flips) for rgb, _ in full)
    times = {key: [] for key in models}
    for _ in range(blocks):
        for key, m in models.items():
            t0 = time.process_time()
            for rgb, (cx, cy) in sample:
                m.detect_at(rgb, cx, cy, 1, detector.flips)
            times[key].append(1e3 * (time.process_time() - t0) / len(sample))
    return {"base": rev, "tracked_calls": len(sample), "full_calls": len(full), "differ": differ,
            "tracked_pass_ms": {f"{tag}{' folded' if folded else ' unfolded'}": statistics.median(v)
                                for (tag, folded), v in times.items()}}


def main(argv: list[str] | None = None) -> int:
    import cv2
    import torch

    from ccisac_camera.detector.evaluate import summarise
    from ccisac_camera.detector.exported import RUNTIMES
    from ccisac_camera.detector.infer import Detector
    from ccisac_camera.detector.train import MIN_VISIBLE_FRACTION, _parse_seeds, gt_box_px
    from ccisac_camera.render import Renderer
    from ccisac_camera.scene import Scene, SceneConfig, default_config_path, read_node_params

    p = read_node_params(default_config_path("camera_node.yaml"), "camera_node")
    from ccisac_msgs_py.paths import share_file

    rt = {**p, **read_node_params(share_file("ccisac_bringup", "config", "realtime.yaml"), "camera_node")}
    new = f"new={rt['track.full_every']},{rt['track.search_every']},{int(rt['track.background'])}"  # the profile
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default=f"{p['eval_seed_first']}:{p['eval_seed_last']}", help="FIRST:LAST")
    ap.add_argument("--frames", type=int, default=int(p["eval_frames"]), help="consecutive frames per seed")
    ap.add_argument("--fps", type=float, default=30.0, help="pace of the frames [1/s]")
    ap.add_argument("--no-pace", action="store_true", help="frames back to back (waits then count the worst case)")
    ap.add_argument("--policy", type=parse_policy, action="append", default=None,
                    help=f"NAME=FULL_EVERY,SEARCH_EVERY,BACKGROUND (default: old=10,1,0 {new} full=1,1,0)")
    ap.add_argument("--runtime", choices=RUNTIMES, default="torch",
                    help="the policies' detector networks: torch (the folded tracked pass) or exported (runtime)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--base", help="compare the tracked pass with model.py of this git revision (no policies)")
    args = ap.parse_args(argv)
    try:
        first, last = _parse_seeds(args.seeds)
    except ValueError as exc:
        ap.error(str(exc))
    if args.frames < 1 or not args.fps > 0:
        ap.error("--frames: expected >= 1 and --fps > 0")
    policies = args.policy or [parse_policy(s) for s in ("old=10,1,0", new, "full=1,1,0")]
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    detector = Detector(score_threshold=float(p["score_threshold"]), top_k=int(p["top_k"]), flips=bool(p["flips"]),
                        fold_tracked=True,  # every policy on the folded tracked pass (track.fold_bn) ...
                        runtime=args.runtime)  # ... and the networks in this runtime (camera_node's runtime)
    seqs = []
    for seed in range(first, last + 1):
        scene = Scene(replace(SceneConfig.from_yaml(), seed=seed))
        renderer = Renderer(scene, noise_seed=seed)
        cam, frames = scene.camera, []
        for k in range(args.frames):
            truth = scene.truth(k)
            gt = gt_box_px(truth, cam.width_px, cam.height_px)
            frames.append((truth, renderer.render(truth), gt,
                           truth.in_view and truth.visible_fraction < MIN_VISIBLE_FRACTION))
        seqs.append(frames)
    if args.base:
        load0 = os.getloadavg()[0]
        res = base_comparison(args.base, detector, seqs)
        res["load"] = [load0, os.getloadavg()[0]]
        if args.json:
            print(json.dumps(res, indent=2))
            return 0
        print(f"seeds {first}:{last}, {args.frames} frames each; model.py of {args.base} vs this tree; load "
              f"{res['load'][0]:.1f} -> {res['load'][1]:.1f}")
        print("tracked pass (1 pass), CPU ms per call, median of blocks: " + ", ".join(
            f"{k} {v:.3f}" for k, v in res["tracked_pass_ms"].items()))
        print(f"outputs that differ ({res['tracked_calls']} tracked calls, {res['full_calls']} full detections): "
              + ", ".join(f"{k} {v}" for k, v in res["differ"].items()))
        return 0
    passes = int(p["track.passes"])
    track = {"passes": passes, "max_gap_s": float(p["track.max_gap_s"]), "merge_after": int(p["track.merge_after"])}
    out = {"seeds": f"{first}:{last}", "frames_per_seed": args.frames, "fps": args.fps, "paced": not args.no_pace,
           "load_at_start": os.getloadavg()[0], "pass_cpu_ms": pass_cpu_ms(detector, seqs, passes), "policies": {}}
    for name, kwargs in policies:
        res = run_policy(detector, kwargs, track, seqs, args.fps, not args.no_pace)
        s = summarise(res["rows"])
        out["policies"][name] = {
            **kwargs, "cpu_ms_per_frame": res["cpu_ms_per_frame"], "frames": res["frames"],
            "frames_waiting_for_full": res["waits"], "counts": res["counts"],
            "recall": s["recall"], "precision": s["precision"], "map50": s["map50"], "fp_per_frame": s["fp_per_frame"],
            "median_iou": s["median_iou"], "gt_frames": s["gt_frames"],
            "acquisition_delay_frames": acquisition_delay(res["rows"], [len(f) for f in seqs]),
        }
        print(f"{name}: done", file=sys.stderr, flush=True)
    out["load_at_end"] = os.getloadavg()[0]
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    pc = out["pass_cpu_ms"]
    pace = f"paced at {args.fps:g} fps" if out["paced"] else "unpaced"
    print(f"seeds {out['seeds']}, {args.frames} consecutive frames each, {pace}, merge_after {track['merge_after']}; "
          f"load {out['load_at_start']:.1f} -> {out['load_at_end']:.1f}")
    print(f"CPU per call: tracked pass {pc['tracked_pass']:.2f} ms (torch, folded; unfolded stage 2: "
          f"{pc['tracked_pass_unfolded']:.2f} ms; onnxruntime {pc['tracked_pass_onnxruntime']:.2f} ms), full detection "
          f"{pc['full_detection']:.2f} ms (onnxruntime {pc['full_detection_onnxruntime']:.2f} ms), of it stage 1 "
          f"{pc['stage1_torch']:.2f} ms ({pc['stage1_onnxruntime']:.2f}) and the flip pass {pc['flip_pass_torch']:.2f} "
          f"ms ({pc['flip_pass_onnxruntime']:.2f}); the policies' runtime: {args.runtime}")
    hdr = f"{'policy':<8}{'full/search/bg':>16}{'CPU ms/frame':>14}{'waits':>8}{'full':>7}{'recall':>9}" \
          f"{'precision':>11}{'mAP@0.5':>9}{'FP/frame':>10}{'acq delay':>11}"
    print(hdr)
    for name, r in out["policies"].items():
        print(f"{name:<8}{r['full_every']:>8}/{r['search_every']}/{int(r['background'])}    "
              f"{r['cpu_ms_per_frame']:>12.2f}{r['frames_waiting_for_full']:>8}{r['counts']['full']:>7}"
              f"{r['recall']:>9.4f}{r['precision']:>11.4f}{r['map50']:>9.4f}{r['fp_per_frame']:>10.4f}"
              f"{r['acquisition_delay_frames']:>11.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
