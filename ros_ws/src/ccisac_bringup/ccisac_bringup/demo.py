"""``ccisac-demo`` (``make demo``): run the default CC-ISAC graph and summarise it.

Until every piece of the graph is installed this prints which executables are still
missing and exits 1, so `make demo` never pretends to have run a graph it does not have.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from ccisac_bs.scanning import HIERARCHICAL_SCANS_PER_LEVEL
from ccisac_msgs_py import cli

from .launcher.graph import GRAPH, executable

#: The launcher and the offline evaluation (package, executable).
LAUNCHER = ("ccisac_bringup", "ccisac-launch")
EVALUATE = ("ccisac_bringup", "ccisac-eval")


def needed() -> list[tuple[str, str]]:
    """What the graph needs (package, executable), in pipeline order (sources first: the reverse of the
    launcher's start order), then the launcher."""
    return [*((spec.package, spec.name) for spec in reversed(GRAPH)), LAUNCHER]


def main(argv: list[str] | None = None) -> int:
    try:
        missing = [f"{pkg}/{exe}" for pkg, exe in needed() if not os.access(executable(pkg, exe), os.X_OK)]
    except FileNotFoundError as exc:  # no ament index knows the package (graph.ExecutableNotFound says why)
        return cli.fail("ccisac-demo", exc)
    if missing:
        print("make demo: the CC-ISAC graph is not complete yet; missing executables:")
        for m in missing:
            print(f"  - {m}")
        print("What exists today: `make test`, `ccisac-topics` (the contract), `ccisac-topic-echo` (watch topics).")
        return 1
    parser = cli.ArgumentParser(
        prog="ccisac-demo",
        description="Run the default CC-ISAC graph with ccisac-launch, print its summary and the offline "
        "re-run of every tracker (ccisac-eval).",
        epilog="Every other flag passes through to ccisac-launch (see ccisac-launch --help); "
        "default: --duration 30.",
    )
    parser.add_argument("--out", type=Path, default=Path("runs/latest"), help="output directory")
    ns, args = parser.parse_known_args(sys.argv[1:] if argv is None else argv)
    out: Path = ns.out
    args = args or ["--duration", "30"]
    cmd = [str(executable(*LAUNCHER)), "--out", str(out), *args]
    print(f"make demo: running the CC-ISAC graph ({' '.join(args)}); output in {out}/", flush=True)
    rc = subprocess.call(cmd)
    summary_path = out / "summary.json"
    if not summary_path.is_file():
        print("make demo: no summary was written; see", out / "launch.log")
        return rc or 1
    print_summary(json.loads(summary_path.read_text()), out)
    evaluate = executable(*EVALUATE)
    if rc == 0 and os.access(evaluate, os.X_OK):
        ev = subprocess.run([str(evaluate), str(out / "graph.mcap"), "--out", str(out / "eval")],
                            capture_output=True, text=True)
        metrics = out / "eval" / "metrics.json"
        if ev.returncode == 0 and metrics.is_file():
            rmse = json.loads(metrics.read_text()).get("rmse_deg", {})
            print("  angle RMSE [deg] of each tracker re-run offline on this recording (ccisac-eval):")
            for method, r in rmse.items():
                az, el = r.get("az"), r.get("el")
                if az is not None and el is not None:
                    print(f"    {method:<14} azimuth {az:.3f}  elevation {el:.3f}")
            print(f"  full report: {out / 'eval' / 'report.md'}")
        else:
            print(f"  ccisac-eval failed: {ev.stderr.strip()[-300:]}")
    return rc


def print_summary(s: dict, out: Path) -> None:
    """A short human summary of a run (summary.json of ccisac-launch)."""
    level = s.get("level") or 4
    frames = s.get("frames", 0)
    pf = s.get("phase_fraction", {})
    beams = s.get("mean_beams_per_slot")
    lat = s.get("latency_ms", {})
    err = s.get("esi_error_deg", {})
    hier = HIERARCHICAL_SCANS_PER_LEVEL * level

    def num(x, fmt="{:.2f}"):
        return "n/a" if x is None else fmt.format(x)

    print()
    print(f"  frames            {frames} over {num(s.get('duration_s'), '{:.1f}')} s "
          f"({s.get('dropped_frames', 0)} without a beam decision)")
    print(f"  detections        {s.get('detections', 0)}   VSI {s.get('vsi', 0)}   valid ESI {s.get('esi_valid', 0)}")
    print("  phase fraction    " + "  ".join(f"{k} {100 * v:.0f}%" for k, v in pf.items()))
    print(f"  beams per slot    {num(beams)}  (hierarchical search at s={level}: {hier:.1f} per slot)")
    print(f"  ESI error         azimuth {num(err.get('az_median'), '{:.3f}')} deg, "
          f"elevation {num(err.get('el_median'), '{:.3f}')} deg (median, vs truth)")
    print(f"  latency           capture -> beam decision p50 {num(lat.get('p50'))} ms, p99 {num(lat.get('p99'))} ms")
    print(f"  node exit codes   {s.get('node_exit_codes')}")
    print()
    print(f"  MCAP              {out / 'graph.mcap'}  (rosbag2-compatible: profile ros2, cdr)")
    print("  open it in Foxglove (File > Open local file), or on a ROS 2 install:")
    print(f"    ros2 bag info {out / 'graph.mcap'}   /   ros2 bag play {out / 'graph.mcap'}")
    print(f"  or replay it here: ccisac-replay {out / 'graph.mcap'}")


if __name__ == "__main__":
    raise SystemExit(main())
