#!/usr/bin/env python3
"""End-to-end A/B of two graph configurations on one tree: alternating runs, medians per arm.

``python bench/ab_e2e.py --b-config FILE [--a-config FILE] [--a-args "..."] [--b-args "..."] [--rounds 2]
[--seconds 30] [--fps 30]``

Each round runs arm A, then arm B (``ccisac-launch --config``: per-node ROS parameter overrides; ``--a-args`` /
``--b-args``: more ccisac-launch flags, e.g. ``"--layout hosts --executor events"``), so both see the same
machine load on average. Prints per run and per arm: camera frames dropped, the
capture -> beam decision latency (p50 / p99), camera_node's render / detect medians inside the graph,
its detection mode counts, and CPU seconds per node. Writes ``--out/ab.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from run_bench import e2e  # noqa: E402


def run_arm(label: str, config: Path | None, fps: float, seconds: float, out: Path, k: int,
            flags: tuple[str, ...] = ()) -> dict:
    extra = (*(("--config", str(config)) if config else ()), *flags)
    r = e2e(fps, seconds, out, extra, name=f"{label}{k}")
    cam = r["camera"]
    cpu = {n: v.get("cpu_s") for n, v in r["nodes"].items()}
    total = r.get("cpu_ms_per_frame_total")
    print(f"{label} round {k}: camera dropped {r['camera_dropped']} of {r['frames']}, latency p50 {r['p50_ms']:.0f} / "
          f"p99 {r['p99_ms']:.0f} ms, render / detect p50 {cam.get('latency_ms.render.p50')} / "
          f"{cam.get('latency_ms.detect.p50')} ms, tracked {cam.get('detect_tracked', '-')} full "
          f"{cam.get('detect_full', '-')}, CPU s {cpu}, CPU ms per frame {total}", flush=True)
    return r


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--a-config", type=Path, default=None, help="arm A overrides (default: the shipped defaults)")
    ap.add_argument("--b-config", type=Path, required=True, help="arm B overrides")
    ap.add_argument("--a-args", default="", help="more ccisac-launch flags of arm A (one string)")
    ap.add_argument("--b-args", default="", help="more ccisac-launch flags of arm B (one string)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="ab_e2e_"))
    runs: dict[str, list] = {"A": [], "B": []}
    for k in range(1, args.rounds + 1):
        runs["A"].append(run_arm("A", args.a_config, args.fps, args.seconds, out, k, tuple(args.a_args.split())))
        runs["B"].append(run_arm("B", args.b_config, args.fps, args.seconds, out, k, tuple(args.b_args.split())))
    summary = {}
    for arm, rs in runs.items():
        summary[arm] = {
            "camera_dropped_median": statistics.median(r["camera_dropped"] for r in rs),
            "p50_ms_median": statistics.median(r["p50_ms"] for r in rs),
            "p99_ms_median": statistics.median(r["p99_ms"] for r in rs),
            "cpu_s_total_median": statistics.median(sum(v.get("cpu_s", 0) for v in r["nodes"].values()) for r in rs),
            "cpu_ms_per_frame_total_median": statistics.median(r.get("cpu_ms_per_frame_total") or 0.0 for r in rs),
        }
        print(f"arm {arm}: " + ", ".join(f"{k} {v:.1f}" for k, v in summary[arm].items()))
    (out / "ab.json").write_text(json.dumps({"runs": runs, "summary": summary, "fps": args.fps,
                                             "seconds": args.seconds}, indent=2))
    print(f"-> {out / 'ab.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
