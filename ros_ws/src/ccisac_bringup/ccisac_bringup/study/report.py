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
    L = [title, "",
         "| s | hierarchical | paper V2EDA | ours (simulation) | delta | ours eq.(over) | ours authors' eq. |",
         "|---|---|---|---|---|---|---|"]
    for k in levels:
        s, so = int(k[1:]), m["steering_overhead"][k]
        L.append(f"| {s} | {so['hierarchical']:.1f} | {fmt(PAPER_STEERING.get(s))} | {fmt(so['v2eda'])} | "
                 f"{delta(so['v2eda'], PAPER_STEERING.get(s))} | {fmt(m['v2eda_paper_eq'][k])} | "
                 f"{fmt(m['v2eda_authors_eq'][k])} |")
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


def comm_section(m: dict) -> list[str]:
    L = ["| s | T_comm steering paper / FR2 [ms] | T_comm MMFE tracking paper / FR2 [ms] |", "|---|---|---|"]
    for k in m["comm_time_ms"]:
        c = m["comm_time_ms"][k]
        f2 = lambda x: f"{fmt(x['paper']['t_comm_ms'], 3)} / {fmt(x['fr2']['t_comm_ms'], 3)}" if x else MISSING  # noqa: E731
        L.append(f"| {k[1:]} | {f2(c.get('steering'))} | {f2(c.get('tracking_mmfe'))} |")
    return L


__all__ = ["MISSING", "fmt", "delta", "steering_section", "hit_rate_section", "tracking_section", "rmse_section",
           "comm_section"]
