"""One (cell, flight) task of a sweep, as a worker runs it (docs/sweeps.md, "Protocols" and "Metrics").

:func:`run_task` runs the task's protocols on its flight with its cell's parameters and returns the row: the
sweep's metrics by name (None: no sample, or the protocol did not run on that flight).

* ``closed_loop``, camera ``engine``: the offline engine (``engine.closed_loop``: ``engine_parameters`` of the
  cell's overrides, the scenario seed, ``start_frame = flight x frames_per_flight``, ``duration_s`` of the
  sweep or the whole flight, bs_node ``latency_ms`` 0 unless set, bs_node ``seed`` the task's), its camera part
  from the :class:`~ccisac_bringup.engine.camera_part.CameraCache` in ``CACHE/camera`` (keyed by the scene and
  camera parameters and the frames: shared by every cell of the same scenario, flight and camera config), the
  VSI of every frame by v2eda_node's core; ``study.closed_loop.closed_loop_metrics`` of the records (frame
  period 1 / fps).
* ``closed_loop``, camera ``study``: ``ccisac-paper``'s closed loop (``study.paper.run_closed_loop``) on the
  flight's samples of the study's table (``study.paper.simulate_flight``, cached in ``CACHE/study``), the
  cell's bs_node parameters as the case, frame period ``frame_stride / fps``.
* ``paper``: the paper's protocol (Sec. VI; ``study.paper.evaluate_case``) on the flight alone: its complete
  7-frame windows of the base SNR, the echo at the cell's ``echo.snr_db`` and ``sync_offset_mode``, one history
  echo dropped in ``echo_loss_rate`` of the windows; the echo losses and offsets drawn from the task's seed. The
  evaluation covers every method and level, so it is cached per (flight, case, seed) in ``CACHE/paper`` and
  shared by cells that differ in level, method or a closed-loop parameter.

``hierarchical-only`` as bs_node ``method``: hierarchical search in every slot (``study.paper``'s
``HierarchicalOnlyTracker``); it has no paper-protocol metrics (None).
"""

from __future__ import annotations

import fcntl
import functools
import hashlib
import json
import os
import socket
import tempfile
import time
from pathlib import Path

import numpy as np

# --- metrics ------------------------------------------------------------------------------------------------


def flatten(d: dict, prefix: str = "") -> dict:
    """Nested dicts -> ``{"a.b.c": value}``."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _hit(k: str):
    return lambda m, method, s: m["hit_rates"][f"s{s}"][k]


#: The paper protocol's metrics: name -> value of ``evaluate_case``'s metrics for the cell's method and level s.
PAPER_METRICS = {
    "rmse_az_deg": lambda m, method, s: m["rmse_deg"][method]["az"],
    "rmse_el_deg": lambda m, method, s: m["rmse_deg"][method]["el"],
    "rmse_n": lambda m, method, s: m["rmse_deg"][method]["n"],
    "track_beams": lambda m, method, s: m["tracking_overhead"][method][f"s{s}"],
    "fallback_fraction": lambda m, method, s: m["tracking_fallback_fraction"][method],
    "search_beams": lambda m, method, s: m["steering_overhead"][f"s{s}"]["v2eda"],
    "hierarchical_beams": lambda m, method, s: m["steering_overhead"][f"s{s}"]["hierarchical"],
    **{f"hit_rate_{k}": _hit(k) for k in ("I1", "I2", "I3", "I4", "miss")},
    "v2eda_rmse_az_deg": lambda m, method, s: m["rmse_deg"]["v2eda"]["az"],
    "v2eda_rmse_el_deg": lambda m, method, s: m["rmse_deg"]["v2eda"]["el"],
    "vsi_rmse_az_deg": lambda m, method, s: m["rmse_deg"]["vsi-recorded"]["az"],
    "vsi_rmse_el_deg": lambda m, method, s: m["rmse_deg"]["vsi-recorded"]["el"],
    "esi_rmse_az_deg": lambda m, method, s: m["esi_rmse_deg"]["az"],
    "esi_rmse_el_deg": lambda m, method, s: m["esi_rmse_deg"]["el"],
    "esi_valid_fraction": lambda m, method, s: m["esi_valid_fraction"],
    "imputed_echo_fraction": lambda m, method, s: m["imputed_echo_fraction"],
    "windows": lambda m, method, s: m["windows"],
    "t_comm_steering_ms": lambda m, method, s: m["comm_time_ms"][f"s{s}"]["steering"]["paper"]["t_comm_ms"],
    "t_comm_tracking_ms": lambda m, method, s: m["comm_time_ms"][f"s{s}"]["tracking_mmfe"]["paper"]["t_comm_ms"],
}


def closed_loop_result(records: list, frame_period_s: float) -> dict:
    """``study.closed_loop.closed_loop_metrics`` of a run, plus ``track_hit_rate``: TRACK slots whose scan found
    the UAV / TRACK slots (1 - losses / TRACK slots; None without a TRACK slot), as ``engine.latency_sweep``."""
    from ..study.closed_loop import closed_loop_metrics

    m = closed_loop_metrics(records, frame_period_s)
    c = m["counts"]
    m["track_hit_rate"] = (c["track_slots"] - c["losses"]) / c["track_slots"] if c["track_slots"] else None
    return m


@functools.cache
def metric_names() -> dict[str, tuple]:
    """protocol -> its metric names (``closed_loop.<key>``: the flattened keys of :func:`closed_loop_result`)."""
    return {"closed_loop": tuple(f"closed_loop.{k}" for k in flatten(closed_loop_result([], 1.0))),
            "paper": tuple(f"paper.{k}" for k in PAPER_METRICS)}


def extract(name: str, results: dict, method: str, level: int):
    """Metric ``name`` of a task's results (protocol -> its metrics dict); None without a value."""
    proto, _, key = name.partition(".")
    m = results.get(proto)
    if m is None:
        return None
    if proto == "closed_loop":
        return flatten(m).get(key)
    try:
        return PAPER_METRICS[key](m, method, level)
    except (KeyError, TypeError):  # a method the protocol does not evaluate (hierarchical-only), a level without data
        return None


# --- helpers ------------------------------------------------------------------------------------------------

@functools.cache
def _defaults() -> dict:
    from ..engine.closed_loop import engine_parameters

    return engine_parameters()


@functools.cache
def _study_config() -> dict:
    from ..study.paper import load_config

    return load_config()


@functools.cache
def _v2eda_model():
    from ccisac_bs.models.weights import load_weights

    return load_weights("v2eda")[0]


@functools.cache
def _code_digest() -> str:
    """What a cached paper-protocol evaluation depends on besides its parameters: the BS package's and the study's
    source, the BS weights (the camera part has its own key, ``study.paper.camera_cache_key``)."""
    import ccisac_bs
    from ccisac_msgs_py.paths import share_file

    from .. import study

    h = hashlib.sha256()
    for root in (Path(ccisac_bs.__file__).parent, Path(study.__file__).parent):
        for src in sorted(root.rglob("*.py")):
            h.update(src.name.encode())
            h.update(src.read_bytes())
    try:
        weights = share_file("ccisac_bs", "weights")
        for f in sorted(p for p in Path(weights).rglob("*") if p.is_file()):
            h.update(f.name.encode())
            h.update(f.read_bytes())
    except FileNotFoundError:
        pass
    return h.hexdigest()[:16]


def _write_text(path: Path, text: str) -> None:
    """Write ``text`` atomically (a temporary file in the same folder, then a rename: whole or absent)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def _write_json(path: Path, obj) -> None:
    """Write ``obj`` as JSON atomically (:func:`_write_text`)."""
    _write_text(path, json.dumps(obj, allow_nan=False, sort_keys=True))


def method_and_level(task: dict) -> tuple[str, int]:
    bs = task["overrides"].get("bs_node", {})
    d = _defaults()["bs_node"]
    return str(bs.get("method", d["method"])), int(bs.get("codebook.level", d["codebook.level"]))


def _study_flight(task: dict, cache_dir: Path, echo_keys, seed: int, max_offset_s: float, truths: bool) -> dict:
    """``study.paper.simulate_flight`` of the task's flight (camera table cached in ``cache_dir/study``), with the
    VSI of the shipped V2EDA (``simulate.add_vsi``)."""
    from ..study import paper
    from ..study.simulate import add_vsi

    cfg = _study_config()
    key = paper.camera_cache_key(int(task["scene_seed"]), cfg["frame_stride"])
    job = {"flight": int(task["flight"]), "frame_stride": cfg["frame_stride"], "scene_seed": int(task["scene_seed"]),
           "base_snr_db": cfg["base_snr_db"],
           "cache_path": str(cache_dir / "study" / f"camera_{key}_f{int(task['flight']):04d}.npz"),
           "echo_keys": list(echo_keys), "max_offset_s": float(max_offset_s), "seed": int(seed), "truths": truths}
    lock = cache_dir / "study" / f"f{int(task['flight']):04d}.lock"
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "w") as fh:  # one writer of the flight's cached table at a time (its temporary name is fixed)
        fcntl.flock(fh, fcntl.LOCK_EX)
        r = paper.simulate_flight(job)
    add_vsi(r["table"], _v2eda_model())
    return r


def _frame_rate() -> float:
    return float(_defaults()["scene_node"]["fps"])


# --- the protocols ------------------------------------------------------------------------------------------

def closed_loop_engine(task: dict, cache_dir: Path) -> dict:
    """The closed loop of the task on the engine's camera part (module docstring)."""
    from ..engine.camera_part import CameraCache
    from ..engine.closed_loop import ClosedLoop, engine_parameters, frame_vsis, run_length
    from ..study.paper import HierarchicalOnlyTracker
    from ..study.report import HIERARCHICAL_ONLY

    ov = {node: dict(p) for node, p in task["overrides"].items()}
    d = _defaults()
    scene = ov.setdefault("scene_node", {})
    fpf = int(scene.get("frames_per_flight", d["scene_node"]["frames_per_flight"]))
    fps = float(scene.get("fps", d["scene_node"]["fps"]))
    scene.update({"seed": int(task["scene_seed"]), "start_frame": int(task["flight"]) * fpf,
                  "duration_s": float(task["duration_s"]) if task["duration_s"] else fpf / fps})
    ov.setdefault("camera_node", {})["seed"] = int(task["scene_seed"])
    bs = ov.setdefault("bs_node", {})
    bs.setdefault("seed", int(task["seed"]))
    bs.setdefault("latency_ms", 0.0)
    hierarchical = bs.get("method") == HIERARCHICAL_ONLY
    if hierarchical:
        del bs["method"]
    params = engine_parameters(ov)
    frames = CameraCache(cache_dir / "camera").frames(params["scene_node"], params["camera_node"],
                                                      run_length(params["scene_node"]))
    vsis = frame_vsis(frames, params["v2eda_node"])
    loop = ClosedLoop(params)
    if hierarchical:
        loop.bs.tracker = HierarchicalOnlyTracker(int(params["bs_node"]["codebook.level"]))
    records = loop.run(frames, None, vsis)
    return closed_loop_result(records, 1.0 / float(params["scene_node"]["fps"]))


def closed_loop_study(task: dict, cache_dir: Path) -> dict:
    """The closed loop of the task on the study's camera part, as ``ccisac-paper`` runs it (module docstring)."""
    from ..study import paper

    cfg = _study_config()
    bs = dict(task["overrides"].get("bs_node", {}))
    method, level = method_and_level(task)
    bs.pop("method", None)
    bs.pop("codebook.level", None)
    seed = int(bs.pop("seed", task["seed"]))
    latency = float(bs.pop("latency_ms", cfg["closed_loop_latency_ms"]))
    r = _study_flight(task, cache_dir, [], seed, 0.0, truths=True)
    frames = paper.closed_loop_frames(r["truths"], r["table"])
    period = cfg["frame_stride"] / _frame_rate()
    records = paper.run_closed_loop(frames, bs, level, method, seed, period, latency)
    return closed_loop_result(records, period)


def paper_protocol(task: dict, cache_dir: Path) -> dict:
    """The paper's protocol on the task's flight (module docstring); cached per (flight, case, seed)."""
    from ccisac_bs.training import datasets
    from ccisac_bs.training.train import drop_echoes

    from ..study import paper
    from ..study.recording import clean

    cfg = _study_config()
    d = _defaults()["bs_node"]
    bs = task["overrides"].get("bs_node", {})
    _method, level = method_and_level(task)
    snr = float(bs.get("echo.snr_db", cfg["base_snr_db"]))
    loss = float(bs.get("echo_loss_rate", 0.0))
    mode = str(bs.get("sync_offset_mode", "none"))
    max_off = float(bs.get("sync_offset_max_s", d["sync_offset_max_s"]))
    seed = int(bs.get("seed", task["seed"]))
    levels = tuple(sorted({int(s) for s in cfg["levels"]} | {level}))
    ident = {"flight": int(task["flight"]), "scene_seed": int(task["scene_seed"]), "snr_db": snr, "echo_loss": loss,
             "offset_mode": mode, "offset_max_s": max_off, "seed": seed, "levels": levels,
             "stride": cfg["frame_stride"], "base_snr_db": cfg["base_snr_db"], "code": _code_digest()}
    key = hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]
    path = cache_dir / "paper" / f"eval_{key}.json"
    if path.is_file():
        return json.loads(path.read_text())
    base_key = (cfg["base_snr_db"], "none")
    r = _study_flight(task, cache_dir, sorted({(snr, mode), base_key}), seed, max_off, truths=False)
    table = r["table"]

    def with_echo(k):
        t = table.select(np.ones(len(table), bool))
        t.esi[:], t.esi_valid[:] = r["echoes"][k][0], r["echoes"][k][1]
        return t

    base = datasets.mmfe_windows(with_echo(base_key), complete=True)
    now_rows = base["rows"][:, -1] if len(base["rows"]) else np.zeros(0, np.int64)
    case_table = with_echo((snr, mode))
    win = paper.select_windows(datasets.mmfe_windows(case_table, complete=False), now_rows)
    if loss > 0 and len(now_rows):
        win["window"] = drop_echoes(win["window"], loss, seed)
    case = paper.Case(f"snr{snr:g}", snr, loss, mode)
    data = {"table": case_table, "truth_box": r["truth_box"], "in_view": r["in_view"], "beams": [], "snr_db": []}
    _name, m, _raw = paper.evaluate_case({"case": case, "data": data, "windows": win, "levels": levels,
                                          "max_offset_s": max_off})
    m = clean(m)
    _write_json(path, m)
    return m


def run_task(task: dict, cache_dir: str) -> dict:
    """One (cell, flight) task (module docstring): ``{"id", "row": metric -> value, "wall_s", "cpu_s", "worker"}``.
    The row depends on the task alone (its parameters and seed), not on the worker or the cache's state."""
    import torch

    torch.set_num_threads(1)  # the nodes' threads: the same arithmetic on every worker
    t0, c0 = time.perf_counter(), time.process_time()
    cache = Path(cache_dir)
    results = {}
    if "closed_loop" in task["protocols"]:
        run = closed_loop_study if task["camera"] == "study" else closed_loop_engine
        results["closed_loop"] = run(task, cache)
    if "paper" in task["protocols"]:
        results["paper"] = paper_protocol(task, cache)
    method, level = method_and_level(task)
    row = {name: extract(name, results, method, level) for name in task["metrics"]}
    return {"id": task["id"], "row": row, "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
            "worker": f"{socket.gethostname()}:{os.getpid()}"}
