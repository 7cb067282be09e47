"""Closed-loop metrics of a run: what the system itself achieved, slot by slot (docs/paper.md, "Two protocols").

The paper's protocol (``recording.evaluate``, paper Sec. VI) scores every estimator on windows chosen
with the truth: each ESI is a dwell on the beam that contains the truth, a hit is geometric (the truth's
cell, eq. (12)) and only complete windows count. A closed-loop run is the system: the BS illuminates
the beams its own tracker chose (``ccisac_bs.tracker``), a hit is physical (CFAR + the angle gate of
``radar.EchoSimulator.dwell``), a miss costs a re-search, vision gaps send the predictor to its Echo-only
fallback (Sec. V-B), and no frame is left out. :func:`closed_loop_metrics` reads such a run as a list of
``engine.records.SlotRecord`` (the live graph via ``ccisac-eval``, the offline engine via ``ccisac-paper``).

Definitions (the phase is ``BeamDecision.phase``: the phase the slot *ran* in, set by the tracker
before the slot; ``hit`` is whether the slot's scan found the UAV, after which the tracker is in TRACK):

* a slot's phase: ``SEARCH`` = a VSI-guided search (I1 -> I4 around the VSI's beam, eq. (13), then the
  hierarchical fallback) from IDLE or LOST; ``TRACK`` = the predictor's scan while a track is held;
  ``LOST`` = the Echo-only re-scan from the history without a VSI; ``IDLE`` = nothing illuminated;
* ``search_beams`` / ``track_beams`` / ``lost_beams``: mean ``BeamDecision.beams_scanned`` over the
  SEARCH / TRACK / LOST slots (None without such a slot); ``beams_per_slot``: over every slot (IDLE's
  zeros included);
* ``track_fraction``: TRACK slots / slots (a frame is *in track* when its slot ran in TRACK: the UAV was
  held when the frame arrived); ``hit_fraction``: slots whose scan found the UAV / slots;
  ``phase_fraction``: the four phases' shares;
* a *loss*: a TRACK slot whose scan missed (the transition TRACK -> LOST, or -> IDLE when the tracker
  keeps no lost slots); ``losses_per_min``: losses per minute of flight, the flight's duration being
  its stamp span plus one ``frame_period_s`` per flight (= slots x ``frame_period_s`` without gaps);
* a *reacquisition* starts at a loss slot, or at the slot of a frame where the UAV enters the camera's
  view (``UAVTruth.in_view`` true after a false, or at a flight's first slot) when that slot is not in
  TRACK and none is open; it ends at the first slot (the start slot included) whose scan hits. Its
  time is ``stamp(hit) - stamp(start) + frame_period_s``: from the start of the event's slot to the
  start of the first slot in track. A UAV found in the slot it entered the view in costs one frame
  period, a loss re-found by the next slot two. An entry into the view while one is open does not
  restart it. ``reacquire_ms_p50`` / ``_p95`` are over the ended ones; ``counts.reacquire_unresolved``
  counts those still open at the end of their flight (excluded from the percentiles);
* ``rmse_deg`` {``az``, ``el``, ``n``}: the MSI angle against the truth's BS angles
  (``ccisac_msgs_py.frames.enu_to_bs_polar`` of the position at capture) over every TRACK slot with a
  valid MSI (azimuth difference wrapped; ``study.metrics.rmse_deg``); ``rmse_deg_fov``: the same over those
  whose truth lies in the camera's FoV window (``frames.FOV_WINDOW``, the window the learned models normalise
  to and the paper's protocol keeps: the comparable figure); ``esi_rmse_deg``: the valid ESI against the same
  truth, every slot;
* ``t_comm_ms`` / ``t_comm_fr2_ms``: mean ``SlotResources.t_comm_paper_ms`` / ``t_comm_fr2_ms`` over every
  slot (one 5 ms half-frame per slot; paper numerology, Sec. III-E eq. (22)); ``t_sens_ms``: the paper
  numerology's sensing time;
* ``fallback_fraction``: TRACK slots whose MSI fell back to Echo-only (``MSI.fallback``) / TRACK slots;
  ``vision_gap_fraction``: slots without a valid VSI / slots;
* ``counts``: slots, flights, per-phase slots, hits, losses, hierarchical slots (the scan ended in the
  hierarchical fallback), vision-gap and fallback slots, in-view slots, TRACK slots with a valid MSI in the FoV
  window, reacquisitions, unresolved.

Records are grouped by ``UAVTruth.flight_id`` (first appearance order; the given order within a
flight, which is frame order), so reacquisitions never span two flights. Pure numpy, no rclpy or torch.
JSON-ready without NaN (``ccisac_msgs_py.summary.json_safe``): a metric without samples is None.
"""

from __future__ import annotations

import math

import numpy as np

from ccisac_msgs_py import frames
from ccisac_msgs_py.summary import json_safe
from ccisac_msgs_py.types import Phase, ScanStage

#: The phases' keys in ``phase_fraction`` / ``counts`` (``types.Phase``).
PHASE_KEYS = {Phase.IDLE: "idle", Phase.SEARCH: "search", Phase.TRACK: "track", Phase.LOST: "lost"}


def _mean(values) -> float | None:
    return float(np.mean(values)) if len(values) else None


def _pct(values, q: float) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


def _by_flight(records) -> list[list]:
    groups: dict[int, list] = {}
    for r in records:
        groups.setdefault(int(r.truth.flight_id), []).append(r)
    return list(groups.values())


def reacquisition_times_s(flight: list, frame_period_s: float) -> tuple[list[float], int]:
    """(times [s] of the ended reacquisitions of one flight's records, count still open at its end)."""
    times: list[float] = []
    start: int | None = None  # stamp [ns] of the open reacquisition's first slot
    prev_in_view = False
    for r in flight:
        phase, hit = r.beam.phase, r.beam.hit
        entered = bool(r.truth.in_view) and not prev_in_view
        prev_in_view = bool(r.truth.in_view)
        if start is None:
            if phase is Phase.TRACK and not hit:
                start = r.stamp_ns  # a loss; the re-search starts with the next slot
                continue
            if entered and phase is not Phase.TRACK:
                start = r.stamp_ns
        if start is not None and hit:
            times.append((r.stamp_ns - start) / 1e9 + frame_period_s)
            start = None
    return times, int(start is not None)


def closed_loop_metrics(records: list, frame_period_s: float) -> dict:
    """The closed-loop metrics of one run (module docstring); ``records``: ``SlotRecord`` in frame order,
    one or more flights; ``frame_period_s``: the time between two slots [s] (> 0)."""
    from .metrics import rmse_deg

    if not (frame_period_s > 0 and math.isfinite(frame_period_s)):
        raise ValueError(f"frame_period_s: expected a positive number of seconds, got {frame_period_s!r}")
    records = list(records)
    n = len(records)
    phase = np.array([int(r.beam.phase) for r in records], dtype=int)
    beams = np.array([int(r.beam.beams_scanned) for r in records], dtype=float)
    hit = np.array([bool(r.beam.hit) for r in records], dtype=bool)
    is_ = {p: phase == int(p) for p in PHASE_KEYS}
    track = is_[Phase.TRACK]
    vision = np.array([r.vsi is not None and r.vsi.valid for r in records], dtype=bool)
    fallback = np.array([r.msi.valid and r.msi.fallback for r in records], dtype=bool)
    in_view = np.array([bool(r.truth.in_view) for r in records], dtype=bool)
    hier = np.array([r.beam.stage is ScanStage.HIERARCHICAL for r in records], dtype=bool)
    losses = int(np.sum(track & ~hit))

    flights = _by_flight(records)
    duration_s = sum((f[-1].stamp_ns - f[0].stamp_ns) / 1e9 + frame_period_s for f in flights)
    reacq, unresolved = [], 0
    for f in flights:
        t, u = reacquisition_times_s(f, frame_period_s)
        reacq += t
        unresolved += u
    reacq_ms = np.array(reacq) * 1e3

    def truth_angles(rows):
        pos = np.array([records[i].truth.position_enu_m for i in rows], dtype=float).reshape(-1, 3)
        theta, phi, _ = frames.enu_to_bs_polar(pos)
        return theta, phi

    rm = [i for i in range(n) if track[i] and records[i].msi.valid]
    tt, tp = truth_angles(rm)
    rmse = rmse_deg([records[i].msi.theta_rad for i in rm], [records[i].msi.phi_rad for i in rm], tt, tp)
    fov = np.asarray(frames.FOV_WINDOW.contains(tt, tp), dtype=bool).reshape(-1)
    rf = [i for i, ok in zip(rm, fov) if ok]
    rmse_fov = rmse_deg([records[i].msi.theta_rad for i in rf], [records[i].msi.phi_rad for i in rf], tt[fov], tp[fov])
    re = [i for i in range(n) if records[i].esi.valid]
    et, ep = truth_angles(re)
    esi_rmse = rmse_deg([records[i].esi.theta_rad for i in re], [records[i].esi.phi_rad for i in re], et, ep)

    counts = {"slots": n, "flights": len(flights), **{f"{k}_slots": int(is_[p].sum()) for p, k in PHASE_KEYS.items()},
              "hits": int(hit.sum()), "losses": losses, "hierarchical_slots": int(hier.sum()),
              "vision_gap_slots": int(np.sum(~vision)), "fallback_slots": int(np.sum(fallback & track)),
              "in_view_slots": int(in_view.sum()), "track_slots_in_fov": int(fov.sum()),
              "reacquisitions": len(reacq), "reacquire_unresolved": unresolved}
    out = {
        "search_beams": _mean(beams[is_[Phase.SEARCH]]),
        "track_beams": _mean(beams[track]),
        "lost_beams": _mean(beams[is_[Phase.LOST]]),
        "beams_per_slot": _mean(beams),
        "track_fraction": float(track.mean()) if n else None,
        "hit_fraction": float(hit.mean()) if n else None,
        "phase_fraction": {k: (float(is_[p].mean()) if n else None) for p, k in PHASE_KEYS.items()},
        "losses_per_min": losses / (duration_s / 60.0) if duration_s > 0 else None,
        "reacquire_ms_p50": _pct(reacq_ms, 50),
        "reacquire_ms_p95": _pct(reacq_ms, 95),
        "rmse_deg": rmse,
        "rmse_deg_fov": rmse_fov,
        "esi_rmse_deg": esi_rmse,
        "t_comm_ms": _mean([r.resources.t_comm_paper_ms for r in records]),
        "t_comm_fr2_ms": _mean([r.resources.t_comm_fr2_ms for r in records]),
        "t_sens_ms": _mean([r.resources.t_sens_paper_ms for r in records]),
        "fallback_fraction": float(np.mean(fallback[track])) if track.any() else None,
        "vision_gap_fraction": float(np.mean(~vision)) if n else None,
        "duration_s": float(duration_s),
        "frame_period_s": float(frame_period_s),
        "counts": counts,
    }
    return json_safe(out)


__all__ = ["PHASE_KEYS", "closed_loop_metrics", "reacquisition_times_s"]
