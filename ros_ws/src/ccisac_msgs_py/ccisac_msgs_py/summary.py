"""Summarise a recorded run (an MCAP of the contract topics): the launcher's ``summary.json``.

All figures come from the recording alone, so the same summary can be made for any MCAP
(a live run, a replayed one, a DeepSense import):

* ``frames``: ground-truth instants (``/ccisac/truth``), ``duration_s`` between the first
  and last of them; ``topics``: message count per topic;
* ``detections`` (frames with a detection), ``vsi`` (valid VSI), ``esi_valid`` (valid ESI);
* ``mean_beams_per_slot`` and ``phase_fraction`` (search / track / lost / idle) over the
  beam decisions;
* ``latency_ms`` (``p50``, ``p99``, ``max``): capture stamp of a frame -> the recorder's
  receive time of that frame's beam decision (so it includes the last DDS hop, ~0.5 ms);
* ``dropped_frames``: truth instants that got no beam decision;
* ``esi_error_deg``: median |ESI - truth| in azimuth and elevation over valid ESI.
"""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np

from . import convert, topics
from .mcap_io import ReadReport, read_messages
from .types import ContractError, Phase


def json_safe(obj):
    """``obj`` ready for ``json.dumps``, recursively through dicts, lists and tuples (tuples become lists):
    every non-finite float (NaN, +-inf) becomes None (JSON has no NaN, so figures without data, e.g. the
    latency of a run with no beam decisions, are written as null), numpy scalars become Python numbers and
    dict keys strings (which ``json.dumps`` would reject or rename)."""
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, (np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def _percentile(values, q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else math.nan


def summarise(path: str | Path, *, allow_partial: bool = False) -> dict:
    """Read ``path`` once and return the summary dictionary (see the module docstring)."""
    report = ReadReport()
    counts: Counter = Counter()
    rejected: Counter = Counter()
    truth: dict[int, tuple[float, float]] = {}
    detections = vsi_valid = 0
    esi: list[tuple[int, float, float]] = []
    beams: list[int] = []
    phases: Counter = Counter()
    beam_stamps: set[int] = set()
    latency_ms: list[float] = []
    for rec in read_messages(path, allow_partial=allow_partial, report=report):
        counts[rec.topic] += 1
        decode = convert.DECODERS.get(rec.topic)
        if decode is None:
            continue
        try:
            obj = decode(rec.deserialize())
        except (ContractError, KeyError):
            rejected[rec.topic] += 1
            continue
        if rec.topic == topics.TRUTH.name:
            truth[obj.stamp_ns] = (obj.theta_rad, obj.phi_rad)
        elif rec.topic == topics.DETECTION.name:
            detections += int(obj.detected)
        elif rec.topic == topics.VSI.name:
            vsi_valid += int(obj.valid)
        elif rec.topic == topics.ESI.name and obj.valid:
            esi.append((obj.stamp_ns, obj.theta_rad, obj.phi_rad))
        elif rec.topic == topics.BEAM.name:
            beams.append(obj.beams_scanned)
            phases[obj.phase] += 1
            beam_stamps.add(obj.stamp_ns)
            latency_ms.append((rec.log_time_ns - obj.stamp_ns) / 1e6)
    stamps = sorted(truth)
    n_beam = sum(phases.values())
    errs = [
        (abs(math.degrees(th - truth[s][0])), abs(math.degrees(ph - truth[s][1]))) for s, th, ph in esi if s in truth
    ]
    return {
        "source": str(path),
        "partial": report.partial,
        "read_error": report.error,
        "frames": len(stamps),
        "duration_s": (stamps[-1] - stamps[0]) / 1e9 if len(stamps) > 1 else 0.0,
        "topics": dict(sorted(counts.items())),
        "rejected": dict(sorted(rejected.items())),
        "detections": detections,
        "vsi": vsi_valid,
        "esi_valid": len(esi),
        "mean_beams_per_slot": float(np.mean(beams)) if beams else math.nan,
        "phase_fraction": {p.name.lower(): (phases[p] / n_beam if n_beam else 0.0) for p in Phase},
        "latency_ms": {
            "p50": _percentile(latency_ms, 50),
            "p99": _percentile(latency_ms, 99),
            "max": max(latency_ms) if latency_ms else math.nan,
        },
        "dropped_frames": sum(1 for s in stamps if s not in beam_stamps) if beams else len(stamps),
        "esi_error_deg": {
            "az_median": float(np.median([e[0] for e in errs])) if errs else math.nan,
            "el_median": float(np.median([e[1] for e in errs])) if errs else math.nan,
        },
    }
