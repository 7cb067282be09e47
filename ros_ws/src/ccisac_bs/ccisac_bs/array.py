"""Uniform planar array (UPA) steering vectors, paper eqs. (2)-(5), kept separable.

The BS UPA lies in the East-Up plane (``ccisac_msgs_py.frames``): ``N_h`` elements along
East, ``N_v`` along Up, half-wavelength spacing. Eqs. (4)-(5)::

    v_N(theta, phi) = N_h^-1/2 [1, e^{j psi_h}, ..., e^{j (N_h - 1) psi_h}],  psi_h = pi sin(theta) cos(phi)
    u_N(phi)        = N_v^-1/2 [1, e^{j psi_v}, ..., e^{j (N_v - 1) psi_v}],  psi_v = pi sin(phi)

and eqs. (2)-(3): ``a = v ⊗ u`` (transmit), ``b = v ⊗ u`` (receive), unit norm. Element
``(n_h, n_v)`` of the flattened vector is ``n_h * N_v + n_v`` (C order), so an array
snapshot is stored as an ``(..., N_h, N_v)`` array and ``b`` as the outer product
``v[:, None] * u[None, :]``.

Separability is used everywhere: an inner product of two Kronecker vectors is the product
of the two ULA inner products (``(v1 ⊗ u1)^H (v2 ⊗ u2) = (v1^H v2)(u1^H u2)``), and the
ULA inner product has the closed form of the Dirichlet kernel, so beam gains cost O(1)
per direction instead of O(N_h N_v). :meth:`UPA.steering_vector` builds the full vector
only for tests and plots.

Hand-written: no library offers steering vectors in this paper's (psi_h, psi_v)
convention; numpy is all that is needed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ccisac_msgs_py import frames


def ula_steering(psi_rad, n: int) -> np.ndarray:
    """Unit-norm ULA steering vector(s) ``n^-1/2 exp(j k psi)``, k = 0..n-1. Shape ``(..., n)``."""
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"n: expected a positive integer element count, got {n!r}")
    psi = np.asarray(psi_rad, dtype=float)[..., None]
    return np.exp(1j * psi * np.arange(n)) / np.sqrt(n)


def ula_inner(psi_a_rad, psi_b_rad, n: int) -> np.ndarray:
    """``v_n(psi_a)^H v_n(psi_b)`` in closed form (Dirichlet kernel), complex. Broadcasts.

    ``= (1/n) sum_k exp(j k x)``, x = psi_b - psi_a; magnitude ``|sin(n x/2) / (n sin(x/2))|``,
    1 at x = 0 (mod 2 pi), first nulls at ``|x| = 2 pi / n``.
    """
    x = np.asarray(psi_b_rad, dtype=float) - np.asarray(psi_a_rad, dtype=float)
    half = 0.5 * x
    s = np.sin(half)
    small = np.abs(s) < 1e-9
    if not small.any():  # the common case: the second branch of the np.where below, computed alone
        return np.exp(1j * (n - 1) * half) * (np.sin(n * half) / (n * s))
    ratio = np.where(small, np.cos(n * half) / np.where(small, np.cos(half), 1.0),
                     np.sin(n * half) / (n * np.where(small, 1.0, s)))
    # np.where(small): the limit of sin(n x/2)/(n sin(x/2)) at x = 2 pi k is cos(n pi k)/cos(pi k).
    return np.exp(1j * (n - 1) * half) * ratio


@dataclass(frozen=True)
class UPA:
    """A half-wavelength UPA of ``n_h x n_v`` elements in the East-Up plane."""

    n_h: int
    n_v: int

    def __post_init__(self) -> None:
        for name in ("n_h", "n_v"):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and v >= 1):
                raise ValueError(f"UPA.{name}: expected a positive integer, got {v!r}")

    @property
    def size(self) -> int:
        """Number of elements N = n_h n_v (the N_t or N_r of kappa = sqrt(N_r N_t))."""
        return self.n_h * self.n_v

    def factors_psi(self, psi_h_rad, psi_v_rad) -> tuple[np.ndarray, np.ndarray]:
        """``(v, u)`` of eqs. (4)-(5) from spatial frequencies [rad]: shapes ``(..., n_h)``, ``(..., n_v)``."""
        return ula_steering(psi_h_rad, self.n_h), ula_steering(psi_v_rad, self.n_v)

    def factors(self, theta_rad, phi_rad) -> tuple[np.ndarray, np.ndarray]:
        """``(v(theta, phi), u(phi))`` of eqs. (4)-(5) from angles [rad] (eq. (6) inside)."""
        return self.factors_psi(*frames.spatial_frequencies(theta_rad, phi_rad))

    def steering_psi(self, psi_h_rad, psi_v_rad) -> np.ndarray:
        """Eqs. (2)-(3) as an ``(..., n_h, n_v)`` array (the Kronecker vector, unflattened)."""
        v, u = self.factors_psi(psi_h_rad, psi_v_rad)
        return v[..., :, None] * u[..., None, :]

    def steering_vector(self, theta_rad, phi_rad) -> np.ndarray:
        """Eqs. (2)-(3) flattened: ``v ⊗ u``, shape ``(..., n_h n_v)``, unit norm (tests, plots)."""
        v, u = self.factors(theta_rad, phi_rad)
        return (v[..., :, None] * u[..., None, :]).reshape(*v.shape[:-1], self.size)

    def inner_psi(self, psi_h_a, psi_v_a, psi_h_b, psi_v_b) -> np.ndarray:
        """``a(psi_a)^H a(psi_b)`` by separability: the product of the two ULA kernels. Broadcasts."""
        return ula_inner(psi_h_a, psi_h_b, self.n_h) * ula_inner(psi_v_a, psi_v_b, self.n_v)
