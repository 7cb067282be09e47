"""Markdown helpers shared by the reports: ``ccisac-eval``'s (``recording``), ``ccisac-paper``'s (``paper``) and the
recovery section (``recovery``).

* :func:`fmt`: a number with a fixed count of decimals, or the dash for a missing value;
* :func:`delta`: ours minus the paper's, signed, with the relative change;
* the sections that print a metrics dict of ``recording.evaluate`` beside the paper's numbers
  (:mod:`.paper_reference`): lists of markdown lines.

Pure Python (no numpy, no torch).
"""

from __future__ import annotations

import math

from .paper_reference import PAPER_FIG10, PAPER_RMSE_SNR0, PAPER_STEERING, PAPER_TRACKING

#: What a report prints for a missing value.
MISSING = "–"


def fmt(v, nd: int = 4) -> str:
    """``v`` with ``nd`` decimals; :data:`MISSING` for None, NaN or inf."""
    if v is None or not math.isfinite(v):
        return MISSING
    return f"{v:.{nd}f}"


def delta(ours, paper) -> str:
    """``ours - paper`` (4 decimals, signed) and the change relative to ``paper`` [%]; :data:`MISSING` when
    either is missing."""
    if ours is None or paper is None:
        return MISSING
    return f"{ours - paper:+.4f}" + (f" ({100 * (ours - paper) / paper:+.1f} %)" if paper else "")


# --- sections of a metrics dict (``recording.evaluate``): lists of markdown lines -----------------------------

def steering_section(m: dict, title: str = "## Beam steering (Table 2): mean beams scanned") -> list[str]:
    levels = list(m["steering_overhead"])
    post = any("v2eda_posterior" in m["steering_overhead"][k] for k in levels)
    sig = any("v2eda_posterior_sigma" in m["steering_overhead"][k] for k in levels)
    L = [title, "",
         "| s | hierarchical | paper V2EDA | ours (simulation) | delta | ours eq.(over) | ours authors' eq. |"
         + (" posterior-ordered (simulation; bound, fallback share) |" if post else "")
         + (" predicted-sigma posterior (simulation; bound, rejected, fallback share) |" if sig else ""),
         "|---|---|---|---|---|---|---|" + ("---|" if post else "") + ("---|" if sig else "")]
    for k in levels:
        s, so = int(k[1:]), m["steering_overhead"][k]
        sp = m.get("steering_posterior", {}).get(k, {})
        ss = m.get("steering_posterior_sigma", {}).get(k, {})
        L.append(f"| {s} | {so['hierarchical']:.1f} | {fmt(PAPER_STEERING.get(s))} | {fmt(so['v2eda'])} | "
                 f"{delta(so['v2eda'], PAPER_STEERING.get(s))} | {fmt(m['v2eda_paper_eq'][k])} | "
                 f"{fmt(m['v2eda_authors_eq'][k])} |"
                 + (f" {fmt(so.get('v2eda_posterior'))} ({fmt(sp.get('mass_bound'), 2)}, "
                    f"{fmt(sp.get('hierarchical_fraction'), 3)}) |" if post else "")
                 + (f" {fmt(so.get('v2eda_posterior_sigma'))} ({fmt(ss.get('mass_bound'), 2)}, "
                    f"{fmt(ss.get('rejected_fraction'), 3)}, {fmt(ss.get('hierarchical_fraction'), 3)}) |"
                    if sig else ""))
    if post:
        L += ["", "Posterior-ordered scanning (beyond the paper; docs/models.md): beams in the order of the VSI "
              "posterior's mass per cell, the first hit ends the scan, the hierarchical search once the mass tried "
              "passes the bound (chosen per level on the validation flights); the I1 -> I4 columns are the paper's "
              "scan, the default."
              + (" The predicted-sigma posterior scales one error shape by each VSI's predicted sigma (the "
                 "calibrated uncertainty head); a VSI whose sigma exceeds the level's rule is rejected and pays "
                 "the hierarchical search (the fallback share counts it)." if sig else "")]
    return L


def hit_rate_section(m: dict, title: str = "## Hit rates of the recorded VSI (Fig. 10)") -> list[str]:
    levels = list(m["steering_overhead"])
    L = [title, "",
         "| s | I1 (paper) | I2 | I3 | I4 | miss (paper) | top3 (paper) | top4 (paper) |",
         "|---|---|---|---|---|---|---|---|"]
    for k in levels:
        s, h, tk = int(k[1:]), m["hit_rates"][k], m["top_k"].get(k, {})
        p = PAPER_FIG10.get(s, (None,) * 4)
        L.append(f"| {s} | {fmt(h['I1'], 3)} ({fmt(p[0], 3)}) | {fmt(h['I2'], 3)} | {fmt(h['I3'], 3)} | "
                 f"{fmt(h['I4'], 3)} | {fmt(h['miss'], 3)} ({fmt(p[3], 3)}) | {fmt(tk.get('top3'), 3)} "
                 f"({fmt(p[1], 3)}) | {fmt(tk.get('top4'), 3)} ({fmt(p[2], 3)}) |")
    return L


def tracking_section(m: dict, title: str = "## Tracking (Table 3, paper at SNR 0 dB): mean beams scanned",
                     paper: dict | None = None) -> list[str]:
    """``paper``: method -> level -> the paper's value (default: Table 3 at SNR 0 dB)."""
    levels = list(m["steering_overhead"])
    paper = PAPER_TRACKING if paper is None else paper
    L = [title, "",
         "| method | " + " | ".join(f"{k} ours (paper, delta)" for k in levels) + " |",
         "|---|" + "---|" * len(levels)]
    for name, row in m["tracking_overhead"].items():
        pap = paper.get(name, {})
        L.append(f"| {name} | " + " | ".join(
            f"{fmt(row.get(k))} ({fmt(pap.get(int(k[1:])))}, {delta(row.get(k), pap.get(int(k[1:])))})"
            for k in levels) + " |")
    return L


def rmse_section(m: dict, title: str = "## Angle RMSE [deg] (paper: authors' logged results, SNR 0 dB)",
                 paper: dict | None = None) -> list[str]:
    """``paper``: estimator -> (az, el) of the paper, None where not given (default: SNR 0 dB)."""
    paper = PAPER_RMSE_SNR0 if paper is None else paper
    L = [title, "",
         "| estimator | n | az ours | az paper | az delta | el ours | el paper | el delta |",
         "|---|---|---|---|---|---|---|---|"]
    for name, r in m["rmse_deg"].items():
        p = paper.get(name, (None, None))
        L.append(f"| {name} | {r.get('n', 0)} | {fmt(r['az'])} | {fmt(p[0])} | {delta(r['az'], p[0])} | "
                 f"{fmt(r['el'])} | {fmt(p[1])} | {delta(r['el'], p[1])} |")
    return L


#: Short column names of the tail's causes (``metrics.TAIL_CAUSES``).
_CAUSE_LABEL = {"truth_outside_window": "outside window", "false_detection": "false det.",
                "mixed_up_flight": "mixed-up flight", "truncated_box": "truncated box", "occlusion": "occlusion",
                "regression": "regression"}


def vsi_tail_section(m: dict, title: str = "## Where the VSI tail comes from") -> list[str]:
    """The VSI error quantiles, the share of frames beyond 1 / 2 / 4 cells per level and the causes of those beyond
    1 cell (``metrics.vsi_tail``: ``m["vsi_tail"]``); nothing when the metrics lack it."""
    t = m.get("vsi_tail")
    if not t or not t.get("n"):
        return []
    e = t["error_deg"]
    causes = list(t["causes"])
    L = [title, "",
         f"{t['n']} frames with a VSI; |error| az p50 / p90 / p99 / max {fmt(e['az']['p50'], 2)} / "
         f"{fmt(e['az']['p90'], 2)} / {fmt(e['az']['p99'], 2)} / {fmt(e['az']['max'], 1)} deg, el "
         f"{fmt(e['el']['p50'], 2)} / {fmt(e['el']['p90'], 2)} / {fmt(e['el']['p99'], 2)} / {fmt(e['el']['max'], 1)} "
         "deg. Cause of each frame: the first that applies (docs/models.md \"The VSI tail\")"
         + ("" if t.get("occlusion_known", True) else "; the visible fraction is unknown here, so no frame is "
            "called occluded") + ".", "",
         "| s | beyond 1 / 2 / 4 cells | beyond 1 cell, by cause: " + " / ".join(_CAUSE_LABEL.get(c, c) for c in causes)
         + " |", "|---|---|---|",
         "| all frames | - | " + " / ".join(str(t["causes"][c]) for c in causes) + " |"]
    for k, v in t.items():
        if not (k.startswith("s") and k[1:].isdigit()):
            continue
        by = v["causes_beyond_1_cell"]
        L.append(f"| {k[1:]} | {fmt(v['beyond_1_cell'], 3)} / {fmt(v['beyond_2_cells'], 3)} / "
                 f"{fmt(v['beyond_4_cells'], 3)} | " + " / ".join(str(by[c]) for c in causes) + " |")
    return L + vsi_uncertainty_lines(m)


def vsi_uncertainty_lines(m: dict) -> list[str]:
    """The predicted uncertainty's coverage (``vsi_calibration``) and the validity rule per level (``vsi_rule``,
    beside the I1 -> I4 steering without it); nothing when the metrics lack them."""
    c, rule = m.get("vsi_calibration"), m.get("vsi_rule")
    if not c or not c.get("n"):
        return []
    L = ["", f"Predicted VSI uncertainty (docs/models.md \"VSI uncertainty\"), {c['n']} frames: |error| within "
         f"1 sigma {fmt(c['cover_1sigma'], 3)} (az {fmt(c['cover_1sigma_az'], 3)}, el {fmt(c['cover_1sigma_el'], 3)}; "
         f"nominal 0.683), within 2 sigma {fmt(c['cover_2sigma'], 3)} (az {fmt(c['cover_2sigma_az'], 3)}, el "
         f"{fmt(c['cover_2sigma_el'], 3)}; nominal 0.954)."]
    if rule:
        L += ["", "| s | rule: reject if sigma > [cells] | rejected | beams with the rule (rejected: hierarchical) | "
              "beams without |", "|---|---|---|---|---|"]
        for k, r in rule.items():
            so = m.get("steering_overhead", {}).get(k, {})
            L.append(f"| {k[1:]} | {fmt(r['max_sigma_cells'], 2) if r['max_sigma_cells'] is not None else 'none'} | "
                     f"{fmt(r['rejected_fraction'], 3)} | {fmt(r['beams'])} | {fmt(so.get('v2eda'))} |")
    return L


def comm_section(m: dict) -> list[str]:
    L = ["| s | T_comm steering paper / FR2 [ms] | T_comm MMFE tracking paper / FR2 [ms] |", "|---|---|---|"]
    for k in m["comm_time_ms"]:
        c = m["comm_time_ms"][k]
        f2 = lambda x: f"{fmt(x['paper']['t_comm_ms'], 3)} / {fmt(x['fr2']['t_comm_ms'], 3)}" if x else MISSING  # noqa: E731
        L.append(f"| {k[1:]} | {f2(c.get('steering'))} | {f2(c.get('tracking_mmfe'))} |")
    return L


# --- the closed loop beside the paper's protocol (``closed_loop.closed_loop_metrics``; docs/paper.md) ---------

#: The closed-loop method without vision: hierarchical search in every slot (docs/paper.md, "Two protocols").
HIERARCHICAL_ONLY = "hierarchical-only"
#: The closed-loop method of MMFE with bs_node's posterior-ordered scan (``scan_mode: posterior``; beyond the paper,
#: docs/models.md "Posterior-ordered scanning"). Its protocol figures: MMFE's RMSE, the posterior-ordered steering
#: (``v2eda_posterior``) and tracking (``tracking_overhead_posterior``).
POSTERIOR_METHOD = "mmfe-posterior"
#: Closed-loop methods that are another bs_node configuration of a tracker: ``mmfe-posterior`` is MMFE with
#: ``scan_mode: posterior`` (bs_node.yaml; docs/models.md "Posterior-ordered scanning").
CLOSED_LOOP_VARIANTS = {POSTERIOR_METHOD: {"method": "mmfe", "scan_mode": "posterior"}}


def closed_loop_method_name(method: str, scan_mode: str | None) -> str:
    """The closed-loop method of a bs_node that ran the predictor ``method`` (a ``Method.cli_name``) with
    ``scan_mode`` (None or ``diffusive``: the method itself): the :data:`CLOSED_LOOP_VARIANTS` name of that
    configuration, else ``method`` (a posterior scan of a method without a variant reads ``METHOD+posterior``)."""
    if scan_mode in (None, "diffusive"):
        return method
    for name, cfg in CLOSED_LOOP_VARIANTS.items():
        if cfg == {"method": method, "scan_mode": scan_mode}:
            return name
    return f"{method}+{scan_mode}"


def _variant(method: str) -> tuple[str, bool]:
    """(the tracker, whether it scans posterior-ordered) of closed-loop ``method`` (:data:`CLOSED_LOOP_VARIANTS`)."""
    cfg = CLOSED_LOOP_VARIANTS.get(method, {})
    return cfg.get("method", method), cfg.get("scan_mode") == "posterior"


def _protocol_track_beams(m: dict, level_key: str, method: str):
    """The paper protocol's beams per tracking slot of ``method`` at ``level_key`` (hierarchical-only: the
    hierarchical baseline of Table 2; a posterior-ordered variant: its tracker's posterior-ordered tracking scan)."""
    if method == HIERARCHICAL_ONLY:
        return (m.get("steering_overhead", {}).get(level_key) or {}).get("hierarchical")
    tracker, posterior = _variant(method)
    key = "tracking_overhead_posterior" if posterior else "tracking_overhead"
    return (m.get(key, {}).get(tracker) or {}).get(level_key)


def _protocol_steer(m: dict, level_key: str, method: str):
    """The paper protocol's steering beams of the SEARCH slots of ``method`` (the posterior-ordered one for a
    posterior-ordered variant; none for hierarchical-only)."""
    if method == HIERARCHICAL_ONLY:
        return None
    so = m.get("steering_overhead", {}).get(level_key) or {}
    return so.get("v2eda_posterior" if _variant(method)[1] else "v2eda")


def _protocol_rmse(m: dict, method: str) -> dict:
    return m.get("rmse_deg", {}).get(_variant(method)[0], {})


def _protocol_t_comm(m: dict, level_key: str, method: str):
    c = (m.get("comm_time_ms", {}).get(level_key) or {}).get("tracking_mmfe") if method == "mmfe" else None
    return (c or {}).get("paper", {}).get("t_comm_ms")


def closed_loop_section(m: dict, cl: dict, title: str = "## Closed loop beside the paper's protocol") -> list[str]:
    """The closed-loop metrics ``cl`` (``s<level>`` -> method -> ``closed_loop_metrics``) beside the paper-protocol
    numbers of the metrics dict ``m`` (``recording.evaluate``) in brackets: steering for search, the tracking
    overhead for tracking, the RMSE of its windows beside the closed loop's over the TRACK slots in the FoV window
    (then over all of them), T_comm of MMFE tracking."""
    L = [title, ""]
    if not cl:
        return L + ["No closed-loop slot (no beam decision with its ESI, MSI and resources at a truth stamp).", ""]
    L += ["| s | method | slots | in track | losses / min | reacquire p50 / p95 [ms] | search beams (protocol) | "
          "track beams (protocol) | az / el RMSE in FoV [deg] (protocol) | az / el RMSE all [deg] | "
          "T_comm [ms] (protocol) | Echo-only fallback |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for key, by_method in cl.items():
        for method, c in by_method.items():
            r, ra, pr = c["rmse_deg_fov"], c["rmse_deg"], _protocol_rmse(m, method)
            L.append(f"| {key[1:]} | {method} | {c['counts']['slots']} | {fmt(c['track_fraction'], 3)} | "
                     f"{fmt(c['losses_per_min'], 1)} | "
                     f"{fmt(c['reacquire_ms_p50'], 0)} / {fmt(c['reacquire_ms_p95'], 0)} | "
                     f"{fmt(c['search_beams'], 2)} ({fmt(_protocol_steer(m, key, method), 2)}) | "
                     f"{fmt(c['track_beams'], 2)} ({fmt(_protocol_track_beams(m, key, method), 2)}) | "
                     f"{fmt(r['az'], 3)} / {fmt(r['el'], 3)} ({fmt(pr.get('az'), 3)} / {fmt(pr.get('el'), 3)}) | "
                     f"{fmt(ra['az'], 3)} / {fmt(ra['el'], 3)} | "
                     f"{fmt(c['t_comm_ms'], 3)} ({fmt(_protocol_t_comm(m, key, method), 3)}) | "
                     f"{fmt(c['fallback_fraction'], 3)} |")
    return L + [""]


def _span(values, nd: int = 2) -> str:
    """``lo .. hi`` of ``values`` (one number when they agree), :data:`MISSING` when empty."""
    if not values:
        return MISSING
    lo, hi = fmt(min(values), nd), fmt(max(values), nd)
    return lo if lo == hi else f"{lo} .. {hi}"


def closed_loop_text(m: dict, cl: dict, protocol_windows: str = "the complete windows") -> str:
    """What differs between the closed loop ``cl`` and the paper's protocol ``m``, and why, from the numbers.
    ``protocol_windows``: which windows the protocol's RMSE is over (the tool's own)."""
    cells = [(key, method, c) for key, by_method in cl.items() for method, c in by_method.items()]
    if not cells:
        return "No closed-loop run to compare."
    ratios = [c["track_beams"] / p for key, method, c in cells
              if c["track_beams"] is not None and (p := _protocol_track_beams(m, key, method))]
    pooled = lambda name: [c[name] for _, _, c in cells if c.get(name) is not None]  # noqa: E731
    tracked = [(method, c) for _, method, c in cells if method != HIERARCHICAL_ONLY]
    hier = [c["counts"]["hierarchical_slots"] / c["counts"]["slots"] for _, c in tracked if c["counts"]["slots"]]
    rmse = [(c["rmse_deg_fov"]["az"], pr["az"]) for method, c in tracked
            if c["rmse_deg_fov"].get("az") is not None and (pr := _protocol_rmse(m, method)).get("az")]
    outside = [1.0 - c["counts"]["track_slots_in_fov"] / c["rmse_deg"]["n"] for _, c in tracked if c["rmse_deg"]["n"]]
    grow = [c["rmse_deg"]["az"] / c["rmse_deg_fov"]["az"] for _, c in tracked
            if c["rmse_deg"].get("az") is not None and c["rmse_deg_fov"].get("az")]
    cells_txt = f"{len(cells)} (level, method) cell" + ("s" if len(cells) > 1 else "")
    txt = [f"Over {cells_txt}, a closed-loop TRACK slot scans {_span(ratios)} times the beams the paper's "
           "protocol charges a tracking slot"
           + (f", and the closed-loop azimuth RMSE over the TRACK slots in the FoV window is "
              f"{_span([a / b for a, b in rmse])} times the protocol's." if rmse else ".")]
    txt.append("The protocol scores every window alone, on a history of echoes from the beam that contains the truth, "
               "so a miss costs that slot's scan and nothing after it. In the closed loop the UAV is in track in "
               f"{_span(pooled('track_fraction'), 3)} of the frames and is lost {_span(pooled('losses_per_min'), 1)} "
               f"times per minute; each loss costs the re-scan of the LOST slots ({_span(pooled('lost_beams'), 1)} "
               f"beams) and a search ({_span(pooled('search_beams'), 1)} beams per SEARCH slot) the protocol never "
               f"pays, and the history then holds the gaps of the lost echoes.")
    txt.append("Its hits are physical (CFAR detection and the angle gate of the dwell, Sec. III-B): a dwell on the "
               "UAV's beam can miss at a low SNR and a neighbouring beam can pass the gate; "
               f"{_span(hier, 3)} of the slots of the trackers end in the hierarchical fallback. The protocol's hit "
               "is the truth's cell.")
    txt.append(f"Vision is missing in {_span(pooled('vision_gap_fraction'), 3)} of the slots, and "
               f"{_span(pooled('fallback_fraction'), 3)} of the TRACK slots run the Echo-only fallback (Sec. V-B).")
    txt.append(f"The protocol's RMSE is over {protocol_windows}; the closed loop keeps tracking on its echoes where "
               f"the protocol stops, and {_span(outside, 3)} of its TRACK slots have the UAV outside the camera's FoV "
               "window, where the learned predictors (and the Echo-only fallback's learned model) run on angles "
               "outside the window they normalise to and were trained in: over every TRACK slot the azimuth RMSE is "
               f"{_span(grow)} times that inside the window. T_comm counts every slot, the search and lost slots "
               "too.")
    return " ".join(txt)


__all__ = ["MISSING", "fmt", "delta", "steering_section", "hit_rate_section", "tracking_section", "rmse_section",
           "vsi_tail_section", "comm_section", "HIERARCHICAL_ONLY", "POSTERIOR_METHOD", "closed_loop_section",
           "closed_loop_text"]
