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

import functools
import math
from dataclasses import dataclass

import numpy as np

from ccisac_msgs_py import frames

from .array import ula_steering
from .physics_config import MusicConfig

#: Rows of (a, a_x, a_xx) and of (w, w_y, w_yy) whose products sum to g, g_x, g_y, g_xx, g_yy, g_xy
#: (the function value and derivatives of the Newton refinement, Music2D._g_and_derivs).
_A_ROWS = np.array([0, 1, 0, 2, 0, 1])
_W_ROWS = np.array([0, 0, 1, 0, 2, 1])
#: Early stop of the power iteration: 1 - |<u_k+1, u_k>| below this (the subspace no longer moves).
POWER_ITERATION_TOL = 1e-10


def _norm(x: np.ndarray) -> float:
    return math.sqrt(float((x.real**2 + x.imag**2).sum()))  # ndarray.sum: np.sum's reduction, no wrapper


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
        converged = 1.0 - abs(complex((np.conj(x) * u).sum())) < POWER_ITERATION_TOL
        u = x
        if converged:
            break
    lam = _norm(np.einsum("cm,m->c", yc, u)) ** 2 / n
    return u, lam


#: Largest matrix (elements) of one BLAS matrix-vector product in :func:`dominant_eigenvector_blas` and
#: :func:`stacked_vecmat`: below OpenBLAS's threading threshold for gemv (1024 x GEMM_MULTITHREAD_THRESHOLD = 4096
#: elements), so a product never waits on a second thread whatever the process's BLAS threads (a threaded gemv
#: of a (128, 64) matrix on a loaded machine stalled for milliseconds).
BLAS_CHUNK_ELEMENTS = 2048


@functools.lru_cache(maxsize=64)
def _row_chunks(n_rows: int, n_cols: int) -> int:
    """Rows per stacked block: the largest divisor of ``n_rows`` whose block has <= BLAS_CHUNK_ELEMENTS."""
    best = 1
    for r in range(1, n_rows + 1):
        if n_rows % r == 0 and r * n_cols <= BLAS_CHUNK_ELEMENTS:
            best = r
    return best


def stacked_vecmat(w: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``w @ y`` for ``w`` (N,) and ``y`` (N, M) as BLAS products of row blocks (:data:`BLAS_CHUNK_ELEMENTS`),
    summed block by block: the same sum as ``w @ y`` to float precision."""
    n, m = y.shape
    r = _row_chunks(n, m)
    if r == n:
        return w @ y
    return (w.reshape(n // r, 1, r) @ y.reshape(n // r, r, m)).sum(axis=0)[0]


def dominant_eigenvector_blas(y: np.ndarray, iterations: int, init: np.ndarray) -> tuple[np.ndarray, float]:
    """:func:`dominant_eigenvector` with the two products of each step as BLAS matrix-vector products
    (``Y^* x``, then ``Y^T (.)`` by :func:`stacked_vecmat`, in row blocks below OpenBLAS's threading threshold):
    the same iteration with the sums in another order, so equal to float precision. ``init`` (M,) required."""
    n, m = y.shape
    r = _row_chunks(n, m)
    yc = y.conj().reshape(n // r, r, m)
    u = np.asarray(init, dtype=complex)
    u = u / _norm(u)
    for _ in range(iterations):
        x = stacked_vecmat((yc @ u).reshape(-1), y)
        x = x / _norm(x)
        converged = 1.0 - abs(complex((np.conj(x) * u).sum())) < POWER_ITERATION_TOL
        u = x
        if converged:
            break
    lam = _norm((yc @ u).reshape(-1)) ** 2 / n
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
        # Constant factors of the Newton refinement, computed once (the same values as inline).
        self._sqrt_nh, self._sqrt_nv = math.sqrt(self.n_h), math.sqrt(self.n_v)
        self._d1_h, self._d2_h = -1j * self._nh_c, -(self._nh_c**2)
        self._d1_v, self._d2_v = -1j * self._nv_c, -(self._nv_c**2)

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
        """``|g|^2`` at ``(x, y)``, its gradient ``(f_x, f_y)`` and Hessian ``(f_xx, f_xy, f_yy)`` (float64 scalars)."""
        v3 = np.empty((3, self.n_h), complex)
        w3 = np.empty((3, self.n_v), complex)
        np.divide(np.exp(-1j * x * self._nh_c), self._sqrt_nh, out=v3[0])
        np.divide(np.exp(-1j * y * self._nv_c), self._sqrt_nv, out=w3[0])
        np.multiply(v3[0], self._d1_h, out=v3[1])
        np.multiply(v3[0], self._d2_h, out=v3[2])
        np.multiply(w3[0], self._d1_v, out=w3[1])
        np.multiply(w3[0], self._d2_v, out=w3[2])
        # a, a_x, a_xx (3, n_v) in one product, then the six sums g, g_x, g_y, g_xx, g_yy, g_xy in one
        # reduction: per element the same products and the same summation order as one sum at a time.
        a3 = np.einsum("kh,hv->kv", v3, uu)
        g, gx, gy, gxx, gyy, gxy = (a3[_A_ROWS] * w3[_W_ROWS]).sum(axis=1)
        f = abs(g) ** 2
        cg = np.conj(g)
        h01 = 2 * (np.conj(gx) * gy + cg * gxy).real
        return (f, (2 * (cg * gx).real, 2 * (cg * gy).real),
                (2 * (abs(gx) ** 2 + cg * gxx).real, h01, 2 * (abs(gy) ** 2 + cg * gyy).real))

    def _f(self, uu: np.ndarray, x: float, y: float) -> float:
        vh = np.exp(-1j * x * self._nh_c) / self._sqrt_nh
        wv = np.exp(-1j * y * self._nv_c) / self._sqrt_nv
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
            # Scalars throughout (float64, one IEEE operation each: the values of the former 2-vector code).
            f0, (g0, g1), (h00, h01, h11) = self._g_and_derivs(uu, x, y)
            det = h00 * h11 - h01**2
            if h00 < 0 and det > 0:  # concave: Newton step -H^-1 grad (2x2 inverse)
                s0, s1 = -(h11 * g0 - h01 * g1) / det, -(h00 * g1 - h01 * g0) / det
            else:  # not concave here: a short gradient step
                c = 0.25 * step_max / max(float(np.hypot(g0, g1)), 1e-30)
                s0, s1 = g0 * c, g1 * c
            nrm = float(np.hypot(s0, s1))
            if nrm > step_max:
                c = step_max / nrm
                s0, s1 = s0 * c, s1 * c
            for _ in range(4):
                f1 = self._f(uu, x + s0, y + s1)
                if f1 >= f0:
                    x, y, f = x + float(s0), y + float(s1), f1
                    break
                s0, s1 = s0 * 0.5, s1 * 0.5
            else:
                break
            if nrm < 1e-9:
                break
        return x, y, f

    def estimate(self, snapshots: np.ndarray, init_psi: tuple[float, float] | None = None,
                 init_vector: np.ndarray | None = None, reference: bool = True) -> MusicResult:
        """MUSIC on snapshots ``(N, n_h, n_v)``.

        Power-iteration start: ``init_vector`` (M,) if given, else the steering vector of
        ``init_psi`` (e.g. the beam centre), else the strongest snapshot. ``reference``: the einsum power
        iteration (:func:`dominant_eigenvector`); False: :func:`dominant_eigenvector_blas` (the dwell's
        batched path; equal to float precision).
        """
        y = np.asarray(snapshots)
        if y.ndim != 3 or y.shape[1:] != (self.n_h, self.n_v):
            raise ValueError(f"snapshots: expected shape (N, {self.n_h}, {self.n_v}), got {y.shape}")
        y = y.reshape(y.shape[0], -1)
        init = init_vector
        if init is None and init_psi is not None:
            init = (ula_steering(init_psi[0], self.n_h)[:, None] * ula_steering(init_psi[1], self.n_v)[None, :])
            init = init.reshape(-1)
        if reference or init is None:
            u, lam = dominant_eigenvector(y, self.cfg.power_iterations, init)
        else:
            u, lam = dominant_eigenvector_blas(y, self.cfg.power_iterations, init)
        # Phase reference of the centred steering: u is used with centred indices, |.| is unchanged.
        x, yv, peak = self.peak_from_eigenvector(u)
        m = self.n_h * self.n_v
        trace = float((np.abs(y) ** 2).sum() / y.shape[0])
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


def disagreement_sigma(psi_a: tuple[float, float], psi_b: tuple[float, float], snr_post_lin: float,
                       n_h: int, n_v: int) -> float:
    """Distance of two direction estimates in CRB standard deviations at ``snr_post_lin``.

    ``sqrt((d_h / sigma_h)^2 + (d_v / sigma_v)^2)`` with ``d`` the differences of the spatial frequencies
    as reported (each folded into [-pi, pi) and the visible disk, like the ESI angles; not wrapped again:
    an estimate folded across +-pi and one that is not are as far apart as their angles) and
    ``sigma = sqrt(CRB(psi))`` (:func:`crb_psi`). The ESI quality measure (docs/physics.md section 6,
    "ESI quality"): MUSIC against the Doppler-focused ML direction of the same dwell, at the SNR the
    dwell itself measured.
    """
    c_h, c_v = crb_psi(max(float(snr_post_lin), 1e-300), n_h, n_v)
    d_h, d_v = psi_a[0] - psi_b[0], psi_a[1] - psi_b[1]
    return math.sqrt(d_h * d_h / float(c_h) + d_v * d_v / float(c_v))


def crb_std_deg(theta_rad, phi_rad, snr_post_lin, n_h: int, n_v: int) -> tuple[float, float]:
    """sqrt of the CRB diagonal in degrees: (azimuth, elevation)."""
    c = crb_angles(theta_rad, phi_rad, snr_post_lin, n_h, n_v)
    return float(np.degrees(np.sqrt(c[..., 0, 0]))), float(np.degrees(np.sqrt(c[..., 1, 1])))
