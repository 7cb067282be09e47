"""The offline engine is the lockstep graph without DDS: one seed and config give the same slots, record by record.

The lockstep graph (``ccisac-launch --clock lockstep``) runs every node as its own process on simulated time;
the engine (``ccisac_bringup.engine.closed_loop``) calls the same cores in the same order in one process. Both
start from the nodes' YAML defaults with the same flags, so every record of every frame must be equal:
truth, VSI, ESI, MSI, beam decision and resources, compared field by field (NaN equal to NaN).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from ccisac_bringup.engine.closed_loop import run_closed_loop
from ccisac_bringup.engine.record_io import record_to_dict
from ccisac_bringup.launcher.graph import FLAG_PARAMS
from ccisac_bringup.study.recording import slot_records
from ccisac_bs.training.datasets import decode_recording
from ccisac_msgs_py import topics

#: One short lockstep flight with latency-true physics at a fine level (the slots search, track and scan
#: several beams, so the comparison covers the tracker, the predictor and the dwells).
FLAGS = {"seed": 7, "fps": 10.0, "duration": 3.0, "level": 6}
LATENCY_MS = 33.0
LAUNCH = [sys.executable, "-m", "ccisac_bringup.launcher"]


def _overrides() -> dict[str, dict]:
    out: dict[str, dict] = {}
    for flag, value in FLAGS.items():
        for node, key in FLAG_PARAMS[flag]:
            out.setdefault(node, {})[key] = value
    out.setdefault("bs_node", {})["latency_ms"] = LATENCY_MS
    return out


def _plain(d):
    """A record as JSON text with NaN spelled out, so NaN fields compare equal."""
    def fix(x):
        if isinstance(x, float) and math.isnan(x):
            return "NaN"
        if isinstance(x, dict):
            return {k: fix(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [fix(v) for v in x]
        return x

    return json.dumps(fix(d), sort_keys=True)


@pytest.fixture(scope="module")
def graph_records(tmp_path_factory):
    out = tmp_path_factory.mktemp("lockstep")
    args = ["--clock", "lockstep", "--latency-ms", str(LATENCY_MS), "--out", str(out)]
    for flag, value in FLAGS.items():
        args += [f"--{flag.replace('_', '-')}", str(value)]
    r = subprocess.run([*LAUNCH, *args], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    by_topic, _rejected = decode_recording(out / "graph.mcap", (topics.BEAM, topics.MSI, topics.RESOURCES),
                                           strict=True, allow_partial=False)
    records, bad = slot_records(by_topic)
    assert bad == 0
    return records


def test_the_engine_gives_the_lockstep_graphs_slots_record_by_record(graph_records):
    engine = run_closed_loop(_overrides())
    n = int(round(FLAGS["duration"] * FLAGS["fps"]))
    assert len(engine) == n, "the engine decides every frame"
    assert len(graph_records) == n, "lockstep drops no frame"
    assert [r.stamp_ns for r in graph_records] == [r.stamp_ns for r in engine]
    phases = {r.beam.phase.name for r in engine}
    assert "TRACK" in phases and sum(r.beam.beams_scanned for r in engine) > n, "the run exercises the tracker"
    for g, e in zip(graph_records, engine):
        gd, ed = record_to_dict(g), record_to_dict(e)
        for part in ("truth", "vsi", "esi", "msi", "beam", "resources"):
            assert _plain(gd[part]) == _plain(ed[part]), f"frame {e.frame_index} ({e.stamp_ns} ns): {part} differs"
