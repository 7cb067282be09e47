#!/usr/bin/env python3
"""Where the time of each hot path goes: the parts of the camera frame, scene_node's truth, one dwell and
one MMFE prediction, each timed directly (median per call [ms]), and optionally a cProfile listing.

    AMENT_PREFIX_PATH=$PWD/.venv .venv/bin/python bench/profile_stages.py [--calls N] [--cprofile PATH]

``--cprofile PATH`` (camera | scene | dwell | dwell_miss | mmfe) prints the 25 functions of largest own
time of that path under cProfile (which inflates Python-heavy code; use it for shares, the direct
timings for figures). One thread for torch, BLAS and OpenCV, as the nodes run. docs/perf.md quotes it.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import cProfile  # noqa: E402
import dataclasses  # noqa: E402
import io  # noqa: E402
import math  # noqa: E402
import pstats  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


class Parts:
    """Accumulates per-call durations of named parts; ``print`` gives medians and shares."""

    def __init__(self, title: str):
        self.title, self.t = title, {}

    def add(self, name: str, seconds: float) -> None:
        self.t.setdefault(name, []).append(seconds * 1e3)

    def print(self) -> dict:
        med = {k: float(np.median(v)) for k, v in self.t.items()}
        total = sum(med.values())
        print(f"{self.title}: sum of medians {total:.3f} ms")
        for k, v in med.items():
            print(f"  {k:34s}{v:9.3f} ms {100 * v / total:6.1f} %")
        return med


def camera_paths(calls: int) -> dict:
    import cv2
    import torch

    from ccisac_camera import render as rd
    from ccisac_camera.detector.infer import Detector
    from ccisac_camera.scene import Scene, SceneConfig
    from ccisac_msgs_py import convert
    from ccisac_msgs_py.node_runtime import node_defaults

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    jpeg_quality = int(node_defaults("ccisac_camera", "camera_node")["jpeg_quality"])  # the published frames
    scene = Scene(SceneConfig.from_yaml(seed=9000))
    truths = [t for t in (scene.truth(k) for k in range(2400)) if t.in_view][:60]
    setup = scene.flight_setup(truths[0].flight_id)
    renderer = rd.Renderer(scene)
    det = Detector(num_threads=1)
    msgs = [convert.truth_to_msgs(t) for t in truths]
    renderer.render(truths[0])
    out = {}
    # scene_node: truth of a frame (uncached) and its messages
    p = Parts("scene_node per frame")
    for j in range(calls):
        i = j % setup.n_frames
        fl = setup.flight
        t0 = time.perf_counter()
        sprite = rd.render_uav_sprite(scene.camera, setup.model, fl.position_enu_m[i], fl.attitude_xyzw[i],
                                      fl.velocity_enu_mps[i], setup.sky.exposure_s, setup.sky.sun_dir_enu)
        t1 = time.perf_counter()
        rd.sprite_visibility(sprite, setup.occluder_alpha, scene.camera.width_px, scene.camera.height_px)
        t2 = time.perf_counter()
        truth = scene._truth_of(setup, i)
        t3 = time.perf_counter()
        convert.truth_to_msgs(dataclasses.replace(truth, stamp_ns=1))
        t4 = time.perf_counter()
        p.add("UAV sprite (render_uav_sprite)", t1 - t0)
        p.add("visible box (sprite_visibility)", t2 - t1)
        p.add("truth_to_msgs", t4 - t3)
    out["scene"] = p.print()
    # camera_node: one frame, part by part (render split into its steps)
    p = Parts("camera_node per frame (UAV in view)")
    for j in range(calls):
        o, c = msgs[j % len(msgs)]
        t0 = time.perf_counter()
        truth = convert.truth_from_msgs(o, c)
        t1 = time.perf_counter()
        base, c_alpha, c_beta, c_rgb, _, occ, occ_beta, occ_rgb = renderer._flight_fields(truth.flight_id)
        h, w = scene.camera.height_px, scene.camera.width_px
        win = (slice(0, h), slice(0, w))
        img = cv2.blendLinear(base, c_rgb[win], c_beta[win], c_alpha[win])
        t2 = time.perf_counter()
        s = rd.render_uav_sprite(scene.camera, setup.model, truth.position_enu_m, truth.attitude_xyzw,
                                 truth.velocity_enu_mps, setup.sky.exposure_s, setup.sky.sun_dir_enu)
        t3 = time.perf_counter()
        if s is not None:
            rd._composite(img, s)
        t4 = time.perf_counter()
        noise = renderer._noise[:h, :w]
        u8 = cv2.addWeighted(img, 1.0, noise, setup.sky.noise_sigma, 0.0, dtype=cv2.CV_8U)
        t5 = time.perf_counter()
        rd.jpeg_roundtrip(u8, setup.sky.jpeg_quality)
        t6 = time.perf_counter()
        rgb = renderer.render(truth)
        t7 = time.perf_counter()
        d, crop = det.detect(rgb, truth.stamp_ns)
        t8 = time.perf_counter()
        convert.detection_to_msg(d)
        if crop is not None:
            convert.crop_to_msg(crop)
        t9 = time.perf_counter()
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        buf.tobytes()
        t10 = time.perf_counter()
        p.add("truth_from_msgs", t1 - t0)
        p.add("render: sky/cloud blend", t2 - t1)
        p.add("render: UAV sprite", t3 - t2)
        p.add("render: composite", t4 - t3)
        p.add("render: illumination + noise", t5 - t4)
        p.add("render: JPEG round trip", t6 - t5)
        p.add("render (whole, for reference)", 0.0)
        p.t.setdefault("_render_whole", []).append((t7 - t6) * 1e3)
        p.add("detect (two-stage CNN) + crop", t8 - t7)
        p.add("detection + crop messages", t9 - t8)
        p.add("compressed frame (JPEG q85)", t10 - t9)
    whole = float(np.median(p.t.pop("_render_whole")))
    p.t.pop("render (whole, for reference)")
    out["camera"] = p.print()
    out["camera"]["render_whole"] = whole
    print(f"  (render() as one call: {whole:.3f} ms; the parts above include occluder/bird-free steps only)")
    return out


def bs_paths(calls: int) -> dict:
    import torch

    from ccisac_bs.codebook import Beam
    from ccisac_bs.echo import EchoTarget
    from ccisac_bs.models import robust
    from ccisac_bs.models.mmfe import esi_features, vsi_features
    from ccisac_bs.physics_config import load_physics_config
    from ccisac_bs.radar import EchoSimulator, cfar_detect
    from ccisac_msgs_py.types import ESI, VSI, Method

    torch.set_num_threads(1)
    cfg = load_physics_config()
    sim = EchoSimulator(cfg)
    rng = np.random.default_rng(0)
    th, ph = math.radians(130.0), math.radians(40.0)
    tg = EchoTarget.from_angles(th, ph, 150.0, 3.0)
    beam = Beam.from_angles(th, ph, cfg.codebook.level)
    out = {}
    p = Parts("one on-target dwell")
    n_c = cfg.echo.chirps_per_dwell
    for _ in range(calls):
        t0 = time.perf_counter()
        rd = sim.rd_data(tg, beam, rng)
        t1 = time.perf_counter()
        peak = cfar_detect(rd, cfg)
        t2 = time.perf_counter()
        snaps = rd.snapshots(peak.k)
        t3 = time.perf_counter()
        mu = float(sim.fm.doppler_from_bin(peak.col - n_c // 2 + peak.dcol))
        focus = np.exp(-2j * np.pi * mu * cfg.echo.chirp_period_s * np.arange(n_c))
        y_d = np.einsum("c,chv->hv", focus, snaps).reshape(-1)
        u_d = y_d / max(math.sqrt(float((y_d.real**2 + y_d.imag**2).sum())), 1e-300)
        sim.music.peak_from_eigenvector(u_d)
        t4 = time.perf_counter()
        y = snaps.reshape(n_c, -1)
        from ccisac_bs.music import dominant_eigenvector

        u, _ = dominant_eigenvector(y, sim.music.cfg.power_iterations, u_d)
        t5 = time.perf_counter()
        sim.music.peak_from_eigenvector(u)
        t6 = time.perf_counter()
        t7 = time.perf_counter()
        sim.dwell(tg, beam, rng)
        t8 = time.perf_counter()
        p.add("synthesis (fast path) + Doppler FFT", t1 - t0)
        p.add("CFAR", t2 - t1)
        p.add("snapshots (per-element draw)", t3 - t2)
        p.add("Doppler focus + angle-gate peak", t4 - t3)
        p.add("MUSIC power iteration (8 steps)", t5 - t4)
        p.add("MUSIC grid + Newton peak", t6 - t5)
        p.t.setdefault("_whole", []).append((t8 - t7) * 1e3)
    whole = float(np.median(p.t.pop("_whole")))
    out["dwell"] = p.print()
    out["dwell"]["dwell_whole"] = whole
    print(f"  (dwell() as one call: {whole:.3f} ms)")
    pred = robust.Predictor.from_weights(Method.MMFE)
    vh = [VSI(k, True, th, ph, 0.9) for k in range(6)]
    eh = [ESI(k, True, th, ph, 3.0, 150.0, 20.0) for k in range(6)]
    now = VSI(6, True, th, ph, 0.9)
    w = robust.Window.from_messages(vh, eh, now)
    pred.predict(w)
    p = Parts("one MMFE prediction (Predictor.predict_one)")
    for _ in range(calls):
        t0 = time.perf_counter()
        w = robust.Window.from_messages(vh, eh, now)
        t1 = time.perf_counter()
        lv = robust.last_valid_index(w.esi_valid)
        pred.vision_reliable(w, lv)
        esi = robust.impute_echo(w, True, lv)
        t2 = time.perf_counter()
        vsi_h = np.where(w.vsi_valid[..., None], w.vsi_hist, esi[..., :2])
        inputs = (vsi_features(vsi_h[:, :, 0], vsi_h[:, :, 1]), esi_features(*np.moveaxis(esi, -1, 0)),
                  vsi_features(w.vsi_now[:, 0], w.vsi_now[:, 1]))
        t3 = time.perf_counter()
        pred._run("mmfe", inputs)
        t4 = time.perf_counter()
        t5 = time.perf_counter()
        pred.predict_one(vh, eh, now)
        t6 = time.perf_counter()
        p.add("Window from messages", t1 - t0)
        p.add("validity, imputation", t2 - t1)
        p.add("features", t3 - t2)
        p.add("frozen MMFE call (_run)", t4 - t3)
        p.t.setdefault("_whole", []).append((t6 - t5) * 1e3)
    whole = float(np.median(p.t.pop("_whole")))
    out["mmfe"] = p.print()
    out["mmfe"]["predict_one_whole"] = whole
    print(f"  (predict_one() as one call: {whole:.3f} ms)")
    return out


def cprofile(path: str, calls: int) -> None:
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    if path in ("camera", "scene"):
        from ccisac_camera.detector.infer import Detector
        from ccisac_camera.render import Renderer
        from ccisac_camera.scene import Scene, SceneConfig

        scene = Scene(SceneConfig.from_yaml(seed=9000))
        truths = [t for t in (scene.truth(k) for k in range(2400)) if t.in_view][:60]
        setup = scene.flight_setup(truths[0].flight_id)
        if path == "scene":
            idx = iter(range(10**9))

            def fn():
                return scene._truth_of(setup, next(idx) % setup.n_frames)
        else:
            r, det = Renderer(scene), Detector(num_threads=1)
            it = iter(range(10**9))

            def fn():
                t = truths[next(it) % len(truths)]
                return det.detect(r.render(t), 0)
    elif path in ("dwell", "dwell_miss"):
        from ccisac_bs.codebook import Beam
        from ccisac_bs.echo import EchoTarget
        from ccisac_bs.physics_config import load_physics_config
        from ccisac_bs.radar import EchoSimulator

        cfg = load_physics_config()
        sim, rng = EchoSimulator(cfg), np.random.default_rng(0)
        th, ph = math.radians(130.0), math.radians(40.0)
        tg = EchoTarget.from_angles(th, ph, 150.0, 3.0)
        beam = Beam.from_angles(th, ph, cfg.codebook.level)
        if path == "dwell_miss":
            beam = Beam(beam.level, 1, 1)

        def fn():
            return sim.dwell(tg, beam, rng)
    elif path == "mmfe":
        from ccisac_bs.models.robust import Predictor
        from ccisac_msgs_py.types import ESI, VSI, Method

        th, ph = math.radians(130.0), math.radians(40.0)
        pred = Predictor.from_weights(Method.MMFE)
        vh = [VSI(k, True, th, ph, 0.9) for k in range(6)]
        eh = [ESI(k, True, th, ph, 3.0, 150.0, 20.0) for k in range(6)]
        now = VSI(6, True, th, ph, 0.9)

        def fn():
            return pred.predict_one(vh, eh, now)
    else:
        raise SystemExit(f"--cprofile: expected camera, scene, dwell, dwell_miss or mmfe, got {path!r}")
    for _ in range(5):
        fn()
    pr = cProfile.Profile()
    pr.enable()
    for _ in range(calls):
        fn()
    pr.disable()
    s = io.StringIO()
    st = pstats.Stats(pr, stream=s)
    print(f"cProfile of {path}: {st.total_tt / calls * 1e3:.3f} ms per call under the profiler, "
          f"{st.total_calls / calls:.0f} function calls per call")
    st.sort_stats("tottime").print_stats(25)
    print(s.getvalue())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=100)
    ap.add_argument("--cprofile", default=None, help="camera | scene | dwell | dwell_miss | mmfe")
    args = ap.parse_args(argv)
    print(f"load average {os.getloadavg()}")
    if args.cprofile:
        cprofile(args.cprofile, args.calls)
        return 0
    camera_paths(args.calls)
    bs_paths(args.calls)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
