"""2-D MUSIC (rank-1 fast path) and the Cramer-Rao bound for (theta, phi) of the 8x8 UPA."""

import math

import numpy as np
import pytest

from ccisac_bs.array import UPA
from ccisac_bs.music import Music2D, crb_angles, crb_psi, dominant_eigenvector
from ccisac_msgs_py import frames

N_H = N_V = 8
THETA, PHI = math.radians(128.0), math.radians(37.0)


def snapshots(rng, snr_post_db, n=128, theta=THETA, phi=PHI):
    """y_c = s_c a + n_c with unit-modulus a, |s_c| constant, post-processing SNR M N |s|^2 / sigma^2."""
    a = UPA(N_H, N_V).steering_psi(*frames.spatial_frequencies(theta, phi)) * math.sqrt(N_H * N_V)
    m = N_H * N_V
    amp = math.sqrt(10 ** (snr_post_db / 10) / (m * n))
    s = amp * np.exp(1j * rng.uniform(0, 2 * np.pi, n))
    noise = (rng.standard_normal((n, N_H, N_V)) + 1j * rng.standard_normal((n, N_H, N_V))) / math.sqrt(2)
    return s[:, None, None] * a[None] + noise


def test_power_iteration_finds_the_dominant_eigenvector():
    rng = np.random.default_rng(0)
    y = snapshots(rng, 35.0).reshape(128, -1)
    u, lam = dominant_eigenvector(y, 8)
    r = y.T @ y.conj() / y.shape[0]
    w, v = np.linalg.eigh(r)
    assert abs(np.vdot(v[:, -1], u)) > 0.999
    assert lam == pytest.approx(w[-1], rel=1e-3)


def test_crb_formula_matches_a_numerical_fisher_information():
    # FIM of psi for y = s a(psi) + n, deterministic unknown s: (2/sigma^2) |s|^2 N Re(D^H P_perp D).
    snr_post = 10 ** (20 / 10)
    upa = UPA(N_H, N_V)
    psi = np.array(frames.spatial_frequencies(THETA, PHI))
    a = upa.steering_psi(*psi).reshape(-1) * math.sqrt(upa.size)
    eps = 1e-6
    d = np.stack([(upa.steering_psi(*(psi + eps * e)).reshape(-1) - upa.steering_psi(*(psi - eps * e)).reshape(-1))
                  / (2 * eps) * math.sqrt(upa.size) for e in np.eye(2)], axis=1)
    p_perp = np.eye(upa.size) - np.outer(a, a.conj()) / upa.size
    fim = 2 * (snr_post / upa.size) * np.real(d.conj().T @ p_perp @ d)  # N |s|^2 / sigma^2 = SNR / M
    crb = np.linalg.inv(fim)
    c_h, c_v = crb_psi(snr_post, N_H, N_V)
    np.testing.assert_allclose(np.diag(crb), [c_h, c_v], rtol=1e-5)
    assert abs(crb[0, 1]) < 1e-9 * c_h
    # and the angle bound is the Jacobian transform of it
    th, ph = THETA, PHI
    j = np.pi * np.array([[math.cos(th) * math.cos(ph), -math.sin(th) * math.sin(ph)], [0.0, math.cos(ph)]])
    ji = np.linalg.inv(j)
    np.testing.assert_allclose(crb_angles(th, ph, snr_post, N_H, N_V), ji @ crb @ ji.T, rtol=1e-5)


def test_music_rmse_is_within_1_5_x_crb_above_its_threshold_snr():
    rng = np.random.default_rng(1)
    music = Music2D(N_H, N_V)
    trials = 100
    ratios = {}
    for snr_db in (10.0, 20.0, 25.0, 30.0, 35.0, 40.0):
        err = []
        for _ in range(trials):
            res = music.estimate(snapshots(rng, snr_db))
            err.append(((res.theta_rad - THETA + np.pi) % (2 * np.pi) - np.pi, res.phi_rad - PHI))
        rmse = np.sqrt(np.mean(np.square(err), axis=0))
        crb = np.sqrt(np.diag(crb_angles(THETA, PHI, 10 ** (snr_db / 10), N_H, N_V)))
        ratios[snr_db] = rmse / crb
    above = [s for s, r in ratios.items() if np.all(r <= 1.5)]
    threshold = min(s for s in above if all(np.all(ratios[t] <= 1.5) for t in ratios if t >= s))
    print(f"MUSIC threshold SNR (post-processing): {threshold} dB; RMSE/CRB: "
          + ", ".join(f"{s:g} dB: {r[0]:.2f}/{r[1]:.2f}" for s, r in ratios.items()))
    # The sample-covariance subspace of M = 64 elements from N = 128 snapshots separates from the
    # noise eigenvalue bulk ((1 + sqrt(M/N))^2 = 2.9 sigma^2) only when M |s|^2 / sigma^2 = SNR / N
    # exceeds ~2-3, i.e. SNR ~ 25-27 dB: that is MUSIC's threshold here (docs/physics.md).
    assert threshold <= 30.0
    assert np.any(ratios[10.0] > 1.5)  # ... and there is a threshold region below it
    assert all(np.all(r >= 0.8) for r in ratios.values())  # no estimator beats the bound by much


def test_music_refinement_is_finer_than_the_crb_at_high_snr_and_checks_shapes():
    rng = np.random.default_rng(2)
    music = Music2D(N_H, N_V)
    res = music.estimate(snapshots(rng, 60.0))
    crb = np.sqrt(np.diag(crb_angles(THETA, PHI, 1e6, N_H, N_V)))
    assert abs(res.theta_rad - THETA) < 5 * crb[0] and abs(res.phi_rad - PHI) < 5 * crb[1]
    assert res.peak == pytest.approx(1.0, abs=1e-3)
    with pytest.raises(ValueError, match="snapshots"):
        music.estimate(np.zeros((10, 4, 8)))
