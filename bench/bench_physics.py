#!/usr/bin/env python3
"""Timing of the BS physics cores, and the echo-check figures at SNR 0/-1/-2 dB and two ranges
(60 and 150 m: the default scenario's BS ranges).

    AMENT_PREFIX_PATH=$PWD/.venv .venv/bin/python bench/bench_physics.py [--trials N] [--json]

Prints median / p99 [ms] per call of: one dwell (fast path: synthesis + range-Doppler +
CFAR + MUSIC), one missed dwell (no detection: no MUSIC), MUSIC alone, the full time-domain
dwell (reference), and one slot's scan at s = 6 whose VSI is far off (25 diffusive beams +
the hierarchical fallback, physical criterion). Targets (docs/perf.md section 3): dwell <= 1 ms, MUSIC
<= 1 ms, the s = 6 worst-case scan inside one frame period (33.3 ms at 30 fps). BLAS is pinned to
one thread: these are small matrices, and threads only add jitter on a shared machine.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from ccisac_bs import scanning  # noqa: E402
from ccisac_bs.codebook import Beam  # noqa: E402
from ccisac_bs.echo import EchoTarget  # noqa: E402
from ccisac_bs.physics_config import load_physics_config  # noqa: E402
from ccisac_bs.radar import EchoSimulator, echo_check  # noqa: E402


def timeit(fn, n: int) -> tuple[float, float]:
    for _ in range(min(20, n)):
        fn()
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts) * 1e3), float(np.percentile(ts, 99) * 1e3)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=300, help="Monte-Carlo trials per echo-check point")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    cfg = load_physics_config()
    sim = EchoSimulator(cfg)
    rng = np.random.default_rng(0)
    target = EchoTarget.from_angles(math.radians(130.0), math.radians(45.0), 90.0, 6.0)  # inside the 20 dB coverage
    on = Beam.from_psi(target.psi_h_rad, target.psi_v_rad, cfg.codebook.level)
    off = Beam(on.level, on.m_h, max(1, on.m_v - 5))
    timings = {}
    timings["dwell_on_target"] = timeit(lambda: sim.dwell(target, on, rng), 500)
    timings["dwell_no_detection"] = timeit(lambda: sim.dwell(target, off, rng), 500)
    rd = sim.rd_data(target, on, rng)
    snaps = rd.snapshots(int(round(90.0 / sim.fm.range_bin_m)))
    timings["music"] = timeit(lambda: sim.music.estimate(snaps, init_psi=on.center_psi), 500)
    timings["dwell_full_time_domain"] = timeit(lambda: sim.dwell(target, on, rng, fast=False), 5)

    far = EchoTarget.from_angles(math.radians(112.0), math.radians(75.0), 90.0, 6.0)  # inside the default coverage
    vsi = Beam.from_angles(math.radians(148.0), math.radians(12.0), 6)
    counts = []

    def worst_scan():
        res = scanning.scan(vsi, scanning.physical_illuminator(sim, far, rng))
        counts.append((res.beams_scanned, res.stage.name))

    timings["scan_s6_vsi_far_off"] = timeit(worst_scan, 30)
    checks = [echo_check(cfg, snr, d, args.trials, seed=1) for d in (60.0, 150.0) for snr in (0.0, -1.0, -2.0)]
    if args.json:
        print(json.dumps({"timings_ms": timings, "scan_beams": counts[-1], "echo_check": checks}, indent=1))
        return 0
    print(f"timings [ms] (median, p99), BLAS threads = {os.environ['OPENBLAS_NUM_THREADS']}:")
    for k, (med, p99) in timings.items():
        print(f"  {k:28s} {med:8.3f} {p99:8.3f}")
    print(f"  (s=6 far-off scan illuminates {counts[-1][0]} beams, stage {counts[-1][1]})")
    print(f"echo check (level {cfg.codebook.level}, {args.trials} trials):")
    hdr = "  snr_db range_m   pd   hit  pfa  pfa_raw  music_az/el [deg]   crb_az/el [deg]   rng_rmse  vel_rmse  dwell"
    print(hdr)
    for c in checks:
        print(f"  {c['snr_db']:5.1f} {c['range_m']:7.0f} {c['pd']:5.3f} {c['hit']:5.3f} {c['pfa']:5.3f} "
              f"{c['pfa_raw']:6.3f}  {c['music_rmse_deg']['az']:.4f}/{c['music_rmse_deg']['el']:.4f}    "
              f"{c['crb_deg']['az']:.4f}/{c['crb_deg']['el']:.4f}   {c['range_rmse_m']:.3f} m  "
              f"{c['velocity_rmse_mps']:.3f}  {c['dwell_ms']:.2f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
