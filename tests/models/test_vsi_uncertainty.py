"""The heteroscedastic VSI head (models.vsi_uncertainty): shapes, NLL fit recovers a known sigma, calibration."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ccisac_bs.models.vsi_uncertainty import (
    N_FEATURES,
    NOMINAL_COVERAGE,
    VsiUncertainty,
    calibrate_scale,
    coverage,
    uncertainty_features,
)
from ccisac_msgs_py import frames


def _synthetic(n: int, seed: int):
    """Features of random boxes; the true sigma grows with the box's log width (az) and the VSI's b (el)."""
    rng = np.random.default_rng(seed)
    box = np.stack([rng.uniform(0.1, 0.9, n), rng.uniform(0.1, 0.9, n), rng.uniform(0.01, 0.1, n),
                    rng.uniform(0.01, 0.1, n)], -1)
    th, ph = frames.denormalise_angles(rng.uniform(0.05, 0.95, n), rng.uniform(0.05, 0.95, n))
    x = uncertainty_features(box, rng.uniform(0.5, 1.0, n), th, ph)
    sigma = np.stack([0.002 * np.exp(-(x[:, 2] + 3.0)), 0.004 + 0.02 * x[:, 7]], -1)
    return x, sigma, rng.normal(0, 1, (n, 2)) * sigma


def test_features_and_output_shapes():
    x, _, _ = _synthetic(16, 0)
    assert x.shape == (16, N_FEATURES) and x.dtype == np.float32
    edge = uncertainty_features([[0.02, 0.5, 0.06, 0.02]], [0.9], [2.3], [0.5])[0, 4]
    assert edge == pytest.approx(-0.01)  # the box sticks out of the left edge by 0.01
    m = VsiUncertainty()
    assert m.sigma(x).shape == (16, 2) and np.all(m.sigma(x) > 0)
    with pytest.raises(ValueError, match="features"):
        m.sigma(np.zeros((3, 5)))


def test_nll_fit_recovers_a_known_heteroscedastic_sigma_and_calibrates(tmp_path):
    x, sigma, e = _synthetic(2000, 1)
    m = VsiUncertainty()
    curve = m.fit(x, e, epochs=250, seed=0)
    assert curve[-1] < curve[0]
    xt, st, et = _synthetic(3000, 2)
    pred = m.sigma(xt)
    ratio = pred / st
    assert np.median(np.abs(np.log(ratio)), axis=0).max() < 0.25  # within ~25 % of the true sigma
    assert np.corrcoef(np.log(pred[:, 1]), np.log(st[:, 1]))[0, 1] > 0.9
    scale = calibrate_scale(m.sigma(x), e)
    assert np.all(np.abs(np.log(scale)) < 0.3)  # a good fit needs little calibration
    m.scale.copy_(torch.as_tensor(scale, dtype=torch.float32))
    cov = coverage(m.sigma(xt), et)
    assert abs(cov["cover_1sigma"] - 0.6827) < 0.05 and abs(cov["cover_2sigma"] - 0.9545) < 0.03
    back = VsiUncertainty.load(m.save(tmp_path))
    np.testing.assert_allclose(back.sigma(xt), m.sigma(xt), rtol=1e-6)


def test_calibration_fixes_a_sigma_that_is_too_small():
    rng = np.random.default_rng(3)
    e = rng.normal(0, 1, (5000, 2)) * np.array([0.01, 0.03])
    too_small = np.full((5000, 2), 1.0) * np.array([0.005, 0.01])
    assert coverage(too_small, e)["cover_1sigma"] < 0.5
    scale = calibrate_scale(too_small, e)
    np.testing.assert_allclose(scale, [2.0, 3.0], rtol=0.06)
    cov = coverage(too_small * scale, e)
    assert abs(cov["cover_1sigma"] - 0.6827) < 0.03 and abs(cov["joint_2sigma"] - 0.865) < 0.03
    assert coverage(np.zeros((0, 2)), np.zeros((0, 2)))["cover_1sigma"] is None


def _gaps(sigma, e) -> np.ndarray:
    """(2,) |1-sigma coverage - nominal|, |2-sigma coverage - nominal| (mean of the two axes)."""
    cov = coverage(sigma, e)
    return np.abs([cov["cover_1sigma"] - NOMINAL_COVERAGE[1], cov["cover_2sigma"] - NOMINAL_COVERAGE[2]])


def test_minimax_calibration_splits_a_heavy_tails_miss_between_the_two_coverages():
    """Student-t errors (3 degrees of freedom): no factor makes both coverages nominal. The sum criterion puts
    the 1-sigma coverage on nominal and the whole miss on the 2-sigma one; minimax balances the two gaps, so its
    larger gap is smaller."""
    rng = np.random.default_rng(11)
    e = rng.standard_t(3, (20000, 2)) * np.array([0.01, 0.02])
    sigma = np.full_like(e, 1.0) * np.array([0.01, 0.02])
    g_sum = _gaps(sigma * calibrate_scale(sigma, e, criterion="sum"), e)
    g_max = _gaps(sigma * calibrate_scale(sigma, e), e)
    assert g_sum[0] < 0.01 and g_sum[1] > 0.03  # the miss on the 2-sigma coverage
    assert g_max.max() < g_sum.max() - 0.01
    assert abs(g_max[0] - g_max[1]) < 0.01  # split between the two
    with pytest.raises(ValueError, match="criterion 'mean'"):
        calibrate_scale(sigma, e, criterion="mean")


def test_recalibration_undoes_the_previous_scale_and_keeps_the_training_record(make_table):
    from ccisac_bs.training.vsi_calibration import calibrate_uncertainty, normalised_errors, table_features

    table = make_table(n_flights=30, n_frames=24, seed=7)
    rng = np.random.default_rng(8)
    table.vsi[:] = table.truth[:, :2] + rng.standard_t(3, (len(table), 2)) * np.radians([0.5, 1.0])
    m = VsiUncertainty()
    rows = np.arange(len(table))
    m.fit(table_features(table, rows), normalised_errors(table, rows), epochs=150, seed=0)
    m.info = {"training_frames": 123, "epochs": 150}
    first = calibrate_uncertainty(m, table, levels=(2,)).scale.clone()
    assert np.all((first.numpy() > 0.26) & (first.numpy() < 7.9))  # inside the grid, not at a bound
    m.scale.mul_(3.0)  # a stale scale must not leak into the next calibration
    again = calibrate_uncertainty(m, table, levels=(2,))
    torch.testing.assert_close(again.scale, first)
    assert again.info["training_frames"] == 123 and again.info["criterion"] == "minimax"
    summed = calibrate_uncertainty(m, table, levels=(2,), criterion="sum")
    assert summed.info["criterion"] == "sum" and not torch.equal(summed.scale, first)


def test_the_shipped_sigma_posterior_was_chosen_on_the_shipped_scale():
    """weights/vsi_posterior_sigma.json scales its error shape by the uncertainty head's calibrated sigma: it must
    have been chosen on the scale the shipped head has (re-run ``vsi_posterior --what sigma --ship`` after a
    recalibration)."""
    import json

    from ccisac_bs.models.weights import SOURCE_WEIGHTS_DIR

    head = json.loads((SOURCE_WEIGHTS_DIR / "vsi_uncertainty.json").read_text())["info"]
    posterior = json.loads((SOURCE_WEIGHTS_DIR / "vsi_posterior_sigma.json").read_text())["info"]
    assert posterior["uncertainty_scale"] == pytest.approx(head["scale"], rel=1e-12)


def test_calibrate_scale_names_a_bad_shape():
    with pytest.raises(ValueError, match=r"calibrate_scale: sigma \(5,\) and errors \(5, 2\)"):
        calibrate_scale(np.ones(5), np.ones((5, 2)))


def test_recalibration_keeps_the_heads_split():
    from ccisac_bs.training.vsi_calibration import recalibration_split

    head = VsiUncertainty()
    head.info = {"split_seed": 3, "fractions": [0.6, 0.2, 0.2]}
    assert recalibration_split(head, (0.7, 0.1, 0.2), None) == ((0.6, 0.2, 0.2), 3)
    assert recalibration_split(head, (0.7, 0.1, 0.2), 3) == ((0.6, 0.2, 0.2), 3)
    with pytest.raises(ValueError, match="--split-seed 0: the shipped head was trained on the split of seed 3"):
        recalibration_split(head, (0.7, 0.1, 0.2), 0)
    head.info = {}
    assert recalibration_split(head, (0.7, 0.1, 0.2), None) == ((0.7, 0.1, 0.2), 0)
