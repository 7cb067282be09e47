"""Latency sweep of the closed loop: hit rate and tracking overhead against the processing latency L per codebook
level s (docs/physics.md section 12, beside the paper's coherence-time argument, Sec. III-D, Fig. 4).

For each held-out flight of the study (``study.paper.held_out_flights``, the flights no model trained on; the
camera part computed once per flight and cached), each tracking method (default: MMFE, and Vision-only, the
paper's predictor from the VSI history alone), each level s and each ``latency_ms`` L, one closed-loop run of the whole
flight (:func:`.closed_loop.run_closed_loop`: the same camera frames, bs_node's seed, the echo of beam j from
the truth at capture + L + t_ssb(j)). ``truth-vsi`` (:data:`TRUTH_VSI`) is a study instrument, not a tracker
of the system: every frame's VSI is the UAV's exact direction at capture (when it is in the camera's view) and
every TRACK slot is steered by it (:class:`SteerByVsi`), so what the latency costs is all that is left. Per
(method, s, L), over the flights' slots:

* ``track_hit_rate``: TRACK slots whose scan found the UAV / TRACK slots (the track kept from slot to slot);
* ``hit_fraction``: slots whose scan found the UAV / slots; ``track_fraction``: TRACK slots / slots;
* ``track_beams``: mean beams illuminated per TRACK slot (the tracking overhead, eq. (over)'s simulation
  accounting), ``beams_per_slot``: over every slot;
* ``search_beams``: mean beams per SEARCH slot (a VSI-steered search from IDLE/LOST), ``search_i1_share``:
  SEARCH slots that hit the VSI's own beam (stage I1);
* ``coherence_ms_p50``: the median over the TRACK slots of Delta T_s = tan(1/2^(s+1)) d / v_perp
  (``ccisac_bs.resources.coherence_time_s``; d and v_perp of the truth at capture), the time the UAV stays
  within half a level-s beam: the paper's argument is that one camera frame (33 ms) is well inside it.

Writes ``DIR/latency_sweep.json`` (every number and the run's settings), ``DIR/latency_sweep.md`` (the
tables) and ``DIR/latency_sweep.png`` (both metrics against L, one line per s).
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from ccisac_msgs_py.types import Phase

from .camera_part import CameraCache
from .closed_loop import ClosedLoop, EngineStats, engine_parameters, frame_vsis, run_closed_loop, run_length

DEFAULT_LATENCIES_MS = (0.0, 10.0, 33.0, 66.0, 100.0, 200.0)
DEFAULT_LEVELS = (2, 3, 4, 5, 6)
#: The study instrument: the exact direction at capture steers every slot (module docstring).
TRUTH_VSI = "truth-vsi"
#: MMFE (the paper's tracker: echo history + current VSI) and Vision-only (the paper's predictor from the VSI
#: history alone); the instrument on request (``--method truth-vsi``).
DEFAULT_METHODS = ("mmfe", "vision-only")


class SteerByVsi:
    """A tracking predictor that steers each slot by the frame's own VSI (no history, no prediction); the
    interface of ``models.robust.Predictor.predict_one``."""

    def predict_one(self, _vsi_hist, _esi_hist, vsi_now):
        from ccisac_msgs_py.types import Method

        return vsi_now.theta_rad, vsi_now.phi_rad, Method.VISION_ONLY, False, bool(vsi_now.valid)


def truth_vsis(frames) -> list:
    """The exact VSI of every frame: the truth's direction at capture while the UAV is in the camera's view."""
    from ccisac_msgs_py import frames as fr
    from ccisac_msgs_py.types import VSI

    out = []
    for f in frames:
        t = f.truth
        if t.in_view:
            theta, phi, _d = fr.enu_to_bs_polar(t.position_enu_m)
            out.append(VSI(t.stamp_ns, True, float(theta), float(phi), 1.0))
        else:
            out.append(VSI(t.stamp_ns, False))
    return out


def held_out(n: int) -> list[int]:
    """The first ``n`` held-out flights of the study (``ccisac-paper``'s test flights)."""
    from ..study.paper import held_out_flights, load_config

    cfg = load_config()
    return [int(f) for f in held_out_flights(cfg["n_flights"], cfg["split_fractions"], cfg["split_seed"])[:n]]


def v_perp_and_range(records) -> tuple[np.ndarray, np.ndarray]:
    """(v_perp [m/s], d [m]) of each record's truth at capture: the speed across the line of sight."""
    p = np.array([r.truth.position_enu_m for r in records], float).reshape(-1, 3)
    v = np.array([r.truth.velocity_enu_mps for r in records], float).reshape(-1, 3)
    d = np.linalg.norm(p, axis=1)
    radial = np.sum(v * p, axis=1) / d
    return np.sqrt(np.maximum(np.sum(v * v, axis=1) - radial**2, 0.0)), d


def metrics(records, level: int) -> dict:
    from ccisac_bs.resources import coherence_time_s
    from ccisac_msgs_py.types import ScanStage

    n = len(records)
    track = [r for r in records if r.beam.phase is Phase.TRACK]
    search = [r for r in records if r.beam.phase is Phase.SEARCH]
    out = {
        "slots": n, "track_slots": len(track), "search_slots": len(search),
        "track_hit_rate": float(np.mean([r.beam.hit for r in track])) if track else None,
        "hit_fraction": float(np.mean([r.beam.hit for r in records])) if n else None,
        "track_fraction": len(track) / n if n else None,
        "track_beams": float(np.mean([r.beam.beams_scanned for r in track])) if track else None,
        "beams_per_slot": float(np.mean([r.beam.beams_scanned for r in records])) if n else None,
        "search_beams": float(np.mean([r.beam.beams_scanned for r in search])) if search else None,
        "search_i1_share": float(np.mean([r.beam.stage is ScanStage.I1 for r in search])) if search else None,
        "coherence_ms_p50": None,
    }
    if track:
        vp, d = v_perp_and_range(track)
        out["coherence_ms_p50"] = float(np.median(coherence_time_s(level, d, vp)) * 1e3)
    return out


def sweep(flights: list[int], latencies_ms=DEFAULT_LATENCIES_MS, levels=DEFAULT_LEVELS, methods=DEFAULT_METHODS,
          cache: CameraCache | None = None, progress: bool = True) -> dict:
    """The sweep (module docstring); ``{"settings", "results": [{method, level, latency_ms, flights, metrics}],
    "speed"}``."""
    t_start = time.perf_counter()
    fpf = int(engine_parameters()["scene_node"]["frames_per_flight"])
    results, speed = [], {"frames": 0, "v2eda_s": 0.0, "bs_s": 0.0, "camera_s": 0.0}
    frames_of, vsis_of = {}, {}
    for f in flights:
        scene = {"start_frame": f * fpf, "duration_s": fpf / float(engine_parameters()["scene_node"]["fps"])}
        p = engine_parameters({"scene_node": scene})
        t0 = time.perf_counter()
        if cache is None:
            from .camera_part import compute_camera_frames

            frames_of[f] = compute_camera_frames(p["scene_node"], p["camera_node"], run_length(p["scene_node"]))
        else:
            frames_of[f] = cache.frames(p["scene_node"], p["camera_node"], run_length(p["scene_node"]))
        speed["camera_s"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        vsis_of[f] = frame_vsis(frames_of[f], p["v2eda_node"])  # the same in every cell (camera part alone)
        speed["v2eda_s"] += time.perf_counter() - t0
    for method in methods:
        for s in levels:
            for lat in latencies_ms:
                recs = []
                for f in flights:
                    scene = {"start_frame": f * fpf,
                             "duration_s": fpf / float(engine_parameters()["scene_node"]["fps"])}
                    bs = {"codebook.level": int(s), "latency_ms": float(lat)}
                    st = EngineStats(frames=len(frames_of[f]))
                    if method == TRUTH_VSI:
                        loop = ClosedLoop(engine_parameters({"scene_node": scene, "bs_node": bs}), st.counters)
                        loop.bs.tracker.predictor = SteerByVsi()
                        recs += loop.run(frames_of[f], st, truth_vsis(frames_of[f]))
                    else:
                        recs += run_closed_loop({"scene_node": scene, "bs_node": {**bs, "method": method}},
                                                camera_frames=frames_of[f], vsis=vsis_of[f], stats=st)
                    speed["frames"] += st.frames
                    speed["bs_s"] += st.bs_s
                m = metrics(recs, int(s))
                results.append({"method": method, "level": int(s), "latency_ms": float(lat), "flights": list(flights),
                                **m})
                if progress:
                    print(f"  {method} s={s} L={lat:5.0f} ms  track hit {m['track_hit_rate'] or math.nan:.3f}  "
                          f"track beams {m['track_beams'] or math.nan:.2f}  track {m['track_fraction']:.0%}  "
                          f"search beams {m['search_beams'] or math.nan:.1f}", file=sys.stderr)
    flight_s = speed["frames"] / float(engine_parameters()["scene_node"]["fps"])
    speed.update({"wall_s": time.perf_counter() - t_start, "flight_s": flight_s,
                  "x_realtime_bs": flight_s / max(speed["bs_s"], 1e-9)})
    settings = {"flights": list(flights), "latencies_ms": list(latencies_ms), "levels": list(levels),
                "methods": list(methods), "beam_timing": engine_parameters()["bs_node"]["beam_timing"]}
    return {"settings": settings, "results": results, "speed": speed}


def _cell(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def markdown(result: dict) -> str:
    """Per metric a table: rows (method, s), columns L, and the median coherence time Delta T_s per s."""
    res = result["results"]
    st = result["settings"]
    lats, levels, methods = st["latencies_ms"], st["levels"], st["methods"]
    by = {(r["method"], r["level"], r["latency_ms"]): r for r in res}
    head = "| method | s | " + " | ".join(f"L = {lat:g} ms" for lat in lats) + " | Delta T_s p50 [ms] |"
    sep = "|---" * (len(lats) + 3) + "|"
    lines = []
    for key, title, fmt in (("track_hit_rate", "track hit rate (TRACK slots whose scan found the UAV)", ".3f"),
                            ("track_beams", "tracking overhead (beams per TRACK slot)", ".2f"),
                            ("search_beams", "beams per SEARCH slot (VSI-steered search)", ".1f"),
                            ("track_fraction", "share of slots in TRACK", ".3f")):
        lines += [f"**{title}**", "", head, sep]
        for method in methods:
            for s in levels:
                coh = by[(method, s, lats[0])]["coherence_ms_p50"]
                lines.append(f"| {method} | {s} | " + " | ".join(_cell(by[(method, s, lat)][key], fmt) for lat in lats)
                             + f" | {_cell(coh, '.0f')} |")
        lines.append("")
    return "\n".join(lines)


def figure(result: dict, path: Path) -> None:
    """Track hit rate and beams per TRACK slot against L, one line per (method, s)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = result["results"]
    st = result["settings"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    styles = {m: ls for m, ls in zip(st["methods"], ("-", "--", ":", "-."))}
    for method in st["methods"]:
        for i, s in enumerate(st["levels"]):
            rows = sorted((r for r in res if r["level"] == s and r["method"] == method), key=lambda r: r["latency_ms"])
            lat = [r["latency_ms"] for r in rows]
            for ax, key in zip(axes, ("track_hit_rate", "track_beams")):
                ax.plot(lat, [np.nan if r[key] is None else r[key] for r in rows], marker="o", ls=styles[method],
                        color=f"C{i}", label=f"{method} s={s}")
    axes[0].set(xlabel="latency L [ms]", ylabel="track hit rate", title="TRACK slots whose scan hit")
    axes[1].set(xlabel="latency L [ms]", ylabel="beams per TRACK slot", title="tracking overhead")
    for ax in axes:
        ax.axvline(1e3 / 30.0, color="grey", lw=0.8, ls=":")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, ncol=2)
    fig.suptitle(f"closed loop vs processing latency ({len(st['flights'])} held-out flights, "
                 f"beam timing {st['beam_timing']})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def sweep_main(out: Path, *, flights=None, n_flights: int = 4, latencies_ms=DEFAULT_LATENCIES_MS,
               levels=DEFAULT_LEVELS, methods=DEFAULT_METHODS, cache: CameraCache | None = None,
               argv=None) -> int:
    flights = list(flights) if flights else held_out(n_flights)
    result = sweep(flights, tuple(latencies_ms), tuple(levels), tuple(methods), cache)
    result["settings"]["command"] = "ccisac-closed-loop " + " ".join(argv or [])
    out.mkdir(parents=True, exist_ok=True)
    (out / "latency_sweep.json").write_text(json.dumps(result, indent=1))
    md = markdown(result)
    (out / "latency_sweep.md").write_text(md + "\n")
    figure(result, out / "latency_sweep.png")
    print(md)
    sp = result["speed"]
    print(f"{len(result['results'])} cells x {len(flights)} flights in {sp['wall_s']:.0f} s "
          f"(the BS side {sp['x_realtime_bs']:.1f}x real time); {out}/latency_sweep.{{json,md,png}}")
    return 0
