"""The VSI posterior of posterior-ordered scanning (training.vsi_posterior): the fast beam count equals the
scanner's, the form and the bounds are chosen on the validation flights, the file round-trips."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ccisac_bs import scanning
from ccisac_bs.codebook import beam_index
from ccisac_bs.training import datasets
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


def test_the_fast_beam_count_equals_the_posterior_scan():
    rng = np.random.default_rng(0)
    post = VsiPosterior.gaussian(math.radians(0.8), math.radians(2.5))
    for _ in range(40):
        a, b = frames.denormalise_angles(*rng.uniform(0.1, 0.9, 2))
        ta, tb = a + rng.normal(0, math.radians(1.5)), b + rng.normal(0, math.radians(4.0))
        level = int(rng.integers(2, 7))
        cells, mass = post.cell_masses(a, b, level)
        psi = frames.spatial_frequencies(ta, tb)
        ill = scanning.geometric_illuminator(*psi)
        h = len(scanning.hierarchical_search(level, ill)[1])
        truth_cell = (int(beam_index(psi[0], level)[0]), int(beam_index(psi[1], level)[0]))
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
