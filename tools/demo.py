#!/usr/bin/env python3
"""`make demo`: run the default CC-ISAC graph and summarise it.

Until every piece of the graph is installed this prints which executables are still
missing and exits 1, so `make demo` never pretends to have run a graph it does not have.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

PREFIX = Path(sys.prefix)
#: What the graph needs (package, executable), in pipeline order.
GRAPH = [
    ("ccisac_camera", "scene_node"),
    ("ccisac_camera", "camera_node"),
    ("ccisac_bs", "v2eda_node"),
    ("ccisac_bs", "bs_node"),
    ("ccisac_msgs_py", "recorder_node"),
    ("ccisac_bs", "ccisac-launch"),
]


def main() -> int:
    missing = [f"{pkg}/{exe}" for pkg, exe in GRAPH if not os.access(PREFIX / "lib" / pkg / exe, os.X_OK)]
    if missing:
        print("make demo: the CC-ISAC graph is not complete yet; missing executables:")
        for m in missing:
            print(f"  - {m}")
        print("What exists today: `make test`, `ccisac-topics` (the topic contract), `ccisac-echo` (watch topics).")
        return 1
    out = Path("runs/latest")
    cmd = [str(PREFIX / "lib" / "ccisac_bs" / "ccisac-launch"), "--out", str(out), *sys.argv[1:]]
    return subprocess.call(cmd)


if __name__ == "__main__":
    raise SystemExit(main())
