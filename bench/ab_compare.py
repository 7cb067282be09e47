#!/usr/bin/env python3
"""Before/after in one process: the hot paths of a baseline source tree against the current one.

    git worktree add /tmp/base <commit>          # the baseline (any copy of ros_ws/src works)
    AMENT_PREFIX_PATH=$PWD/.venv .venv/bin/python bench/ab_compare.py --baseline-src /tmp/base/ros_ws/src

The baseline's ``ccisac_camera`` and ``ccisac_bs`` packages are copied to a temporary directory as
``ccisac_camera_base`` / ``ccisac_bs_base`` (their imports are package-relative) and imported beside the
current packages, so both run in this process on the same inputs, interleaved repetition by repetition
(the machine is shared: compare the ratios, not the absolute figures). Two parts:

* ``identical``: the outputs of both trees for the same seeds -- scene truth, rendered frames (sprite
  cache hit and miss, OpenCV on one thread), dwells on and off target at three SNRs and three levels
  (every DwellResult field), Predictor windows of every method with random validity flags. Printed as
  "N compared, M differing"; the exit status is 1 if any differs.
* ``timing``: median per call [ms] of each stage, the median over ``--reps`` interleaved repetitions,
  and the ratio new / old. OpenCV runs on one thread (what camera_node and scene_node run), torch and
  BLAS on one thread.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

#: Packages compared, and the suffix of their baseline copies.
PACKAGES = ("ccisac_camera", "ccisac_bs")
BASE_SUFFIX = "_base"


def load_trees(baseline_src: Path, tmp: Path) -> dict:
    """{'old': modules of the baseline copy, 'new': the current modules}."""
    for pkg in PACKAGES:
        src = baseline_src / pkg / pkg
        if not (src / "__init__.py").is_file():
            raise SystemExit(f"--baseline-src: expected {src}/__init__.py (a copy of ros_ws/src)")
        shutil.copytree(src, tmp / f"{pkg}{BASE_SUFFIX}")
    sys.path.insert(0, str(tmp))
    names = ("scene", "render", "echo", "radar", "codebook", "physics_config", "models.robust")
    out = {}
    for tag, suffix in (("old", BASE_SUFFIX), ("new", "")):
        m = {}
        for n in names:
            pkg = "ccisac_camera" if n in ("scene", "render") else "ccisac_bs"
            m[n] = importlib.import_module(f"{pkg}{suffix}.{n}")
        out[tag] = m
    return out


def _fields(obj) -> tuple:
    if obj is None or not dataclasses.is_dataclass(obj):
        return obj
    return tuple(_fields(getattr(obj, f.name)) if dataclasses.is_dataclass(getattr(obj, f.name))
                 else getattr(obj, f.name) for f in dataclasses.fields(obj))


def identical(trees: dict, frames_per_seed: int, dwells: int) -> dict:
    import cv2

    cv2.setNumThreads(1)
    old, new = trees["old"], trees["new"]
    res = {}
    # scene truth and rendered frames
    n_truth = n_frame = bad_truth = bad_frame = 0
    for seed in (9000, 9001, 3):
        s1 = new["scene"].Scene(new["scene"].SceneConfig.from_yaml(seed=seed))
        s0 = old["scene"].Scene(old["scene"].SceneConfig.from_yaml(seed=seed))
        r1, r0 = new["render"].Renderer(s1), old["render"].Renderer(s0)
        for k in range(0, frames_per_seed * 3, 3):
            t1, t0 = s1.truth(k), s0.truth(k)
            n_truth += 1
            bad_truth += t1 != t0
            if k % 9 == 0:  # right after the truth: the sprite cache path
                n_frame += 1
                bad_frame += not np.array_equal(r1.render(t1), r0.render(t0))
        for k in range(0, frames_per_seed * 3, 27):  # truths from the cache: the sprite drawn again
            n_frame += 1
            bad_frame += not np.array_equal(r1.render(s1.truth(k)), r0.render(s0.truth(k)))
    res["scene_truth"] = (n_truth, bad_truth)
    res["render"] = (n_frame, bad_frame)
    # dwells
    n = bad = 0
    for snr in (None, 0.0, -2.0):
        for level in (4, 5, 6):
            sims, rngs, beams, targets = {}, {}, {}, {}
            for tag, m in (("old", old), ("new", new)):
                pc = m["physics_config"]
                cfg = pc.replace(pc.load_physics_config(), codebook={"level": level})
                if snr is not None:
                    cfg = pc.replace(cfg, echo={"snr_db": snr})
                sims[tag] = m["radar"].EchoSimulator(cfg)
                rngs[tag] = np.random.default_rng(level)
            draw = np.random.default_rng(100 + level)
            for _ in range(dwells):
                th, ph = math.radians(draw.uniform(110, 150)), math.radians(draw.uniform(10, 80))
                d, v, off = draw.uniform(30, 400), draw.uniform(-20, 20), int(draw.integers(0, 3))
                out = {}
                for tag, m in (("old", old), ("new", new)):
                    targets[tag] = m["echo"].EchoTarget.from_angles(th, ph, d, v)
                    b = m["codebook"].Beam.from_angles(th, ph, level)
                    beams[tag] = m["codebook"].Beam(level, max(1, b.m_h - off), b.m_v)
                    r = sims[tag].dwell(targets[tag], beams[tag], rngs[tag])
                    out[tag] = (r.detected, r.hit, _fields(r.esi), r.snr_db, r.range_m, r.radial_velocity_mps,
                                r.psi_h_rad, r.psi_v_rad, _fields(r.music), r.psi_h_focused_rad,
                                r.psi_v_focused_rad)
                n += 1
                bad += out["old"] != out["new"]
    res["dwell"] = (n, bad)
    # predictor
    import torch

    from ccisac_bs.models.weights import load_weights
    from ccisac_msgs_py import frames
    from ccisac_msgs_py.types import Method

    torch.set_num_threads(1)
    models = {k: load_weights(k)[0] for k in ("mmfe", "mmfe-nofuse", "echo-only")}
    draw = np.random.default_rng(0)
    w = frames.FOV_WINDOW
    n = bad = 0
    for method in (Method.MMFE, Method.MMFE_NOFUSE, Method.ECHO_ONLY, Method.KF, Method.VISION_ONLY):
        preds = {tag: m["models.robust"].Predictor(method, models) for tag, m in (("old", old), ("new", new))}
        for b in (1, 1, 1, 7):
            for _ in range(40):
                th = draw.uniform(w.theta_min_rad - 0.1, w.theta_max_rad + 0.1, (b, 6))
                ph = draw.uniform(w.phi_min_rad, w.phi_max_rad, (b, 6))
                kw = dict(vsi_hist=np.stack([th, ph], -1), vsi_valid=draw.random((b, 6)) > 0.2,
                          esi_hist=np.stack([th + 0.01, ph, draw.normal(0, 5, (b, 6)), draw.uniform(30, 300, (b, 6))],
                                            -1),
                          esi_valid=draw.random((b, 6)) > draw.choice([0.0, 0.3, 0.9, 1.0]),
                          vsi_now=np.stack([th[:, -1], ph[:, -1]], -1), now_valid=draw.random(b) > 0.2,
                          now_score=draw.random(b))
                p = {tag: preds[tag].predict(trees[tag]["models.robust"].Window(**kw)) for tag in preds}
                n += 1
                bad += not all(np.array_equal(getattr(p["old"], f.name), getattr(p["new"], f.name))
                               for f in dataclasses.fields(p["new"]))
    res["predictor"] = (n, bad)
    return res


def _median_call_ms(fn, calls: int, warmup: int = 5) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts) * 1e3)


def _cycle(items):
    """A function returning the items in turn, forever."""
    state = {"i": -1}

    def nxt():
        state["i"] += 1
        return items[state["i"] % len(items)]

    return nxt


def _stage_fns(m: dict, models: dict) -> dict:
    """Stage name -> a no-argument call of tree ``m`` (the same inputs for every tree)."""
    from ccisac_msgs_py.types import ESI, VSI, Method

    th, ph = math.radians(130.0), math.radians(40.0)
    scene = m["scene"].Scene(m["scene"].SceneConfig.from_yaml(seed=9000))
    truths = [t for t in (scene.truth(k) for k in range(2400)) if t.in_view][:60]  # frames with the UAV in view
    setup = scene.flight_setup(truths[0].flight_id)
    renderer = m["render"].Renderer(scene)
    renderer.render(truths[0])
    next_truth, next_index = _cycle(truths), _cycle(list(range(240)))
    sprite = m["render"].render_uav_sprite

    def draw_sprite():
        t = next_truth()
        return sprite(scene.camera, setup.model, t.position_enu_m, t.attitude_xyzw, t.velocity_enu_mps,
                      setup.sky.exposure_s, setup.sky.sun_dir_enu)

    cfg = m["physics_config"].load_physics_config()
    sim = m["radar"].EchoSimulator(cfg)
    rng = np.random.default_rng(0)
    tg = m["echo"].EchoTarget.from_angles(th, ph, 150.0, 3.0)
    beam = m["codebook"].Beam.from_angles(th, ph, cfg.codebook.level)
    far = m["codebook"].Beam(beam.level, 1, 1)
    rd = sim.rd_data(tg, beam, rng)
    snaps = rd.snapshots(m["radar"].cfar_detect(rd, cfg).k)
    rb = m["models.robust"]
    pred = rb.Predictor(Method.MMFE, models)
    vh = [VSI(k, True, th, ph, 0.9) for k in range(6)]
    eh = [ESI(k, True, th, ph, 3.0, 150.0, 20.0) for k in range(6)]
    now = VSI(6, True, th, ph, 0.9)
    win = rb.Window.from_messages(vh, eh, now)
    return {
        "sprite": draw_sprite,
        "scene_truth": lambda: scene._truth_of(setup, next_index()),  # uncached: sprite + visibility, any frame
        "render": lambda: renderer.render(next_truth()),
        "dwell": lambda: sim.dwell(tg, beam, rng),
        "dwell_miss": lambda: sim.dwell(tg, far, rng),
        "dwell_synth_cfar": lambda: m["radar"].cfar_detect(sim.rd_data(tg, beam, rng), cfg),
        "music": lambda: sim.music.estimate(snaps, init_psi=beam.center_psi),
        "mmfe_predict": lambda: pred.predict(win),
        "mmfe_predict_one": lambda: pred.predict_one(vh, eh, now),
    }


def cases(trees: dict) -> dict:
    """Stage name -> {'old': fn, 'new': fn}, each on the same inputs."""
    import torch

    from ccisac_bs.models.weights import load_weights

    torch.set_num_threads(1)
    models = {k: load_weights(k)[0] for k in ("mmfe", "echo-only")}
    per_tree = {tag: _stage_fns(m, models) for tag, m in trees.items()}
    return {k: {tag: per_tree[tag][k] for tag in per_tree} for k in per_tree["new"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline-src", type=Path, required=True, help="ros_ws/src of the baseline tree")
    ap.add_argument("--reps", type=int, default=5, help="interleaved repetitions (default 5)")
    ap.add_argument("--calls", type=int, default=100, help="calls per stage and repetition (default 100)")
    ap.add_argument("--skip-identical", action="store_true")
    ap.add_argument("--json", type=Path, help="also write the figures to this file")
    args = ap.parse_args(argv)
    import cv2

    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmp:
        trees = load_trees(args.baseline_src.resolve(), Path(tmp))
        result = {"load_avg_at_start": os.getloadavg()}
        status = 0
        if not args.skip_identical:
            same = identical(trees, frames_per_seed=300, dwells=150)
            result["identical"] = same
            print("identical outputs (compared, differing):")
            for k, (n, bad) in same.items():
                print(f"  {k:12s} {n:6d} {bad:4d}")
                status |= bad > 0
        fns = cases(trees)
        times = {k: {"old": [], "new": []} for k in fns}
        for _ in range(args.reps):
            for k, ab in fns.items():
                for tag in ("old", "new"):
                    times[k][tag].append(_median_call_ms(ab[tag], args.calls))
        result["timing_ms"] = {k: {t: float(np.median(v[t])) for t in v} for k, v in times.items()}
        result["load_avg_at_end"] = os.getloadavg()
    print(f"timing [ms per call], median of {args.reps} interleaved reps x {args.calls} calls "
          f"(load {result['load_avg_at_start'][0]:.1f} -> {result['load_avg_at_end'][0]:.1f}):")
    print(f"  {'stage':18s}{'old':>9s}{'new':>9s}{'new/old':>9s}")
    for k, v in result["timing_ms"].items():
        print(f"  {k:18s}{v['old']:9.3f}{v['new']:9.3f}{v['new'] / v['old']:9.2f}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return status


if __name__ == "__main__":
    raise SystemExit(main())
