"""``ccisac-paper --out DIR [--quick]``: the study of the paper's Sec. VI on held-out flights (``make paper``).

What it does (offline, no DDS, through the cores of the nodes; defaults in ``config/models.yaml``,
section ``ccisac_paper``):

1. **Flights**: the TEST flights of the by-flight split the shipped weights were trained with
   (``datasets.split_by_flight`` over the ``ccisac_simulate.flights`` flights with ``ccisac_train``'s
   fractions and seed; :func:`held_out_flights`), so no model has seen them. ``--quick``: the first
   ``quick_flights`` of them.
2. **Camera + echo** per flight (``simulate.simulate_table``: scene -> renderer -> detector ->
   eq. (9)-(10); processes over flights), cached as ``DIR/cache/camera_<key>_f<id>.npz`` where the key
   hashes the scene config, the detector weights, the camera package's source, the scene seed and the
   frame stride (:func:`camera_cache_key`: a scenario or detector change makes a new key). The VSI: V2EDA
   (shipped weights) on the detections (``simulate.add_vsi``). The ESI of every case:
   ``simulate.resimulate_echo`` (eq. (1) synthesis, range-Doppler, CFAR, 2-D MUSIC) at the case's SNR,
   and for the offset cases with the VSI/ESI offset of each row drawn by ``tracker.sync_offset_s`` (the
   bs_node model: the echo comes from the truth propagated at constant velocity by the offset; over half
   a frame, 16.7 ms at 30 fps, the neglected acceleration term 0.5 a dt^2 is at most 1.1 mm at the
   scenario's 8 m/s^2, below 0.003 deg at 20 m). The echo noise of a flight is the same stream in every
   case (common random numbers), so the cases differ by their condition only.
3. **Windows**: the complete 7-frame windows of the base case (``mmfe_windows(complete=True)``: every
   history VSI/ESI and the current VSI valid, ``ccisac-train eval``'s protocol). Every case evaluates
   these same rows; an ESI a case loses (lower SNR, CFAR miss) goes through the Predictor's
   imputation; the echo-loss cases drop one history echo per window with probability 0.2 / 0.9
   (``train.drop_echoes``, seeds ``seed`` / ``seed + 1`` as in ``ccisac-train eval``).
4. **Metrics** per case: ``ccisac_bringup.study.recording.evaluate`` with those windows: every method (vision-only,
   echo-only, kf, mmfe, mmfe-nofuse) through ``Predictor``, V2EDA and its ablations, steering and
   tracking overhead and hit rates per level s, T_comm. ``DIR/paper.json``: case -> that structure
   plus ``case`` (the condition), ``windows``, ``imputed_echo_fraction`` (history echoes the windows
   lack, after the case's losses), and over the frames of the windows' histories ``esi_valid_fraction``
   and ``esi_rmse_deg`` (ESI vs truth at the frame instant: an offset case's error includes the offset).
   **The closed loop** (docs/paper.md, "Two protocols"): every case, level and method (the five trackers,
   hierarchical-only: :class:`HierarchicalOnlyTracker`, and mmfe-posterior: MMFE with bs_node's posterior-ordered
   scan, :data:`CLOSED_LOOP_VARIANTS`) also runs as a system, through the offline closed-loop
   engine (``ccisac_bringup.engine.closed_loop``) on the same camera part and VSI (:func:`closed_loop_frames`),
   the case as bs_node's parameters (:func:`case_parameters`); ``closed_loop.closed_loop_metrics`` of the runs
   pooled over the flights is ``paper.json[case]["closed_loop"]["s<level>"][method]``. ``--quick``: on the
   first ``quick_closed_loop_flights`` flight(s) (config/study.yaml). The (case, level) jobs share the worker
   pool with the cases' evaluation.
5. ``DIR/complexity.json`` (``ccisac_bs.models.complexity.measure``), the Fig. 4 heatmaps
   (``ccisac_bringup.figures.coherence``),
   figures per case under ``DIR/figures/<case>/`` (``recording.write_figures``) and
   ``fig9_rmse_by_case.png``, ``DIR/report.md`` (the paper's numbers of ``paper_reference`` beside ours,
   the text generated from the numbers), ``DIR/run.json`` (flights, wall time, cache use).

Seeded and deterministic: the same config, weights and flights give the same ``paper.json`` (results
are ordered by flight and case, never by completion).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from ccisac_msgs_py.types import Method

from .paper_reference import (
    PAPER_ECHO_LOSS_INCREASE,
    PAPER_FIG10,
    PAPER_OFFSET_MAX_DEGRADATION,
    PAPER_REDUCTION_VS_ECHO,
    PAPER_REDUCTION_VS_KF,
    PAPER_RMSE,
    PAPER_STEERING_REDUCTION,
    PAPER_TABLE3,
)
from .recording import METHODS
from .report import (
    CLOSED_LOOP_VARIANTS,
    HIERARCHICAL_ONLY,
    MISSING,
    POSTERIOR_METHOD,
    closed_loop_section,
    closed_loop_text,
    comm_section,
    fmt,
    hit_rate_section,
    steering_section,
    tracking_section,
    vsi_tail_section,
)

CONFIG_NODE = "ccisac_paper"
#: Every case the study knows (names of paper.json's keys).
ALL_CASES = ("snr0", "snr-1", "snr-2", "few_lost", "many_lost", "offset_delay", "offset_random", "offset_advance")
#: The trackers of the paper's RMSE ordering, best first (Sec. VI-B: MMFE < Echo-only < KF): a claim's order.
ORDER_RMSE = tuple(m.cli_name for m in (Method.MMFE, Method.ECHO_ONLY, Method.KF))
#: The trackers of the paper's robustness claims (echo losses, offsets; Sec. VI-B), in the order the text names.
ROBUST_METHODS = tuple(m.cli_name for m in (Method.MMFE, Method.ECHO_ONLY))


# --- cases ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Case:
    """One condition of the study: transmit SNR [dB], echo-loss probability per window, offset mode."""

    name: str
    snr_db: float
    echo_loss: float = 0.0
    offset_mode: str = "none"

    @property
    def echo_key(self) -> tuple[float, str]:
        """The echo synthesis this case needs (cases with one key share one ESI column)."""
        return (self.snr_db, self.offset_mode)


def parse_case(name: str, base_snr_db: float = 0.0) -> Case:
    """``snr<X>`` (X dB), ``few_lost`` / ``many_lost`` (``train.ECHO_LOSS_FEW`` / ``_MANY`` at the base
    SNR), ``offset_<delay|random|advance>`` (``tracker.SYNC_OFFSET_MODES`` at the base SNR)."""
    from ccisac_bs.tracker import SYNC_OFFSET_MODES
    from ccisac_bs.training.train import ECHO_LOSS_FEW, ECHO_LOSS_MANY

    if name.startswith("snr"):
        try:
            return Case(name, float(name[3:]))
        except ValueError:
            pass
    elif name == "few_lost":
        return Case(name, base_snr_db, echo_loss=ECHO_LOSS_FEW)
    elif name == "many_lost":
        return Case(name, base_snr_db, echo_loss=ECHO_LOSS_MANY)
    elif name.startswith("offset_") and name[7:] in SYNC_OFFSET_MODES and name[7:] != "none":
        return Case(name, base_snr_db, offset_mode=name[7:])
    raise ValueError(f"case {name!r}: expected snr<dB>, few_lost, many_lost or offset_<delay|random|advance>")


def row_offsets_s(mode: str, n: int, max_offset_s: float, seed: int, flight: int) -> np.ndarray:
    """(n,) VSI/ESI offsets [s] of one flight's rows, one ``tracker.sync_offset_s`` draw per row, seeded by
    (seed, flight, mode)."""
    from ccisac_bs.tracker import SYNC_OFFSET_MODES, sync_offset_s

    if mode not in SYNC_OFFSET_MODES:
        raise ValueError(f"offset mode: expected one of {SYNC_OFFSET_MODES}, got {mode!r}")
    rng = np.random.default_rng((seed, flight, 3, SYNC_OFFSET_MODES.index(mode)))
    return np.array([sync_offset_s(mode, max_offset_s, rng) for _ in range(n)], dtype=float)


def held_out_flights(n_flights: int, fractions, seed: int) -> np.ndarray:
    """Sorted ids of the test flights of ``datasets.split_by_flight`` over flights ``0..n_flights-1``
    (what ``ccisac-train`` holds out when it trains on those flights)."""
    from ccisac_bs.training.datasets import split_by_flight

    ids = np.arange(int(n_flights))
    return np.sort(ids[split_by_flight(ids, fractions, seed, ids)[2]])


def select_windows(win: dict, now_rows: np.ndarray) -> dict:
    """The windows of ``win`` (a ``datasets.mmfe_windows`` dict) whose current row is in ``now_rows``, in
    ``now_rows``' order (ValueError naming a row that ``win`` lacks)."""
    from ccisac_bs.models.robust import Window

    now_rows = np.asarray(now_rows, dtype=np.int64)
    pos = {int(r): i for i, r in enumerate(win["rows"][:, -1])}
    missing = [int(r) for r in now_rows if int(r) not in pos]
    if missing:
        raise ValueError(f"windows: no window ends at table rows {missing[:5]}")
    idx = np.array([pos[int(r)] for r in now_rows], dtype=np.int64)
    w = win["window"]
    return {
        "window": Window(*(getattr(w, f.name)[idx] for f in fields(Window))),
        **{k: v[idx] for k, v in win.items() if k != "window"},
    }


# --- configuration ---------------------------------------------------------------------------------

def load_config() -> dict:
    """The ``ccisac_paper`` section plus what it derives from ``ccisac_train`` / ``ccisac_simulate``."""
    from ccisac_bs.training.train import load_training_config
    from ccisac_msgs_py.config import package_parameters

    cfg = package_parameters("ccisac_bringup", CONFIG_NODE, "study.yaml")
    train, sim = load_training_config(), package_parameters("ccisac_bringup", "ccisac_simulate", "study.yaml")
    cfg.update({"split_fractions": tuple(train["split_fractions"]),
                "split_seed": int(train["split_seed"]),
                "n_flights": int(sim["flights"]), "frame_stride": int(sim["frame_stride"]),
                "scene_seed": int(sim["seed"]), "base_snr_db": float(sim["snr_db"])})
    for c in cfg["cases"]:
        parse_case(c)
    return cfg


def camera_cache_key(scene_seed: int, frame_stride: int) -> str:
    """Hash of what the rendered camera part depends on: the scene config, the detector weights, the
    source of the camera package (scene, renderer, detector, crops), the scene seed and the frame
    stride (12 hex digits)."""
    import ccisac_camera
    from ccisac_camera.detector.infer import default_weights_path
    from ccisac_camera.scene import SceneConfig

    h = hashlib.sha256()
    h.update(repr(SceneConfig.from_yaml(seed=scene_seed)).encode())
    h.update(Path(default_weights_path()).read_bytes())
    for src in sorted(Path(ccisac_camera.__file__).parent.rglob("*.py")):
        h.update(src.read_bytes())
    h.update(f"{scene_seed}/{frame_stride}".encode())
    return h.hexdigest()[:12]


# --- per-flight work (runs in the worker processes) -------------------------------------------------

def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def _camera_part(flight: int, frame_stride: int, scene_seed: int, base_snr_db: float, path: Path) -> tuple:
    """The flight's camera table (cached at ``path``) and the camera-side truth (truth_box, in_view, and
    visible_fraction: None from a cache written without it)."""
    from ccisac_bs.training.datasets import FrameTable

    names = [f.name for f in fields(FrameTable)]
    if path.is_file():
        with np.load(path) as z:
            vis = z["visible_fraction"] if "visible_fraction" in z else None
            return FrameTable(**{k: z[k] for k in names}), z["truth_box"], z["in_view"], True, vis
    from ccisac_camera.scene import Scene, SceneConfig

    from .simulate import simulate_table

    table = simulate_table(1, frame_stride, scene_seed, base_snr_db, first_flight=flight, progress=False)
    scene = Scene(SceneConfig.from_yaml(seed=scene_seed))
    truth = [scene.truth(flight * scene.frames_per_flight + int(j) * frame_stride) for j in table.frame_index]
    truth_box = np.array([u.box_xywh if u.in_view else (0.0, 0.0, 0.0, 0.0) for u in truth], dtype=float)
    in_view = np.array([bool(u.in_view) for u in truth])
    vis = np.array([float(u.visible_fraction) for u in truth])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, truth_box=truth_box, in_view=in_view, visible_fraction=vis,
                        **{k: getattr(table, k) for k in names})
    tmp.replace(path)
    return table, truth_box, in_view, False, vis


def simulate_flight(job: dict) -> dict:
    """One flight: the camera part (cache) and the ESI of every echo key. ``job``: flight, frame_stride,
    scene_seed, base_snr_db, cache_path, echo_keys [(snr_db, offset_mode)], max_offset_s, seed, truths (also
    return the scene's truth of every sample, :func:`flight_truths`, for the closed loop)."""
    from .simulate import resimulate_echo

    table, truth_box, in_view, cached, vis = _camera_part(job["flight"], job["frame_stride"], job["scene_seed"],
                                                          job["base_snr_db"], Path(job["cache_path"]))
    echoes = {}
    for snr_db, mode in job["echo_keys"]:
        off = None if mode == "none" else row_offsets_s(mode, len(table), job["max_offset_s"], job["seed"],
                                                        job["flight"])
        t = resimulate_echo(table, snr_db, job["frame_stride"], job["scene_seed"], offset_s=off)
        echoes[(snr_db, mode)] = (t.esi, t.esi_valid, np.zeros(len(table)) if off is None else off)
    truths = (flight_truths(job["flight"], table.frame_index, job["scene_seed"], job["frame_stride"], table.stamp_ns)
              if job.get("truths") else None)
    return {"flight": job["flight"], "table": table, "truth_box": truth_box, "in_view": in_view,
            "visible_fraction": vis, "echoes": echoes, "cached": cached, "truths": truths}


def evaluate_case(job: dict) -> tuple[str, dict, dict]:
    """One case through ``recording.evaluate`` (runs in a worker). ``job``: case, data, windows, levels."""
    from . import metrics
    from .recording import evaluate

    case: Case = job["case"]
    data, win = job["data"], job["windows"]
    m, raw = evaluate(data, tuple(job["levels"]), windows=win)
    t = data["table"]
    w = win["window"]
    hist = np.unique(win["rows"][:, :-1]) if len(win["rows"]) else np.zeros(0, np.int64)
    ok = hist[t.esi_valid[hist]]
    m["case"] = {"name": case.name, "snr_db": case.snr_db, "echo_loss": case.echo_loss,
                 "offset_mode": case.offset_mode, "offset_max_s": job["max_offset_s"]}
    m["windows"] = int(w.batch)
    m["esi_valid_fraction"] = float(len(ok) / len(hist)) if len(hist) else None
    m["esi_rmse_deg"] = metrics.rmse_deg(t.esi[ok, 0], t.esi[ok, 1], t.truth[ok, 0], t.truth[ok, 1])
    m["imputed_echo_fraction"] = float(np.mean(~w.esi_valid)) if w.batch else None
    return case.name, m, raw


# --- the closed loop (docs/paper.md, "Two protocols") ----------------------------------------------------

#: The closed-loop methods: every tracker of the paper's protocol, then hierarchical search in every slot
#: without vision (the baseline of Table 2 run as a system), then MMFE with the posterior-ordered scan (beyond the
#: paper: :data:`CLOSED_LOOP_VARIANTS`).
CLOSED_LOOP_METHODS = (*METHODS, HIERARCHICAL_ONLY, POSTERIOR_METHOD)


def case_parameters(case: Case, max_offset_s: float) -> dict:
    """The closed loop's parameters of ``case``, in bs_node's names (bs_node.yaml): the transmit SNR
    ``echo.snr_db``; ``echo_loss_rate`` = the case's echo-loss probability, per slot (bs_node.yaml's reading of
    few / many lost: 0.2 / 0.9 of the slots lose their echo; the paper's protocol drops one history echo in
    that fraction of the windows instead); ``sync_offset_mode`` and ``sync_offset_max_s`` (half a frame)."""
    return {"echo.snr_db": float(case.snr_db), "echo_loss_rate": float(case.echo_loss),
            "sync_offset_mode": case.offset_mode, "sync_offset_max_s": float(max_offset_s)}


def closed_loop_seed(seed: int, flight: int, level: int, case_params: dict) -> int:
    """The BS generator's seed of one run (echo noise, losses, offsets): one stream per (study seed, flight,
    level, SNR), the same for every method and for the loss and offset cases at that SNR (common random
    numbers: the first draws agree; the streams part where the methods illuminate different beams)."""
    snr = int(round((float(case_params["echo.snr_db"]) + 100.0) * 100))
    return int(np.random.SeedSequence((int(seed), int(flight), 7, int(level), snr)).generate_state(1)[0] >> 1)


def flight_truths(flight: int, frame_index, scene_seed: int, frame_stride: int, stamps=None) -> list:
    """The scene's truth of every sample of ``flight`` (global frame ``flight * frames_per_flight + frame_index
    * frame_stride``), in the order of ``frame_index``; ``stamps``: the table's, checked against the scene."""
    from ccisac_camera.scene import Scene, SceneConfig

    scene = Scene(SceneConfig.from_yaml(seed=scene_seed))
    out = [scene.truth(int(flight) * scene.frames_per_flight + int(j) * frame_stride) for j in frame_index]
    if stamps is not None and any(u.stamp_ns != int(t) for u, t in zip(out, stamps)):
        raise ValueError(f"flight {flight}: the table's stamps do not match the scene (wrong seed or frame_stride?)")
    return out


def closed_loop_frames(truths: list, table, rows=slice(None)) -> tuple[list, list]:
    """The camera part of one flight for the engine, ``(camera_frames, vsis)`` in frame order: per sample the
    scene's truth (:func:`flight_truths`) with the cached detection of ``table`` (a ``FrameTable`` after
    ``simulate.add_vsi``; its ``rows`` of the flight), as ``engine.camera_part.CameraFrame``, and the VSI the
    paper's protocol uses for that frame (V2EDA on the detection; ``valid = False`` without one). The VSIs are
    given to the engine, so the frames carry no crop."""
    from ccisac_msgs_py.types import VSI, Detection

    from ..engine.camera_part import CameraFrame

    det, box, score = table.det_valid[rows], table.box[rows], table.score[rows]
    vsi, ok = table.vsi[rows], table.vsi_valid[rows]
    if len(det) != len(truths):
        raise ValueError(f"closed_loop_frames: {len(truths)} truths for {len(det)} table rows")
    frames, vsis = [], []
    for j, u in enumerate(truths):
        d = (Detection(u.stamp_ns, True, *(float(x) for x in box[j]), float(np.clip(score[j], 0.0, 1.0)))
             if det[j] else Detection.none(u.stamp_ns))
        frames.append(CameraFrame(u, d, None))
        if ok[j]:
            th, ph = (float(x) for x in vsi[j])
            vsis.append(VSI(u.stamp_ns, True, th % (2 * np.pi), float(np.clip(ph, -np.pi / 2, np.pi / 2)), d.score))
        else:
            vsis.append(VSI(u.stamp_ns, False))
    return frames, vsis


class HierarchicalOnlyTracker:
    """Hierarchical search in every slot without vision (the Table 2 baseline as a system): each slot runs
    ``scanning.hierarchical_search`` from the root down to level s through the slot's physical illuminator.
    The slot's phase is TRACK when the previous slot found the UAV (held), else SEARCH; no prediction, so the
    MSI is invalid; an ESI enters nothing (no history). The interface of ``tracker.CcIsacTracker.step``."""

    def __init__(self, level: int) -> None:
        from ccisac_bs.codebook import Beam
        from ccisac_msgs_py.types import Phase

        self.level = int(level)
        self.phase = Phase.IDLE
        self.last_beam = Beam(self.level, 1, 1)

    def reset(self) -> None:
        from ccisac_msgs_py.types import Phase

        self.phase = Phase.IDLE

    def step(self, stamp_ns: int, vsi, illuminate, *, echo_lost: bool = False):
        from ccisac_bs.resources import slot_resources
        from ccisac_bs.scanning import ScanResult, hierarchical_search
        from ccisac_bs.tracker import SlotOutcome
        from ccisac_msgs_py.types import ESI, MSI, BeamDecision, Phase, ScanStage

        slot_phase = Phase.TRACK if self.phase is Phase.TRACK else Phase.SEARCH
        beam, illuminated, payload = hierarchical_search(self.level, illuminate)
        found = beam is not None
        esi = ESI(stamp_ns, False)
        if found:
            got = getattr(payload, "esi", None)
            if got is not None and got.valid and not echo_lost:
                esi = got
            self.last_beam = beam
        stage = ScanStage.HIERARCHICAL if found else ScanStage.NONE
        self.phase = Phase.TRACK if found else Phase.IDLE
        shown = beam if found else self.last_beam
        decision = BeamDecision(stamp_ns, self.level, shown.m_h, shown.m_v, len(illuminated), slot_phase, found, stage)
        scan = ScanResult(self.level, found, beam, stage, tuple(illuminated), (0, 0, 0, 0), 0, len(illuminated),
                          payload)
        return SlotOutcome(decision, esi, MSI(stamp_ns, False), slot_resources(len(illuminated), stamp_ns), scan,
                           self.phase)


def engine_overrides(case_params: dict, level: int, method: str, seed: int, n_frames: int,
                     frame_period_s: float, latency_ms: float | None = None) -> dict:
    """The engine's overrides of one run (``engine.closed_loop.engine_parameters``): scene_node's frame rate and
    duration of the given frames (1 / ``frame_period_s``, ``n_frames`` of them), bs_node's case parameters,
    level, method (hierarchical-only: bs_node's default, its tracker is replaced; :data:`CLOSED_LOOP_VARIANTS`: their
    bs_node parameters), seed and latency [ms] (None:
    ``closed_loop_latency_ms`` of config/study.yaml)."""
    if latency_ms is None:
        latency_ms = float(load_config()["closed_loop_latency_ms"])
    bs = {**case_params, "codebook.level": int(level), "seed": int(seed), "latency_ms": float(latency_ms)}
    if method in CLOSED_LOOP_VARIANTS:
        bs.update(CLOSED_LOOP_VARIANTS[method])
    elif method != HIERARCHICAL_ONLY:
        bs["method"] = method
    return {"scene_node": {"fps": 1.0 / frame_period_s, "duration_s": n_frames * frame_period_s}, "bs_node": bs}


def run_closed_loop(frames: tuple[list, list], case_params: dict, level: int, method: str, seed: int = 0,
                    frame_period_s: float = 0.1, latency_ms: float | None = None) -> list:
    """One closed-loop run of a flight through the offline engine (``ccisac_bringup.engine.closed_loop``,
    imported here): ``engine.records.SlotRecord`` per frame, in frame order.

    ``frames``: :func:`closed_loop_frames` (the camera part given to the engine, with the frames' VSIs);
    ``case_params``: :func:`case_parameters`; ``method``: one of :data:`CLOSED_LOOP_METHODS`; ``seed``: the BS
    generator's (:func:`closed_loop_seed`); ``frame_period_s``: the time between the frames. Hierarchical-only
    runs the engine's ``ClosedLoop`` (slot scheduler, slot core, physical dwells) with
    :class:`HierarchicalOnlyTracker` in place of the tracker."""
    from ..engine import closed_loop as engine

    camera_frames, vsis = frames
    params = engine.engine_parameters(engine_overrides(case_params, level, method, seed, len(camera_frames),
                                                       frame_period_s, latency_ms))
    if engine.run_length(params["scene_node"]) != len(camera_frames):
        raise ValueError(f"frame_period_s {frame_period_s}: the engine's run length differs from "
                         f"{len(camera_frames)} frames")
    loop = engine.ClosedLoop(params)
    if method == HIERARCHICAL_ONLY:
        loop.bs.tracker = HierarchicalOnlyTracker(int(level))
    return loop.run(camera_frames, None, vsis)


def closed_loop_job(job: dict) -> tuple[str, str, dict]:
    """One (case, level) of the closed loop (runs in a worker): every method of ``job["methods"]`` on every
    flight of ``job["frames"]`` (flight -> :func:`closed_loop_frames`), pooled per method ->
    ``(case, "s<level>", method -> closed_loop_metrics)``. ``job``: case, case_params, level, methods, frames,
    seed, frame_period_s, latency_ms (absent: config/study.yaml)."""
    from .closed_loop import closed_loop_metrics

    level, params = int(job["level"]), job["case_params"]
    out = {}
    for method in job["methods"]:
        records = []
        for flight, frames in job["frames"].items():
            records += run_closed_loop(frames, params, level, method,
                                       closed_loop_seed(job["seed"], flight, level, params), job["frame_period_s"],
                                       job.get("latency_ms"))
        out[method] = closed_loop_metrics(records, job["frame_period_s"])
    return job["case"], f"s{level}", out


def closed_loop_results(cells) -> dict:
    """``case -> {"s<level>": {method: metrics}}`` from ``(case, level_key, {method: metrics})`` cells, the levels
    in increasing order and the methods in :data:`CLOSED_LOOP_METHODS`' order (others after them)."""
    out: dict = {}
    for case, key, by_method in cells:
        out.setdefault(case, {})[key] = by_method
    order = {m: i for i, m in enumerate(CLOSED_LOOP_METHODS)}
    return {case: {k: dict(sorted(levels[k].items(), key=lambda kv: (order.get(kv[0], len(order)), kv[0])))
                   for k in sorted(levels, key=lambda k: int(k[1:]))}
            for case, levels in out.items()}


def closed_loop_jobs(the_cases, levels, per_flight: list[dict], camera, cfg: dict, max_offset_s: float,
                     frame_period_s: float, flights=None) -> list[dict]:
    """The (case, level) jobs of :func:`closed_loop_job`, the highest level first (the longest scans). The
    frames of each flight of ``flights`` (None: all of ``per_flight``): its truths (``simulate_flight``) with
    its rows of ``camera`` (the concatenated tables of ``per_flight``, in that order, after ``simulate.add_vsi``)."""
    frames, start = {}, 0
    for r in per_flight:
        rows = slice(start, start + len(r["table"]))
        start = rows.stop
        if flights is None or int(r["flight"]) in flights:
            frames[int(r["flight"])] = closed_loop_frames(r["truths"], camera, rows)
    return [{"kind": "closed_loop", "case": case.name, "case_params": case_parameters(case, max_offset_s),
             "level": int(s), "methods": CLOSED_LOOP_METHODS, "frames": frames, "seed": int(cfg["seed"]),
             "frame_period_s": float(frame_period_s), "latency_ms": float(cfg["closed_loop_latency_ms"])}
            for s in sorted(levels, reverse=True) for case in the_cases]


def _run_job(job: dict):
    """The pool's one entry point: a case's evaluation or a (case, level) of the closed loop."""
    return closed_loop_job(job) if job.get("kind") == "closed_loop" else evaluate_case(job)


# --- the study ---------------------------------------------------------------------------------------

class _InProcess(contextlib.AbstractContextManager):
    """``--workers 1``: the pool's ``map`` in this process (same results, easier to debug)."""

    def __exit__(self, *exc) -> None:
        return None

    @staticmethod
    def map(fn, iterable):
        return map(fn, iterable)


def run_study(out: Path, *, quick: bool = False, flights: list[int] | None = None, cases=None, workers=None,
              complexity_runs: int | None = None, progress: bool = True, closed_loop: bool = True,
              closed_loop_flights: int | None = None) -> dict:
    """The whole study into ``out``; returns ``{"paper": case -> metrics, "run": run info}``. ``closed_loop``:
    also run the closed loop of every case, level and method (``paper[case]["closed_loop"]``) on the first
    ``closed_loop_flights`` of the flights (None: ``quick_closed_loop_flights`` with ``quick``, else
    ``closed_loop_flights`` of config/study.yaml)."""
    import torch
    from tqdm import tqdm

    from ccisac_bs.models.weights import load_weights
    from ccisac_bs.training import datasets
    from ccisac_bs.training.train import drop_echoes
    from ccisac_camera.scene import SceneConfig

    from . import recording as ev
    from .simulate import add_vsi

    t_start = time.perf_counter()
    torch.set_num_threads(1)
    cfg = load_config()
    case_names = list(cases or cfg["cases"])
    the_cases = [parse_case(c, cfg["base_snr_db"]) for c in case_names]
    held = held_out_flights(cfg["n_flights"], cfg["split_fractions"], cfg["split_seed"])
    if flights is None:
        flights = held[: int(cfg["quick_flights"])] if quick else held
    flights = [int(f) for f in flights]
    if not flights:
        raise ValueError("flights: expected at least one flight")
    levels = tuple(int(s) for s in cfg["levels"])
    workers = int(workers or cfg["workers"])
    if closed_loop_flights is None:
        closed_loop_flights = int(cfg["quick_closed_loop_flights"] if quick else cfg["closed_loop_flights"])
    if closed_loop_flights < 1:
        raise ValueError(f"closed_loop_flights: expected >= 1, got {closed_loop_flights}")
    cl_flights = flights[: int(closed_loop_flights)]
    scene_cfg = SceneConfig.from_yaml(seed=cfg["scene_seed"])
    max_offset_s = float(cfg["offset_max_frames"]) / scene_cfg.fps
    key = camera_cache_key(cfg["scene_seed"], cfg["frame_stride"])
    cache = out / "cache"
    echo_keys = sorted({c.echo_key for c in the_cases} | {(cfg["base_snr_db"], "none")})
    out.mkdir(parents=True, exist_ok=True)
    jobs = [{"flight": f, "frame_stride": cfg["frame_stride"], "scene_seed": cfg["scene_seed"],
             "base_snr_db": cfg["base_snr_db"], "cache_path": str(cache / f"camera_{key}_f{f:04d}.npz"),
             "echo_keys": echo_keys, "max_offset_s": max_offset_s, "seed": int(cfg["seed"]),
             "truths": closed_loop and f in cl_flights} for f in flights]

    if workers > 1:
        import multiprocessing

        pool_cm = ProcessPoolExecutor(max_workers=workers, initializer=_init_worker,
                                      mp_context=multiprocessing.get_context("spawn"))
    else:
        pool_cm = _InProcess()
    with pool_cm as pool:
        per_flight = list(tqdm(pool.map(simulate_flight, jobs), total=len(jobs), desc="simulate flights",
                               unit="flight", disable=not progress, file=sys.stderr))
        t_sim = time.perf_counter() - t_start
        per_flight.sort(key=lambda r: r["flight"])
        camera = datasets.FrameTable.concatenate([r["table"] for r in per_flight])
        truth_box = np.concatenate([r["truth_box"] for r in per_flight])
        in_view = np.concatenate([r["in_view"] for r in per_flight])
        vis = (None if any(r.get("visible_fraction") is None for r in per_flight)
               else np.concatenate([r["visible_fraction"] for r in per_flight]))  # the VSI tail's occlusion test
        add_vsi(camera, load_weights("v2eda")[0])
        tables = {}
        for k in echo_keys:
            t = camera.select(np.ones(len(camera), bool))
            t.esi[:] = np.concatenate([r["echoes"][k][0] for r in per_flight])
            t.esi_valid[:] = np.concatenate([r["echoes"][k][1] for r in per_flight])
            tables[k] = t
        base = datasets.mmfe_windows(tables[(cfg["base_snr_db"], "none")], complete=True)
        now_rows = base["rows"][:, -1]
        if not len(now_rows):
            raise ValueError(f"flights {flights}: no complete 7-frame window in the FoV (too few frames?)")
        eval_jobs = []
        for case in the_cases:
            table = tables[case.echo_key]
            win = select_windows(datasets.mmfe_windows(table, complete=False), now_rows)
            if case.echo_loss > 0:
                # ccisac-train eval's seeds: few -> seed, many -> seed + 1
                loss_seed = int(cfg["seed"]) + (0 if case.name == "few_lost" else 1)
                win["window"] = drop_echoes(win["window"], case.echo_loss, loss_seed)
            data = {"table": table, "truth_box": truth_box, "in_view": in_view, "visible_fraction": vis,
                    "beams": [], "snr_db": []}
            eval_jobs.append({"case": case, "data": data, "windows": win, "levels": levels,
                              "max_offset_s": max_offset_s})
        cl_jobs = closed_loop_jobs(the_cases, levels, per_flight, camera, cfg, max_offset_s,
                                   cfg["frame_stride"] / scene_cfg.fps, cl_flights) if closed_loop else []
        # the closed loop's (case, level) jobs first, the longest first: the pool stays busy to the end
        results = list(tqdm(pool.map(_run_job, cl_jobs + eval_jobs), total=len(cl_jobs) + len(eval_jobs),
                            desc="closed loop + evaluate cases", unit="job", disable=not progress, file=sys.stderr))
        cl_cells, results = results[:len(cl_jobs)], results[len(cl_jobs):]
    t_eval = time.perf_counter() - t_start - t_sim
    paper = {name: ev.clean(m) for name, m, _ in results}
    if closed_loop:
        for name, cl in closed_loop_results(cl_cells).items():
            paper[name]["closed_loop"] = ev.clean(cl)
    raws = {name: raw for name, _, raw in results}
    (out / "paper.json").write_text(json.dumps(paper, indent=2, allow_nan=False) + "\n")

    # figures, complexity, coherence
    for name in case_names:
        d = out / "figures" / name
        d.mkdir(parents=True, exist_ok=True)
        ev.write_figures(paper[name], raws[name], d, live=False)
    write_rmse_figure(paper, out / "fig9_rmse_by_case.png")
    from ccisac_bringup.figures import coherence
    from ccisac_bs.models import complexity

    runs = int(complexity_runs or (cfg["quick_complexity_runs"] if quick else cfg["complexity_runs"]))
    comp = {name: complexity.measure(name, runs) for name in complexity.REPORTED}
    (out / "complexity.json").write_text(json.dumps({"runs": runs, "models": comp}, indent=2) + "\n")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        coherence.main(["--out", str(out)])
    run = {"flights": flights, "held_out_flights": [int(f) for f in held], "quick": quick, "cases": case_names,
           "frames": len(camera), "windows": int(len(now_rows)), "levels": list(levels), "workers": workers,
           "camera_cache": {"key": key, "hits": sum(r["cached"] for r in per_flight), "flights": len(per_flight)},
           "max_offset_s": max_offset_s, "seed": int(cfg["seed"]), "frame_stride": cfg["frame_stride"],
           "fps": float(scene_cfg.fps),
           "complexity_runs": runs, "coherence": buf.getvalue().strip().splitlines(),
           "closed_loop": {"flights": cl_flights if closed_loop else [],
                           "runs": len(cl_jobs) * len(CLOSED_LOOP_METHODS) * len(cl_flights),
                           "methods": list(CLOSED_LOOP_METHODS) if closed_loop else [],
                           "latency_ms": float(cfg["closed_loop_latency_ms"]),
                           "frame_period_s": cfg["frame_stride"] / scene_cfg.fps,
                           "case_parameters": {c.name: case_parameters(c, max_offset_s) for c in the_cases}},
           "seconds": {"simulate": round(t_sim, 1), "evaluate": round(t_eval, 1),
                       "total": round(time.perf_counter() - t_start, 1)}}
    write_report(paper, comp, run, out)
    run["seconds"]["total"] = round(time.perf_counter() - t_start, 1)
    (out / "run.json").write_text(json.dumps(run, indent=2) + "\n")
    return {"paper": paper, "run": run}


# --- figures --------------------------------------------------------------------------------------

def write_rmse_figure(paper: dict, path: Path) -> None:
    """Fig. 9 analogue: azimuth / elevation RMSE of every method in every case (bars)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .recording import TRACKERS as METHODS  # the KF with the authors' settings too

    cases = list(paper)
    fig, ax = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    width = 0.8 / len(METHODS)
    for j, comp in enumerate(("az", "el")):
        for i, name in enumerate(METHODS):
            vals = [paper[c]["rmse_deg"].get(name, {}).get(comp) for c in cases]
            ax[j].bar(np.arange(len(cases)) + i * width, [np.nan if v is None else v for v in vals], width,
                      label=name)
        ax[j].set(ylabel=f"{'azimuth' if comp == 'az' else 'elevation'} RMSE [deg]", yscale="log")
    ax[1].set_xticks(np.arange(len(cases)) + 0.4 - width / 2, cases, fontsize=8)
    ax[0].legend(fontsize=7, ncol=len(METHODS))
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


# --- the generated text ----------------------------------------------------------------------------

def ordering_holds(values: dict, order) -> bool | None:
    """Whether ``values[order[0]] < values[order[1]] < ...`` (None when a value is missing)."""
    v = [values.get(k) for k in order]
    if any(x is None for x in v):
        return None
    return all(a < b for a, b in zip(v, v[1:]))


def reduction_pct(ours, baseline):
    """(ours - baseline) / baseline in %, None when a value is missing or the baseline is 0."""
    if ours is None or baseline is None or baseline == 0:
        return None
    return 100.0 * (ours - baseline) / baseline


def _count(flags) -> tuple[int, int]:
    known = [f for f in flags if f is not None]
    return sum(known), len(known)


def steering_text(m: dict) -> str:
    so = m["steering_overhead"]
    red = {k: reduction_pct(v["v2eda"], v["hierarchical"]) for k, v in so.items()}
    known = [r for r in red.values() if r is not None]
    if not known:
        return "No frame had a VSI, so the steering overhead is not measured."
    mean = -float(np.mean(known))
    fewer = f"{mean:.1f} % fewer" if mean >= 0 else f"{-mean:.1f} % more"
    grows = ordering_holds({k: v["v2eda"] for k, v in so.items()}, list(so))
    i1 = m["hit_rates"].get("s2", {}).get("I1")
    miss6 = m["hit_rates"].get("s6", {}).get("miss")
    return (f"V2EDA-guided steering scans on average {fewer} beams than hierarchical scanning over "
            f"s = {', '.join(k[1:] for k in so)} (paper: {PAPER_STEERING_REDUCTION:.0f} % fewer; reduction per level "
            + ", ".join(f"{k} {fmt(-r if r is not None else None, 1)} %" for k, r in red.items())
            + f"). The cost {'grows strictly' if grows else 'does not grow strictly'} with s "
            f"(paper: it grows, as the beams narrow). The VSI's own beam (I1) is hit in {fmt(i1, 3)} of the frames "
            f"at s = 2 (paper {PAPER_FIG10[2][0]:g}), and {fmt(miss6, 3)} are missed by I1..I4 at s = 6 "
            f"(paper {PAPER_FIG10[6][3]:g}). "
            f"The VSI's RMSE (az {fmt(m['rmse_deg'].get('vsi-recorded', {}).get('az'), 3)}, el "
            f"{fmt(m['rmse_deg'].get('vsi-recorded', {}).get('el'), 3)} deg) sets these rates: the beams' cells "
            f"(width pi / 2^s in psi) halve per level, so the same VSI error costs more scans at larger s.")


def rmse_case_text(name: str, m: dict, base: dict | None) -> str:
    r = {k: v for k, v in m["rmse_deg"].items()}
    parts = []
    for comp, label in (("az", "azimuth"), ("el", "elevation")):
        vals = {k: r.get(k, {}).get(comp) for k in ORDER_RMSE}
        ok = ordering_holds(vals, ORDER_RMSE)
        paper = PAPER_RMSE.get(name, {})
        pv = {k: (paper.get(k) or (None, None))[0 if comp == "az" else 1] for k in ORDER_RMSE}
        pok = ordering_holds(pv, ORDER_RMSE)
        verdict = "is unknown" if ok is None else "holds" if ok else "does not hold"
        parts.append(f"{label}: MMFE < Echo-only < KF {verdict}"
                     f" ({', '.join(f'{k} {fmt(v)}' for k, v in vals.items())} deg"
                     + ("" if pok is None else f"; paper {'holds' if pok else 'does not hold'}") + ")")
    txt = "; ".join(parts) + "."
    if base is not None and name != "snr0":
        deltas = []
        for k in ORDER_RMSE:
            a, b = r.get(k, {}), base["rmse_deg"].get(k, {})
            if None not in (a.get("az"), b.get("az"), a.get("el"), b.get("el")):
                deltas.append(f"{k} {a['az'] - b['az']:+.4f} / {a['el'] - b['el']:+.4f}")
        if deltas:
            txt += " Change over snr0 (az / el, deg): " + ", ".join(deltas) + "."
        if name.startswith("offset_"):
            txt += (" Paper: at most +" + ", +".join(f"{v[0]:.2f} / {v[1]:.2f} ({k})"
                                                  for k, v in PAPER_OFFSET_MAX_DEGRADATION.items()) + " deg.")
    return txt


def overhead_text(paper: dict) -> str:
    """MMFE's reduction over Echo-only / KF over every case and level, and the orderings in beams."""
    vs_echo, vs_kf, order = [], [], []
    for m in paper.values():
        to = m["tracking_overhead"]
        for k in to.get("mmfe", {}):
            mm, eo, kf = to["mmfe"].get(k), to.get("echo-only", {}).get(k), to.get("kf", {}).get(k)
            if (r := reduction_pct(mm, eo)) is not None:
                vs_echo.append(-r)
            if (r := reduction_pct(mm, kf)) is not None:
                vs_kf.append(-r)
            order.append(None if None in (mm, eo, kf) else (mm <= eo <= kf))
    held, n = _count(order)
    rng = lambda v: f"{min(v):.2f} .. {max(v):.2f} %" if v else MISSING  # noqa: E731
    return (f"Over all {len(paper)} cases and the levels, MMFE's tracking overhead is lower than Echo-only's by "
            f"{rng(vs_echo)} (paper {PAPER_REDUCTION_VS_ECHO[0]} .. {PAPER_REDUCTION_VS_ECHO[1]} %; negative = MMFE "
            f"scans more) and lower than KF's by {rng(vs_kf)} (paper {PAPER_REDUCTION_VS_KF[0]} .. "
            f"{PAPER_REDUCTION_VS_KF[1]} %). The ordering MMFE <= Echo-only <= KF in beams scanned holds in {held} of "
            f"{n} (case, level) cells (paper: in all of them).")


def why_text(paper: dict, sample_interval_s: float | None = None) -> str:
    """Explanations that follow from the measured accuracies. ``sample_interval_s``: time between samples."""
    b = paper.get("snr0") or next(iter(paper.values()))
    r = b["rmse_deg"]
    esi, vsi = b.get("esi_rmse_deg", {}), r.get("vsi-recorded", {})
    L = []
    if None not in (esi.get("az"), vsi.get("az")):
        ratio = vsi["az"] / max(esi["az"], 1e-9)
        better = f"{ratio:.1f}x more" if ratio >= 1 else f"{1 / max(ratio, 1e-9):.1f}x less"
        L.append(f"The ESI of our echo chain (2-D MUSIC after CFAR) has RMSE az {fmt(esi['az'])} / el "
                 f"{fmt(esi.get('el'))} deg against the truth (history frames of the windows), the VSI az "
                 f"{fmt(vsi['az'])} / el {fmt(vsi.get('el'))} deg (every frame with a VSI): the echo is {better} "
                 "accurate in azimuth. "
                 + ("With an echo that much better than vision, fusing the VSI can add little, so MMFE cannot gain "
                    "much over Echo-only. "
                    if ratio > 3 else
                    "The two modalities are of comparable accuracy, the regime where fusion can help. "))
    eo, mm = r.get("echo-only", {}).get("az"), r.get("mmfe", {}).get("az")
    pe, pm = PAPER_RMSE["snr0"]["echo-only"][0], PAPER_RMSE["snr0"]["mmfe"][0]
    if None not in (eo, mm):
        txt = f"Our Echo-only azimuth RMSE is {eo / pe:.2f}x the paper's and MMFE's {mm / pm:.2f}x"
        if esi.get("az") is not None and esi["az"] > 0:
            step = "" if sample_interval_s is None else f" {sample_interval_s * 1e3:.0f} ms"
            txt += (f"; Echo-only's error is {eo / esi['az']:.1f}x that of the ESI it is fed, the rest being the "
                    f"prediction of the next sample ({step.strip() or 'one interval'} ahead) from the history")
        L.append(txt + ".")
    snr = [c for c in ("snr0", "snr-1", "snr-2") if c in paper]
    if len(snr) > 1:
        grows = {k: ordering_holds({c: paper[c]["rmse_deg"].get(k, {}).get("az") for c in snr}, snr)
                 for k in (m.cli_name for m in (Method.ECHO_ONLY, Method.MMFE, Method.KF))}  # the sentence's order
        ev = [paper[c].get("esi_rmse_deg", {}).get("az") for c in snr]
        fr = [paper[c].get("esi_valid_fraction") for c in snr]
        L.append("Lowering the transmit SNR (" + ", ".join(snr) + ") changes the ESI azimuth RMSE "
                 + " -> ".join(fmt(v) for v in ev) + " deg and the fraction of valid echoes "
                 + " -> ".join(fmt(v, 3) for v in fr) + "; the tracking azimuth RMSE grows strictly with falling "
                 "SNR for " + (", ".join(k for k, g in grows.items() if g) or "no method")
                 + " (paper: for every method).")
    offs = [c for c in ("offset_delay", "offset_random", "offset_advance") if c in paper]
    if len(offs) > 1:
        best = {}
        for comp in ("az", "el"):
            for k in ROBUST_METHODS:
                vals = {c: paper[c]["rmse_deg"].get(k, {}).get(comp) for c in offs}
                if None not in vals.values():
                    best[(comp, k)] = min(vals, key=vals.get)[7:]
        if best:
            L.append("Among the offsets, the lowest RMSE is at: " + ", ".join(
                f"{k} {'azimuth' if comp == 'az' else 'elevation'} {mode}" for (comp, k), mode in best.items())
                + " (paper: azimuth benefits from echo delay, elevation from echo advance).")
    lost = [c for c in ("few_lost", "many_lost") if c in paper]
    if lost:
        frac = ", ".join(f"{c} {fmt(paper[c].get('imputed_echo_fraction'), 3)}" for c in lost)
        worst = {k: max((paper[c]["rmse_deg"].get(k, {}).get("az") or 0.0) - (b["rmse_deg"].get(k, {}).get("az")
                                                                              or 0.0) for c in lost)
                 for k in ROBUST_METHODS}
        robust = worst["mmfe"] <= worst["echo-only"]
        inc = PAPER_ECHO_LOSS_INCREASE
        pap = f"+{max(inc['mmfe'][0]):.2f} vs +{max(inc['echo-only'][0]):.2f}"  # largest azimuth increases
        L.append(f"The echo-loss cases impute a fraction {frac} of the history echoes (one echo in 0.2 / 0.9 of "
                 f"the windows, the authors' protocol). The largest azimuth increase is {worst['mmfe']:+.4f} deg for "
                 f"MMFE and {worst['echo-only']:+.4f} deg for Echo-only: MMFE is "
                 + (f"the more robust, as in the paper ({pap})." if robust else
                    f"the less robust, unlike the paper ({pap}): its modality-aware imputation puts the VSI "
                    "of the lost step in the azimuth, so a VSI less accurate than the ESI (above) hurts it."))
    return " ".join(x.strip() for x in L)


def write_report(paper: dict, comp: dict, run: dict, out: Path) -> None:
    """``out/report.md``: the results section, ours beside the paper's, the text generated from the numbers."""
    from ccisac_bs.models import V2EDA_NAMES

    from . import recording as ev
    from .paper_reference import PAPER_TABLE1

    cases = list(paper)
    base_name = "snr0" if "snr0" in paper else cases[0]
    base = paper[base_name]
    flights = run["flights"]
    L = ["# CC-ISAC study of Sec. VI (ccisac-paper)", "",
         f"Held-out flights of the default scenario: {len(flights)} ({', '.join(map(str, flights))}), "
         f"{run['frames']} frames (camera frame stride {run['frame_stride']}), {run['windows']} complete 7-frame "
         f"windows evaluated in every case; codebook levels s = {', '.join(map(str, run['levels']))}; study seed "
         f"{run['seed']}; VSI/ESI offsets up to t = {1e3 * run['max_offset_s']:.2f} ms (half a frame). "
         f"{'QUICK run (few flights): wide error bars. ' if run['quick'] else ''}"
         + ("The flights are the test part of the by-flight split the shipped weights were trained with, so no "
            "model has seen them. " if set(flights) <= set(run["held_out_flights"]) else
            f"**{len(set(flights) - set(run['held_out_flights']))} of these flights are not held out: the models may "
            "have trained on them.** ")
         + "Our world is synthetic (renderer, detector, echo simulator), not DeepSense 6G: compare "
         "orderings and trends, not absolute values.", "",
         "Cases: " + "; ".join(
             f"`{c}`: SNR {paper[c]['case']['snr_db']:g} dB"
             + (f", echo loss p = {paper[c]['case']['echo_loss']:g}" if paper[c]['case']['echo_loss'] else "")
             + (f", offset {paper[c]['case']['offset_mode']}" if paper[c]['case']['offset_mode'] != "none" else "")
             for c in cases) + ".", ""]

    L += ["## A. Vision-assisted beam steering (Task B)", "",
          f"The VSI does not depend on the echo, so steering is the same in every case (from `{base_name}`).", ""]
    L += steering_section(base, "### Table 2: mean beams scanned") + [""]
    L += hit_rate_section(base, "### Fig. 10: hit rates of the VSI") + ["", steering_text(base), ""]
    L += vsi_tail_section(base, "### Where the VSI tail comes from") + [""]
    v = {k: base["rmse_deg"].get(k, {}) for k in V2EDA_NAMES}
    best = min((k for k in v if v[k].get("az") is not None), key=lambda k: v[k]["az"] + v[k]["el"], default=None)
    L += ["### V2EDA and its ablations (Fig. 7)", "", "| model | n | az RMSE [deg] | el RMSE [deg] |",
          "|---|---|---|---|"]
    L += [f"| {k} | {x.get('n', 0)} | {fmt(x.get('az'))} | {fmt(x.get('el'))} |" for k, x in v.items()]
    L += ["", f"Lowest az + el RMSE: {best} (paper: the full V2EDA, with real cross-attention, beats its ablations)"
          + (", as in the paper." if best == "v2eda" else ", unlike the paper.") if best else "No V2EDA sample.", ""]

    L += ["## B. Tracking accuracy (Task C, Fig. 8-9)", "",
          "| method | " + " | ".join(f"{c} az / el" for c in cases) + " |", "|---|" + "---|" * len(cases)]
    for name in ev.TRACKERS:  # the contract's methods, then the KF with the authors' settings
        cells = []
        for c in cases:
            r = paper[c]["rmse_deg"].get(name, {})
            p = PAPER_RMSE.get(c, {}).get(name)
            cells.append(f"{fmt(r.get('az'), 3)} / {fmt(r.get('el'), 3)}"
                         + ("" if p is None else f" ({fmt(p[0], 3)} / {fmt(p[1], 3)})"))
        L.append(f"| {name} | " + " | ".join(cells) + " |")
    L += ["", "RMSE [deg], ours (paper's in brackets where it gives them). "]
    for c in cases:
        L += [f"- `{c}`: {rmse_case_text(c, paper[c], base)}"]
    L += ["", "## C. Tracking overhead (Table 3)", "", overhead_text(paper), ""]
    for c in cases:
        pap = {k: v for k, v in PAPER_TABLE3.get(c, {}).items()}
        L += tracking_section(paper[c], f"### `{c}`: mean beams scanned", paper=pap) + [""]
    L += ["## D. Communication time recovered (Fig. 11)", "", f"From `{base_name}`.", ""]
    L += comm_section(base) + [""]
    L += ["## E. Complexity (Table 1)", "", f"Batch 1, one thread, frozen TorchScript, {run['complexity_runs']} timed "
          "calls (`ccisac-complexity`).", "",
          "| model | params (paper) | FLOPs (paper) | latency ms (paper) |", "|---|---|---|---|"]
    for name, r in comp.items():
        p = PAPER_TABLE1.get(name, {})
        L.append(f"| {name} | {r['params']} ({p.get('params', MISSING)}) | {r['flops']} "
                 f"({p.get('flops') or MISSING}) | {r['latency_ms_mean']:.3f} ({p.get('latency_ms', MISSING)}) |")
    L += ["", "## F. Coherence time (Fig. 4)", "", "`coherence_d100.png`, `coherence_d200.png`:", ""]
    L += [f"- {line.replace(str(out) + '/', '')}" for line in run["coherence"]]
    L += ["", "## G. What matches, what does not, and why", "",
          why_text(paper, run["frame_stride"] / run["fps"]), "",
          f"Wall time: {run['seconds']['total']:.0f} s (simulation {run['seconds']['simulate']:.0f} s, evaluation "
          f"{run['seconds']['evaluate']:.0f} s) with {run['workers']} workers; camera cache "
          f"{run['camera_cache']['hits']} of {run['camera_cache']['flights']} flights.", ""]
    if any("closed_loop" in paper[c] for c in cases):
        L += closed_loop_report(paper, run)
    (out / "report.md").write_text("\n".join(L) + "\n")


def closed_loop_report(paper: dict, run: dict) -> list[str]:
    """Section H: per case, the closed loop of every level and method beside the paper's protocol (report.py's
    table), the generated comparison of the two, and the orderings across cases."""
    cl_run = run.get("closed_loop", {})
    period = cl_run.get("frame_period_s")
    flights = cl_run.get("flights", [])
    intro = ("Each case also runs as a system (docs/paper.md, \"Two protocols\"), through the offline closed-loop "
             f"engine on held-out flight{'s' if len(flights) != 1 else ''} {', '.join(map(str, flights))} "
             f"({cl_run.get('runs', 0)} runs): every sample frame of the protocol, with its camera part and VSI, is a "
             "sensing slot of bs_node's scheduler and slot core (tracker, physical dwells, Echo-only fallback, "
             f"latency {fmt(cl_run.get('latency_ms'), 0)} ms), {fmt(period * 1e3 if period else None, 0)} ms apart, "
             "with the case's transmit SNR, echo losses (per slot, bs_node's `echo_loss_rate`) and VSI/ESI offsets; "
             "hierarchical-only searches hierarchically in every slot without vision. Closed-loop numbers, the "
             "paper's protocol in brackets (search: V2EDA steering; track: the tracking overhead, for "
             "hierarchical-only the 2.5 s of Table 2; RMSE: the complete windows; T_comm: MMFE tracking).")
    L = ["## H. Closed loop beside the paper's protocol", "", intro, "",
         closed_loop_cases_text(paper), ""]
    for c, m in paper.items():
        if "closed_loop" not in m:
            continue
        L += closed_loop_section(m, m["closed_loop"], f"### `{c}`")
        L += [closed_loop_text(m, m["closed_loop"], "the complete 7-frame windows of snr0"), ""]
    return L


def closed_loop_cases_text(paper: dict) -> str:
    """The orderings of the two protocols side by side over the (case, level) cells."""
    order_cl, order_pp, track = [], [], []
    for m in paper.values():
        for by_method in m.get("closed_loop", {}).values():
            order_cl.append(ordering_holds({k: (by_method.get(k) or {}).get("rmse_deg_fov", {}).get("az")
                                            for k in ORDER_RMSE}, ORDER_RMSE))
            order_pp.append(ordering_holds({k: m["rmse_deg"].get(k, {}).get("az") for k in ORDER_RMSE}, ORDER_RMSE))
            track.append(ordering_holds({k: (by_method.get(k) or {}).get("track_beams") for k in ORDER_RMSE},
                                        ORDER_RMSE))
    (hc, nc), (hp, npp), (ht, nt) = _count(order_cl), _count(order_pp), _count(track)
    return (f"The azimuth ordering MMFE < Echo-only < KF holds in {hc} of {nc} (case, level) cells of the closed loop "
            f"(RMSE over the TRACK slots in the FoV window) and in {hp} of {npp} of the paper's protocol (its RMSE "
            f"does not depend on the level); in closed-loop beams per TRACK slot the same ordering holds in {ht} of "
            f"{nt} cells.")


# --- CLI ----------------------------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    from ccisac_msgs_py import cli  # one-line errors, exit 2

    cfg = load_config()
    ap = cli.ArgumentParser(prog="ccisac-paper", description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=cli.output_dir, required=True, help="output directory (created; DIR/cache is reused)")
    ap.add_argument("--quick", action="store_true", help=f"the first {cfg['quick_flights']} held-out flights only")
    ap.add_argument("--flights", type=cli.number(0, integer=True), nargs="+", default=None,
                    help="these flight ids instead (any flights)")
    ap.add_argument("--cases", nargs="+", default=None, choices=ALL_CASES, help="a subset of the cases")
    ap.add_argument("--workers", type=cli.number(1, integer=True), default=int(cfg["workers"]))
    ap.add_argument("--complexity-runs", type=cli.number(1, integer=True), default=None)
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.add_argument("--no-closed-loop", action="store_true",
                    help="the paper's protocol only (no closed-loop runs, no paper.json closed_loop keys)")
    ap.add_argument("--closed-loop-flights", type=cli.number(1, integer=True), default=None,
                    help=f"the closed loop on the first N flights (default: {cfg['quick_closed_loop_flights']} with "
                    f"--quick, else {cfg['closed_loop_flights']}; config/study.yaml)")
    args = ap.parse_args(argv)
    if args.workers < 1:
        ap.error("--workers must be >= 1")
    res = run_study(args.out, quick=args.quick, flights=args.flights, cases=args.cases, workers=args.workers,
                    complexity_runs=args.complexity_runs, progress=not args.quiet,
                    closed_loop=not args.no_closed_loop, closed_loop_flights=args.closed_loop_flights)
    run, paper = res["run"], res["paper"]
    mm = {c: paper[c]["rmse_deg"].get("mmfe", {}) for c in paper}
    print(f"ccisac-paper: {len(run['flights'])} flights, {run['frames']} frames, {run['windows']} windows, "
          f"{len(paper)} cases in {run['seconds']['total']:.0f} s -> {args.out}: paper.json, report.md, run.json, "
          "complexity.json, figures/; MMFE az RMSE " + ", ".join(f"{c} {fmt(v.get('az'), 3)}" for c, v in mm.items()))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
