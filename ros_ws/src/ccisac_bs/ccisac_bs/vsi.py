"""A frame's detection (+ crop) -> its VSI, paper Sec. IV (pure Python, no rclpy): v2eda_node's core and the
offline closed-loop engine's.

:class:`VsiEstimator` holds the frozen batch-1 V2EDA (``models.inference.FrozenV2EDA``) and decides validity:

* "no detection" -> VSI(valid = False) (the BS then tracks Echo-only);
* detected, the model needs the crop and there is none -> VSI(valid = False) (v2eda_node: its crop did not
  come within ``crop_wait_s``, counted ``crop_missing``);
* detected -> V2EDA on the eq. (9) box [x_c, y_c, w, h] and the eq. (10) 64x64 crop -> VSI(valid, theta, phi,
  score of the detection) (eqs. (26)-(27)).

:class:`VsiPosterior`: where the UAV is given a VSI (a Gaussian of per-axis sigma, or the errors measured on
validation flights), and the probability mass of every codebook cell around a VSI: the order in which
``scanning.posterior_scan`` illuminates beams (docs/models.md "Posterior-ordered scanning"); :meth:`VsiPosterior.scaled`
makes a posterior in units of a predicted sigma the posterior of one VSI. :class:`ScanPosteriors`: the posteriors of
the tracker's posterior scan (bs_node.yaml ``scan_mode: posterior``): the VSI's in a SEARCH slot, the predictor's in
a TRACK / LOST slot.
"""

from __future__ import annotations

import numpy as np

from ccisac_msgs_py import frames
from ccisac_msgs_py.types import VSI, Crop, Detection


class VsiEstimator:
    """The VSI of one frame at a time (module docstring). ``model``: a ``FrozenV2EDA`` (or anything with its
    ``predict_angles(box (1, 4), crop (1, 64, 64, 3) | None) -> (theta (1,), phi (1,))`` and ``uses_crop``)."""

    def __init__(self, model):
        self.model = model
        self.uses_crop = bool(getattr(model, "uses_crop", True))

    @classmethod
    def from_weights(cls, name: str, weights_dir: str | None = None) -> VsiEstimator:
        """v2eda_node's model: the registry's ``name`` (``model_names.V2EDA_NAMES``) from ``weights_dir`` (None:
        the shipped weights), frozen for batch 1. Raises what ``models.weights.load_weights`` raises."""
        from .models.inference import FrozenV2EDA
        from .models.weights import load_weights

        model, _meta = load_weights(name, weights_dir or None)
        return cls(FrozenV2EDA(model.eval(), name))

    def vsi(self, det: Detection, crop: Crop | None) -> VSI:
        """The VSI of the frame of ``det`` (stamped with it); ``crop``: its crop, or None when it has none."""
        if not det.detected or (self.uses_crop and crop is None):
            return VSI(det.stamp_ns, False)
        image = crop.image[None] if (self.uses_crop and crop is not None) else None
        theta, phi = self.model.predict_angles(np.array([det.box_xywh]), image)
        return VSI(det.stamp_ns, True, float(theta[0]), float(phi[0]), det.score)


# --- the VSI's posterior (docs/models.md "Posterior-ordered scanning") ------------------------------------------

#: Gauss-Hermite nodes per axis of :meth:`VsiPosterior.gaussian` (documented choice: 24 x 24 = 576 weighted
#: points put the mass per cell within ~1e-3 of the exact integral for cells down to a quarter sigma).
GAUSS_HERMITE_NODES = 24


class VsiPosterior:
    """Where the UAV is, given a VSI: a weighted point set of offsets ``truth - VSI`` in (theta, phi) [rad].

    ``offsets`` (M, 2) [rad], ``weights`` (M,) >= 0 (normalised to sum 1). :meth:`gaussian`: independent Gaussians
    per axis (Gauss-Hermite quadrature, deterministic); :meth:`empirical`: the errors measured on validation
    flights, each of weight 1 / M. :meth:`cell_masses` gives the probability mass of every codebook cell of a
    level around one VSI (eq. (12) map), most probable first: the order of ``scanning.posterior_scan``."""

    def __init__(self, offsets, weights=None, kind: str = "points", info: dict | None = None):
        off = np.asarray(offsets, dtype=float)
        if off.ndim != 2 or off.shape[1] != 2 or len(off) == 0 or not np.all(np.isfinite(off)):
            raise ValueError(f"VsiPosterior.offsets: expected finite (M >= 1, 2) [rad], got shape {off.shape}")
        w = np.full(len(off), 1.0 / len(off)) if weights is None else np.asarray(weights, dtype=float)
        if w.shape != (len(off),) or np.any(w < 0) or not np.isfinite(w).all() or w.sum() <= 0:
            raise ValueError(f"VsiPosterior.weights: expected ({len(off)},) non-negative, got shape {w.shape}")
        self.offsets, self.weights, self.kind, self.info = off, w / w.sum(), kind, dict(info or {})

    @classmethod
    def gaussian(cls, sigma_theta_rad: float, sigma_phi_rad: float, nodes: int = GAUSS_HERMITE_NODES,
                 info: dict | None = None) -> VsiPosterior:
        """Independent zero-mean Gaussians of ``sigma_theta_rad``, ``sigma_phi_rad`` [rad] per axis."""
        for name, v in (("sigma_theta_rad", sigma_theta_rad), ("sigma_phi_rad", sigma_phi_rad)):
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"VsiPosterior.gaussian: {name} expected > 0, got {v}")
        x, w = np.polynomial.hermite_e.hermegauss(int(nodes))  # probabilists': weight exp(-x^2 / 2)
        gx, gy = np.meshgrid(x, x, indexing="ij")
        off = np.stack([gx.ravel() * sigma_theta_rad, gy.ravel() * sigma_phi_rad], -1)
        return cls(off, np.outer(w, w).ravel(), "gaussian",
                   {"sigma_rad": [float(sigma_theta_rad), float(sigma_phi_rad)], **(info or {})})

    @classmethod
    def empirical(cls, errors_rad, info: dict | None = None) -> VsiPosterior:
        """The measured errors ``truth - VSI`` (M, 2) [rad] (azimuth wrapped to (-pi, pi]), equally weighted."""
        e = np.asarray(errors_rad, dtype=float).copy()
        if e.ndim == 2 and e.shape[1] == 2:
            e[:, 0] = np.angle(np.exp(1j * e[:, 0]))
        return cls(e, None, "empirical", info)

    def scaled(self, sigma_theta_rad: float, sigma_phi_rad: float, info: dict | None = None) -> VsiPosterior:
        """This posterior with its offsets multiplied per axis by ``sigma_theta_rad``, ``sigma_phi_rad`` [rad]: a
        posterior in units of a sigma (``gaussian(1, 1)``, or measured errors over their predicted sigma) made
        the posterior of one VSI of that predicted sigma (docs/models.md "Posterior-ordered scanning")."""
        for name, v in (("sigma_theta_rad", sigma_theta_rad), ("sigma_phi_rad", sigma_phi_rad)):
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"VsiPosterior.scaled: {name} expected > 0, got {v}")
        out = VsiPosterior.__new__(VsiPosterior)
        out.offsets = self.offsets * np.array([sigma_theta_rad, sigma_phi_rad])
        out.weights, out.kind, out.info = self.weights, self.kind, dict(info or self.info)
        if self.kind == "gaussian":  # its sigma scales with it (to_dict writes it)
            st, sp = self.info.get("sigma_rad", (1.0, 1.0))
            out.info["sigma_rad"] = [float(st * sigma_theta_rad), float(sp * sigma_phi_rad)]
        return out

    def cell_masses(self, theta_rad: float, phi_rad: float, level: int) -> tuple[np.ndarray, np.ndarray]:
        """Cells of ``level`` with mass > 0 around the VSI ``(theta, phi)`` [rad]: ``(cells (K, 2) int (m_h, m_v),
        mass (K,))``, most probable first; ties by distance from the VSI's own cell, then by index
        (deterministic). Mass beyond the codebook's edge falls into its edge cells (eq. (12)'s clipping)."""
        from .codebook import beam_index, beams_per_axis

        theta = theta_rad + self.offsets[:, 0]
        phi = np.clip(phi_rad + self.offsets[:, 1], -np.pi / 2, np.pi / 2)
        psi_h, psi_v = frames.spatial_frequencies(theta, phi)
        n = beams_per_axis(level)
        flat = (beam_index(psi_h, level)[0] - 1) * n + (beam_index(psi_v, level)[0] - 1)
        mass = np.bincount(flat, weights=self.weights, minlength=n * n)
        cells = np.flatnonzero(mass > 0)
        h0, v0 = (int(beam_index(x, level)[0]) - 1 for x in frames.spatial_frequencies(theta_rad, phi_rad))
        dist = np.maximum(np.abs(cells // n - h0), np.abs(cells % n - v0))
        order = np.lexsort((cells, dist, -mass[cells]))
        cells = cells[order]
        return np.stack([cells // n + 1, cells % n + 1], -1), mass[cells]

    def to_dict(self) -> dict:
        if self.kind == "gaussian":
            return {"kind": "gaussian", "sigma_rad": self.info["sigma_rad"], "info": self.info}
        return {"kind": self.kind, "offsets_rad": np.round(self.offsets, 6).tolist(),
                "weights": None if np.allclose(self.weights, self.weights[0]) else self.weights.tolist(),
                "info": self.info}

    @classmethod
    def from_dict(cls, d: dict) -> VsiPosterior:
        if d.get("kind") == "gaussian":
            return cls.gaussian(*d["sigma_rad"], info=d.get("info"))
        return cls(d["offsets_rad"], d.get("weights"), d.get("kind", "points"), d.get("info"))


class ScanPosteriors:
    """The posteriors of the BS's posterior-ordered scan (bs_node.yaml ``scan_mode: posterior``; docs/models.md
    "Posterior-ordered scanning"): around the VSI in a SEARCH slot, around the predicted MSI in a TRACK / LOST slot.

    ``search``: the VSI's posterior (``weights/vsi_posterior.json``: one measured error distribution; the VSI
    message carries no box, so the predicted-sigma posterior of the paper's protocol cannot run here) and
    ``search_bounds`` ``{"s<k>": mass bound}``; ``track``: ``{method cli name: (VsiPosterior, {"s<k>": bound})}``
    (``weights/vsi_posterior_track.json``: a Gaussian per axis of the method's RMSE on the validation flights'
    windows). A slot whose MSI fell back to Echo-only (``MSI.fallback``) uses ``echo-only``'s.
    """

    #: TRACK / LOST scans with ``scanning.posterior_scan(..., then_diffusive=track_then_diffusive)``: False, the
    #: posterior's cells then the hierarchical search (the scan the bounds were chosen for). True (eq. (13)'s
    #: remaining beams before the hierarchical search) was measured in the closed loop and scans more beams per
    #: TRACK slot at s = 3..6 (docs/models.md "Posterior-ordered scanning"); it stays an option of the scanner.
    track_then_diffusive = False

    def __init__(self, search: VsiPosterior, search_bounds: dict, track: dict):
        self.search, self.search_bounds, self.track = search, dict(search_bounds), dict(track)

    def check(self, level: int, method_name: str) -> None:
        """``ValueError`` naming what is missing for a tracker at ``level`` running ``method_name``."""
        key = f"s{int(level)}"
        if key not in self.search_bounds:
            raise ValueError(f"scan posteriors: the VSI posterior has no mass bound for {key} "
                             f"(has {sorted(self.search_bounds)})")
        for name in dict.fromkeys((method_name, "echo-only")):
            if name not in self.track:
                raise ValueError(f"scan posteriors: no tracking posterior for method {name!r} "
                                 f"(has {sorted(self.track)})")
            if key not in self.track[name][1]:
                raise ValueError(f"scan posteriors: the {name} tracking posterior has no mass bound for {key}")

    def search_cells(self, theta_rad: float, phi_rad: float, level: int):
        """``(cells, masses, mass_bound)`` of a SEARCH slot around the VSI ``(theta, phi)`` [rad]."""
        cells, mass = self.search.cell_masses(theta_rad, phi_rad, level)
        return cells, mass, float(self.search_bounds[f"s{level}"])

    def track_cells(self, theta_rad: float, phi_rad: float, level: int, method_name: str, fallback: bool):
        """``(cells, masses, mass_bound)`` of a TRACK / LOST slot around the predicted ``(theta, phi)`` [rad] of
        ``method_name`` (``echo-only``'s when the prediction fell back to it)."""
        post, bounds = self.track["echo-only" if fallback else method_name]
        cells, mass = post.cell_masses(theta_rad, phi_rad, level)
        return cells, mass, float(bounds[f"s{level}"])
