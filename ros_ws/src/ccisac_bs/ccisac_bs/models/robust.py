"""Inference robustness of paper Sec. V-B and the one predictor API of the BS side.

:class:`Predictor` turns the last ``P`` (VSI, ESI) pairs, each with its validity flag, and the
current VSI into the predicted BS angles ``(theta, phi)`` [rad] with the method actually used and
whether it fell back. The BS node (one window per slot) and the offline tools (batches) call it.

Paths (the paper's Sec. V-B, the authors' evaluation in docs/reference.md section 2):

* **Missing echo** (``esi_valid[i]`` False), modality-aware imputation:
  for MMFE and MMFE w/o Fuse the azimuth comes from the VSI of that step, the elevation (and the
  radial velocity and range) from the most recent valid ESI; for Echo-only and KF all fields come
  from the most recent valid ESI. "Most recent" is the last valid step at or before ``i``; steps
  before the first valid echo take the first valid one.
* **Missing history vision** (``vsi_valid[i]`` False) for the fusion models: the (imputed) ESI
  angles of that step stand in for the VSI, so GRIF sees two agreeing inputs (a documented choice;
  the paper does not treat it).
* **Missing or unreliable current vision** (no detection, score below ``min_vision_score``, or the
  last valid echo outside the camera's FoV window widened by ``fov_margin_rad``): automatic Echo-only
  mode from the history ESI (``fallback = True``). Vision-only falls back the same way.
* **No valid echo in the whole history**: the echo-based methods cannot run; the current VSI is
  used if reliable (Vision-only, ``fallback = True``), else the prediction is invalid.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ccisac_msgs_py import frames
from ccisac_msgs_py.types import ESI, VSI, Method

from .baselines import KFSettings
from .inference import freeze_for_inference
from .mmfe import HISTORY_P, esi_features, vsi_features
from .numpy_forward import numpy_forward
from .weights import load_kf_settings, load_weights

#: Detection score below which the current VSI is "unreliable" (a documented choice: half of the
#: detector's [0, 1] score range).
DEFAULT_MIN_VISION_SCORE = 0.5
#: Margin [rad] around the FoV window for the "UAV left the camera's view" test (documented choice:
#: 2 deg, about the azimuth error of V2EDA at the window's edge).
DEFAULT_FOV_MARGIN_RAD = float(np.radians(2.0))

#: The KF settings of :meth:`Predictor.from_weights`: the tuned ``kf.json`` (``kf``) or the authors' (``kf-authors``).
KF_SETTINGS_CHOICES = ("tuned", "authors")
#: Registry names of the learned predictors.
_MODEL_OF = {Method.MMFE: "mmfe", Method.MMFE_NOFUSE: "mmfe-nofuse", Method.ECHO_ONLY: "echo-only"}


@dataclass(frozen=True)
class Window:
    """A batch of ``B`` prediction windows of ``P`` history steps, physical units.

    ``vsi_hist`` (B, P, 2) ``[theta, phi]`` [rad], ``vsi_valid`` (B, P) bool; ``esi_hist`` (B, P, 4)
    ``[theta, phi, v_radial, d]`` [rad, rad, m/s, m], ``esi_valid`` (B, P) bool; ``vsi_now`` (B, 2)
    [rad], ``now_valid`` (B,) bool, ``now_score`` (B,) in [0, 1]. Values under a False flag are ignored.
    """

    vsi_hist: np.ndarray
    vsi_valid: np.ndarray
    esi_hist: np.ndarray
    esi_valid: np.ndarray
    vsi_now: np.ndarray
    now_valid: np.ndarray
    now_score: np.ndarray = field(default=None)

    def __post_init__(self) -> None:
        get = lambda n, dt: np.asarray(getattr(self, n), dtype=dt)  # noqa: E731
        vh, vv, eh, ev, vn, nv = (get("vsi_hist", float), get("vsi_valid", bool), get("esi_hist", float),
                                  get("esi_valid", bool), get("vsi_now", float), get("now_valid", bool))
        if vh.ndim != 3 or vh.shape[2] != 2:
            raise ValueError(f"Window.vsi_hist: expected shape (B, P, 2), got {vh.shape}")
        b, p, _ = vh.shape
        for name, arr, shape in (("vsi_valid", vv, (b, p)), ("esi_hist", eh, (b, p, 4)), ("esi_valid", ev, (b, p)),
                                 ("vsi_now", vn, (b, 2)), ("now_valid", nv, (b,))):
            if arr.shape != shape:
                raise ValueError(f"Window.{name}: expected shape {shape}, got {arr.shape}")
        score = np.where(nv, 1.0, 0.0) if self.now_score is None else get("now_score", float)
        if score.shape != (b,):
            raise ValueError(f"Window.now_score: expected shape {(b,)}, got {score.shape}")
        for name, arr in (("vsi_hist", vh), ("esi_hist", eh), ("vsi_now", vn), ("now_score", score)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"Window.{name}: expected finite numbers")
        for name, arr in (("vsi_hist", vh), ("vsi_valid", vv), ("esi_hist", eh), ("esi_valid", ev),
                          ("vsi_now", vn), ("now_valid", nv), ("now_score", score)):
            object.__setattr__(self, name, arr)

    @classmethod
    def from_messages(cls, vsi_hist: list[VSI], esi_hist: list[ESI], vsi_now: VSI) -> Window:
        """One window (B = 1) from contract objects, oldest first."""
        if len(vsi_hist) != len(esi_hist):
            raise ValueError(f"window: {len(vsi_hist)} VSI but {len(esi_hist)} ESI in the history")
        return cls(
            vsi_hist=[[[v.theta_rad, v.phi_rad] for v in vsi_hist]],
            vsi_valid=[[v.valid for v in vsi_hist]],
            esi_hist=[[[e.theta_rad, e.phi_rad, e.radial_velocity_mps, e.range_m] for e in esi_hist]],
            esi_valid=[[e.valid for e in esi_hist]],
            vsi_now=[[vsi_now.theta_rad, vsi_now.phi_rad]],
            now_valid=[vsi_now.valid],
            now_score=[vsi_now.score],
        )

    @property
    def batch(self) -> int:
        return self.vsi_hist.shape[0]


@dataclass(frozen=True)
class Predictions:
    """Outputs for a batch: ``theta``, ``phi`` [rad] (B,), ``valid`` (B,), ``method`` (B,) ints of
    :class:`Method`, ``fallback`` (B,), ``imputed_echoes`` (B,) count of imputed history ESI."""

    theta_rad: np.ndarray
    phi_rad: np.ndarray
    valid: np.ndarray
    method: np.ndarray
    fallback: np.ndarray
    imputed_echoes: np.ndarray


def last_valid_index(valid: np.ndarray) -> np.ndarray:
    """(B, P) bool -> (B, P) index of the last valid step at or before each step (first valid if none)."""
    p = valid.shape[1]
    idx = np.maximum.accumulate(np.where(valid, np.arange(p), -1), axis=1)
    return np.where(idx < 0, np.argmax(valid, axis=1)[:, None], idx)


def impute_echo(window: Window, modality_aware: bool, last_valid: np.ndarray | None = None) -> np.ndarray:
    """The history ESI (B, P, 4) with missing steps imputed (module docstring); rows without any
    valid echo are returned unchanged (the caller treats them). ``last_valid``: ``last_valid_index
    (window.esi_valid)`` when the caller has it already."""
    idx = last_valid_index(window.esi_valid) if last_valid is None else last_valid
    filled = window.esi_hist[np.arange(len(idx))[:, None], idx]  # = take_along_axis on axis 1, less overhead
    if modality_aware:
        use_vsi = ~window.esi_valid & window.vsi_valid
        filled[..., 0] = np.where(use_vsi, window.vsi_hist[..., 0], filled[..., 0])
    return np.where(window.esi_valid[..., None], window.esi_hist, filled)


class Predictor:
    """The angle predictor of the tracking phase for one ``method`` (a :class:`Method`).

    ``models``: registry name -> eager model; the learned methods need theirs and ``"echo-only"``
    (the fallback); KF and Vision-only need only ``"echo-only"`` for their fallback. ``kf``: the
    :class:`~.baselines.KFSettings` of the KF method (default: the authors'). Use
    :meth:`from_weights` for the shipped weights (and the tuned KF). ``predict(window)`` -> :class:`Predictions`;
    ``predict_one(vsi_hist, esi_hist, vsi_now)`` -> ``(theta, phi, method, fallback, valid)``.

    Batch 1 runs the models' numpy forward pass (:mod:`.numpy_forward`) or, with ``numpy_forward = False``, their
    frozen TorchScript form (:mod:`.inference`): equal to float32 rounding. Larger batches run the eager model.
    """

    #: What batch 1 runs while a predictor's ``numpy_forward`` is None (the default): True = the numpy forward pass
    #: (a benchmark switches every predictor of a process with it, or one predictor by its ``numpy_forward``).
    NUMPY_FORWARD_DEFAULT = True

    def __init__(self, method: Method, models: dict, *, min_vision_score: float = DEFAULT_MIN_VISION_SCORE,
                 fov_margin_rad: float = DEFAULT_FOV_MARGIN_RAD, history: int = HISTORY_P,
                 window: frames.AngleWindow = frames.FOV_WINDOW, kf: KFSettings | None = None):
        self.method = Method(method)
        needed = {"echo-only"} | ({_MODEL_OF[self.method]} if self.method in _MODEL_OF else set())
        missing = needed - set(models)
        if missing:
            raise ValueError(f"Predictor({self.method.cli_name}): models {sorted(missing)} are required")
        if not 0.0 <= min_vision_score <= 1.0:
            raise ValueError(f"min_vision_score: expected a value in [0, 1], got {min_vision_score}")
        self.models = {k: models[k].eval() for k in needed}
        self._fast: dict = {}
        self._numpy: dict = {}
        self.numpy_forward: bool | None = None
        self.kf_settings = kf or KFSettings.authors()
        self.kf = self.kf_settings.filter()
        self.min_vision_score = float(min_vision_score)
        self.fov_margin_rad = float(fov_margin_rad)
        self.history = int(history)
        self.angle_window = window

    @classmethod
    def from_weights(cls, method: Method, directory=None, *, kf_settings: str = "tuned", **kw) -> Predictor:
        """A predictor on the shipped weights (local files only, see :mod:`.weights`). ``kf_settings`` (KF only):
        ``"tuned"`` (``kf.json``, :func:`.weights.load_kf_settings`; reported as ``kf``) or ``"authors"``
        (docs/reference.md section 2; ``kf-authors``)."""
        method = Method(method)
        if kf_settings not in KF_SETTINGS_CHOICES:
            raise ValueError(f"kf_settings: expected one of {KF_SETTINGS_CHOICES}, got {kf_settings!r}")
        names = {"echo-only"} | ({_MODEL_OF[method]} if method in _MODEL_OF else set())
        if method is Method.KF and "kf" not in kw:
            kw["kf"] = load_kf_settings(directory) if kf_settings == "tuned" else KFSettings.authors()
        return cls(method, {n: load_weights(n, directory)[0] for n in names}, **kw)

    # --- model calls ------------------------------------------------------------------------
    def _run(self, name: str, inputs: tuple[np.ndarray, ...]) -> np.ndarray:
        use_numpy = self.NUMPY_FORWARD_DEFAULT if self.numpy_forward is None else self.numpy_forward
        if use_numpy and inputs[0].shape[0] == 1:  # batch 1: the numpy forward pass
            fn = self._numpy.get(name)
            if fn is None:
                fn = self._numpy[name] = numpy_forward(self.models[name])
            return fn(*inputs).astype(float)
        tensors = tuple(torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)) for x in inputs)
        with torch.inference_mode():
            if tensors[0].shape[0] == 1:  # batch 1: the frozen TorchScript form (see .inference)
                if name not in self._fast:
                    self._fast[name] = freeze_for_inference(self.models[name], name)
                out = self._fast[name](*tensors)
            else:
                out = self.models[name](*tensors)
        return out.numpy().astype(float)

    def _echo_only(self, esi: np.ndarray) -> np.ndarray:
        return self._run("echo-only", (esi_features(*esi.transpose(2, 0, 1), window=self.angle_window),))

    # --- the predictor ----------------------------------------------------------------------
    def vision_reliable(self, window: Window, last_valid: np.ndarray | None = None) -> np.ndarray:
        """(B,) True where the current VSI may be used (module docstring); ``last_valid`` as in
        :func:`impute_echo`."""
        ok = window.now_valid & (window.now_score >= self.min_vision_score)
        idx = last_valid_index(window.esi_valid) if last_valid is None else last_valid
        last = window.esi_hist[np.arange(len(idx)), idx[:, -1]]  # (B, 4): the last valid ESI of each row
        w, m = self.angle_window, self.fov_margin_rad
        in_fov = (
            (last[:, 0] >= w.theta_min_rad - m) & (last[:, 0] <= w.theta_max_rad + m)
            & (last[:, 1] >= w.phi_min_rad - m) & (last[:, 1] <= w.phi_max_rad + m)
        )
        return ok & (in_fov | ~window.esi_valid.any(axis=1))

    def predict(self, window: Window) -> Predictions:
        if window.vsi_hist.shape[1] != self.history:
            raise ValueError(f"window: expected {self.history} history steps, got {window.vsi_hist.shape[1]}")
        b = window.batch
        method = np.full(b, int(self.method))
        out = np.zeros((b, 2))  # normalised (a, b)
        has_echo = window.esi_valid.any(axis=1)
        last_valid = last_valid_index(window.esi_valid)  # once per call: both tests below read it
        vision = self.vision_reliable(window, last_valid)
        fusion = self.method in (Method.MMFE, Method.MMFE_NOFUSE)
        esi = impute_echo(window, modality_aware=fusion, last_valid=last_valid)

        if self.method is Method.VISION_ONLY:
            primary = vision
        elif fusion:
            primary = has_echo & vision
        else:  # Echo-only and KF use no vision
            primary = has_echo
        now_norm = vsi_features(window.vsi_now[:, 0], window.vsi_now[:, 1], self.angle_window)
        rows = np.flatnonzero(primary)
        if rows.size:
            if fusion:
                vsi_h = np.where(window.vsi_valid[..., None], window.vsi_hist, esi[..., :2])
                inputs = (vsi_features(vsi_h[rows, :, 0], vsi_h[rows, :, 1], self.angle_window),
                          esi_features(*esi[rows].transpose(2, 0, 1), window=self.angle_window), now_norm[rows])
                out[rows] = self._run(_MODEL_OF[self.method], inputs)
            elif self.method is Method.ECHO_ONLY:
                out[rows] = self._echo_only(esi[rows])
            elif self.method is Method.KF:
                z = vsi_features(esi[rows, :, 0], esi[rows, :, 1], self.angle_window)
                out[rows] = self.kf.predict(z)
            else:  # Vision-only
                out[rows] = now_norm[rows]
        # fallbacks: Echo-only where vision failed but echoes exist; Vision-only where no echo at all
        to_echo = ~primary & has_echo
        rows = np.flatnonzero(to_echo)
        if rows.size:  # the plain (not modality-aware) imputation, only where a fallback needs it
            esi_plain = esi if not fusion else impute_echo(window, modality_aware=False, last_valid=last_valid)
            out[rows] = self._echo_only(esi_plain[rows])
            method[rows] = int(Method.ECHO_ONLY)
        to_vision = ~primary & ~has_echo & vision
        out[to_vision] = now_norm[to_vision]
        method[to_vision] = int(Method.VISION_ONLY)
        valid = primary | to_echo | to_vision
        theta, phi = frames.denormalise_angles(out[:, 0], out[:, 1], self.angle_window)
        return Predictions(
            theta_rad=np.where(valid, theta, 0.0),
            phi_rad=np.where(valid, phi, 0.0),
            valid=valid,
            method=method,
            fallback=valid & ~primary,
            imputed_echoes=np.where(has_echo, (~window.esi_valid).sum(axis=1), 0),
        )

    def predict_one(self, vsi_hist: list[VSI], esi_hist: list[ESI], vsi_now: VSI):
        """One window from contract objects -> ``(theta_rad, phi_rad, Method, fallback, valid)``."""
        p = self.predict(Window.from_messages(vsi_hist, esi_hist, vsi_now))
        method = Method(int(p.method[0]))
        return float(p.theta_rad[0]), float(p.phi_rad[0]), method, bool(p.fallback[0]), bool(p.valid[0])
