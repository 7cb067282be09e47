"""Recovery after injected faults (docs/reliability.md): how fast and how cheaply the BS gets its track back.

Pure Python (numpy; no rclpy). Inputs are the beam decisions of a recording, one per sensing
slot (stamp, phase, hit, beams scanned), whether the true UAV was inside the camera's angle
window (``frames.FOV_WINDOW``) at each slot, and the fault windows ``[start, end)`` [ns] of
the recording (``ccisac_msgs_py.faults`` records them on ``/diagnostics``). Per window:

* ``frames`` / ``decided``: truth frames inside the window and how many got a beam decision
  (a killed bs_node decides nothing until its respawn is up);
* ``track_continuity``: fraction of the window's decided slots with the UAV in the FoV window
  whose phase is TRACK (1 = the track held through the fault); None without such slots;
* after the fault clears (``end``), from the first decided slot with the UAV in the FoV window
  (``first_slot_after_s`` [s] after ``end``): ``reacquire_slots`` = slots before the first one
  whose scan found the UAV (``hit``; 0 = the first slot after the fault already had it: the
  track held or came back at once), ``reacquire_s`` [s] = that slot's stamp - ``end``,
  ``beams_in_recovery`` = beams scanned from the first slot after ``end`` through that slot;
  ``reacquired`` False (and the figures None) when no slot of the recording found it again.

``by_kind`` aggregates the windows of one fault kind (worst and median re-acquisition, mean
continuity); ``baseline`` is the TRACK fraction and beams per slot outside every window.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .report import fmt

#: Phase codes of ``ccisac_msgs_py.types.Phase`` (kept numeric so this module needs no message types).
PHASE_TRACK = 2


@dataclass(frozen=True)
class Slots:
    """Beam decisions of a recording, sorted by stamp: ``stamp_ns`` (N,) int64 [ns], ``phase`` (N,) int
    (Phase codes), ``hit`` (N,) bool, ``beams`` (N,) int (beams scanned), ``in_fov`` (N,) bool (truth inside
    the FoV window), and ``frame_stamps_ns`` (M,) int64: every truth frame of the recording."""

    stamp_ns: np.ndarray
    phase: np.ndarray
    hit: np.ndarray
    beams: np.ndarray
    in_fov: np.ndarray
    frame_stamps_ns: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.stamp_ns)
        for name in ("phase", "hit", "beams", "in_fov"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"Slots.{name}: expected {n} values (one per slot), got {len(getattr(self, name))}")
        if n > 1 and np.any(np.diff(self.stamp_ns) < 0):
            raise ValueError("Slots.stamp_ns: expected stamps sorted in increasing order")

    @classmethod
    def from_lists(cls, stamp_ns, phase, hit, beams, in_fov=None, frame_stamps_ns=None) -> Slots:
        st = np.asarray(stamp_ns, np.int64)
        order = np.argsort(st, kind="stable")
        fov = np.ones(len(st), bool) if in_fov is None else np.asarray(in_fov, bool)
        frames_ = st if frame_stamps_ns is None else np.sort(np.asarray(frame_stamps_ns, np.int64))
        return cls(st[order], np.asarray(phase, np.int64)[order], np.asarray(hit, bool)[order],
                   np.asarray(beams, np.int64)[order], fov[order], frames_)


@dataclass(frozen=True)
class FaultWindow:
    """One fault: ``kind`` (e.g. ``camera_blackout``, ``kill.bs_node``), active over ``[start_ns, end_ns)``."""

    kind: str
    start_ns: int
    end_ns: int

    def __post_init__(self) -> None:
        if self.end_ns < self.start_ns:
            raise ValueError(f"FaultWindow {self.kind}: expected start <= end, got {self.start_ns} > {self.end_ns}")


def window_recovery(slots: Slots, w: FaultWindow) -> dict:
    """The recovery figures of one window (module docstring); times in s, counts in slots/beams."""
    st = slots.stamp_ns
    inside = (st >= w.start_ns) & (st < w.end_ns)
    fr = slots.frame_stamps_ns
    held = inside & slots.in_fov
    out: dict = {
        "kind": w.kind,
        "start_ns": int(w.start_ns),
        "end_ns": int(w.end_ns),
        "duration_s": (w.end_ns - w.start_ns) / 1e9,
        "frames": int(np.sum((fr >= w.start_ns) & (fr < w.end_ns))),
        "decided": int(inside.sum()),
        "track_continuity": float(np.mean(slots.phase[held] == PHASE_TRACK)) if held.any() else None,
        "beams_in_window": int(slots.beams[inside].sum()),
        "first_slot_after_s": None,
        "reacquired": False,
        "reacquire_slots": None,
        "reacquire_s": None,
        "beams_in_recovery": None,
    }
    after = np.flatnonzero((st >= w.end_ns) & slots.in_fov)
    if not len(after):
        return out
    first = int(after[0])
    out["first_slot_after_s"] = (int(st[first]) - w.end_ns) / 1e9
    hits = np.flatnonzero(slots.hit[first:])
    if not len(hits):
        return out
    j = first + int(hits[0])
    out.update(reacquired=True, reacquire_slots=int(j - first), reacquire_s=(int(st[j]) - w.end_ns) / 1e9,
               beams_in_recovery=int(slots.beams[first:j + 1].sum()))
    return out


def _stats(values) -> dict:
    vals = [v for v in values if v is not None]
    if not vals:
        return {"max": None, "median": None}
    return {"max": float(max(vals)), "median": float(np.median(vals))}


def aggregate(rows: list[dict]) -> dict[str, dict]:
    """Per fault kind: windows, how many re-acquired, max / median of the re-acquisition figures, mean continuity."""
    by_kind: dict[str, dict] = {}
    for kind in sorted({r["kind"] for r in rows}):
        rs = [r for r in rows if r["kind"] == kind]
        cont = [r["track_continuity"] for r in rs if r["track_continuity"] is not None]
        by_kind[kind] = {
            "windows": len(rs),
            "reacquired": sum(r["reacquired"] for r in rs),
            **{k: _stats([r[k] for r in rs])
               for k in ("reacquire_slots", "reacquire_s", "first_slot_after_s", "beams_in_recovery")},
            "track_continuity_mean": float(np.mean(cont)) if cont else None,
        }
    return by_kind


def recovery_metrics(slots: Slots, windows: list[FaultWindow]) -> dict:
    """``{"windows": [per window], "by_kind": {kind: aggregate}, "baseline": {...}}`` (module docstring)."""
    rows = [window_recovery(slots, w) for w in sorted(windows, key=lambda w: (w.start_ns, w.kind))]
    by_kind = aggregate(rows)
    outside = np.ones(len(slots.stamp_ns), bool)
    for w in windows:
        outside &= ~((slots.stamp_ns >= w.start_ns) & (slots.stamp_ns < w.end_ns))
    base = outside & slots.in_fov
    baseline = {
        "slots": int(base.sum()),
        "track_fraction": float(np.mean(slots.phase[base] == PHASE_TRACK)) if base.any() else None,
        "beams_per_slot": float(np.mean(slots.beams[base])) if base.any() else None,
    }
    return {"windows": rows, "by_kind": by_kind, "baseline": baseline}


# --- from a recording ------------------------------------------------------------------------------

def read_recording(path: str | Path, allow_partial: bool = False) -> tuple[Slots, list[FaultWindow]]:
    """Beam decisions, truth and the fault windows recorded on ``/diagnostics`` of one MCAP.

    Each diagnostics status's ``fault.*`` keys are read with that status's ``fault.t0_ns`` (else the
    first truth stamp of the recording: frame 0 when the recorder started first).
    """
    from ccisac_msgs_py import convert, faults, frames, topics
    from ccisac_msgs_py.mcap_io import read_messages
    from ccisac_msgs_py.types import ContractError

    truth: dict[int, tuple[float, float]] = {}
    beams: dict[int, object] = {}
    statuses: dict[str, dict[str, str]] = {}
    names = [topics.TRUTH.name, topics.BEAM.name, topics.DIAGNOSTICS_TOPIC.name]
    for rec in read_messages(path, names, allow_partial=allow_partial):
        if rec.topic == topics.DIAGNOSTICS_TOPIC.name:
            try:
                arr = rec.deserialize()
            except Exception:  # noqa: BLE001 - a damaged diagnostics record is not a fault record
                continue
            for st in arr.status:
                vals = {kv.key: kv.value for kv in st.values if kv.key.startswith(faults.KEY_PREFIX)}
                if vals:
                    statuses.setdefault(st.name, {}).update(vals)
            continue
        try:
            obj = convert.DECODERS[rec.topic](rec.deserialize())
        except (ContractError, ValueError):
            continue
        if rec.topic == topics.TRUTH.name:
            truth[obj.stamp_ns] = (obj.theta_rad, obj.phi_rad)
        else:
            beams[obj.stamp_ns] = obj
    stamps = sorted(beams)
    fov = [bool(frames.FOV_WINDOW.contains(*truth[s])) if s in truth else True for s in stamps]
    slots = Slots.from_lists(stamps, [int(beams[s].phase) for s in stamps], [bool(beams[s].hit) for s in stamps],
                             [int(beams[s].beams_scanned) for s in stamps], fov, sorted(truth))
    first = min(truth) if truth else (stamps[0] if stamps else 0)
    last = max([*truth, *stamps], default=first)
    windows: list[FaultWindow] = []
    for vals in statuses.values():
        t0 = faults.faults_from_diagnostics(vals, 0.0).t0_ns or first
        rec_faults = faults.faults_from_diagnostics(vals, max((last - t0) / 1e9, 0.0) + 1e-9)
        for kind, spans in rec_faults.windows.items():
            for s, e in spans:
                start, end = t0 + int(round(s * 1e9)), t0 + int(round(e * 1e9))
                if start <= last:
                    windows.append(FaultWindow(kind, start, min(end, last + 1)))
    return slots, windows


def recovery_from_recordings(paths, allow_partial: bool = False) -> dict | None:
    """Recovery figures per recording (``files``) and per fault kind over all of them; None without faults."""
    files = []
    all_rows: list[dict] = []
    for p in paths:
        slots, windows = read_recording(p, allow_partial)
        if not windows:
            continue
        m = recovery_metrics(slots, windows)
        files.append({"input": str(p), **m})
        all_rows += m["windows"]
    if not files:
        return None
    return {"by_kind": aggregate(all_rows), "files": files}


def report_lines(rec: dict) -> list[str]:
    """The "Recovery" section of ccisac-eval's report.md."""
    lines = ["", "## Recovery after injected faults", "",
             "Per fault kind over all windows (docs/reliability.md): re-acquisition = the first slot after the "
             "fault clears whose scan finds the UAV (0 slots: the track held); continuity = TRACK fraction of the "
             "slots inside the window with the UAV in the FoV window.", "",
             "| fault | windows | re-acquired | slots (max / median) | time [s] (max / median) | first slot after "
             "[s] (max) | beams in recovery (max) | continuity |",
             "|---|---|---|---|---|---|---|---|"]
    for kind, a in rec["by_kind"].items():
        lines.append(
            f"| {kind} | {a['windows']} | {a['reacquired']} | {fmt(a['reacquire_slots']['max'], 0)} / "
            f"{fmt(a['reacquire_slots']['median'], 1)} | {fmt(a['reacquire_s']['max'], 2)} / "
            f"{fmt(a['reacquire_s']['median'], 2)} | {fmt(a['first_slot_after_s']['max'], 2)} | "
            f"{fmt(a['beams_in_recovery']['max'], 0)} | {fmt(a['track_continuity_mean'], 3)} |")
    for f in rec["files"]:
        b = f["baseline"]
        lines += ["", f"{f['input']}: outside the fault windows {b['slots']} slots, TRACK fraction "
                  f"{fmt(b['track_fraction'], 3)}, {fmt(b['beams_per_slot'], 2)} beams per slot."]
    return lines
