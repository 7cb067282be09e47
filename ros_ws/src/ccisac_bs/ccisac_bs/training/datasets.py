"""Training data of the learning modules: per-frame tables, V2EDA samples, MMFE windows, splits.

The common currency is a :class:`FrameTable`: one row per camera frame, in time order within each
flight, with the ground truth, the detector output (box, score, crop), the VSI and the ESI of that
frame. It is built

* from an MCAP log of the live graph (or a DeepSense import) with the contract topics
  (:func:`table_from_mcap`): TRUTH (Odometry) and TRUTH_CAMERA (flight id, frame index), DETECTION,
  CROP, VSI and ESI, decoded by ``ccisac_msgs_py.convert.DECODERS`` and paired by header stamp;
* or from the simulator through the same code path (``ccisac_bringup.study.simulate``),

and stored as ``.npz`` (:func:`save_table` / :func:`load_table`).

From a table:

* :func:`v2eda_samples`: frames with a detection and a crop whose true angles lie in the FoV window
  (the sigmoid output of eqs. (26)-(27) cannot leave it): box (N, 4), crop (N, 64, 64, 3) uint8,
  target (N, 2) normalised angles.
* :func:`mmfe_windows`: windows of ``P`` history frames + the current frame (paper: 7-frame
  windows, P = 6) over consecutive frame indices of one flight: a :class:`~ccisac_bs.models.robust.Window`
  and the target (N, 2) normalised true angles at the current frame.
* :func:`split_by_flight` (the default: frames of one flight are near duplicates, so a by-frame split
  leaks the test set into training) and :func:`split_by_frame` (the authors' protocol, for comparison).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from ccisac_msgs_py import frames
from ccisac_msgs_py.types import CROP_SIZE_PX

from ..models.mmfe import HISTORY_P, esi_features, vsi_features
from ..models.robust import Window


@dataclass
class FrameTable:
    """Per-frame arrays, ``N`` rows sorted by (flight_id, frame_index). Angles [rad], range [m], m/s.

    ``truth`` (N, 3) ``[theta, phi, d]``; ``det_valid`` (N,), ``box`` (N, 4), ``score`` (N,);
    ``crop`` (N, 64, 64, 3) uint8 with ``crop_valid`` (N,); ``vsi`` (N, 2), ``vsi_valid`` (N,);
    ``esi`` (N, 4) ``[theta, phi, v_radial, d]``, ``esi_valid`` (N,).
    """

    stamp_ns: np.ndarray
    flight_id: np.ndarray
    frame_index: np.ndarray
    truth: np.ndarray
    det_valid: np.ndarray
    box: np.ndarray
    score: np.ndarray
    crop: np.ndarray
    crop_valid: np.ndarray
    vsi: np.ndarray
    vsi_valid: np.ndarray
    esi: np.ndarray
    esi_valid: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.stamp_ns)
        shapes = {"truth": (n, 3), "box": (n, 4), "crop": (n, CROP_SIZE_PX, CROP_SIZE_PX, 3), "vsi": (n, 2),
                  "esi": (n, 4)}
        for f in fields(self):
            arr = np.asarray(getattr(self, f.name))
            want = shapes.get(f.name, (n,))
            if arr.shape != want:
                raise ValueError(f"FrameTable.{f.name}: expected shape {want}, got {arr.shape}")
            setattr(self, f.name, arr)
        if self.crop.dtype != np.uint8:
            raise ValueError(f"FrameTable.crop: expected uint8, got {self.crop.dtype}")
        order = np.lexsort((self.frame_index, self.flight_id))
        if not np.array_equal(order, np.arange(n)):
            for f in fields(self):
                setattr(self, f.name, getattr(self, f.name)[order])

    def __len__(self) -> int:
        return len(self.stamp_ns)

    def select(self, mask) -> FrameTable:
        return FrameTable(**{f.name: getattr(self, f.name)[mask] for f in fields(self)})

    @classmethod
    def concatenate(cls, tables: list[FrameTable]) -> FrameTable:
        return cls(**{f.name: np.concatenate([getattr(t, f.name) for t in tables]) for f in fields(cls)})


def save_table(table: FrameTable, path: str | Path) -> None:
    """Write the table as a compressed ``.npz``."""
    np.savez_compressed(path, **{f.name: getattr(table, f.name) for f in fields(table)})


def load_table(path: str | Path) -> FrameTable:
    """Read a table written by :func:`save_table` (``ValueError`` naming a missing array)."""
    with np.load(path) as z:
        missing = [f.name for f in fields(FrameTable) if f.name not in z]
        if missing:
            raise ValueError(f"{path}: not a FrameTable file, missing arrays {missing}")
        return FrameTable(**{f.name: z[f.name] for f in fields(FrameTable)})


# --- MCAP logs -----------------------------------------------------------------------------

def decode_recording(path: str | Path, extra_topics=(), *, strict: bool = True, allow_partial: bool = False,
                     report=None, on_message=None, raw_topics=(),
                     on_raw=None) -> tuple[dict[str, dict[int, object]], int]:
    """One pass over an MCAP log: contract topic -> {header stamp: decoded object}, and the rejected count.

    Reads the frame topics (TRUTH, TRUTH_CAMERA, DETECTION, CROP, VSI, ESI) and ``extra_topics``;
    TRUTH_CAMERA decodes to its field dict. ``strict``: a message that violates the contract raises
    (``ContractError`` is a ``ValueError``); otherwise it is counted and skipped. ``allow_partial``/``report`` as in
    ``mcap_io.read_messages``. ``on_message(rec, value)`` sees every decoded message (e.g. log times).
    ``raw_topics`` (topic names without a contract decoder, e.g. ``/diagnostics``) are read in the same pass and
    handed undecoded to ``on_raw(rec)`` (a ``mcap_io.RecordedMessage``).
    """
    from ccisac_msgs_py import topics
    from ccisac_msgs_py.convert import DECODERS
    from ccisac_msgs_py.mcap_io import read_messages

    wanted = [topics.TRUTH, topics.TRUTH_CAMERA, topics.DETECTION, topics.CROP, topics.VSI, topics.ESI,
              *extra_topics]
    by_topic: dict[str, dict[int, object]] = {t.name: {} for t in wanted}
    rejected = 0
    raw = set(raw_topics)
    if raw and on_raw is None:
        raise ValueError("decode_recording: raw_topics given without on_raw")
    names = [t.name for t in wanted] + sorted(raw)
    for rec in read_messages(path, names, allow_partial=allow_partial, report=report):
        if rec.topic in raw:
            on_raw(rec)
            continue
        try:
            value = DECODERS[rec.topic](rec.deserialize())
        except ValueError:  # ContractError, or CDR that does not deserialise
            if strict:
                raise
            rejected += 1
            continue
        if rec.topic == topics.TRUTH_CAMERA.name:
            stamp, value = value
        else:
            stamp = value.stamp_ns
        if on_message is not None:
            on_message(rec, value)
        by_topic[rec.topic][stamp] = value
    return by_topic, rejected


def pair_frames(by_topic: dict[str, dict[int, object]], flight_offset: int = 0) -> tuple[FrameTable, dict]:
    """Rows paired by header stamp, one per TRUTH message with its TRUTH_CAMERA twin.

    A frame without a DETECTION / CROP / VSI / ESI message gets that part marked invalid. Returns the
    table (sorted by flight, frame) and, in the same row order, the camera-side truth the table does not
    keep: ``truth_box`` (N, 4) normalised, ``in_view`` (N,) and ``visible_fraction`` (N,) in [0, 1] (1 = unoccluded
    and fully inside the image). ``flight_offset`` is added to the flight
    ids (several recordings in one table).
    """
    from ccisac_msgs_py import topics

    truth, cam = by_topic[topics.TRUTH.name], by_topic[topics.TRUTH_CAMERA.name]
    stamps = sorted(s for s in truth if s in cam)
    n = len(stamps)
    arr = dict(
        stamp_ns=np.array(stamps, dtype=np.int64), flight_id=np.zeros(n, np.int64), frame_index=np.zeros(n, np.int64),
        truth=np.zeros((n, 3)), det_valid=np.zeros(n, bool), box=np.zeros((n, 4)), score=np.zeros(n),
        crop=np.zeros((n, CROP_SIZE_PX, CROP_SIZE_PX, 3), np.uint8), crop_valid=np.zeros(n, bool),
        vsi=np.zeros((n, 2)), vsi_valid=np.zeros(n, bool), esi=np.zeros((n, 4)), esi_valid=np.zeros(n, bool),
    )
    truth_box, in_view, visible = np.zeros((n, 4)), np.zeros(n, bool), np.zeros(n)
    dets, crops = by_topic[topics.DETECTION.name], by_topic[topics.CROP.name]
    vsis, esis = by_topic[topics.VSI.name], by_topic[topics.ESI.name]
    for i, s in enumerate(stamps):
        u, c = truth[s], cam[s]
        arr["flight_id"][i], arr["frame_index"][i] = int(c["flight_id"]) + flight_offset, int(c["frame_index"])
        arr["truth"][i] = (u.theta_rad, u.phi_rad, u.range_m)
        in_view[i], truth_box[i] = bool(c["in_view"] > 0.5), (c["x_c"], c["y_c"], c["w"], c["h"])
        visible[i] = float(c.get("visible_fraction", 0.0))
        if s in dets and dets[s].detected:
            arr["det_valid"][i], arr["box"][i], arr["score"][i] = True, dets[s].box_xywh, dets[s].score
        if s in crops:
            arr["crop_valid"][i], arr["crop"][i] = True, crops[s].image
        if s in vsis and vsis[s].valid:
            arr["vsi_valid"][i], arr["vsi"][i] = True, (vsis[s].theta_rad, vsis[s].phi_rad)
        if s in esis and esis[s].valid:
            e = esis[s]
            arr["esi_valid"][i], arr["esi"][i] = True, (e.theta_rad, e.phi_rad, e.radial_velocity_mps, e.range_m)
    order = np.lexsort((arr["frame_index"], arr["flight_id"]))  # FrameTable's order, applied to the extras too
    table = FrameTable(**{k: v[order] for k, v in arr.items()})
    return table, {"truth_box": truth_box[order], "in_view": in_view[order], "visible_fraction": visible[order]}


def table_from_mcap(path: str | Path) -> FrameTable:
    """A table from an MCAP log with the contract topics (:func:`decode_recording`, :func:`pair_frames`)."""
    from ccisac_msgs_py import topics

    table, _ = pair_frames(decode_recording(path)[0])
    if len(table) == 0:
        raise ValueError(f"{path}: no frame has both {topics.TRUTH.name} and {topics.TRUTH_CAMERA.name}")
    return table


def load_any(path: str | Path) -> FrameTable:
    """A table from ``.npz`` (:func:`save_table`) or ``.mcap`` (:func:`table_from_mcap`)."""
    suffix = Path(path).suffix.lower()
    if suffix == ".npz":
        return load_table(path)
    if suffix == ".mcap":
        return table_from_mcap(path)
    raise ValueError(f"data file {path}: expected a .npz table or a .mcap log")


def load_tables(paths) -> FrameTable:
    """The ``--data`` files of a training CLI as one table; ``ValueError`` naming the first file that is missing
    or is not a FrameTable (``.npz``) or a log (``.mcap``)."""
    for p in paths:
        if not Path(p).is_file():
            raise ValueError(f"--data {p}: no such file")
    tables = []
    for p in paths:
        try:
            tables.append(load_any(p))
        except (ValueError, OSError, KeyError) as exc:
            raise ValueError(f"--data {p}: expected a FrameTable (.npz or .mcap): {exc}") from None
    return FrameTable.concatenate(tables)


# --- samples and windows ---------------------------------------------------------------------

def _in_window(truth: np.ndarray, window: frames.AngleWindow) -> np.ndarray:
    return window.contains(truth[:, 0], truth[:, 1])


def v2eda_samples(table: FrameTable, window: frames.AngleWindow = frames.FOV_WINDOW) -> dict:
    """V2EDA samples: ``box`` (N, 4) float32, ``crop`` (N, 64, 64, 3) uint8, ``target`` (N, 2) float32
    normalised true angles, ``flight_id`` (N,), ``row`` (N,) row of the table."""
    rows = np.flatnonzero(table.det_valid & table.crop_valid & _in_window(table.truth, window))
    a, b = frames.normalise_angles(table.truth[rows, 0], table.truth[rows, 1], window)
    return {
        "box": table.box[rows].astype(np.float32),
        "crop": table.crop[rows],
        "target": np.stack([a, b], axis=-1).astype(np.float32),
        "flight_id": table.flight_id[rows],
        "row": rows,
    }


def window_rows(table: FrameTable, history: int = HISTORY_P) -> np.ndarray:
    """(M, P + 1) table rows of every window of P history frames + the current one that lies on
    consecutive frame indices of one flight (oldest first, current last)."""
    n = len(table)
    if n <= history:
        return np.zeros((0, history + 1), dtype=np.int64)
    idx = np.arange(n - history)[:, None] + np.arange(history + 1)[None]
    same_flight = np.all(table.flight_id[idx] == table.flight_id[idx[:, :1]], axis=1)
    consecutive = np.all(np.diff(table.frame_index[idx], axis=1) == 1, axis=1)
    return idx[same_flight & consecutive]


def mmfe_windows(table: FrameTable, history: int = HISTORY_P, *, complete: bool = True,
                 window: frames.AngleWindow = frames.FOV_WINDOW) -> dict:
    """MMFE windows: ``window`` (:class:`Window`, physical units), ``target`` (N, 2) normalised true
    angles at the current frame, ``truth`` (N, 2) [rad], ``flight_id`` (N,), ``rows`` (N, P + 1).

    The current frame's truth must lie in the FoV window. ``complete=True`` (training) keeps only
    windows whose history VSI/ESI and current VSI are all valid; ``False`` keeps every window with a
    valid current VSI (evaluation of the robustness paths).
    """
    rows = window_rows(table, history)
    now = rows[:, -1]
    keep = _in_window(table.truth[now], window)
    if complete:
        hist = rows[:, :-1]
        keep &= table.vsi_valid[hist].all(axis=1) & table.esi_valid[hist].all(axis=1) & table.vsi_valid[now]
    rows = rows[keep]
    hist, now = rows[:, :-1], rows[:, -1]
    a, b = frames.normalise_angles(table.truth[now, 0], table.truth[now, 1], window)
    score = np.where(table.vsi_valid[now], np.maximum(table.score[now], 0.0), 0.0)
    w = Window(
        vsi_hist=table.vsi[hist], vsi_valid=table.vsi_valid[hist], esi_hist=table.esi[hist],
        esi_valid=table.esi_valid[hist], vsi_now=table.vsi[now], now_valid=table.vsi_valid[now], now_score=score,
    )
    return {
        "window": w,
        "target": np.stack([a, b], axis=-1).astype(np.float32),
        "truth": table.truth[now, :2],
        "flight_id": table.flight_id[now],
        "rows": rows,
    }


def mmfe_model_inputs(name: str, w: Window, window: frames.AngleWindow = frames.FOV_WINDOW) -> tuple:
    """The model-unit inputs of ``name`` (``mmfe``, ``mmfe-nofuse``, ``echo-only``) for complete windows."""
    esi = esi_features(*np.moveaxis(w.esi_hist, -1, 0), window=window)
    if name == "echo-only":
        return (esi,)
    vsi = vsi_features(w.vsi_hist[..., 0], w.vsi_hist[..., 1], window)
    return vsi, esi, vsi_features(w.vsi_now[:, 0], w.vsi_now[:, 1], window)


# --- splits ----------------------------------------------------------------------------------

#: Train / validation / test fractions (a documented choice; the paper's 80/20 has no validation
#: split and chose checkpoints on the test set, docs/reference.md section 2).
SPLIT_FRACTIONS = (0.7, 0.1, 0.2)


def _check_fractions(fractions) -> tuple[float, float, float]:
    f = tuple(float(x) for x in fractions)
    if len(f) != 3 or any(x < 0 for x in f) or abs(sum(f) - 1.0) > 1e-9:
        raise ValueError(f"split fractions: expected three non-negative numbers summing to 1, got {fractions}")
    return f


def split_by_flight(flight_id, fractions=SPLIT_FRACTIONS, seed: int = 0, flights=None) -> tuple[np.ndarray, ...]:
    """Boolean masks (train, val, test) over samples, whole flights to each part (shuffled, seeded).

    ``flights``: the flight ids to split (default: those of ``flight_id``). Pass every flight of the
    table so that models trained on different samples of it (V2EDA: frames with a detection; MMFE:
    complete windows) get the same test flights. Every part gets at least one flight when there are
    at least three."""
    fid = np.asarray(flight_id)
    f = _check_fractions(fractions)
    flights = np.random.default_rng(seed).permutation(np.unique(fid if flights is None else flights))
    n = len(flights)
    n_val = max(1, round(f[1] * n)) if n >= 3 and f[1] > 0 else round(f[1] * n)
    n_test = max(1, round(f[2] * n)) if n >= 3 and f[2] > 0 else round(f[2] * n)
    parts = (flights[: n - n_val - n_test], flights[n - n_val - n_test : n - n_test], flights[n - n_test :])
    return tuple(np.isin(fid, p) for p in parts)


def training_flight_folds(flight_id, folds: int, fractions=SPLIT_FRACTIONS, seed: int = 0,
                          flights=None) -> dict[int, int]:
    """Flight id -> fold ``0..folds-1`` for the TRAINING flights of :func:`split_by_flight` (same
    ``fractions``, ``seed``, ``flights``); validation and test flights are in no fold.

    Cross-fitting (stacking): the VSI that MMFE trains on must be as good as the VSI it meets on new
    flights, so the VSI of a training flight comes from a V2EDA that did not see it (docs/models.md)."""
    if folds < 2:
        raise ValueError(f"folds: expected >= 2, got {folds}")
    fid = np.asarray(flight_id)
    train_mask = split_by_flight(fid, fractions, seed, flights)[0]
    train_flights = np.random.default_rng((seed, folds)).permutation(np.unique(fid[train_mask]))
    return {int(f): i % folds for i, f in enumerate(train_flights)}


def split_by_frame(n_samples: int, fractions=SPLIT_FRACTIONS, seed: int = 0) -> tuple[np.ndarray, ...]:
    """Boolean masks (train, val, test) over samples drawn frame by frame (the authors' protocol)."""
    f = _check_fractions(fractions)
    perm = np.random.default_rng(seed).permutation(n_samples)
    n_val, n_test = round(f[1] * n_samples), round(f[2] * n_samples)
    cuts = (perm[: n_samples - n_val - n_test], perm[n_samples - n_val - n_test : n_samples - n_test],
            perm[n_samples - n_test :])
    masks = []
    for c in cuts:
        m = np.zeros(n_samples, bool)
        m[c] = True
        masks.append(m)
    return tuple(masks)
