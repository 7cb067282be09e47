"""2-D MUSIC for (theta, phi) on the receive UPA, and its Cramer-Rao bound (paper Sec. III-B).

Snapshots: the per-element range-FFT outputs of the detected range bin across the
``N_c`` chirps, ``Y`` of shape ``(N_c, N_h, N_v)``. Sample covariance
``R = (1/N_c) sum_c y_c y_c^H`` (M = N_h N_v). One point target makes the signal subspace
rank 1, so the subspace split needs only the dominant eigenvector ``u`` of R, found by
power iteration on ``Y`` without forming R (``R x = Y^T (Y^* x) / N_c``; 8 iterations from
the receive beam's direction), and the noise projector is ``I - u u^H``. The MUSIC
pseudo-spectrum of a unit-norm steering vector ``a = v ⊗ w`` (eqs. (2)-(5)) is then::

    P(psi_h, psi_v) = 1 / (a^H (I - u u^H) a) = 1 / (1 - |a^H u|^2),
    a^H u = v(psi_h)^H U conj(w(psi_v)),  U = reshape(u, N_h, N_v),

a separable bilinear form: the coarse grid is two small matrix products, and the local
refinement is Newton's method on ``|a^H u|^2`` with analytic derivatives. (A full 64x64
eigendecomposition costs ~0.6-0.9 ms here; this path costs a few hundredths of that.)

CRB (docs/physics.md): for ``y_c = s_c a(psi) + n_c`` with unit-modulus element phases,
unknown deterministic ``s_c`` and ``n_c ~ CN(0, sigma^2 I)``, the bound on the spatial
frequencies is diagonal for a full grid::

    CRB(psi_h) = 6 / (SNR (N_h^2 - 1)),   CRB(psi_v) = 6 / (SNR (N_v^2 - 1))   [rad^2]

with ``SNR = M sum_c |s_c|^2 / sigma^2`` the coherent post-processing SNR of the snapshots;
the bound on (theta, phi) follows by the Jacobian of eq. (6).

Hand-written: no maintained Python library offers 2-D MUSIC on a UPA with this steering
convention and a rank-1 fast path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ccisac_msgs_py import frames

from .array import ula_steering
from .physics_config import MusicConfig

#: Early stop of the power iteration: 1 - |<u_k+1, u_k>| below this (the subspace no longer moves).
POWER_ITERATION_TOL = 1e-10


def _norm(x: np.ndarray) -> float:
    return math.sqrt(float(np.sum(x.real**2 + x.imag**2)))


def dominant_eigenvector(y: np.ndarray, iterations: int, init: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Dominant eigenvector of ``R = Y^T Y^* / N`` by power iteration; ``y`` shape ``(N, M)``.

    At most ``iterations`` steps, fewer once the direction stops moving (POWER_ITERATION_TOL).

    Returns ``(u, lambda)``: unit-norm ``u`` (M,) and its Rayleigh quotient ``u^H R u``.
    """
    n = y.shape[0]
    if init is None:
        init = y[int(np.argmax(np.sum(np.abs(y) ** 2, axis=1)))]  # the strongest snapshot
    u = np.asarray(init, dtype=complex)
    u = u / _norm(u)
    yc = y.conj()
    # Products written as einsum (no BLAS call): these matrices are tiny, and a threaded BLAS on
    # a loaded machine turns each call into a millisecond-scale stall.
    for _ in range(iterations):
        x = np.einsum("cm,c->m", y, np.einsum("cm,m->c", yc, u))
        x = x / _norm(x)
        converged = 1.0 - abs(complex(np.sum(np.conj(x) * u))) < POWER_ITERATION_TOL
        u = x
        if converged:
            break
    lam = _norm(np.einsum("cm,m->c", yc, u)) ** 2 / n
    return u, lam


def _centred(n: int) -> np.ndarray:
    return np.arange(n) - 0.5 * (n - 1)


@dataclass(frozen=True)
class MusicResult:
    """MUSIC estimate: spatial frequencies and angles [rad], peak |a^H u|^2, eigenvalue ratio."""

    psi_h_rad: float
    psi_v_rad: float
    theta_rad: float
    phi_rad: float
    peak: float  # |a^H u|^2 in [0, 1]; the spectrum peak is 1 / (1 - peak)
    eigenvalue: float  # dominant eigenvalue of R
    noise_floor: float  # mean of the other eigenvalues, (trace R - lambda) / (M - 1)


class Music2D:
    """2-D MUSIC on an ``n_h x n_v`` half-wavelength UPA (eqs. (2)-(6))."""

    def __init__(self, n_h: int, n_v: int, cfg: MusicConfig | None = None) -> None:
        self.n_h, self.n_v = int(n_h), int(n_v)
        self.cfg = cfg or MusicConfig()
        g = self.cfg.grid_points
        self.grid = -np.pi + 2.0 * np.pi * np.arange(g) / g  # psi in [-pi, pi)
        # Conjugate steering factors on the grid, with centred phase reference (numerics of Newton).
        self._vg = np.conj(np.exp(1j * self.grid[:, None] * _centred(self.n_h)[None, :])) / math.sqrt(self.n_h)
        self._wg = np.conj(np.exp(1j * self.grid[:, None] * _centred(self.n_v)[None, :])) / math.sqrt(self.n_v)
        visible = (self.grid[:, None] / np.pi) ** 2 + (self.grid[None, :] / np.pi) ** 2 <= 1.0
        self._invisible = ~visible
        self._nh_c = _centred(self.n_h)
        self._nv_c = _centred(self.n_v)

    def spectrum_factor(self, u: np.ndarray, psi_h, psi_v) -> np.ndarray:
        """``|a(psi)^H u|^2`` for arrays of psi_h (Gh,) and psi_v (Gv,): shape (Gh, Gv)."""
        uu = u.reshape(self.n_h, self.n_v)
        vh = np.conj(ula_steering(np.asarray(psi_h, float), self.n_h))
        wv = np.conj(ula_steering(np.asarray(psi_v, float), self.n_v))
        return np.abs(np.einsum("ah,hv,bv->ab", vh, uu, wv)) ** 2

    def spectrum(self, u: np.ndarray, psi_h, psi_v) -> np.ndarray:
        """MUSIC pseudo-spectrum ``1 / (1 - |a^H u|^2)`` on a (Gh, Gv) grid."""
        return 1.0 / np.maximum(1.0 - self.spectrum_factor(u, psi_h, psi_v), 1e-12)

    def _g_and_derivs(self, uu: np.ndarray, x: float, y: float):
        vh = np.exp(-1j * x * self._nh_c) / math.sqrt(self.n_h)
        wv = np.exp(-1j * y * self._nv_c) / math.sqrt(self.n_v)
        a = np.einsum("h,hv->v", vh, uu)  # (n_v,)
        ah = np.einsum("h,hv->v", vh * (-1j * self._nh_c), uu)
        ahh = np.einsum("h,hv->v", vh * (-(self._nh_c**2)), uu)
        wv1 = wv * (-1j * self._nv_c)
        wv2 = wv * (-(self._nv_c**2))
        g = np.sum(a * wv)
        gx, gy = np.sum(ah * wv), np.sum(a * wv1)
        gxx, gyy, gxy = np.sum(ahh * wv), np.sum(a * wv2), np.sum(ah * wv1)
        f = abs(g) ** 2
        cg = np.conj(g)
        grad = np.array([2 * (cg * gx).real, 2 * (cg * gy).real])
        hess = np.array([[2 * (abs(gx) ** 2 + cg * gxx).real, 2 * (np.conj(gx) * gy + cg * gxy).real],
                         [0.0, 2 * (abs(gy) ** 2 + cg * gyy).real]])
        hess[1, 0] = hess[0, 1]
        return f, grad, hess

    def _f(self, uu: np.ndarray, x: float, y: float) -> float:
        vh = np.exp(-1j * x * self._nh_c) / math.sqrt(self.n_h)
        wv = np.exp(-1j * y * self._nv_c) / math.sqrt(self.n_v)
        return float(abs(np.einsum("h,hv,v->", vh, uu, wv)) ** 2)

    def peak_from_eigenvector(self, u: np.ndarray) -> tuple[float, float, float]:
        """Coarse grid + Newton refinement of ``|a^H u|^2``: returns ``(psi_h, psi_v, peak)``."""
        uu = u.reshape(self.n_h, self.n_v)
        coarse = np.abs(np.einsum("ah,hv->av", self._vg, uu) @ self._wg.T) ** 2
        coarse[self._invisible] = -1.0
        i, j = np.unravel_index(int(np.argmax(coarse)), coarse.shape)
        x, y = float(self.grid[i]), float(self.grid[j])
        f = float(coarse[i, j])
        step_max = 2.0 * np.pi / self.cfg.grid_points
        for _ in range(self.cfg.newton_iterations):
            f0, grad, hess = self._g_and_derivs(uu, x, y)
            det = hess[0, 0] * hess[1, 1] - hess[0, 1] ** 2
            if hess[0, 0] < 0 and det > 0:  # concave: Newton step -H^-1 grad (2x2 inverse)
                step = -np.array([hess[1, 1] * grad[0] - hess[0, 1] * grad[1],
                                  hess[0, 0] * grad[1] - hess[0, 1] * grad[0]]) / det
            else:  # not concave here: a short gradient step
                step = grad * (0.25 * step_max / max(float(np.hypot(*grad)), 1e-30))
            nrm = float(np.hypot(*step))
            if nrm > step_max:
                step *= step_max / nrm
            for _ in range(4):
                f1 = self._f(uu, x + step[0], y + step[1])
                if f1 >= f0:
                    x, y, f = x + float(step[0]), y + float(step[1]), f1
                    break
                step *= 0.5
            else:
                break
            if nrm < 1e-9:
                break
        return x, y, f

    def estimate(self, snapshots: np.ndarray, init_psi: tuple[float, float] | None = None,
                 init_vector: np.ndarray | None = None) -> MusicResult:
        """MUSIC on snapshots ``(N, n_h, n_v)``.

        Power-iteration start: ``init_vector`` (M,) if given, else the steering vector of
        ``init_psi`` (e.g. the beam centre), else the strongest snapshot.
        """
        y = np.asarray(snapshots)
        if y.ndim != 3 or y.shape[1:] != (self.n_h, self.n_v):
            raise ValueError(f"snapshots: expected shape (N, {self.n_h}, {self.n_v}), got {y.shape}")
        y = y.reshape(y.shape[0], -1)
        init = init_vector
        if init is None and init_psi is not None:
            init = (ula_steering(init_psi[0], self.n_h)[:, None] * ula_steering(init_psi[1], self.n_v)[None, :])
            init = init.reshape(-1)
        u, lam = dominant_eigenvector(y, self.cfg.power_iterations, init)
        # Phase reference of the centred steering: u is used with centred indices, |.| is unchanged.
        x, yv, peak = self.peak_from_eigenvector(u)
        m = self.n_h * self.n_v
        trace = float(np.sum(np.abs(y) ** 2) / y.shape[0])
        noise = max((trace - lam) / (m - 1), 0.0)
        # Fold into the principal interval and the visible disk before inverting eq. (6).
        x = (x + np.pi) % (2 * np.pi) - np.pi
        yv = (yv + np.pi) % (2 * np.pi) - np.pi
        r = math.hypot(x, yv) / np.pi
        if r > 1.0:
            x, yv = x / r, yv / r
        theta, phi = frames.angles_from_spatial_frequencies(x, yv)
        return MusicResult(x, yv, float(theta), float(phi), peak, lam, noise)


# ---- Cramer-Rao bound -----------------------------------------------------------------------
def crb_psi(snr_post_lin, n_h: int, n_v: int) -> tuple[np.ndarray, np.ndarray]:
    """CRB [rad^2] of (psi_h, psi_v) at the coherent post-processing SNR (linear). Broadcasts."""
    snr = np.asarray(snr_post_lin, dtype=float)
    return 6.0 / (snr * (n_h**2 - 1)), 6.0 / (snr * (n_v**2 - 1))


def crb_angles(theta_rad, phi_rad, snr_post_lin, n_h: int, n_v: int) -> np.ndarray:
    """CRB covariance [rad^2] of (theta, phi), shape ``(..., 2, 2)``: ``J^-1 CRB_psi J^-T`` with J of eq. (6)."""
    th = np.asarray(theta_rad, dtype=float)
    ph = np.asarray(phi_rad, dtype=float)
    c_h, c_v = crb_psi(snr_post_lin, n_h, n_v)
    # J = d(psi_h, psi_v)/d(theta, phi) = pi [[cos th cos ph, -sin th sin ph], [0, cos ph]]
    j11 = np.pi * np.cos(th) * np.cos(ph)
    j12 = -np.pi * np.sin(th) * np.sin(ph)
    j22 = np.pi * np.cos(ph)
    # J^-1 = [[1/j11, -j12/(j11 j22)], [0, 1/j22]]
    i11, i12, i22 = 1.0 / j11, -j12 / (j11 * j22), 1.0 / j22
    c_tt = i11**2 * c_h + i12**2 * c_v
    c_tp = i12 * i22 * c_v
    c_pp = i22**2 * c_v
    out = np.empty(np.broadcast(th, ph, c_h).shape + (2, 2))
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = c_tt, c_tp, c_tp, c_pp
    return out


def crb_std_deg(theta_rad, phi_rad, snr_post_lin, n_h: int, n_v: int) -> tuple[float, float]:
    """sqrt of the CRB diagonal in degrees: (azimuth, elevation)."""
    c = crb_angles(theta_rad, phi_rad, snr_post_lin, n_h, n_v)
    return float(np.degrees(np.sqrt(c[..., 0, 0]))), float(np.degrees(np.sqrt(c[..., 1, 1])))
