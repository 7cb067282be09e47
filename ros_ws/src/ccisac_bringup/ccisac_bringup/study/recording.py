"""``ccisac-eval FILE.mcap [...] --out DIR``: offline evaluation of recorded runs (paper Sec. VI).

What it does
    * Reads the recordings (the contract topics) into one :class:`~ccisac_bs.training.datasets.FrameTable`
      in a single pass per file, through the reader and pairing of ``datasets`` (``decode_recording``
      non-strict and damage-tolerant, ``pair_frames``), plus the beam decisions
      (latency, live beam counts) and the camera truth box (detection quality). Flight ids of the
      k-th file are offset by ``k * FLIGHT_ID_STRIDE`` so flights of different files never merge.
    * Re-runs, on the recorded inputs: every tracking estimator (``Predictor.from_weights``; the KF tuned,
      ``kf``, and with the authors' settings, ``kf-authors``) on the
      recorded VSI/ESI windows (``mmfe_windows(complete=False)``: the robustness paths included);
      V2EDA and its ablations on the recorded (detection box, crop); the geometric scan of every
      method's prediction and of the recorded VSI at each codebook level (``evaluation``).
    * Measures the recorded closed loop itself (docs/paper.md, "Two protocols"): the ``engine.records.SlotRecord``
      of every frame the BS decided on, joined by header stamp from the truth, VSI, ESI, MSI, beam and resources
      topics (:func:`slot_records`), through ``closed_loop.closed_loop_metrics``:
      ``metrics.json["closed_loop"]["s<level>"][method]`` for the level and the method the recording ran
      (:func:`run_of`).
    * Writes ``DIR/metrics.json`` (no NaN: null), ``DIR/report.md`` (the paper's numbers of
      docs/reference.md section 1, from ``paper_reference``, beside ours; the closed loop beside the paper's
      protocol) and the PNG figures fig7, fig8, fig10, fig11, latency.

``source``: ``"deepsense"`` when every truth stamp of every file is below one day in nanoseconds
(the DeepSense importer stamps rows with the time of day since 00:00 UTC; the live graph stamps
with the wall clock since 1970), else ``"synthetic"``.

Exit status: 0 done; 2 a file is missing, truncated or corrupt (the message names the file and the
byte offset; nothing is written), unless ``--allow-partial``: then what is readable is evaluated and
``metrics.json`` / ``report.md`` say partial.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ccisac_msgs_py.types import Method

# The sections of the report, shared with ccisac-paper, print the paper's numbers (paper_reference) beside ours.
from .report import (
    closed_loop_method_name,
    closed_loop_section,
    closed_loop_text,
    comm_section,
    fmt,
    hit_rate_section,
    rmse_section,
    steering_section,
    tracking_section,
    vsi_tail_section,
)

#: Offset between the flight ids of successive input files.
FLIGHT_ID_STRIDE = 1_000_000
#: One day [ns]: truth stamps below it are the DeepSense importer's time of day (module docstring).
DAY_NS = 86_400 * 1_000_000_000
#: Every tracking method (``Method``), in the order of the tables and figures: Vision-only, the baselines on the
#: echo history (Echo-only, KF), then MMFE and its ablation. The order is the row order of report.md and the key
#: order of metrics.json / paper.json, so it is written out (the enum's order differs); the check below keeps it
#: equal to the registry.
METHODS = tuple(m.cli_name for m in (Method.VISION_ONLY, Method.ECHO_ONLY, Method.KF, Method.MMFE,
                                     Method.MMFE_NOFUSE))
if set(METHODS) != {m.cli_name for m in Method}:  # pragma: no cover - a Method added without a table row
    raise ImportError(f"recording.METHODS {METHODS} must list every ccisac_msgs_py.types.Method")
#: The KF with the authors' settings (Q = 1e-4 I, R = 1e-2; docs/reference.md section 2) beside the tuned ``kf``
#: (docs/models.md "Fair baselines"): a tracker of the tables, not a ``Method`` of the contract.
KF_AUTHORS = "kf-authors"
#: Every tracker of the tables: :data:`METHODS`, then the KF with the authors' settings.
TRACKERS = (*METHODS, KF_AUTHORS)
DEFAULT_LEVELS = (2, 3, 4, 5, 6)


class EvalInputError(Exception):
    """A recording that cannot be read (message names the file and the offset)."""


# --- reading -----------------------------------------------------------------------------------

def read_recording(path: Path, allow_partial: bool, flight_offset: int = 0) -> dict:
    """One pass over ``path`` (``datasets.decode_recording``): the FrameTable plus beams, truth boxes
    and the read report."""
    from ccisac_bs.training.datasets import decode_recording, pair_frames
    from ccisac_msgs_py import topics
    from ccisac_msgs_py.mcap_io import McapReadError, ReadReport

    beams: list[tuple[int, int, int, int]] = []  # (stamp, log_time, beams_scanned, phase)
    snr_db: list[float] = []  # of the valid ESI

    scan_mode: list[str | None] = [None]  # bs_node's config.scan_mode in the last diagnostics status that has it

    def collect(rec, value) -> None:
        if rec.topic == topics.BEAM.name:
            beams.append((value.stamp_ns, rec.log_time_ns, int(value.beams_scanned), int(value.phase)))
        elif rec.topic == topics.ESI.name and value.valid:
            snr_db.append(float(value.snr_db))

    def collect_diagnostics(rec) -> None:
        try:
            arr = rec.deserialize()
        except Exception:  # noqa: BLE001 - a damaged diagnostics record says nothing of the configuration
            return
        found = [kv.value for st in arr.status for kv in st.values if kv.key == topics.CONFIG_SCAN_MODE_KEY]
        if found:
            scan_mode[0] = found[-1]

    report = ReadReport()
    if not path.is_file():
        raise EvalInputError(f"{path}: no such file")
    try:
        by_topic, rejected = decode_recording(path, (topics.BEAM, topics.MSI, topics.RESOURCES), strict=False,
                                              allow_partial=allow_partial, report=report, on_message=collect,
                                              raw_topics=(topics.DIAGNOSTICS_TOPIC.name,),
                                              on_raw=collect_diagnostics)
    except McapReadError as exc:
        raise EvalInputError(str(exc)) from None
    table, extra = pair_frames(by_topic, flight_offset)
    slots, bad = slot_records(by_topic, flight_offset)
    return {"table": table, "truth_box": extra["truth_box"], "in_view": extra["in_view"],
            "visible_fraction": extra["visible_fraction"], "beams": beams,
            "snr_db": snr_db, "partial": report.partial, "error": report.error, "rejected": rejected + bad,
            "frames": len(table), "run": run_of(slots, scan_mode[0])}


def slot_records(by_topic: dict, flight_offset: int = 0) -> tuple[list, int]:
    """The closed loop of a recording: one ``engine.records.SlotRecord`` per frame the BS decided on, in stamp
    order, joined by header stamp (the frame's capture time) from the truth (Odometry + camera record), the
    VSI (None where none was recorded), and the ESI, MSI, beam and resources of bs_node. A frame that lacks
    one of bs_node's four records or the truth is no slot. Returns (records, truths that violate the contract
    once joined with their camera record: counted as rejected)."""
    from dataclasses import replace

    from ccisac_msgs_py import topics
    from ccisac_msgs_py.types import ContractError

    from ..engine.records import SlotRecord

    truth, cam = by_topic[topics.TRUTH.name], by_topic[topics.TRUTH_CAMERA.name]
    parts = [by_topic[t.name] for t in (topics.ESI, topics.MSI, topics.BEAM, topics.RESOURCES)]
    vsis = by_topic[topics.VSI.name]
    out, bad = [], 0
    for s in sorted(set(truth).intersection(cam, *parts)):
        c = cam[s]
        try:
            u = replace(truth[s], in_view=c["in_view"] > 0.5, box_xywh=(c["x_c"], c["y_c"], c["w"], c["h"]),
                        visible_fraction=c["visible_fraction"], flight_id=int(c["flight_id"]) + flight_offset,
                        frame_index=int(c["frame_index"]))
        except (ContractError, KeyError):
            bad += 1
            continue
        esi, msi, beam, res = (p[s] for p in parts)
        out.append(SlotRecord(s, u.frame_index, u, vsis.get(s), esi, msi, beam, res))
    return out, bad


def run_of(slots: list, scan_mode: str | None = None) -> dict:
    """What a recording's closed loop ran: the codebook ``level`` (the beam records' most common level), the
    ``method`` (the most common ``MSI.method`` of the TRACK slots whose MSI did not fall back: the configured
    predictor, as a fallback MSI says Echo-only and a search MSI Vision-only; ``"unknown"`` without such a
    slot; named after bs_node's ``scan_mode`` too, ``report.closed_loop_method_name``: ``mmfe-posterior``), the
    ``frame_period_s`` (the median step between the slots of a flight, 1 / fps) and the records. ``scan_mode``:
    bs_node's ``config.scan_mode`` of the recording's ``/diagnostics`` (None: none recorded, e.g. a run shorter
    than bs_node's first diagnostics; read as the default ``diffusive``)."""
    from collections import Counter

    from ccisac_msgs_py.types import Phase

    levels = Counter(r.beam.level for r in slots)
    methods = Counter(r.msi.method for r in slots if r.beam.phase is Phase.TRACK and r.msi.valid and not r.msi.fallback)
    steps = [(b.stamp_ns - a.stamp_ns) / 1e9 for a, b in zip(slots, slots[1:])
             if a.truth.flight_id == b.truth.flight_id and b.stamp_ns > a.stamp_ns]
    return {"level": levels.most_common(1)[0][0] if levels else None,
            "method": (closed_loop_method_name(methods.most_common(1)[0][0].cli_name, scan_mode) if methods
                       else "unknown"),
            "frame_period_s": float(np.median(steps)) if steps else None, "records": slots}


def closed_loop_of_runs(runs: list[dict]) -> dict:
    """``metrics.json["closed_loop"]``: ``s<level>`` -> method -> ``closed_loop.closed_loop_metrics`` of the
    runs (:func:`run_of`) that ran at that level with that method (several recordings of one configuration
    are pooled; their frame period is the median of theirs). Empty when no recording has a slot."""
    from .closed_loop import closed_loop_metrics

    groups: dict[tuple[int, str], list[dict]] = {}
    for r in runs:
        if r["level"] is not None and r["frame_period_s"]:
            groups.setdefault((r["level"], r["method"]), []).append(r)
    out: dict = {}
    for (level, method), rs in sorted(groups.items()):
        period = float(np.median([r["frame_period_s"] for r in rs]))
        out.setdefault(f"s{level}", {})[method] = closed_loop_metrics([x for r in rs for x in r["records"]], period)
    return out


def read_all(paths: list[Path], allow_partial: bool) -> dict:
    from ccisac_bs.training.datasets import FrameTable

    parts = [read_recording(p, allow_partial, k * FLIGHT_ID_STRIDE) for k, p in enumerate(paths)]
    parts = [p for p in parts if p["frames"]] or parts[:1]
    table = FrameTable.concatenate([p["table"] for p in parts])
    return {
        "table": table,
        "truth_box": np.concatenate([p["truth_box"] for p in parts]),
        "in_view": np.concatenate([p["in_view"] for p in parts]),
        "visible_fraction": np.concatenate([p["visible_fraction"] for p in parts]),
        "beams": [b for p in parts for b in p["beams"]],
        "snr_db": [x for p in parts for x in p["snr_db"]],
        "partial": any(p["partial"] for p in parts),
        "errors": [p["error"] for p in parts if p["error"]],
        "rejected": sum(p["rejected"] for p in parts),
        "runs": [p["run"] for p in parts],
    }


# --- metrics -----------------------------------------------------------------------------------

def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of (N, 4) centre-size boxes."""
    a0, a1 = a[:, :2] - a[:, 2:] / 2, a[:, :2] + a[:, 2:] / 2
    b0, b1 = b[:, :2] - b[:, 2:] / 2, b[:, :2] + b[:, 2:] / 2
    inter = np.prod(np.clip(np.minimum(a1, b1) - np.maximum(a0, b0), 0, None), axis=1)
    union = np.prod(a[:, 2:], axis=1) + np.prod(b[:, 2:], axis=1) - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def _pct(values, q):
    return float(np.percentile(values, q)) if len(values) else None


def evaluate(data: dict, levels: tuple[int, ...], windows: dict | None = None) -> tuple[dict, dict]:
    """(metrics for metrics.json, raw arrays for the figures).

    ``data``: :func:`read_all`'s dict (``table``, ``in_view``, ``truth_box``, ``beams``, ``snr_db``).
    ``windows``: the tracking windows to evaluate, a ``datasets.mmfe_windows`` dict over ``data["table"]``
    (default: ``mmfe_windows(table, complete=False)``, every recorded window; ``ccisac-paper`` passes
    its case's windows: echo losses, the same rows in every case).
    """
    import torch

    from ccisac_bs.models import V2EDA_NAMES
    from ccisac_bs.models.robust import Predictor
    from ccisac_bs.models.weights import load_weights
    from ccisac_bs.training.datasets import mmfe_windows, v2eda_samples
    from ccisac_msgs_py import frames
    from ccisac_msgs_py.types import Method

    from . import metrics

    torch.set_num_threads(1)
    table = data["table"]
    tt, tp = table.truth[:, 0], table.truth[:, 1]
    m: dict = {"frames": len(table), "rmse_deg": {}, "tracking_overhead": {}, "tracking_samples": {},
               "tracking_fallback_fraction": {}}
    raw: dict = {"track_err": {}, "v2eda": {}, "levels": levels}

    # tracking estimators on the recorded windows
    win = mmfe_windows(table, complete=False) if windows is None else windows
    now = win["rows"][:, -1] if len(win["rows"]) else np.zeros(0, np.int64)
    preds = {}
    for name in TRACKERS:
        if not len(now):
            preds[name] = (np.zeros(0), np.zeros(0), np.zeros(0, bool))
            continue
        if name == KF_AUTHORS:
            p = Predictor.from_weights(Method.KF, kf_settings="authors").predict(win["window"])
        else:
            p = Predictor.from_weights(Method.from_cli_name(name)).predict(win["window"])
        preds[name] = (p.theta_rad, p.phi_rad, p.valid)
        m["tracking_fallback_fraction"][name] = float(np.mean(p.fallback)) if len(p.fallback) else None
    for name, (th, ph, ok) in preds.items():
        r = now[ok]
        m["rmse_deg"][name] = metrics.rmse_deg(th[ok], ph[ok], tt[r], tp[r])
        m["tracking_samples"][name] = int(ok.sum())
        raw["track_err"][name] = (np.degrees(np.angle(np.exp(1j * (th[ok] - tt[r])))), np.degrees(ph[ok] - tp[r]))
        m["tracking_overhead"][name] = {}
    m["rmse_deg"]["vsi-recorded"] = metrics.rmse_deg(
        table.vsi[table.vsi_valid, 0], table.vsi[table.vsi_valid, 1], tt[table.vsi_valid], tp[table.vsi_valid])

    # V2EDA and its ablations on the recorded (box, crop)
    smp = v2eda_samples(table)
    rows = smp["row"]
    m["v2eda_samples"] = int(len(rows))
    for name in V2EDA_NAMES:
        if not len(rows):
            m["rmse_deg"][name] = {"az": None, "el": None, "n": 0}
            continue
        model, _ = load_weights(name)
        with torch.inference_mode():
            th, ph = model.predict_angles(smp["box"], None if name == "v2eda-nocrop" else smp["crop"])
        m["rmse_deg"][name] = metrics.rmse_deg(th, ph, tt[rows], tp[rows])
        raw["v2eda"][name] = (np.asarray(th), np.asarray(ph))
    raw["v2eda_truth"] = (tt[rows], tp[rows])

    # steering (recorded VSI) and tracking scans per level
    sv = np.flatnonzero(table.vsi_valid)
    posterior = shipped_vsi_posterior()
    track_post = shipped_track_posteriors()
    m.update({"steering_overhead": {}, "v2eda_paper_eq": {}, "v2eda_authors_eq": {}, "hit_rates": {}, "top_k": {},
              "comm_time_ms": {}})
    for s in levels:
        key = f"s{s}"
        comm = {}
        if len(sv):
            res = metrics.geometric_scans(table.vsi[sv, 0], table.vsi[sv, 1], tt[sv], tp[sv], s)
            st = metrics.scan_statistics(res)
            m["steering_overhead"][key] = {"hierarchical": st["hierarchical_baseline"],
                                           "v2eda": st["overhead"]["simulation"]}
            if posterior is not None and key in posterior["mass_bound"]:
                # beyond the paper: posterior-ordered scanning (docs/models.md), simulation accounting
                pres = metrics.posterior_scans(table.vsi[sv, 0], table.vsi[sv, 1], tt[sv], tp[sv], s,
                                               posterior["posterior"], posterior["mass_bound"][key])
                m["steering_overhead"][key]["v2eda_posterior"] = float(np.mean([r.beams_scanned for r in pres]))
                m.setdefault("steering_posterior", {})[key] = {
                    "kind": posterior["posterior"].kind, "mass_bound": posterior["mass_bound"][key],
                    "hierarchical_fraction": float(np.mean([r.hierarchical_beams > 0 for r in pres])),
                    "first_beam_hit": float(np.mean([r.beams_scanned == 1 for r in pres]))}
            m["v2eda_paper_eq"][key] = st["overhead"]["paper_eq"]
            m["v2eda_authors_eq"][key] = st["overhead"]["authors_eq"]
            m["hit_rates"][key], m["top_k"][key] = st["hit_rates"], st["top_k"]
            comm["steering"] = metrics.comm_time_ms([r.beams_scanned for r in res])
        else:
            m["steering_overhead"][key] = {"hierarchical": metrics.HIERARCHICAL_SCANS_PER_LEVEL * s, "v2eda": None}
            m["v2eda_paper_eq"][key] = m["v2eda_authors_eq"][key] = None
            m["hit_rates"][key] = {k: None for k in ("I1", "I2", "I3", "I4", "miss")}
        for name, (th, ph, ok) in preds.items():
            r = now[ok]
            if not len(r):
                m["tracking_overhead"][name][key] = None
                continue
            res = metrics.geometric_scans(th[ok], ph[ok], tt[r], tp[r], s)
            m["tracking_overhead"][name][key] = metrics.scan_statistics(res)["overhead"]["simulation"]
            if name == "mmfe":
                comm["tracking_mmfe"] = metrics.comm_time_ms([x.beams_scanned for x in res])
            if name == "mmfe" and track_post is not None and key in track_post.get(name, {}).get("mass_bound", {}):
                # beyond the paper: the closed loop's posterior-ordered tracking scan (docs/models.md), simulation
                from ccisac_bs.vsi import ScanPosteriors

                tp_ = track_post[name]
                pres = metrics.posterior_scans(th[ok], ph[ok], tt[r], tp[r], s, tp_["posterior"],
                                               tp_["mass_bound"][key],
                                               then_diffusive=ScanPosteriors.track_then_diffusive)  # as the tracker
                m.setdefault("tracking_overhead_posterior", {}).setdefault(name, {})[key] = float(
                    np.mean([x.beams_scanned for x in pres]))
        m["comm_time_ms"][key] = comm

    # where the VSI's large errors come from (metrics.vsi_tail; docs/models.md "The VSI tail")
    m["vsi_tail"] = vsi_tail_of(data, levels)
    # the VSI's predicted uncertainty: coverage and the validity rule (docs/models.md "VSI uncertainty")
    unc = shipped_vsi_uncertainty()
    if unc is not None and len(sv):
        m.update(vsi_uncertainty_metrics(unc, table, sv, levels))
        for key, r in m["vsi_rule"].items():
            m["steering_overhead"][key]["v2eda_rule"] = r["beams"]
        # beyond the paper: the posterior of each VSI's predicted sigma (docs/models.md "Posterior-ordered scanning")
        sigma_post = shipped_vsi_sigma_posterior()
        if sigma_post is not None:
            for key, r in sigma_posterior_metrics(sigma_post, unc, table, sv, levels).items():
                m["steering_overhead"][key]["v2eda_posterior_sigma"] = r.pop("beams")
                m.setdefault("steering_posterior_sigma", {})[key] = r

    # live beams, latency, detection quality
    beams = data["beams"]
    lat = np.array([(log - st) / 1e6 for st, log, _, _ in beams])
    raw["latency_ms"] = lat
    m["latency_ms"] = {"n": int(len(lat)), "p50": _pct(lat, 50), "p90": _pct(lat, 90), "p99": _pct(lat, 99),
                       "max": float(lat.max()) if len(lat) else None,
                       "mean": float(lat.mean()) if len(lat) else None}
    snr = np.array(data["snr_db"])
    m["esi_snr_db"] = {"median": _pct(snr, 50), "p10": _pct(snr, 10), "p90": _pct(snr, 90)}
    m["live_comm_time_ms"] = metrics.comm_time_ms([b[2] for b in beams]) if beams else None
    m["live_mean_beams_per_slot"] = float(np.mean([b[2] for b in beams])) if beams else None
    iv, det = data["in_view"], table.det_valid
    both = iv & det
    iou = box_iou(table.box[both], data["truth_box"][both]) if both.any() else np.zeros(0)
    tp50 = int(np.sum(iou >= 0.5))
    m["detection"] = {"in_view_frames": int(iv.sum()), "detections": int(det.sum()),
                      "recall_iou50": tp50 / int(iv.sum()) if iv.any() else None,
                      "precision_iou50": tp50 / int(det.sum()) if det.any() else None,
                      "median_iou": float(np.median(iou)) if len(iou) else None}
    stamps_ok = len(table) and bool(np.all(table.stamp_ns < DAY_NS))
    m["source"] = "deepsense" if stamps_ok else "synthetic"
    m["fov_fraction"] = float(np.mean(frames.FOV_WINDOW.contains(tt, tp))) if len(table) else None
    return m, raw


def _shipped(name: str, load):
    """``load(<shipped weights>/<name>.json)``, None when no such file is shipped (``models.weights``)."""
    from ccisac_bs.models.weights import default_weights_dir

    try:
        return load(default_weights_dir(name) / f"{name}.json")
    except FileNotFoundError:
        return None


def shipped_vsi_posterior() -> dict | None:
    """The shipped VSI posterior and its mass bounds (``ccisac_bs.training.vsi_posterior.load_posterior`` of
    ``weights/vsi_posterior.json``), None when no such file is shipped (then no ``v2eda_posterior``)."""
    from ccisac_bs.training.vsi_posterior import POSTERIOR_NAME, load_posterior

    return _shipped(POSTERIOR_NAME, load_posterior)


def shipped_track_posteriors() -> dict | None:
    """The shipped tracking posteriors of the closed loop's posterior scan
    (``ccisac_bs.training.vsi_posterior.load_track_posteriors`` of ``weights/vsi_posterior_track.json``), None when
    none is shipped (then no ``tracking_overhead_posterior``)."""
    from ccisac_bs.training.vsi_posterior import TRACK_POSTERIOR_NAME, load_track_posteriors

    return _shipped(TRACK_POSTERIOR_NAME, load_track_posteriors)


def shipped_vsi_sigma_posterior() -> dict | None:
    """The shipped predicted-sigma posterior (``ccisac_bs.training.vsi_posterior.load_sigma_posterior`` of
    ``weights/vsi_posterior_sigma.json``), None when none is shipped (then no ``v2eda_posterior_sigma``)."""
    from ccisac_bs.training.vsi_posterior import SIGMA_POSTERIOR_NAME, load_sigma_posterior

    return _shipped(SIGMA_POSTERIOR_NAME, load_sigma_posterior)


def sigma_posterior_metrics(post: dict, unc, table, rows: np.ndarray, levels) -> dict:
    """Per level ``s<k>`` present in ``post`` (:func:`shipped_vsi_sigma_posterior`), over the frames ``rows`` (with a
    VSI): ``beams``, the mean beams (geometric hit, simulation accounting) of the posterior scan with the unit
    posterior scaled by each VSI's scale from its predicted sigma (``unc``; ``vsi_posterior.sigma_scale``), a VSI
    rejected by the sigma rule costing the hierarchical search; ``mass_bound``, ``max_sigma_cells``,
    ``rejected_fraction``, ``hierarchical_fraction`` (rejected or fallen back) and ``first_beam_hit``."""
    from ccisac_bs import scanning
    from ccisac_bs.training.vsi_calibration import sigma_cells
    from ccisac_bs.training.vsi_posterior import predicted_sigma_rad, sigma_scale
    from ccisac_msgs_py import frames as fr

    sig = predicted_sigma_rad(unc, table, rows)
    scale = sigma_scale(sig, post["power"], post["reference_rad"])
    sig_norm = sig / np.array([fr.FOV_WINDOW.theta_span_rad, fr.FOV_WINDOW.phi_span_rad])
    vsi, truth = table.vsi[rows], table.truth[rows, :2]
    psi_h, psi_v = fr.spatial_frequencies(truth[:, 0], truth[:, 1])
    out = {}
    for s in levels:
        key = f"s{s}"
        if key not in post["mass_bound"]:
            continue
        t = post["max_sigma_cells"].get(key)
        reject = sigma_cells(sig_norm, vsi[:, 0], vsi[:, 1], s) > (np.inf if t is None else float(t))
        beams, hier = np.zeros(len(rows)), np.ones(len(rows), bool)  # a rejected VSI: the hierarchical search
        for j in range(len(rows)):
            ill = scanning.geometric_illuminator(float(psi_h[j]), float(psi_v[j]))
            if reject[j]:
                beams[j] = len(scanning.hierarchical_search(s, ill)[1])
                continue
            cells, mass = post["unit"].scaled(*scale[j]).cell_masses(float(vsi[j, 0]), float(vsi[j, 1]), s)
            r = scanning.posterior_scan(cells, mass, s, ill, post["mass_bound"][key])
            beams[j], hier[j] = r.beams_scanned, r.hierarchical_beams > 0
        first = (beams == 1) & ~reject
        out[key] = {"beams": float(np.mean(beams)), "kind": post["info"].get("kind"),
                    "mass_bound": post["mass_bound"][key], "max_sigma_cells": t,
                    "rejected_fraction": float(np.mean(reject)), "hierarchical_fraction": float(np.mean(hier)),
                    "first_beam_hit": float(np.mean(first))}
    return out


def shipped_vsi_uncertainty():
    """The shipped VSI uncertainty head (``ccisac_bs.models.vsi_uncertainty``; ``weights/vsi_uncertainty.json``),
    None when none is shipped."""
    from ccisac_bs.models.vsi_uncertainty import UNCERTAINTY_NAME, VsiUncertainty

    return _shipped(UNCERTAINTY_NAME, VsiUncertainty.load)


def vsi_uncertainty_metrics(unc, table, rows: np.ndarray, levels) -> dict:
    """``vsi_calibration`` (the coverage of the predicted 1- and 2-sigma intervals on ``rows``, frames with a VSI)
    and ``vsi_rule`` per level (the validity rule chosen on the validation flights: ``max_sigma_cells`` (None: keep
    all), ``rejected_fraction`` and ``beams``: the mean steering beams, I1 -> I4, a rejected VSI costing the
    hierarchical search, over every frame of ``rows``)."""
    from ccisac_bs.models.vsi_uncertainty import coverage
    from ccisac_bs.training.vsi_calibration import normalised_errors, rule_beams, sigma_cells, table_features

    sig = unc.sigma(table_features(table, rows))
    vsi, truth = table.vsi[rows], table.truth[rows, :2]
    out = {"vsi_calibration": coverage(sig, normalised_errors(table, rows)), "vsi_rule": {}}
    rule = unc.info.get("rule_max_sigma_cells", {})
    for s in levels:
        key = f"s{s}"
        t = rule.get(key)
        thr = float("inf") if t is None else float(t)
        cells = sigma_cells(sig, vsi[:, 0], vsi[:, 1], s)
        b = rule_beams(vsi, truth, {key: cells}, (s,), (thr,))
        out["vsi_rule"][key] = {"max_sigma_cells": t, "rejected_fraction": float(b[f"{key}_rejected"][0]),
                                "beams": float(b[key][0])}
    return out


def vsi_tail_of(data: dict, levels) -> dict:
    """``metrics.vsi_tail`` of every frame of ``data["table"]`` with a VSI, its causes from the camera truth of
    ``data`` (``in_view``, ``truth_box``, and ``visible_fraction`` where the data has it)."""
    from . import metrics

    table = data["table"]
    sv = np.flatnonzero(table.vsi_valid)
    in_view = np.asarray(data["in_view"], bool)[sv]
    tbox = np.asarray(data["truth_box"], float)[sv]
    det = table.det_valid[sv] & in_view
    iou = np.zeros(len(sv))
    if det.any():
        iou[det] = box_iou(table.box[sv][det], tbox[det])
    vis = data.get("visible_fraction")
    prev = metrics.previous_flight_truth(table.flight_id, table.truth)[sv]
    cause = metrics.vsi_causes(table.vsi[sv], table.truth[sv], table.flight_id[sv], table.frame_index[sv], in_view,
                               iou, tbox, None if vis is None else np.asarray(vis, float)[sv], prev)
    return metrics.vsi_tail(table.vsi[sv], table.truth[sv], cause, levels, occlusion_known=vis is not None)


def clean(x):
    """JSON-ready (``ccisac_msgs_py.summary.json_safe``: NaN / inf -> None, numpy scalars -> Python, keys -> str)."""
    from ccisac_msgs_py.summary import json_safe

    return json_safe(x)


def __getattr__(name: str):
    """``V2EDA_MODELS``: the V2EDA variants of the ``ccisac_bs.models`` registry (``V2EDA_NAMES``), imported on
    first use (it loads torch; ``ccisac-eval --help`` and input errors do not need it)."""
    if name == "V2EDA_MODELS":
        from ccisac_bs.models import V2EDA_NAMES

        return V2EDA_NAMES
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# --- report ---------------------------------------------------------------------------------------

def write_report(m: dict, out: Path, inputs: list[Path], partial: bool, errors: list[str]) -> None:
    L = ["# ccisac-eval report", "", f"Inputs: {', '.join(str(p) for p in inputs)}", "",
         f"Frames: {m['frames']}; source: {m['source']}; frames with truth in the FoV window: "
         f"{fmt(m['fov_fraction'], 3)}; V2EDA samples: {m['v2eda_samples']}.", ""]
    if partial:
        L += ["**PARTIAL: at least one recording is truncated or corrupt; only its readable part was "
              "evaluated.**", ""] + [f"- {e}" for e in errors] + [""]
    snr = m["esi_snr_db"]
    L += [f"Recorded ESI detection SNR (CFAR peak, after the processing gain) [dB]: median "
          f"{fmt(snr['median'], 1)} (p10 {fmt(snr['p10'], 1)}, p90 {fmt(snr['p90'], 1)})."
          " The paper's 0 dB is the transmit SNR p/sigma^2, another quantity.", ""]
    L += steering_section(m) + [""] + hit_rate_section(m) + [""] + vsi_tail_section(m) + [""] + tracking_section(m)
    L += [""] + rmse_section(m)
    d, lat = m["detection"], m["latency_ms"]
    L += ["", "## Detection, latency, T_comm", "",
          f"Detection vs the truth box: recall@IoU0.5 {fmt(d['recall_iou50'], 3)}, precision@IoU0.5 "
          f"{fmt(d['precision_iou50'], 3)}, median IoU {fmt(d['median_iou'], 3)} ({d['in_view_frames']} frames in "
          f"view, {d['detections']} detections).", "",
          f"Live latency capture -> beam decision (recorder receive time, {lat['n']} decisions): p50 "
          f"{fmt(lat['p50'], 1)} ms, p90 {fmt(lat['p90'], 1)} ms, p99 {fmt(lat['p99'], 1)} ms, "
          f"max {fmt(lat['max'], 1)} ms.", ""] + comm_section(m)
    if "closed_loop" in m:
        L += [""] + closed_loop_section(m, m["closed_loop"], "## Closed loop of the recorded run beside the paper's "
                                        "protocol") + [
            "The recorded run's own slots (`closed_loop`: the beams bs_node illuminated, its physical hits, losses "
            "and re-searches, every frame; docs/paper.md, \"Two protocols\"), beside the paper-protocol numbers "
            "above in brackets (each estimator re-run offline on the recorded windows, geometric hits). "
            + closed_loop_text(m, m["closed_loop"], "every recorded 7-frame window whose current truth lies in the FoV "
                               "window")]
    L += ["", "## What matches and what does not", "", _verdict(m), ""]
    (out / "report.md").write_text("\n".join(L) + "\n")


def _verdict(m: dict) -> str:
    so, to = m["steering_overhead"], m["tracking_overhead"]
    keys = list(so)
    below = [k for k in keys if so[k]["v2eda"] is not None and so[k]["v2eda"] < so[k]["hierarchical"]]
    grows = all(so[a]["v2eda"] is not None and so[b]["v2eda"] is not None and so[a]["v2eda"] <= so[b]["v2eda"] + 1e-9
                for a, b in zip(keys, keys[1:]))
    mm, eo, kf = to.get("mmfe", {}), to.get("echo-only", {}), to.get("kf", {})
    mm_best = [k for k in keys if None not in (mm.get(k), eo.get(k), kf.get(k)) and mm[k] <= min(eo[k], kf[k])]
    txt = (f"V2EDA-guided steering scans fewer beams than the hierarchical baseline at {len(below)} of {len(keys)} "
           f"levels, and its cost {'grows' if grows else 'does not grow monotonically'} with s, as in Table 2. "
           f"MMFE is the cheapest tracker (<= Echo-only and KF) at {len(mm_best)} of {len(keys)} levels (paper: all). "
           "Absolute values are not expected to match: this is our synthetic world (source "
           f"'{m['source']}', {m['frames']} frames), with our detector, our echo simulator at the recorded SNR and "
           "our trained weights, not the authors' DeepSense data; short recordings give wide error bars. "
           "The paper's Table 3 is at transmit SNR 0 dB; ours is whatever echo configuration the recorded run had "
           "(see the ESI SNR above). "
           "Steering uses the VSI the live V2EDA node published; tracking re-runs the estimators offline on the "
           "recorded windows (robustness paths included), not the live BS's closed loop.")
    return txt


# --- figures -----------------------------------------------------------------------------------

def write_figures(m: dict, raw: dict, out: Path, live: bool = True) -> list[str]:
    """fig7, fig8, fig10, fig11 PNGs into ``out``, and ``latency.png`` (the live run's) when ``live``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []

    def save(fig, name):
        fig.tight_layout()
        fig.savefig(out / name, dpi=80)
        plt.close(fig)
        names.append(name)

    # fig7: V2EDA vs truth, error histograms with the ablations
    fig, ax = plt.subplots(2, 2, figsize=(9, 7))
    t_th, t_ph = (np.degrees(a) for a in raw["v2eda_truth"])
    if "v2eda" in raw["v2eda"]:
        th, ph = (np.degrees(a) for a in raw["v2eda"]["v2eda"])
        for a, x, y, lab in ((ax[0, 0], t_th, th, "azimuth"), (ax[0, 1], t_ph, ph, "elevation")):
            a.plot(x, y, ".", ms=3)
            lim = [min(x.min(), y.min()), max(x.max(), y.max())]
            a.plot(lim, lim, "k--", lw=0.8)
            a.set(xlabel=f"true {lab} [deg]", ylabel=f"V2EDA {lab} [deg]")
    for name, (th, ph) in raw["v2eda"].items():
        ax[1, 0].hist(np.degrees(th) - t_th, bins=30, histtype="step", label=name)
        ax[1, 1].hist(np.degrees(ph) - t_ph, bins=30, histtype="step", label=name)
    ax[1, 0].set(xlabel="azimuth error [deg]", ylabel="frames")
    ax[1, 1].set(xlabel="elevation error [deg]")
    ax[1, 0].legend(fontsize=7)
    save(fig, "fig7_v2eda.png")

    # fig8: angle-error boxplots and CDFs per method
    fig, ax = plt.subplots(2, 2, figsize=(10, 7))
    err = {k: v for k, v in raw["track_err"].items() if len(v[0])}
    for j, lab in enumerate(("azimuth", "elevation")):
        if err:
            ax[0, j].boxplot([np.abs(v[j]) for v in err.values()], showfliers=False)
            ax[0, j].set_xticks(range(1, len(err) + 1), list(err), fontsize=7)
        ax[0, j].set(ylabel=f"|{lab} error| [deg]")
        for name, v in err.items():
            e = np.sort(np.abs(v[j]))
            ax[1, j].plot(e, np.arange(1, len(e) + 1) / len(e), label=name)
        ax[1, j].set(xlabel=f"|{lab} error| [deg]", ylabel="CDF")
    ax[1, 0].legend(fontsize=7)
    save(fig, "fig8_tracking_errors.png")

    # fig10: hit rates per set and cumulative top-k per level
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    sets = ("I1", "I2", "I3", "I4", "miss")
    keys = [k for k in m["hit_rates"] if m["hit_rates"][k]["I1"] is not None]
    for i, k in enumerate(keys):
        ax[0].bar(np.arange(5) + i * 0.8 / max(len(keys), 1), [m["hit_rates"][k][s] for s in sets],
                  0.8 / max(len(keys), 1), label=k)
        ax[1].plot(range(1, 5), [m["top_k"][k][f"top{j}"] for j in range(1, 5)], "o-", label=k)
    ax[0].set_xticks(np.arange(5) + 0.3, sets)
    ax[0].set(ylabel="hit rate")
    ax[1].set(xlabel="k", ylabel="cumulative hit rate (top-k)", xticks=range(1, 5))
    ax[0].legend(fontsize=7)
    save(fig, "fig10_hit_rates.png")

    # fig11: T_comm per half-frame, both numerologies
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    lv = list(m["comm_time_ms"])
    for j, num in enumerate(("paper", "fr2")):
        for i, phase in enumerate(("steering", "tracking_mmfe")):
            vals = [(m["comm_time_ms"][k].get(phase) or {}).get(num, {}).get("t_comm_ms") for k in lv]
            ax[j].bar(np.arange(len(lv)) + 0.4 * i, [np.nan if v is None else v for v in vals], 0.4, label=phase)
        ax[j].set_xticks(np.arange(len(lv)) + 0.2, lv)
        ax[j].set(title=f"{num} numerology", ylabel="T_comm per 5 ms half-frame [ms]")
    ax[0].legend(fontsize=7)
    save(fig, "fig11_comm_time.png")

    if not live:
        return names
    fig, ax = plt.subplots(figsize=(6, 4))
    if len(raw["latency_ms"]):
        ax.hist(raw["latency_ms"], bins=30)
    ax.set(xlabel="capture -> beam decision [ms]", ylabel="slots", title="live latency")
    save(fig, "latency.png")
    return names


# --- CLI ---------------------------------------------------------------------------------------

def parse_levels(text: str) -> tuple[int, ...]:
    try:
        levels = tuple(sorted({int(x) for x in text.split(",") if x.strip()}))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not levels or any(not 2 <= s <= 6 for s in levels):
        raise argparse.ArgumentTypeError(f"expected codebook levels in 2..6, got {text!r}")
    return levels


def main(argv: list[str] | None = None) -> int:
    from ccisac_msgs_py import cli  # one-line errors, exit 2

    ap = cli.ArgumentParser(prog="ccisac-eval", description=__doc__.split("\n")[0])
    ap.add_argument("inputs", nargs="+", type=Path, help="MCAP recordings of the contract topics")
    ap.add_argument("--out", type=cli.output_dir, required=True, help="output directory")
    ap.add_argument("--allow-partial", action="store_true", help="evaluate the readable part of damaged files")
    ap.add_argument("--levels", type=parse_levels, default=DEFAULT_LEVELS, help="codebook levels, e.g. 2,3,4,5,6")
    args = ap.parse_args(argv)
    try:
        data = read_all(args.inputs, args.allow_partial)
    except EvalInputError as exc:
        print(f"ccisac-eval: {exc}", file=sys.stderr)
        return 2
    if len(data["table"]) == 0:
        print(f"ccisac-eval: no frame with both truth topics in {', '.join(map(str, args.inputs))}", file=sys.stderr)
        return 2
    metrics, raw = evaluate(data, args.levels)
    metrics.update({"partial": data["partial"], "read_errors": data["errors"], "rejected_messages": data["rejected"],
                    "inputs": [str(p) for p in args.inputs]})
    # the recorded closed loop: level -> the method that ran -> closed_loop.closed_loop_metrics (docs/paper.md)
    metrics["closed_loop"] = closed_loop_of_runs(data["runs"])
    args.out.mkdir(parents=True, exist_ok=True)
    # recovery per fault window (docs/reliability.md, ccisac_bringup.study.recovery): only when faults are recorded
    from .recovery import recovery_from_recordings, report_lines

    recovery = recovery_from_recordings(args.inputs, allow_partial=args.allow_partial)
    if recovery is not None:
        metrics["recovery"] = recovery
    metrics = clean(metrics)
    (args.out / "metrics.json").write_text(json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    write_report(metrics, args.out, args.inputs, data["partial"], data["errors"])
    if recovery is not None:
        with open(args.out / "report.md", "a") as fh:
            fh.write("\n".join(report_lines(metrics["recovery"])) + "\n")
    figs = write_figures(metrics, raw, args.out)
    so = metrics["steering_overhead"]
    print(f"ccisac-eval: {metrics['frames']} frames{' (PARTIAL)' if data['partial'] else ''} -> {args.out}: "
          f"metrics.json, report.md, {', '.join(figs)}; steering " +
          ", ".join(f"{k} {fmt(v['v2eda'], 3)} vs {v['hierarchical']}" for k, v in so.items()))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())


__all__ = ["main", "evaluate", "METHODS", "TRACKERS", "KF_AUTHORS",
           "read_recording", "read_all", "box_iou", "clean", "slot_records", "run_of",
           "closed_loop_of_runs"]
