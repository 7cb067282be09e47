"""The VSI posterior of posterior-ordered scanning (training.vsi_posterior): the fast beam count equals the
scanner's, the form and the bounds are chosen on the validation flights, the file round-trips."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ccisac_bs import scanning
from ccisac_bs.codebook import beam_index
from ccisac_bs.training import datasets
from ccisac_bs.training import vsi_posterior as vp
from ccisac_bs.training.vsi_posterior import (
    BOUND_GRID,
    choose_posterior,
    fit_posterior,
    load_posterior,
    posterior_beams,
    save_posterior,
)
from ccisac_bs.vsi import VsiPosterior
from ccisac_msgs_py import frames


def _random_scan_cases(seed: int, n: int, post: VsiPosterior, sigma_deg: tuple[float, float]):
    """``n`` seeded (level, cells, mass, illuminator, hierarchical beams, truth cell): a VSI in the window, the truth
    off it by Gaussian errors of ``sigma_deg`` (az, el) [deg], the posterior's cells around the VSI."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        a, b = frames.denormalise_angles(*rng.uniform(0.1, 0.9, 2))
        ta, tb = a + rng.normal(0, math.radians(sigma_deg[0])), b + rng.normal(0, math.radians(sigma_deg[1]))
        level = int(rng.integers(2, 7))
        cells, mass = post.cell_masses(a, b, level)
        psi = frames.spatial_frequencies(ta, tb)
        ill = scanning.geometric_illuminator(*psi)
        h = len(scanning.hierarchical_search(level, ill)[1])
        yield level, cells, mass, ill, h, (int(beam_index(psi[0], level)[0]), int(beam_index(psi[1], level)[0]))


def test_the_fast_beam_count_equals_the_posterior_scan():
    post = VsiPosterior.gaussian(math.radians(0.8), math.radians(2.5))
    for level, cells, mass, ill, h, truth_cell in _random_scan_cases(0, 40, post, (1.5, 4.0)):
        fast = posterior_beams(cells, mass, truth_cell, h, BOUND_GRID)
        slow = [scanning.posterior_scan(cells, mass, level, ill, bound).beams_scanned for bound in BOUND_GRID]
        assert fast.tolist() == slow


def test_fit_posterior_forms():
    rng = np.random.default_rng(1)
    e = np.stack([rng.normal(0, 0.01, 4000), rng.normal(0, 0.03, 4000)], -1)
    e[:200] *= 20  # a heavy tail
    rmse = fit_posterior(e, "gaussian_rmse").info["sigma_rad"]
    robust = fit_posterior(e, "gaussian_robust").info["sigma_rad"]
    assert robust == pytest.approx([0.01, 0.03], rel=0.1)  # the core, not the tail
    assert rmse[0] > 3 * robust[0] and rmse[1] > 3 * robust[1]
    assert fit_posterior(e, "empirical").offsets.shape == (4000, 2)
    with pytest.raises(ValueError, match="posterior kind"):
        fit_posterior(e, "laplace")


def test_choose_posterior_on_validation_flights_and_round_trip(make_table, tmp_path):
    table = make_table(n_flights=30, n_frames=12, seed=5)
    val = datasets.split_by_flight(table.flight_id, datasets.SPLIT_FRACTIONS, 0, np.unique(table.flight_id))[1]
    table.vsi[~val] += 0.5  # other flights' VSI ruined: the choice must not see them
    choice = choose_posterior(table, datasets.SPLIT_FRACTIONS, 0, levels=(3, 5))
    info = choice["info"]
    assert info["validation_frames"] == int(val.sum()) and set(choice["mass_bound"]) == {"s3", "s5"}
    assert max(info["error_rmse_deg"]) < 3.0  # make_table's VSI noise (0.6 / 1.1 deg), not the ruined 29 deg
    for key, beams in info["validation_chosen_beams"].items():
        assert beams == min(min(v[key]) for v in info["validation_beams"].values())
    back = load_posterior(save_posterior(choice, tmp_path))
    assert back["mass_bound"] == choice["mass_bound"] and back["posterior"].kind == choice["posterior"].kind
    a, b = table.vsi[np.flatnonzero(val)[0]]
    np.testing.assert_allclose(back["posterior"].cell_masses(a, b, 5)[1], choice["posterior"].cell_masses(a, b, 5)[1],
                               atol=1e-6)


# --- the predicted-sigma posterior and the tracking posteriors ----------------------------------------------------

class OracleSigma:
    """A stand-in for ``VsiUncertainty``: the true sigma of the synthetic table below from the box width (feature 2:
    log w), in normalised units."""

    info = {"scale": [1.0, 1.0]}

    def __init__(self, small_rad, large_rad):
        spans = np.array([frames.FOV_WINDOW.theta_span_rad, frames.FOV_WINDOW.phi_span_rad])
        self.small, self.large = np.asarray(small_rad) / spans, np.asarray(large_rad) / spans

    def sigma(self, features):
        big = np.asarray(features)[:, 2] > math.log(0.03)
        return np.where(big[:, None], self.large, self.small)


def heteroscedastic_table(make_table):
    """30 flights; half the frames (box width 0.04) have a VSI error 12x the other half's (box width 0.02)."""
    table = make_table(n_flights=30, n_frames=24, seed=7)
    rng = np.random.default_rng(8)
    big = rng.random(len(table)) < 0.5
    table.box[big, 2] = 0.04
    small, large = np.radians([0.15, 0.3]), np.radians([1.8, 3.6])
    sig = np.where(big[:, None], large, small)
    table.vsi[:] = table.truth[:, :2] + rng.normal(0, 1, (len(table), 2)) * sig
    return table, OracleSigma(small, large)


def test_sigma_scale_and_unit_posterior_forms():
    sig = np.array([[0.01, 0.02], [0.04, 0.08]])
    ref = [0.02, 0.04]
    np.testing.assert_allclose(vp.sigma_scale(sig, 1.0, ref), sig)
    np.testing.assert_allclose(vp.sigma_scale(sig, 0.5, ref), np.sqrt(sig * ref))
    e = np.array([[0.01, -0.02], [0.08, 0.16]])
    unit = vp.fit_unit_posterior(e, sig, "empirical_sigma", 1.0)
    np.testing.assert_allclose(unit.offsets, [[1.0, -1.0], [2.0, 2.0]])
    np.testing.assert_allclose(unit.scaled(0.5, 0.25).offsets, [[0.5, -0.25], [1.0, 0.5]])
    g = vp.fit_unit_posterior(e, sig, "gaussian_sigma").scaled(0.01, 0.03)
    assert g.to_dict()["sigma_rad"] == pytest.approx([0.01, 0.03])
    with pytest.raises(ValueError, match="sigma posterior kind"):
        vp.fit_unit_posterior(e, sig, "laplace")
    with pytest.raises(ValueError, match="sigma_theta_rad expected > 0"):
        unit.scaled(0.0, 1.0)


def test_the_predicted_sigma_posterior_beats_the_fixed_one_on_heteroscedastic_errors(make_table, tmp_path):
    table, unc = heteroscedastic_table(make_table)
    fixed = choose_posterior(table, datasets.SPLIT_FRACTIONS, 0, levels=(4, 6))
    choice = vp.choose_sigma_posterior(table, unc, datasets.SPLIT_FRACTIONS, 0, levels=(4, 6), powers=(0.5, 1.0),
                                       fixed=fixed)
    info = choice["info"]
    assert set(choice["mass_bound"]) == set(choice["max_sigma_cells"]) == {"s4", "s6"}
    assert info["validation_fixed_beams"] == {k: min(v) for k, v in fixed["info"]["validation_beams"][
        fixed["info"]["kind"]].items()}
    assert info["better_than_fixed"] and sum(info["validation_chosen_beams"].values()) < sum(
        info["validation_fixed_beams"].values())
    assert set(info["validation_beams_best_per_form"]) == {"gaussian_sigma^1", "empirical_sigma^0.5",
                                                          "empirical_sigma^1"}
    back = vp.load_sigma_posterior(vp.save_sigma_posterior(choice, tmp_path))
    assert back["mass_bound"] == choice["mass_bound"] and back["max_sigma_cells"] == choice["max_sigma_cells"]
    assert back["power"] == choice["power"] and back["reference_rad"] == pytest.approx(choice["reference_rad"])
    a, b = table.vsi[0]
    np.testing.assert_allclose(back["unit"].scaled(0.01, 0.02).cell_masses(a, b, 6)[1],
                               choice["unit"].scaled(0.01, 0.02).cell_masses(a, b, 6)[1], atol=1e-6)
    with pytest.raises(ValueError, match="expected name 'vsi_posterior_sigma'"):
        vp.load_sigma_posterior(save_posterior(fixed, tmp_path))


def test_sigma_posterior_beams_charge_a_rejected_vsi_the_hierarchical_search():
    rng = np.random.default_rng(4)
    a, b = frames.denormalise_angles(rng.uniform(0.2, 0.8, 20), rng.uniform(0.2, 0.8, 20))
    vsi = np.stack([a, b], -1)
    truth = vsi + rng.normal(0, 0.01, vsi.shape)
    sig = np.full((20, 2), 0.01)
    cells = {"s5": np.r_[np.zeros(10), np.full(10, 9.0)]}
    ev = vp.sigma_posterior_beams(VsiPosterior.gaussian(1.0, 1.0), vsi, truth, sig, cells, (5,), (1.0,),
                                  (1.0, float("inf")))
    psi = frames.spatial_frequencies(truth[:, 0], truth[:, 1])
    hier = [len(scanning.hierarchical_search(5, scanning.geometric_illuminator(x, y))[1]) for x, y in zip(*psi)]
    post = [scanning.geometric_posterior_scans(vsi[j, 0], vsi[j, 1], truth[j, 0], truth[j, 1], 5,
                                               VsiPosterior.gaussian(0.01, 0.01), 1.0)[0].beams_scanned
            for j in range(20)]
    assert ev["s5"][0, 0] == pytest.approx(np.mean(post[:10] + hier[10:]))  # threshold 1 cell: half rejected
    assert ev["s5"][1, 0] == pytest.approx(np.mean(post))  # inf: none
    assert ev["s5_rejected"].tolist() == [0.5, 0.0]


def test_track_posteriors_on_the_validation_windows_round_trip(make_table, tmp_path):
    table = make_table(n_flights=30, n_frames=20, seed=3)
    out = vp.choose_track_posteriors(table, ["kf", "echo-only"], datasets.SPLIT_FRACTIONS, 0, levels=(3, 6))
    for v in out.values():
        assert v["kind"] in vp.TRACK_POSTERIOR_KINDS and set(v["mass_bound"]) == {"s3", "s6"}
        assert v["validation_beams"] == v["validation_beams_per_kind"][v["kind"]] and v["windows"] > 0
        assert all(x >= 1.0 for x in v["validation_beams"].values())
    back = vp.load_track_posteriors(vp.save_track_posteriors(out, tmp_path))
    assert set(back) == {"kf", "echo-only"}
    assert back["kf"]["posterior"].info["sigma_rad"] == pytest.approx(out["kf"]["sigma_rad"])
    assert back["kf"]["mass_bound"] == out["kf"]["mass_bound"]


def test_the_fast_beam_count_then_diffusive_equals_the_posterior_scan():
    post = VsiPosterior.gaussian(math.radians(0.3), math.radians(0.2))
    for level, cells, mass, ill, h, truth_cell in _random_scan_cases(2, 60, post, (2.0, 2.0)):  # often past the core
        fast = vp.posterior_then_diffusive_beams(cells, mass, truth_cell, h, BOUND_GRID, level)
        slow = [scanning.posterior_scan(cells, mass, level, ill, bound, then_diffusive=True).beams_scanned
                for bound in BOUND_GRID]
        assert fast.tolist() == slow
