"""The tuned KF (training.kf_tuning): R from the measured noise, Q by a grid search, per-channel settings."""

from __future__ import annotations

import numpy as np
import pytest

from ccisac_bs.models.baselines import ConstantVelocityKF, KFSettings
from ccisac_bs.training import datasets
from ccisac_bs.training.kf_tuning import Q_GRID, kf_mse, measured_noise, search_process_noise, tune_kf
from ccisac_msgs_py import frames


def _cv_series(n: int, p: int, q_rate: float, sigma: float, seed: int):
    """(n, p, 1) noisy measurements of a constant-velocity track whose rate is a random walk (variance
    ``q_rate`` per step), and the (n, 1) true next value."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.3, 0.7, n)
    v = rng.normal(0, 0.01, n)
    truth = []
    for _ in range(p + 1):
        truth.append(x.copy())
        v = v + rng.normal(0, np.sqrt(q_rate), n)
        x = x + v
    truth = np.stack(truth, 1)
    z = truth[:, :p] + rng.normal(0, sigma, (n, p))
    return z[..., None], truth[:, p:]


def test_per_channel_settings_equal_one_filter_per_channel():
    rng = np.random.default_rng(1)
    z = 0.5 + np.cumsum(rng.normal(0, 0.01, (16, 6, 2)), axis=1)
    q, r = np.array([[1e-5, 1e-7], [1e-3, 1e-4]]), np.array([1e-4, 4e-3])
    both = ConstantVelocityKF(q, r).predict(z)
    for k in range(2):
        alone = ConstantVelocityKF(q[k : k + 1], r[k]).predict(z[:, :, k : k + 1])[:, 0]
        np.testing.assert_allclose(both[:, k], alone, atol=1e-14)
    # the scalar form is the authors' filter
    np.testing.assert_allclose(ConstantVelocityKF(1e-4, 1e-2).predict(z), KFSettings.authors().filter().predict(z))
    with pytest.raises(ValueError, match="3 channels for measurements of 2"):
        ConstantVelocityKF(np.full((3, 2), 1e-4), 1e-2).predict(z)
    with pytest.raises(ValueError, match="positive"):
        ConstantVelocityKF(-1.0)


def test_measured_noise_recovers_the_variance_per_axis():
    rng = np.random.default_rng(2)
    w = frames.FOV_WINDOW
    n = 20_000
    truth = np.stack(frames.denormalise_angles(rng.uniform(0.1, 0.9, n), rng.uniform(0.1, 0.9, n)), -1)
    sig = np.array([0.004, 0.0015])  # normalised units
    est = truth + rng.normal(0, 1, (n, 2)) * sig * np.array([w.theta_span_rad, w.phi_span_rad])
    got = measured_noise(est, truth)
    np.testing.assert_allclose(got["r"], sig**2, rtol=0.05)
    np.testing.assert_allclose(got["rmse_deg"], sig * np.degrees([w.theta_span_rad, w.phi_span_rad]), rtol=0.03)
    # an azimuth error across the 0 / 2 pi seam counts as the small one it is
    seam = measured_noise(np.array([[0.001, 0.1]]), np.array([[2 * np.pi - 0.001, 0.1]]))
    assert seam["rmse_deg"][0] == pytest.approx(np.degrees(0.002), rel=1e-6)
    with pytest.raises(ValueError, match="at least one"):
        measured_noise(np.zeros((0, 2)), np.zeros((0, 2)))


def test_the_q_search_gets_within_a_few_percent_of_the_true_model():
    # a rate that changes fast against the noise: the authors' Q / R = 0.01 is far from this series' 2.5
    sigma, q_rate = 0.002, 1e-5
    z, target = _cv_series(6000, 6, q_rate, sigma, seed=3)
    found = search_process_noise(z, target, [sigma**2])
    true_mse = kf_mse(z[:, :, 0], target[:, 0], np.array([[1e-12, q_rate]]), np.array([sigma**2]))[0]
    authors = np.mean((ConstantVelocityKF().predict(z) - target) ** 2)  # the authors' Q, R
    assert found["q"].shape == (1, 2) and found["surface"].shape == (1, len(Q_GRID), len(Q_GRID))
    assert found["mse"][0] <= 1.02 * true_mse  # the grid reaches the true model's error
    assert found["mse"][0] < 0.8 * authors  # and beats the authors' settings on this series
    assert found["mse"][0] == pytest.approx(found["surface"][0].min())
    with pytest.raises(ValueError, match="expected z"):
        search_process_noise(np.zeros((0, 6, 1)), np.zeros((0, 1)), [1e-4])


def test_tune_kf_uses_only_the_validation_flights_and_round_trips(tmp_path, make_table):
    table = make_table(n_flights=30, n_frames=30, seed=4)
    val = datasets.split_by_flight(table.flight_id, datasets.SPLIT_FRACTIONS, 0, np.unique(table.flight_id))[1]
    # ruin the ESI of every other flight: the tuning must not see it
    table.esi[~val, :2] += 0.2
    settings = tune_kf(table, datasets.SPLIT_FRACTIONS, 0)
    w = frames.FOV_WINDOW
    sigma_norm = 0.005 / np.array([w.theta_span_rad, w.phi_span_rad])  # make_toy_table's ESI noise [rad]
    np.testing.assert_allclose(settings.measurement_noise, sigma_norm**2, rtol=0.35)  # 90 frames: loose
    assert settings.info["validation_flights"] == int(len(np.unique(table.flight_id[val])))
    assert settings.info["val_rmse_deg"]["tuned"][0] < settings.info["val_rmse_deg"]["authors"][0]
    path = settings.save(tmp_path)
    back = KFSettings.load(path)
    assert back.process_noise == settings.process_noise and back.measurement_noise == settings.measurement_noise
    (tmp_path / "kf.json").write_text('{"name": "mmfe"}')
    with pytest.raises(ValueError, match="kf.json"):
        KFSettings.load(tmp_path / "kf.json")
