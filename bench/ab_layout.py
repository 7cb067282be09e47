#!/usr/bin/env python3
"""Process layout x executor of the graph, side by side: CPU per frame of lockstep runs, and their outputs.

``python bench/ab_layout.py [--rounds 2] [--seconds 20] [--fps 30] [--seed 9000] [--out DIR] [--configs NAME,...]``

Each round runs every configuration of :data:`CONFIGS` once, in order (so each sees the same machine load on
average): ``ccisac-launch --clock lockstep`` (docs/graph.md, "Clocks": every frame is decided before the next
is captured, the work per frame is deterministic, so CPU per frame compares across configurations even on a
loaded host) with its ``--layout`` / ``--executor``. Prints per run and per configuration (median over the
rounds) the CPU [ms] per frame of each process and in total (``summary.json`` node_resources cpu_s / frames:
CPU is measured per process, a container's nodes share it), and whether every run's ``/ccisac/bs/msi`` values
are those of the first run (same seed, same flight: the layout must not change what the graph computes).
Writes ``--out/ab_layout.json``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from run_bench import e2e  # noqa: E402

#: Configuration name -> ccisac-launch flags (docs/graph.md, "Process layout and executors").
CONFIGS: dict[str, tuple[str, ...]] = {
    "per-node/single": ("--layout", "per-node", "--executor", "single"),
    "per-node/events": ("--layout", "per-node", "--executor", "events"),
    "hosts/events": ("--layout", "hosts", "--executor", "events"),
    "hosts/multi": ("--layout", "hosts", "--executor", "multi"),
    "single/multi": ("--layout", "single"),
}

#: Host-time bound [s] of one lockstep run (start-up, discovery and the flight at whatever pace the host allows).
RUN_TIMEOUT_S = 900.0


def msi_digest(mcap: Path) -> dict:
    """The run's ``/ccisac/bs/msi`` values: their count and a SHA-256 of the decoded messages (stamp, names and
    every value, NaN as ``nan``) in stamp order. Decoded, not the CDR bytes: a serialised message's alignment
    padding is whatever memory held, so two equal messages can differ there."""
    from ccisac_msgs_py import mcap_io, topics

    rows = []
    for rec in mcap_io.read_messages(mcap, [topics.MSI.name]):
        m = rec.deserialize()
        stamp = int(m.header.stamp.sec) * 10**9 + int(m.header.stamp.nanosec)
        rows.append(repr((stamp, m.header.frame_id, list(m.name), [list(map(float, v)) for v in
                                                                    (m.position, m.velocity, m.effort)])))
    rows.sort()  # each message carries its slot's stamp (simulated time): a total order
    return {"count": len(rows), "sha256": hashlib.sha256("\n".join(rows).encode()).hexdigest()}


def run_config(name: str, fps: float, seconds: float, seed: int, out: Path, k: int) -> dict:
    flags = ("--clock", "lockstep", "--seed", str(seed), *CONFIGS[name])
    label = f"{name.replace('/', '_')}_{k}"
    r = e2e(fps, seconds, out, flags, name=label, timeout_s=RUN_TIMEOUT_S)
    r["msi"] = msi_digest(out / label / "graph.mcap")
    per = ", ".join(f"{n} {v:.1f}" for n, v in r["cpu_ms_per_frame"].items())
    if not r["cpu_ms_per_frame"]:
        raise RuntimeError(f"{name} round {k}: the run left no CPU figures (summary.json node_resources, "
                           f"frames {r['frames']}); see {out / label / 'launch.log'}")
    print(f"{name:<16} round {k}: CPU {r['cpu_ms_per_frame_total']:.1f} ms/frame ({per}); frames {r['frames']}, "
          f"msi {r['msi']['count']} {r['msi']['sha256'][:12]}, exit codes {set(r['exit_codes'].values())}", flush=True)
    return r


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=20.0, help="flight length [s] of each run (default 20)")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=9000)
    ap.add_argument("--configs", default=",".join(CONFIGS), help=f"comma-separated subset of {list(CONFIGS)}")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    names = [c.strip() for c in args.configs.split(",") if c.strip()]
    unknown = [c for c in names if c not in CONFIGS]
    if unknown:
        ap.error(f"--configs: unknown {unknown}; known {list(CONFIGS)}")
    out = args.out or Path(tempfile.mkdtemp(prefix="ab_layout_"))
    out.mkdir(parents=True, exist_ok=True)
    runs: dict[str, list] = {c: [] for c in names}
    for k in range(1, args.rounds + 1):
        for c in names:
            runs[c].append(run_config(c, args.fps, args.seconds, args.seed, out, k))
    ref = runs[names[0]][0]["msi"]
    summary = {}
    for c, rs in runs.items():
        procs = sorted({p for r in rs for p in r["cpu_ms_per_frame"]})
        summary[c] = {
            "cpu_ms_per_frame_total": [r["cpu_ms_per_frame_total"] for r in rs],
            "cpu_ms_per_frame_total_median": statistics.median(r["cpu_ms_per_frame_total"] for r in rs),
            "cpu_ms_per_frame_median": {p: statistics.median(r["cpu_ms_per_frame"].get(p, 0.0) for r in rs)
                                        for p in procs},
            "msi_identical": all(r["msi"] == ref for r in rs),
        }
        s = summary[c]
        print(f"{c:<16} CPU ms/frame per round {s['cpu_ms_per_frame_total']}, median "
              f"{s['cpu_ms_per_frame_total_median']:.1f}; " + ", ".join(
                  f"{p} {v:.1f}" for p, v in s["cpu_ms_per_frame_median"].items())
              + f"; /ccisac/bs/msi identical to {names[0]} round 1: {s['msi_identical']}")
    (out / "ab_layout.json").write_text(json.dumps({"runs": runs, "summary": summary, "fps": args.fps,
                                                    "seconds": args.seconds, "seed": args.seed}, indent=2))
    print(f"-> {out / 'ab_layout.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
