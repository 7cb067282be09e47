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
* :func:`cell_distance`, :func:`vsi_causes`, :func:`vsi_tail`: where the VSI's large errors come from
  (docs/models.md "The VSI tail"): the error quantiles, the share of frames whose VSI beam is more than
  1, 2 or 4 cells (Chebyshev distance of the eq. (12) indices) from the truth's at each level s, and each
  such frame attributed to its first cause of :data:`TAIL_CAUSES`.
"""

from __future__ import annotations

import math

import numpy as np

from ccisac_bs.codebook import Beam, beam_index
from ccisac_bs.resources import fr2_times, paper_times_ms
from ccisac_bs.scanning import (
    HIERARCHICAL_SCANS_PER_LEVEL,
    ScanResult,
    geometric_illuminator,
    geometric_posterior_scans,
    overheads,
    scan,
)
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


# --- the VSI tail (docs/models.md "The VSI tail") ----------------------------------------------------------

#: Causes of a VSI error, in the order a frame is attributed (the first that applies):
#: ``truth_outside_window``: the true direction lies outside the FoV window V2EDA normalises to;
#: ``false_detection``: a detection with the UAV not in view, or IoU with the truth box < :data:`FALSE_DETECTION_IOU`;
#: ``mixed_up_flight``: one of the first :data:`MIXUP_SAMPLES` samples of a flight whose VSI lies closer to the
#: previous flight's last truth than to its own (a VSI of the previous flight's image);
#: ``truncated_box``: the truth box touches the image edge (the UAV is cut by the frame);
#: ``occlusion``: the visible fraction of the UAV is below :data:`OCCLUDED_BELOW` (box not truncated; only where
#: the visible fraction is known);
#: ``regression``: none of these: a clean input, the regression's own error.
TAIL_CAUSES = ("truth_outside_window", "false_detection", "mixed_up_flight", "truncated_box", "occlusion",
               "regression")
#: IoU with the truth box below which a detection is false (documented choice: a box that barely overlaps the UAV).
FALSE_DETECTION_IOU = 0.1
#: Samples at the start of a flight checked for a VSI of the previous flight (documented choice).
MIXUP_SAMPLES = 3
#: Visible fraction below which an untruncated UAV counts as occluded (documented choice: 5 % hidden).
OCCLUDED_BELOW = 0.95
#: Distance [normalised image units] from the image edge within which a box is truncated (documented choice:
#: about one pixel of the 640-pixel image).
EDGE_TOLERANCE = 2e-3
#: The tail thresholds: cells of Chebyshev distance (metrics.json ``beyond_<k>_cell(s)``).
TAIL_CELLS = (1, 2, 4)


def cell_distance(pred_theta, pred_phi, true_theta, true_phi, level: int) -> np.ndarray:
    """(N,) Chebyshev distance [cells] between the eq. (12) beams of the prediction and of the truth at ``level``
    (0: the same beam; 1: a neighbour, I2 or I3; 2: I4 or a corner of the 5 x 5 block). Angles [rad], (N,)."""
    ph, pv = frames.spatial_frequencies(np.asarray(pred_theta, float), np.asarray(pred_phi, float))
    th, tv = frames.spatial_frequencies(np.asarray(true_theta, float), np.asarray(true_phi, float))
    dh = np.abs(beam_index(ph, level)[0] - beam_index(th, level)[0])
    dv = np.abs(beam_index(pv, level)[0] - beam_index(tv, level)[0])
    return np.maximum(dh, dv)


def _angle_dist(t1, p1, t2, p2) -> np.ndarray:
    return np.hypot(np.angle(np.exp(1j * (np.asarray(t1) - np.asarray(t2)))), np.asarray(p1) - np.asarray(p2))


def vsi_causes(vsi: np.ndarray, truth: np.ndarray, flight_id: np.ndarray, frame_index: np.ndarray,
               in_view: np.ndarray, iou: np.ndarray, truth_box: np.ndarray,
               visible_fraction: np.ndarray | None = None, previous_truth: np.ndarray | None = None,
               window: frames.AngleWindow = frames.FOV_WINDOW) -> np.ndarray:
    """(N,) index into :data:`TAIL_CAUSES` of every frame with a VSI (the first cause that applies).

    ``vsi``, ``truth`` (N, >= 2) [rad]; ``flight_id``, ``frame_index`` (N,); ``in_view`` (N,) bool (camera truth);
    ``iou`` (N,) of the detection with the truth box (0 where not in view); ``truth_box`` (N, 4) normalised
    centre-size; ``visible_fraction`` (N,) in [0, 1] or None (unknown: no frame is called occluded);
    ``previous_truth`` (N, >= 2) [rad]: the last truth of the flight before each frame's flight (NaN where none),
    None: no frame is a mixed-up flight."""
    vsi, truth = np.asarray(vsi, float), np.asarray(truth, float)
    n = len(vsi)
    cause = np.full(n, len(TAIL_CAUSES) - 1)
    box = np.asarray(truth_box, float).reshape(n, 4)
    lo, hi = box[:, :2] - box[:, 2:] / 2, box[:, :2] + box[:, 2:] / 2
    at_edge = (lo <= EDGE_TOLERANCE).any(axis=1) | (hi >= 1 - EDGE_TOLERANCE).any(axis=1)
    truncated = np.asarray(in_view, bool) & at_edge
    tests = [
        ~window.contains(truth[:, 0], truth[:, 1]),
        ~np.asarray(in_view, bool) | (np.asarray(iou, float) < FALSE_DETECTION_IOU),
        np.zeros(n, bool),
        truncated,
        np.zeros(n, bool) if visible_fraction is None else np.asarray(visible_fraction, float) < OCCLUDED_BELOW,
    ]
    if previous_truth is not None:
        prev = np.asarray(previous_truth, float)
        known = np.all(np.isfinite(prev[:, :2]), axis=1)
        near_prev = np.zeros(n, bool)
        near_prev[known] = (_angle_dist(vsi[known, 0], vsi[known, 1], prev[known, 0], prev[known, 1])
                            < _angle_dist(vsi[known, 0], vsi[known, 1], truth[known, 0], truth[known, 1]))
        tests[2] = (np.asarray(frame_index) < MIXUP_SAMPLES) & near_prev
    for i in reversed(range(len(tests))):  # the first cause that applies wins
        cause = np.where(tests[i], i, cause)
    return cause


def previous_flight_truth(flight_id: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(N, 2) for rows sorted by (flight, frame): the last truth [rad] of the flight before each row's flight in the
    table (NaN for the first flight)."""
    fid = np.asarray(flight_id)
    out = np.full((len(fid), 2), np.nan)
    starts = np.flatnonzero(np.r_[True, fid[1:] != fid[:-1]])
    for k, a in enumerate(starts):
        b = starts[k + 1] if k + 1 < len(starts) else len(fid)
        if a > 0:
            out[a:b] = np.asarray(truth, float)[a - 1, :2]
    return out


def _quantiles(x: np.ndarray) -> dict:
    if not len(x):
        return {"p50": None, "p90": None, "p99": None, "max": None}
    q = np.percentile(x, [50, 90, 99])
    return {"p50": float(q[0]), "p90": float(q[1]), "p99": float(q[2]), "max": float(np.max(x))}


def vsi_tail(vsi: np.ndarray, truth: np.ndarray, cause: np.ndarray, levels, *, occlusion_known: bool = True) -> dict:
    """The VSI tail (metrics.json ``vsi_tail``) of N frames with a VSI: ``vsi``, ``truth`` (N, >= 2) [rad], ``cause``
    (N,) of :func:`vsi_causes`. Returns ``n``, ``error_deg`` (az / el: p50, p90, p99, max of the absolute error),
    ``causes`` (count per cause over every frame), ``occlusion_known``, and per level ``s<k>``: ``beyond_1_cell``,
    ``beyond_2_cells``, ``beyond_4_cells`` (shares of the N frames), ``cell_distance`` quantiles and, per
    threshold, ``causes_beyond_<k>`` (count per cause among those frames)."""
    vsi, truth, cause = np.asarray(vsi, float), np.asarray(truth, float), np.asarray(cause)
    n = len(vsi)
    count = lambda mask: {c: int(np.sum(cause[mask] == i)) for i, c in enumerate(TAIL_CAUSES)}  # noqa: E731
    out = {"n": int(n), "occlusion_known": bool(occlusion_known),
           "error_deg": {"az": _quantiles(np.degrees(np.abs(np.angle(np.exp(1j * (vsi[:, 0] - truth[:, 0])))))),
                         "el": _quantiles(np.degrees(np.abs(vsi[:, 1] - truth[:, 1])))},
           "causes": count(np.ones(n, bool))}
    for s in levels:
        d = cell_distance(vsi[:, 0], vsi[:, 1], truth[:, 0], truth[:, 1], int(s)) if n else np.zeros(0, int)
        lv = {"cell_distance": _quantiles(d.astype(float))}
        for k in TAIL_CELLS:
            name = f"beyond_{k}_cell" + ("s" if k > 1 else "")
            lv[name] = float(np.mean(d > k)) if n else None
            lv[f"causes_{name}"] = count(d > k)
        out[f"s{int(s)}"] = lv
    return out



def posterior_scans(pred_theta, pred_phi, true_theta, true_phi, level: int, posterior, mass_bound: float,
                    max_beams: int | None = None, then_diffusive: bool = False) -> list[ScanResult]:
    """:func:`geometric_scans` with the posterior-ordered scan: ``scanning.geometric_posterior_scans`` (per sample
    the cells of ``posterior``, a ``ccisac_bs.vsi.VsiPosterior``, around the prediction, most probable first,
    until the truth's cell or ``mass_bound`` of the mass, then (``then_diffusive``) eq. (13)'s remaining beams, then
    the hierarchical fallback). Angles [rad], (N,)."""
    return geometric_posterior_scans(pred_theta, pred_phi, true_theta, true_phi, level, posterior, mass_bound,
                                     max_beams, then_diffusive)
