"""Metrics of the paper's Sec. VI on arrays of predictions and truth (pure numpy; no rclpy).

* :func:`geometric_scans`: for each sample, the slot's scan around the predicted angle's
  beam (eq. (12)-(13), then the hierarchical fallback) with the *geometric* hit criterion
  (the UAV's (psi_h, psi_v) lies in the beam's cell): the paper's Fig. 10 / Table 2 / Table 3
  definition, through the very scanner the BS runs (``scanning.scan``).
* :func:`scan_statistics`: hit rate of each candidate set I1..I4 and of a miss (Fig. 10 a),
  the cumulative top-k (Fig. 10 b), and the mean overhead in the three accountings of
  ``scanning.overheads`` (simulation count, eq. (over), the authors' formula).
* :func:`rmse_deg`: azimuth / elevation RMSE [deg] (Fig. 8-9, the authors' logged RMSEs).
* :func:`comm_time_ms`: mean T_sens / T_comm per half-frame for the per-slot beam counts,
  paper numerology and 3GPP FR2 case D (Fig. 11).
"""

from __future__ import annotations

import math

import numpy as np

from ccisac_bs.codebook import Beam
from ccisac_bs.resources import fr2_times, paper_times_ms
from ccisac_bs.scanning import HIERARCHICAL_SCANS_PER_LEVEL, ScanResult, geometric_illuminator, overheads, scan
from ccisac_msgs_py import frames
from ccisac_msgs_py.types import ScanStage

STAGES = (ScanStage.I1, ScanStage.I2, ScanStage.I3, ScanStage.I4)


def geometric_scans(pred_theta, pred_phi, true_theta, true_phi, level: int) -> list[ScanResult]:
    """One scan per sample: around the beam of the prediction, hit = the truth's cell. Angles [rad], (N,)."""
    pt, pp, tt, tp = (np.asarray(a, dtype=float).reshape(-1) for a in (pred_theta, pred_phi, true_theta, true_phi))
    if not len(pt) == len(pp) == len(tt) == len(tp):
        raise ValueError(f"angles: expected four arrays of one length, got {len(pt)}, {len(pp)}, {len(tt)}, {len(tp)}")
    psi_h, psi_v = frames.spatial_frequencies(tt, tp)
    return [
        scan(Beam.from_angles(a, b, level), geometric_illuminator(float(h), float(v)))
        for a, b, h, v in zip(pt, pp, psi_h, psi_v)
    ]


def scan_statistics(results: list[ScanResult]) -> dict:
    """Fig. 10 (a)(b) and the three overhead accountings, averaged over the slots."""
    n = len(results)
    if n == 0:
        raise ValueError("results: expected at least one scan")
    stage = np.array([int(r.stage) for r in results])
    rates = {s.name: float(np.mean(stage == int(s))) for s in STAGES}
    rates["miss"] = float(np.mean(~np.isin(stage, [int(s) for s in STAGES])))
    cum = np.cumsum([rates[s.name] for s in STAGES]).tolist()
    ov = [overheads(r) for r in results]
    return {
        "hit_rates": rates,
        "top_k": {f"top{i + 1}": float(c) for i, c in enumerate(cum)},
        "overhead": {
            "simulation": float(np.mean([o.simulation for o in ov])),
            "paper_eq": float(np.mean([o.paper for o in ov])),
            "authors_eq": float(np.mean([o.authors for o in ov])),
        },
        "hierarchical_baseline": HIERARCHICAL_SCANS_PER_LEVEL * results[0].level,
        "slots": n,
    }


def rmse_deg(pred_theta, pred_phi, true_theta, true_phi) -> dict:
    """Root-mean-square error in azimuth and elevation [deg]; NaN for no samples."""
    pt, pp, tt, tp = (np.asarray(a, dtype=float).reshape(-1) for a in (pred_theta, pred_phi, true_theta, true_phi))
    if len(pt) == 0:
        return {"az": math.nan, "el": math.nan, "n": 0}
    d_az = np.angle(np.exp(1j * (pt - tt)))  # wrapped difference
    return {
        "az": float(np.degrees(np.sqrt(np.mean(d_az**2)))),
        "el": float(np.degrees(np.sqrt(np.mean((pp - tp) ** 2)))),
        "n": int(len(pt)),
    }


def comm_time_ms(beams_per_slot) -> dict:
    """Mean T_sens and T_comm [ms] per 5 ms half-frame for per-slot beam counts, both numerologies."""
    beams = [int(b) for b in np.asarray(beams_per_slot).reshape(-1)]
    paper = np.array([paper_times_ms(b) for b in beams]) if beams else np.zeros((0, 2))
    fr2 = [fr2_times(b) for b in beams]
    return {
        "paper": {"t_sens_ms": float(paper[:, 0].mean()) if beams else math.nan,
                  "t_comm_ms": float(paper[:, 1].mean()) if beams else math.nan},
        "fr2": {"t_sens_ms": float(np.mean([f.t_sens_ms for f in fr2])) if beams else math.nan,
                "t_comm_ms": float(np.mean([f.t_comm_ms for f in fr2])) if beams else math.nan},
    }
