"""Baselines: the constant-velocity KF against filterpy, parameter counts near the paper."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from ccisac_bs.models import build_model
from ccisac_bs.models.baselines import KF_MEASUREMENT_NOISE, KF_PROCESS_NOISE, ConstantVelocityKF


def _filterpy_predict(z: np.ndarray) -> float:
    f = KalmanFilter(dim_x=2, dim_z=1)
    f.F = np.array([[1.0, 1.0], [0.0, 1.0]])
    f.H = np.array([[1.0, 0.0]])
    f.Q = KF_PROCESS_NOISE * np.eye(2)
    f.R = np.array([[KF_MEASUREMENT_NOISE]])
    f.P = np.eye(2)
    f.x = np.array([[z[0]], [z[1] - z[0]]])
    for zi in z[1:]:
        f.predict()
        f.update(zi)
    f.predict()
    return float(f.x[0, 0])


def test_kf_matches_filterpy():
    rng = np.random.default_rng(0)
    z = 0.5 + np.cumsum(rng.normal(0, 0.02, (8, 6, 2)), axis=1) + rng.normal(0, 0.05, (8, 6, 2))
    ours = ConstantVelocityKF().predict(z)
    ref = np.array([[_filterpy_predict(z[b, :, k]) for k in range(2)] for b in range(8)])
    assert ours.shape == (8, 2)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-12)


def test_kf_extrapolates_a_noise_free_line():
    z = (0.3 + 0.01 * np.arange(6))[None, :, None]
    assert ConstantVelocityKF().predict(z)[0, 0] == pytest.approx(0.36, abs=1e-9)


def test_kf_rejects_short_windows():
    with pytest.raises(ValueError, match="P >= 2"):
        ConstantVelocityKF().predict(np.zeros((1, 1, 2)))


def test_parameter_counts_near_the_paper():
    n = {k: sum(p.numel() for p in build_model(k).parameters()) for k in ("mmfe", "mmfe-nofuse", "echo-only")}
    # paper Table 1: MMFE 2.665 K, MMFE w/o Fuse 2.653 K, Echo-only 2.545 K
    assert all(2_300 < v < 3_200 for v in n.values()), n
