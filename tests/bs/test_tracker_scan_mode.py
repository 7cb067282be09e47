"""The tracker's scan mode (bs_node.yaml ``scan_mode``; docs/models.md "Posterior-ordered scanning"): the posterior
scan's order, stop at the first hit and hierarchical fallback on a fake illuminator; the mode's validation; the
default is the paper's I1 -> I4 scan, decision for decision."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ccisac_bs import scanning
from ccisac_bs import slot_physics as sp
from ccisac_bs.codebook import LEVEL_ROOT, Beam
from ccisac_bs.tracker import DEFAULT_SCAN_MODE, SCAN_MODES, CcIsacTracker, TrackerConfig
from ccisac_bs.vsi import ScanPosteriors, VsiPosterior
from ccisac_msgs_py import frames
from ccisac_msgs_py.config import package_parameters
from ccisac_msgs_py.types import ESI, VSI, Method, Phase, ScanStage

LEVEL = 4
THETA, PHI = math.radians(130.0), math.radians(40.0)


class FakeIlluminator:
    """Records every beam lit, in order; hits the beams of ``hits`` (at any level: ``(level, m_h, m_v)``)."""

    def __init__(self, hits=()):
        self.hits, self.lit = set(hits), []

    def __call__(self, beam: Beam) -> bool:
        self.lit.append((beam.level, beam.m_h, beam.m_v))
        return (beam.level, beam.m_h, beam.m_v) in self.hits


class Predictor:
    """Predicts (theta, phi) + a fixed offset; ``fallback`` when the VSI is missing (as the robust predictor)."""

    def __init__(self, d_theta=0.0):
        self.d_theta = d_theta

    def predict_one(self, vh, eh, vnow):
        return THETA + self.d_theta, PHI, Method.MMFE, not vnow.valid, True


def points_posterior(offsets_rad, weights):
    return VsiPosterior(np.asarray(offsets_rad, float), np.asarray(weights, float))


def cell_of(theta, phi, level=LEVEL):
    b = Beam.from_angles(theta, phi, level)
    return (level, b.m_h, b.m_v)


def posteriors(search=None, track=None, echo=None, bound=0.9):
    """Search / track posteriors of point masses; bound per level 2..6."""
    bounds = {f"s{s}": bound for s in range(2, 7)}
    g = VsiPosterior.gaussian(math.radians(0.2), math.radians(0.2))
    return ScanPosteriors(search or g, bounds, {"mmfe": (track or g, bounds), "echo-only": (echo or g, bounds)})


def test_search_lights_cells_in_the_order_of_mass_and_stops_at_the_first_hit():
    d = math.radians(6.0)  # ~1.5 cells of level 4 at this angle
    post = points_posterior([[0, 0], [d, 0], [0, d], [-d, 0]], [0.1, 0.4, 0.3, 0.2])
    order = [cell_of(THETA + dt, PHI + dp) for dt, dp in ((d, 0), (0, d), (-d, 0), (0, 0))]
    assert len(set(order)) == 4
    tr = CcIsacTracker(TrackerConfig(level=LEVEL, scan_mode="posterior"), Predictor(), posteriors(search=post))
    ill = FakeIlluminator(hits={order[2]})
    out = tr.step(1, VSI(1, True, THETA, PHI, 0.9), ill)
    assert ill.lit == order[:3]  # most probable first, the third hits, nothing after it
    assert out.beam.phase is Phase.SEARCH and out.beam.hit and out.beam.beams_scanned == 3
    assert (out.beam.m_h, out.beam.m_v) == order[2][1:] and tr.phase is Phase.TRACK


def test_search_falls_back_to_the_hierarchical_search_once_the_mass_bound_is_reached():
    d = math.radians(6.0)
    post = points_posterior([[0, 0], [d, 0], [0, d], [-d, 0]], [0.1, 0.4, 0.3, 0.2])
    order = [cell_of(THETA + dt, PHI + dp) for dt, dp in ((d, 0), (0, d), (-d, 0), (0, 0))]
    truth = (math.radians(60.0), math.radians(10.0))  # far away from every posterior cell
    psi = frames.spatial_frequencies(*truth)
    geo = scanning.geometric_illuminator(float(psi[0]), float(psi[1]))
    lit = []

    def ill(beam):
        lit.append((beam.level, beam.m_h, beam.m_v))
        return geo(beam)

    tr = CcIsacTracker(TrackerConfig(level=LEVEL, scan_mode="posterior"), Predictor(),
                       posteriors(search=post, bound=0.7))
    out = tr.step(1, VSI(1, True, THETA, PHI, 0.9), ill)
    assert lit[:2] == order[:2]  # 0.4 + 0.3 = the bound: the posterior stops after two beams
    assert all(level == LEVEL_ROOT for level, _, _ in lit[2:4])  # then the hierarchical search from the root
    ref = scanning.hierarchical_search(LEVEL, geo)
    assert lit[2:] == [(b.level, b.m_h, b.m_v) for b in ref[1]]
    assert out.beam.hit and out.beam.stage is ScanStage.HIERARCHICAL and out.scan.hierarchical_beams == len(ref[1])


def test_track_slots_use_the_methods_posterior_and_the_fallback_echo_only_s():
    d = math.radians(6.0)
    track = points_posterior([[d, 0], [0, 0]], [0.7, 0.3])  # mmfe: the truth is one cell up in theta
    echo = points_posterior([[-d, 0], [0, 0]], [0.7, 0.3])  # echo-only: one cell down
    tr = CcIsacTracker(TrackerConfig(level=LEVEL, scan_mode="posterior"), Predictor(),
                       posteriors(track=track, echo=echo))
    here = cell_of(THETA, PHI)
    tr.step(1, VSI(1, True, THETA, PHI, 0.9), FakeIlluminator(hits={here}))  # SEARCH: found in its first beam
    ill = FakeIlluminator(hits={here})
    out = tr.step(2, VSI(2, True, THETA, PHI, 0.9), ill)  # TRACK with vision: mmfe's posterior
    assert out.beam.phase is Phase.TRACK and ill.lit == [cell_of(THETA + d, PHI), here]
    ill = FakeIlluminator(hits={here})
    out = tr.step(3, None, ill)  # no VSI: the prediction falls back to Echo-only, so its posterior
    assert out.msi.fallback and ill.lit == [cell_of(THETA - d, PHI), here]


def test_the_default_mode_is_the_paper_scan_decision_for_decision():
    assert DEFAULT_SCAN_MODE == "diffusive" == TrackerConfig().scan_mode
    assert package_parameters("ccisac_bs", "bs_node")["scan_mode"] == DEFAULT_SCAN_MODE
    rng = np.random.default_rng(3)
    for level in (2, 4, 6):
        pred = Predictor(d_theta=math.radians(1.3))
        tr = CcIsacTracker(TrackerConfig(level=level), pred)
        truth_th, truth_ph = THETA, PHI
        for k in range(30):
            truth_th += math.radians(rng.normal(0.3, 0.5))
            psi = frames.spatial_frequencies(truth_th, truth_ph)
            geo = scanning.geometric_illuminator(float(psi[0]), float(psi[1]))
            v = VSI(k, True, truth_th + rng.normal(0, 0.03), truth_ph + rng.normal(0, 0.03), 0.9) \
                if rng.random() < 0.8 else None
            phase = tr.phase
            lit = []
            out = tr.step(k, v, lambda b, lit=lit, geo=geo: lit.append(b) or geo(b))
            # the previous tracker: scan_around_angles around the VSI (SEARCH) or the predicted MSI (TRACK / LOST)
            if out.beam.phase is Phase.SEARCH:
                ref = scanning.scan_around_angles(v.theta_rad, v.phi_rad, level, geo)
            elif out.msi.valid:
                ref = scanning.scan_around_angles(out.msi.theta_rad, out.msi.phi_rad, level, geo)
            else:
                assert phase is Phase.IDLE and not lit
                continue
            assert lit == list(ref.illuminated) and out.beam.beams_scanned == ref.beams_scanned
            assert out.beam.stage is ref.stage and out.scan == ref


def test_a_bad_scan_mode_is_a_clear_error():
    assert SCAN_MODES == ("diffusive", "posterior")
    with pytest.raises(ValueError, match=r"scan_mode: expected one of \('diffusive', 'posterior'\), got 'spiral'"):
        TrackerConfig(scan_mode="spiral")
    with pytest.raises(ValueError, match="scan_mode 'posterior': expected the scan posteriors"):
        CcIsacTracker(TrackerConfig(scan_mode="posterior"), Predictor())
    p = package_parameters("ccisac_bs", "bs_node")
    with pytest.raises(sp.BsParameterError, match="parameter 'scan_mode': expected one of"):
        sp.bs_from_parameters({**p, "scan_mode": "spiral"}, predictor=None)


def test_bs_from_parameters_builds_the_posterior_scan_from_the_weights(tmp_path):
    p = package_parameters("ccisac_bs", "bs_node")
    bs = sp.bs_from_parameters({**p, "scan_mode": "posterior"})
    assert bs.tracker.cfg.scan_mode == "posterior" and isinstance(bs.tracker.posteriors, ScanPosteriors)
    assert sp.bs_from_parameters(p).tracker.posteriors is None  # the default loads nothing
    with pytest.raises(sp.BsParameterError, match="parameter 'scan_mode' posterior: VSI posterior: no file"):
        sp.load_scan_posteriors({**p, "weights_dir": str(tmp_path)})


def test_scan_posteriors_name_what_is_missing():
    post = posteriors()
    post.check(4, "mmfe")
    with pytest.raises(ValueError, match="no tracking posterior for method 'kf'"):
        post.check(4, "kf")
    with pytest.raises(ValueError, match="no mass bound for s7"):
        post.check(7, "mmfe")


def test_the_esi_of_a_posterior_hit_enters_the_history():
    class Dwell:
        def __init__(self, hit):
            self.hit, self.esi = hit, ESI(0, True, THETA, PHI, 0.0, 100.0, 20.0) if hit else ESI(0, False)

    here = cell_of(THETA, PHI)
    tr = CcIsacTracker(TrackerConfig(level=LEVEL, scan_mode="posterior"), Predictor(), posteriors())
    out = tr.step(1, VSI(1, True, THETA, PHI, 0.9), lambda b: Dwell((b.level, b.m_h, b.m_v) == here))
    assert out.esi.valid and len(tr.history) == 1 and tr.history[0][1] == out.esi


def test_bs_node_and_the_launcher_refuse_a_bad_scan_mode_by_name():
    from ccisac_bringup.launcher.validate import RunParameterError, validate_run
    from ccisac_bs import bs_node

    (spec,) = [p for p in bs_node.NODE_PARAMS if p.name == "scan_mode"]
    assert spec.choices == SCAN_MODES and not spec.dynamic  # read at start-up (it shapes the tracker)
    assert spec.check("posterior") == "posterior"
    with pytest.raises(ValueError, match=r"parameter 'scan_mode': expected one of \['diffusive', 'posterior'\]"):
        spec.check("spiral")
    with pytest.raises(RunParameterError, match=r"^bs_node: parameter 'scan_mode': expected one of"):
        validate_run({"bs_node": {"scan_mode": "spiral"}})


def test_a_track_slot_goes_to_the_hierarchical_search_after_its_posterior_or_eq13_with_the_option():
    d = math.radians(6.0)
    track = points_posterior([[d, 0], [0, 0]], [0.7, 0.3])  # two cells, both wrong below
    here = cell_of(THETA, PHI)
    first = Beam(*cell_of(THETA + d, PHI))  # the most probable cell: eq. (13) goes around it
    sets = [b for cand in scanning.diffusive_sets(first) for b in cand]
    far = sets[-1]  # the last beam of I4
    assert not ScanPosteriors.track_then_diffusive  # the default: the scan the bounds were chosen for
    for then_diffusive in (False, True):
        post = posteriors(track=track, bound=1.0)
        post.track_then_diffusive = then_diffusive
        tr = CcIsacTracker(TrackerConfig(level=LEVEL, scan_mode="posterior"), Predictor(), post)
        tr.step(1, VSI(1, True, THETA, PHI, 0.9), FakeIlluminator(hits={here}))
        ill = FakeIlluminator(hits={(far.level, far.m_h, far.m_v)})
        out = tr.step(2, VSI(2, True, THETA, PHI, 0.9), ill)
        lit_post = [cell_of(THETA + d, PHI), here]
        if then_diffusive:  # eq. (13)'s remaining beams: found in I4 before any hierarchical beam
            rest = [(b.level, b.m_h, b.m_v) for b in sets if (b.level, b.m_h, b.m_v) not in lit_post]
            assert ill.lit == lit_post + rest
            assert out.beam.hit and out.beam.stage is ScanStage.I4 and out.scan.hierarchical_beams == 0
        else:  # the hierarchical search from the root right after the posterior's two cells
            assert ill.lit[:2] == lit_post and all(level == LEVEL_ROOT for level, _, _ in ill.lit[2:6])
            assert out.scan.hierarchical_beams == len(ill.lit) - 2
