"""FMCW echo synthesis of paper eq. (1), and its link budget.

Eq. (1), one point target seen by the receive UPA::

    y(t) = kappa sqrt(p) beta e^{j 2 pi mu t} b(theta, phi) a^H(theta, phi) f s(t - tau) + z_r(t)

with ``kappa = sqrt(N_r N_t)``, ``beta = epsilon (2 d)^-2``, ``tau = 2 d / c``,
``mu = 2 v_closing f_c / c`` and ``z_r ~ CN(0, sigma^2 I)``. ``s(t)`` is a train of
``N_c`` linear chirps ``exp(j pi S t'^2)`` (slope S, period T_c); the receiver mixes with
``s*(t)`` (IF signal ``r = y s*``, paper Sec. III-B) and samples ``N_s`` complex IF
samples per chirp at ``f_s``. The IF tone of one element, chirp c, sample n is::

    r[c, n, h, v] = alpha e^{j phi0} e^{j 2 pi mu c T_c} e^{-j 2 pi nu_r n / N_s} e^{j (h psi_h + v psi_v)}

with per-element amplitude ``alpha = kappa sqrt(p) beta (a^H f) / sqrt(N_r) = sqrt(N_t p) beta a^H f``,
fractional range bin ``nu_r = (S tau - mu) N_s / f_s = d / dr - mu N_s / f_s`` and a uniform
random target phase ``phi0`` (the complex RCS). Sign: ``v_closing = -v_radial`` (the
contract's radial velocity is positive receding; a receding target lowers the frequency).

Two synthesis paths produce the same processed data (tests/bs/test_bs_echo.py,
``test_fast_path_is_statistically_indistinguishable_from_the_full_time_domain_path``):

* :func:`synthesize_if` - the full time-domain IF cube ``(N_c, N_s, N_h, N_v)``; the
  radar module processes it (range FFT, receive combining, Doppler FFT). Reference.
* :func:`synthesize_fast` - only what detection and MUSIC consume: the combined-channel
  range-Doppler map on a patch of range bins around the target (all Doppler bins), drawn
  with the exact joint distribution of the windowed FFTs (a periodic Hann window is the
  3-tap kernel [-1/4, 1/2, -1/4] in the DFT domain), the per-element range-bin snapshots
  conditioned on the combined channel, and false alarms of the cells outside the patch as
  a Binomial count (``radar.cfar_pfa`` per cell). ~0.3 ms instead of ~100 ms.
* :func:`synthesize_noise_only` - a **named simplification** of the fast path for a dwell whose echo is
  negligible (:func:`is_noise_only`: the expected SNR of its strongest range-Doppler cell, :func:`peak_cell_snr`,
  below :data:`NOISE_ONLY_CELL_SNR_DB`): the patch is pure noise, so what CFAR does with the dwell is its
  false-alarm process, drawn as the fast path draws the cells outside its patch (a Binomial count over the whole
  gate) without the 7424 noise draws and the Doppler FFT. ``radar.EchoSimulator`` takes it on the fast path
  (``noise_shortcut``); a different random stream, the same statistics (tests/bs/test_noise_only_dwell.py).

Simplifications (docs/physics.md, each tested): constant delay over a dwell (no range
migration: |v| T_c N_c < 0.2 range bins), non-fluctuating target (Swerling 0), the
equal-EIRP codebook (every beam's peak gain ``|a^H f| = 1`` with ``kappa`` fixed by the
8x8 N_t of the paper's table), and the link calibration ``p = 10^(link_gain_db / 10)``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from ccisac_msgs_py import frames

from .array import ula_inner, ula_steering
from .codebook import Beam, array_side
from .physics_config import EchoConfig, RadarConfig

#: Speed of light [m/s] (the authors' 1.171875 m range bins imply c = 3e8; we keep the exact value).
SPEED_OF_LIGHT_MPS = 299_792_458.0
#: Coherent gain (sum w)^2 / sum w^2 of a periodic Hann window of N points, divided by N.
HANN_PROCESSING_GAIN_PER_SAMPLE = 2.0 / 3.0
#: Noise variance factor sum w^2 / N of a periodic Hann window.
HANN_NOISE_FACTOR = 3.0 / 8.0
#: The DFT-domain form of the periodic Hann window: X_w[k] = 0.5 X[k] - 0.25 X[k-1] - 0.25 X[k+1].
HANN_KERNEL = np.array([-0.25, 0.5, -0.25])


def periodic_hann(n: int) -> np.ndarray:
    """Periodic (DFT-even) Hann window ``0.5 - 0.5 cos(2 pi k / n)``, shape ``(n,)``."""
    return 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(n) / n)


@dataclass(frozen=True)
class FmcwParams:
    """Derived FMCW quantities of an :class:`EchoConfig` (SI units)."""

    cfg: EchoConfig

    @property
    def wavelength_m(self) -> float:
        return SPEED_OF_LIGHT_MPS / self.cfg.carrier_hz

    @property
    def slope_hz_per_s(self) -> float:
        """Chirp slope S: the bandwidth B is swept during the ADC window N_s / f_s."""
        return self.cfg.bandwidth_hz * self.cfg.sample_rate_hz / self.cfg.samples_per_chirp

    @property
    def range_bin_m(self) -> float:
        """c / (2 B) [m]."""
        return SPEED_OF_LIGHT_MPS / (2.0 * self.cfg.bandwidth_hz)

    @property
    def max_range_m(self) -> float:
        """Unambiguous range of complex IF sampling: N_s c / (2 B) [m]."""
        return self.cfg.samples_per_chirp * self.range_bin_m

    @property
    def velocity_bin_mps(self) -> float:
        """lambda / (2 N_c T_c) [m/s]."""
        return self.wavelength_m / (2.0 * self.cfg.chirps_per_dwell * self.cfg.chirp_period_s)

    @property
    def max_speed_mps(self) -> float:
        """Unambiguous radial speed +-lambda / (4 T_c) [m/s]."""
        return self.wavelength_m / (4.0 * self.cfg.chirp_period_s)

    @property
    def dwell_s(self) -> float:
        """Coherent processing interval N_c T_c [s]."""
        return self.cfg.chirps_per_dwell * self.cfg.chirp_period_s

    def doppler_hz(self, radial_velocity_mps):
        """mu = 2 v_closing f_c / c = -2 v_radial / lambda [Hz] (v_radial positive receding)."""
        return -2.0 * np.asarray(radial_velocity_mps, dtype=float) / self.wavelength_m

    def radial_velocity_mps(self, doppler_hz):
        """Inverse of :meth:`doppler_hz`."""
        return -np.asarray(doppler_hz, dtype=float) * self.wavelength_m / 2.0

    def range_bin(self, range_m, doppler_hz=0.0):
        """Fractional range bin nu_r = d / dr - mu N_s / f_s of the IF tone (range-Doppler coupling)."""
        return (np.asarray(range_m, dtype=float) / self.range_bin_m
                - np.asarray(doppler_hz, dtype=float) * self.cfg.samples_per_chirp / self.cfg.sample_rate_hz)

    def range_from_bin(self, bin_index, doppler_hz=0.0):
        """Inverse of :meth:`range_bin`: d [m] from a (fractional) range bin and the Doppler estimate."""
        return (np.asarray(bin_index, dtype=float)
                + np.asarray(doppler_hz, dtype=float) * self.cfg.samples_per_chirp / self.cfg.sample_rate_hz
                ) * self.range_bin_m

    def doppler_bin(self, doppler_hz):
        """Fractional Doppler bin mu N_c T_c, signed (after fftshift the map column is this + N_c / 2)."""
        return np.asarray(doppler_hz, dtype=float) * self.cfg.chirps_per_dwell * self.cfg.chirp_period_s

    def doppler_from_bin(self, bin_index):
        return np.asarray(bin_index, dtype=float) / (self.cfg.chirps_per_dwell * self.cfg.chirp_period_s)


@dataclass(frozen=True)
class EchoTarget:
    """A point target as eq. (1) sees it: spatial frequencies [rad], range [m], radial velocity [m/s]."""

    psi_h_rad: float
    psi_v_rad: float
    range_m: float
    radial_velocity_mps: float

    def __post_init__(self) -> None:
        for name in ("psi_h_rad", "psi_v_rad", "range_m", "radial_velocity_mps"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"EchoTarget.{name}: expected a finite number, got {getattr(self, name)!r}")
        if self.range_m <= 0:
            raise ValueError(f"EchoTarget.range_m: expected > 0 m, got {self.range_m}")

    @classmethod
    def from_enu(cls, position_enu_m, velocity_enu_mps) -> EchoTarget:
        """From a position [m] and velocity [m/s] in ``bs_enu`` (shape (3,) each)."""
        theta, phi, d = frames.enu_to_bs_polar(position_enu_m)
        psi_h, psi_v = frames.spatial_frequencies(theta, phi)
        v = frames.radial_velocity(position_enu_m, velocity_enu_mps)
        return cls(float(psi_h), float(psi_v), float(d), float(v))

    @classmethod
    def many_from_enu(cls, positions_enu_m, velocity_enu_mps) -> list[EchoTarget]:
        """:meth:`from_enu` of each row of ``positions_enu_m`` (B, 3) [m] with one velocity (3,) [m/s], computed
        as arrays (elementwise: the values of ``B`` :meth:`from_enu` calls)."""
        p = np.asarray(positions_enu_m, dtype=float)
        theta, phi, d = frames.enu_to_bs_polar(p)
        psi_h, psi_v = frames.spatial_frequencies(theta, phi)
        v = frames.radial_velocity(p, np.broadcast_to(np.asarray(velocity_enu_mps, dtype=float), p.shape))
        return [cls(float(a), float(b), float(c), float(e)) for a, b, c, e in zip(psi_h, psi_v, d, v)]

    @classmethod
    def from_truth(cls, truth) -> EchoTarget:
        """From a ``ccisac_msgs_py.types.UAVTruth``."""
        return cls.from_enu(truth.position_enu_m, truth.velocity_enu_mps)

    @classmethod
    def from_angles(cls, theta_rad, phi_rad, range_m, radial_velocity_mps=0.0) -> EchoTarget:
        psi_h, psi_v = frames.spatial_frequencies(theta_rad, phi_rad)
        return cls(float(psi_h), float(psi_v), float(range_m), float(radial_velocity_mps))


# ---- link budget ---------------------------------------------------------------------------
def reflection_coefficient(range_m, rcs_coefficient: float) -> np.ndarray:
    """beta = epsilon (2 d)^-2 of eq. (1) (amplitude; power falls as d^-4)."""
    d = np.asarray(range_m, dtype=float)
    return rcs_coefficient / (2.0 * d) ** 2


def transmit_power(cfg: EchoConfig) -> float:
    """p of eq. (1): the link calibration 10^(link_gain_db / 10) (the paper's p = 1 is 0 dB; docs)."""
    return 10.0 ** (cfg.link_gain_db / 10.0)


def noise_variance(cfg: EchoConfig) -> float:
    """sigma^2 per element and IF sample, from the transmit-SNR label p_ref / sigma^2 with p_ref = 1."""
    return 10.0 ** (-cfg.snr_db / 10.0)


def element_amplitude(cfg: EchoConfig, range_m, tx_gain) -> np.ndarray:
    """Complex per-element IF amplitude alpha = sqrt(N_t p) beta (a^H f) (see module docstring)."""
    n_t = cfg.tx_elements_h * cfg.tx_elements_v
    return math.sqrt(n_t * transmit_power(cfg)) * reflection_coefficient(range_m, cfg.rcs_coefficient) * tx_gain


@functools.lru_cache(maxsize=4096)
def rx_combiner(beam: Beam, cfg: EchoConfig) -> tuple[np.ndarray, np.ndarray]:
    """Receive combiner of the detection channel: factors ``(w_h, w_v)`` on the full receive UPA.

    Steered to the illuminated beam's centre, on a sub-array no larger than the transmit
    (sub-)array of that beam (so a wide beam is not received through a narrower one);
    zeros elsewhere. ``w = w_h ⊗ w_v`` has unit norm. Shapes ``(N_rh,)``, ``(N_rv,)``. Cached
    per (beam, config): the arrays are read-only.
    """
    ch, cv = beam.center_psi
    side = array_side(beam.level)
    n_h, n_v = min(cfg.rx_elements_h, side), min(cfg.rx_elements_v, side)
    w_h = np.zeros(cfg.rx_elements_h, complex)
    w_v = np.zeros(cfg.rx_elements_v, complex)
    w_h[:n_h] = ula_steering(ch, n_h)
    w_v[:n_v] = ula_steering(cv, n_v)
    w_h.flags.writeable = False
    w_v.flags.writeable = False
    return w_h, w_v


def rx_combiner_gain(beam: Beam, cfg: EchoConfig, psi_h_rad, psi_v_rad):
    """``w^H (sqrt(N_r) b(psi))`` / sqrt(N_r): the combiner's complex gain, magnitude <= sqrt(n_sub / N_r)."""
    ch, cv = beam.center_psi
    side = array_side(beam.level)
    n_h, n_v = min(cfg.rx_elements_h, side), min(cfg.rx_elements_v, side)
    n_r = cfg.rx_elements_h * cfg.rx_elements_v
    return math.sqrt(n_h * n_v / n_r) * ula_inner(ch, psi_h_rad, n_h) * ula_inner(cv, psi_v_rad, n_v)


@functools.lru_cache(maxsize=4096)
def _rx_combiner_flat(beam: Beam, cfg: EchoConfig) -> np.ndarray:
    w_h, w_v = rx_combiner(beam, cfg)
    w = (w_h[:, None] * w_v[None, :]).reshape(-1)
    w.flags.writeable = False
    return w


@dataclass(frozen=True)
class LinkBudget:
    """SNRs [dB] of one dwell on a target; see docs/physics.md for the derivation."""

    per_sample_snr_db: float  # per element and IF sample: N_t p beta^2 |a^H f|^2 / sigma^2
    rx_gain_db: float  # coherent receive combining N_r |w^H b|^2
    processing_gain_db: float  # 2-D windowed FFT (2/3 N_s)(2/3 N_c)
    post_snr_db: float  # range-Doppler cell SNR at the exact bin (no scalloping)


def link_budget(cfg: EchoConfig, range_m: float, tx_gain_sq: float = 1.0, rx_gain_sq: float = 1.0) -> LinkBudget:
    """Link budget of eq. (1) for a target at ``range_m`` [m].

    ``tx_gain_sq = |a^H f|^2`` (1 on the beam axis, (2/pi)^2 at a cell edge),
    ``rx_gain_sq = |w^H b|^2`` of the detection combiner relative to N_r.
    """
    beta = float(reflection_coefficient(range_m, cfg.rcs_coefficient))
    n_t = cfg.tx_elements_h * cfg.tx_elements_v
    n_r = cfg.rx_elements_h * cfg.rx_elements_v
    per_sample = n_t * transmit_power(cfg) * beta**2 * tx_gain_sq / noise_variance(cfg)
    rx = n_r * rx_gain_sq
    proc = (HANN_PROCESSING_GAIN_PER_SAMPLE * cfg.samples_per_chirp) * (
        HANN_PROCESSING_GAIN_PER_SAMPLE * cfg.chirps_per_dwell)
    db = lambda x: 10.0 * math.log10(max(x, 1e-300))  # noqa: E731
    return LinkBudget(db(per_sample), db(rx), db(proc), db(per_sample * rx * proc))


# ---- full time-domain path -----------------------------------------------------------------
def synthesize_if(target: EchoTarget, beam: Beam, cfg: EchoConfig, rng: np.random.Generator,
                  dtype=np.complex128) -> np.ndarray:
    """Eq. (1) after IF mixing: the IF cube ``r[c, n, h, v]``, shape ``(N_c, N_s, N_rh, N_rv)``.

    ``beam`` is the illuminated transmit beam f; noise CN(0, sigma^2) per element and sample.
    """
    fm = FmcwParams(cfg)
    n_c, n_s = cfg.chirps_per_dwell, cfg.samples_per_chirp
    mu = float(fm.doppler_hz(target.radial_velocity_mps))
    nu_r = float(fm.range_bin(target.range_m, mu))
    alpha = complex(element_amplitude(cfg, target.range_m, beam.gain(target.psi_h_rad, target.psi_v_rad)))
    alpha *= np.exp(1j * rng.uniform(0.0, 2.0 * np.pi))
    slow = np.exp(2j * np.pi * mu * cfg.chirp_period_s * np.arange(n_c))
    fast = np.exp(-2j * np.pi * nu_r * np.arange(n_s) / n_s)
    sp_h = np.exp(1j * target.psi_h_rad * np.arange(cfg.rx_elements_h))
    sp_v = np.exp(1j * target.psi_v_rad * np.arange(cfg.rx_elements_v))
    cube = (alpha * slow[:, None, None, None] * fast[None, :, None, None]
            * sp_h[None, None, :, None] * sp_v[None, None, None, :]).astype(dtype)
    shape = cube.shape
    sigma = math.sqrt(noise_variance(cfg) / 2.0)
    cube += (sigma * (rng.standard_normal(shape) + 1j * rng.standard_normal(shape))).astype(dtype)
    return cube


# ---- fast path: only what detection and MUSIC consume --------------------------------------
@dataclass
class RangeDopplerData:
    """The combined-channel range-Doppler map and what MUSIC needs, from either path.

    ``cells``: complex map ``(n_rows, N_c)``, rows = absolute range bins ``k0 .. k0 + n_rows - 1``
    (mod N_s), columns = Doppler bins after fftshift (column N_c/2 = zero Doppler).
    ``eval_rows``: rows whose CFAR windows lie inside the map (all rows for the full map);
    ``outside_false_alarms``: ``(k, l, power)`` false alarms drawn for the cells outside the
    patch (fast path only); ``noise_cell_power``: expected noise power of a map cell.
    ``snapshots(k)``: per-element range-bin outputs at absolute bin k, ``(N_c, N_rh, N_rv)``.
    ``noise_only``: a dwell drawn as its false-alarm process (:func:`synthesize_noise_only`): no map rows,
    every in-gate exceedance in ``outside_false_alarms``.
    """

    cells: np.ndarray
    k0: int
    eval_rows: slice
    full_map: bool
    noise_cell_power: float
    snapshot_fn: object
    outside_false_alarms: list
    noise_only: bool = False

    def snapshots(self, k: int) -> np.ndarray:
        return self.snapshot_fn(int(k))

    @functools.cached_property
    def power(self) -> np.ndarray:
        """``|cells|^2`` (n_rows, N_c), computed once (CFAR and the detection-SNR floor both read it)."""
        return self.cells.real**2 + self.cells.imag**2


def _dirichlet_sum(x: np.ndarray, n: int) -> np.ndarray:
    """sum_{m=0}^{n-1} exp(j 2 pi x m / n) for real x (array), closed form."""
    return n * ula_inner(0.0, 2.0 * np.pi * x / n, n)


def _hann_dft_of_tone(k: np.ndarray, nu: float, n: int, sign: float) -> np.ndarray:
    """Periodic-Hann-windowed DFT of a unit tone at fractional bin nu, read at bins k (closed form).

    ``sum_m w[m] exp(j sign 2 pi (k - nu) m / n)`` with ``w = 1/2 - 1/4 e^{+j..} - 1/4 e^{-j..}``. ``k`` and
    ``nu`` broadcast (e.g. (B, rows) bins and (B, 1) tones); the three Dirichlet sums in one call (elementwise
    ufuncs: the values of three calls).
    """
    x = sign * (k - nu)
    d = _dirichlet_sum(np.stack([x, x + sign, x - sign]), n)
    return 0.5 * d[0] - 0.25 * d[1] - 0.25 * d[2]


def _cn(rng: np.random.Generator, shape, var: float) -> np.ndarray:
    """CN(0, var) samples; drawn in float32 (noise needs no more precision), returned complex128."""
    g = rng.standard_normal((*shape, 2), dtype=np.float32)
    out = np.empty(shape, np.complex128)
    out.view(np.float64).reshape(g.shape)[...] = g  # the float32 pairs as (re, im), widened in place
    out *= math.sqrt(var / 2.0)
    return out


def cfar_half_extent(rcfg: RadarConfig) -> tuple[int, int]:
    """Half-extent (range, Doppler) in cells of the CFAR window: guard + training."""
    return rcfg.cfar_guard_range + rcfg.cfar_train_range, rcfg.cfar_guard_doppler + rcfg.cfar_train_doppler


#: Range bins either side of the target's bin that the fast path evaluates with CFAR
#: (the Hann main lobe is +-2 bins; the Doppler coupling moves the tone by < 1 bin).
FAST_SEARCH_HALF_BINS = 3


def gate_bins(fm: FmcwParams, rcfg: RadarConfig) -> tuple[int, int]:
    """Range bins [k_lo, k_hi] (inclusive) of the CFAR search gate."""
    k_lo = max(0, math.ceil(rcfg.min_range_m / fm.range_bin_m))
    k_hi = min(fm.cfg.samples_per_chirp - 1, math.floor(rcfg.max_range_m / fm.range_bin_m))
    return k_lo, k_hi


def gate_false_alarms(rng: np.random.Generator, fm: FmcwParams, rcfg: RadarConfig, noise_cell: float,
                      evaluated: tuple[int, int] | None = None) -> list[tuple[int, int, float]]:
    """False alarms of the range gate's cells that no map evaluates: those outside the bins ``evaluated``
    ``(lo, hi)`` (inclusive; None: the whole gate). A Binomial(cells, Pfa) count, then per exceedance its range
    bin (uniform over the unevaluated bins), power = threshold + Exp(noise) (``noise_cell`` ln(1 / Pfa) + ...:
    memoryless exponential; exact for a known noise level, an approximation for CA-CFAR) and Doppler bin, in that
    order of draws. ``(range bin, Doppler bin, power)`` per false alarm."""
    n_c = fm.cfg.chirps_per_dwell
    k_lo, k_hi = gate_bins(fm, rcfg)
    ev_lo, ev_hi = evaluated if evaluated is not None else (k_hi + 1, k_hi)  # an empty interval
    inside = max(0, min(k_hi, ev_hi) - max(k_lo, ev_lo) + 1)
    outside_rows = max(0, k_hi - k_lo + 1 - inside)
    n_fa = int(rng.binomial(outside_rows * n_c, rcfg.cfar_pfa)) if outside_rows else 0
    fas = []
    for _ in range(n_fa):
        while True:
            k = int(rng.integers(k_lo, k_hi + 1))
            if not ev_lo <= k <= ev_hi:
                break
        power = noise_cell * (math.log(1.0 / rcfg.cfar_pfa) + rng.exponential())
        fas.append((k, int(rng.integers(0, n_c)), power))
    return fas


def _condition_snapshots(g: np.ndarray, target: EchoTarget, beam: Beam, cfg: EchoConfig, combined_noise: np.ndarray,
                         echo: complex, slow: np.ndarray) -> None:
    """The snapshots of a dwell's detected range bin, in place: white per-element noise ``g`` (N_c, M) conditioned
    on the combined channel's noise ``combined_noise`` (N_c,) of that bin, ``n = w z + (I - w w^H) g`` (exact),
    plus the echo ``echo`` (alpha times the range response at the bin) x slow time ``slow`` (N_c,) x steering."""
    w_flat = _rx_combiner_flat(beam, cfg)
    sp = (np.exp(1j * target.psi_h_rad * np.arange(cfg.rx_elements_h))[:, None]
          * np.exp(1j * target.psi_v_rad * np.arange(cfg.rx_elements_v))[None, :]).reshape(-1)
    # In place: the same sums as g = g + ..., without two (N_c, M) temporaries.
    proj = np.einsum("cm,m->c", g, w_flat.conj())  # no BLAS: see music.dominant_eigenvector
    g += (combined_noise - proj)[:, None] * w_flat[None, :]
    g += echo * slow[:, None] * sp[None, :]


def synthesize_fast(target: EchoTarget, beam: Beam, cfg: EchoConfig, rcfg: RadarConfig,
                    rng: np.random.Generator) -> RangeDopplerData:
    """The processed data of :func:`synthesize_if` + range/Doppler FFT, drawn directly (module docstring)."""
    fm = FmcwParams(cfg)
    n_c, n_s = cfg.chirps_per_dwell, cfg.samples_per_chirp
    mu = float(fm.doppler_hz(target.radial_velocity_mps))
    nu_r = float(fm.range_bin(target.range_m, mu))
    # Range transform: sum_n w[n] r[n] e^{+j 2 pi k n / N_s}; the tone e^{-j 2 pi nu n / N_s} peaks at k = nu.
    half_r, _ = cfar_half_extent(rcfg)
    margin = FAST_SEARCH_HALF_BINS + half_r
    k_center = int(round(nu_r))
    k0 = k_center - margin
    n_rows = 2 * margin + 1
    tone = _hann_dft_of_tone(np.arange(k0, k0 + n_rows).astype(float), nu_r, n_s, 1.0)  # (n_rows,)

    sigma2 = noise_variance(cfg)
    var_bin = sigma2 * HANN_NOISE_FACTOR * n_s  # per element, per range bin, per chirp
    alpha = complex(element_amplitude(cfg, target.range_m, beam.gain(target.psi_h_rad, target.psi_v_rad)))
    alpha *= np.exp(1j * rng.uniform(0.0, 2.0 * np.pi))
    slow = np.exp(2j * np.pi * mu * cfg.chirp_period_s * np.arange(n_c))  # (N_c,)
    n_r = cfg.rx_elements_h * cfg.rx_elements_v
    comb = complex(rx_combiner_gain(beam, cfg, target.psi_h_rad, target.psi_v_rad)) * math.sqrt(n_r)

    # Combined-channel noise in the range-bin domain: white DFT-domain noise through the Hann kernel.
    white = _cn(rng, (n_c, n_rows + 2), sigma2 * n_s)
    noise_rows = 0.5 * white[:, 1:-1] - 0.25 * white[:, :-2] - 0.25 * white[:, 2:]  # (N_c, n_rows)
    z = alpha * comb * slow[:, None] * tone[None, :] + noise_rows
    spec = np.fft.fft(_periodic_hann_ro(n_c)[:, None] * z, axis=0)
    h = n_c // 2  # fftshift along the Doppler axis (the same rows, by slicing)
    cells = np.concatenate([spec[n_c - h:], spec[:n_c - h]]).T  # (n_rows, N_c)
    noise_cell = var_bin * HANN_NOISE_FACTOR * n_c

    # False alarms of the in-gate cells outside the evaluated rows
    fas = gate_false_alarms(rng, fm, rcfg, noise_cell, (k0 + half_r, k0 + n_rows - 1 - half_r))

    def snapshot_fn(k: int) -> np.ndarray:
        g = _cn(rng, (n_c, n_r), var_bin)
        row = k - k0
        if 0 <= row < n_rows:
            _condition_snapshots(g, target, beam, cfg, noise_rows[:, row], alpha * tone[row], slow)
        return g.reshape(n_c, cfg.rx_elements_h, cfg.rx_elements_v)

    return RangeDopplerData(cells=cells, k0=k0, eval_rows=slice(half_r, n_rows - half_r), full_map=False,
                            noise_cell_power=noise_cell, snapshot_fn=snapshot_fn, outside_false_alarms=fas)


# ---- noise-only dwells: the false-alarm process drawn directly ---------------------------------
#: Expected post-processing SNR [dB] of the echo's strongest range-Doppler cell (:func:`peak_cell_snr`, an upper
#: bound) below which the fast path draws a dwell as noise only (:func:`synthesize_noise_only`). Source: the
#: exceedance probability of a non-fluctuating echo cell at SNR s over the threshold T = ln(1 / Pfa) of
#: exponential noise (Marcum Q_1(sqrt(2 s), sqrt(2 T))): at -10 dB and Pfa = 1e-7 it is 3.3e-7 (1e-3: 1.8e-3),
#: i.e. at most ~2.3 Pfa more per cell; the Hann main lobe puts the echo into <= 3 x 3 cells, so the echo adds
#: at most ~20 Pfa to the dwell's expected false-alarm count, against Pfa times the range gate's cells (930 x 128
#: by default: a relative change of ~2e-4 of the dwell's detection probability). Below it the patch is
#: indistinguishable from noise (docs/physics.md section 5, "Noise-only dwells"; tests/bs/test_noise_only_dwell.py).
NOISE_ONLY_CELL_SNR_DB = -10.0


def _ula_gain_sq(x: float, n: int) -> float:
    """``|ula_inner(0, x, n)|^2 = (sin(n x / 2) / (n sin(x / 2)))^2`` for a scalar x [rad] (1 at x = 0 mod 2 pi)."""
    s = math.sin(0.5 * x)
    if abs(s) < 1e-9:
        return 1.0
    r = math.sin(0.5 * n * x) / (n * s)
    return r * r


@functools.lru_cache(maxsize=64)
def _peak_cell_snr_constant(cfg: EchoConfig) -> float:
    """``N_t p eps^2 / sigma^2 (2/3 N_s) (2/3 N_c)``: :func:`peak_cell_snr` times ``(2 d)^4`` over the two gains."""
    n_t = cfg.tx_elements_h * cfg.tx_elements_v
    proc = (HANN_PROCESSING_GAIN_PER_SAMPLE * cfg.samples_per_chirp) * (
        HANN_PROCESSING_GAIN_PER_SAMPLE * cfg.chirps_per_dwell)
    return n_t * transmit_power(cfg) * cfg.rcs_coefficient**2 / noise_variance(cfg) * proc


def peak_cell_snr(target: EchoTarget, beam: Beam, cfg: EchoConfig) -> float:
    """Upper bound (linear) of the expected post-processing SNR of every range-Doppler cell of ``beam``'s dwell on
    ``target``: :func:`link_budget`'s ``post_snr`` (the echo at an exact bin, no scalloping) with the transmit gain
    ``|a^H f|^2`` and the detection combiner's gain ``|w^H b|^2`` toward the target (scalar arithmetic)."""
    side = array_side(beam.level)
    c_h, c_v = beam.center_psi
    x_h, x_v = target.psi_h_rad - c_h, target.psi_v_rad - c_v
    tx = _ula_gain_sq(x_h, side) * _ula_gain_sq(x_v, side)
    n_h, n_v = min(cfg.rx_elements_h, side), min(cfg.rx_elements_v, side)
    rx = n_h * n_v * _ula_gain_sq(x_h, n_h) * _ula_gain_sq(x_v, n_v)
    return _peak_cell_snr_constant(cfg) * tx * rx / (2.0 * target.range_m) ** 4


def is_noise_only(target: EchoTarget, beam: Beam, cfg: EchoConfig,
                  threshold_db: float = NOISE_ONLY_CELL_SNR_DB) -> bool:
    """Whether the dwell's echo is negligible: :func:`peak_cell_snr` below ``threshold_db``."""
    return peak_cell_snr(target, beam, cfg) < 10.0 ** (threshold_db / 10.0)


def synthesize_noise_only(cfg: EchoConfig, rcfg: RadarConfig, rng: np.random.Generator) -> RangeDopplerData:
    """A dwell whose echo is negligible (:func:`is_noise_only`), drawn as its false-alarm process: what CFAR does
    with pure noise, without the noise. Every in-gate cell is treated as :func:`synthesize_fast` treats those
    outside its patch: a Binomial(gate cells, Pfa) count of exceedances at uniform cells, exceedance power =
    threshold + Exp(noise) (``threshold = noise ln(1 / Pfa)``). No map (``cells`` has no rows, ``noise_only``);
    the snapshots of a detection are pure noise, as for a false alarm outside the patch. The draws: the count,
    then per exceedance its range bin, power and Doppler bin (synthesize_fast's order for the outside cells)."""
    fm = FmcwParams(cfg)
    n_c = cfg.chirps_per_dwell
    var_bin = noise_variance(cfg) * HANN_NOISE_FACTOR * cfg.samples_per_chirp
    noise_cell = var_bin * HANN_NOISE_FACTOR * n_c
    k_lo, _ = gate_bins(fm, rcfg)
    fas = gate_false_alarms(rng, fm, rcfg, noise_cell)
    n_r = cfg.rx_elements_h * cfg.rx_elements_v

    def snapshot_fn(k: int) -> np.ndarray:
        return _cn(rng, (n_c, n_r), var_bin).reshape(n_c, cfg.rx_elements_h, cfg.rx_elements_v)

    return RangeDopplerData(cells=np.zeros((0, n_c), np.complex128), k0=k_lo, eval_rows=slice(0, 0), full_map=False,
                            noise_cell_power=noise_cell, snapshot_fn=snapshot_fn, outside_false_alarms=fas,
                            noise_only=True)


def snapshot_post_snr(target: EchoTarget, beam: Beam, cfg: EchoConfig) -> float:
    """Coherent post-processing SNR (linear) of the MUSIC snapshots at the target's nearest range bin.

    ``M N_c |alpha T_w(k)|^2 / (sigma^2 3 N_s / 8)`` with T_w the Hann-windowed range response:
    the SNR that enters the CRB (music.crb_angles).
    """
    fm = FmcwParams(cfg)
    n_s = cfg.samples_per_chirp
    mu = float(fm.doppler_hz(target.radial_velocity_mps))
    nu_r = float(fm.range_bin(target.range_m, mu))
    tone = _hann_dft_of_tone(np.array([float(round(nu_r))]), nu_r, n_s, 1.0)[0]
    alpha = element_amplitude(cfg, target.range_m, beam.gain(target.psi_h_rad, target.psi_v_rad))
    m = cfg.rx_elements_h * cfg.rx_elements_v
    return float(m * cfg.chirps_per_dwell * abs(alpha * tone) ** 2 / (noise_variance(cfg) * HANN_NOISE_FACTOR * n_s))


# ---- the fast path for a batch of beams ------------------------------------------------------
@dataclass
class FastBatch:
    """:func:`synthesize_fast` of ``B`` dwells (one target and one beam each, all beams of one level), in order.

    The draws from the generator are those of ``B`` :func:`synthesize_fast` calls in a row (target phase,
    range-bin noise, outside false alarms, per dwell); what follows them is computed for the whole batch with
    a leading beam axis: the same operations on the same values as the per-beam path, element by element
    (tests/bs/test_dwell_batch.py). ``states[i]``: the generator's state after dwell ``i``'s draws, so a caller
    can give back the draws of the dwells after ``i`` (a dwell that detects draws its snapshots next).

    Shapes: ``cells`` / ``power`` ``(B, n_rows, N_c)`` (rows = absolute range bins ``k0[i] ..``); ``noise_rows``
    ``(B, n_rows, N_c)`` (synthesize_fast's ``noise_rows`` transposed); ``tone`` ``(B, n_rows)``; ``slow``
    ``(B, N_c)``; ``alpha`` ``(B,)`` complex amplitudes.
    """

    targets: list
    beams: list
    k0: np.ndarray
    cells: np.ndarray
    power: np.ndarray
    noise_rows: np.ndarray
    tone: np.ndarray
    slow: np.ndarray
    alpha: np.ndarray
    outside_false_alarms: list
    states: list
    half_r: int
    n_rows: int
    noise_cell_power: float
    var_bin: float

    def __len__(self) -> int:
        return len(self.beams)

    def rd_data(self, i: int, cfg: EchoConfig, rng: np.random.Generator) -> RangeDopplerData:
        """Dwell ``i`` as the :class:`RangeDopplerData` of :func:`synthesize_fast` (its snapshots draw from ``rng``)."""
        return RangeDopplerData(cells=self.cells[i], k0=int(self.k0[i]), eval_rows=slice(self.half_r,
                                self.n_rows - self.half_r), full_map=False, noise_cell_power=self.noise_cell_power,
                                snapshot_fn=lambda k: self.snapshots(i, k, cfg, rng),
                                outside_false_alarms=self.outside_false_alarms[i])

    def snapshots(self, i: int, k: int, cfg: EchoConfig, rng: np.random.Generator) -> np.ndarray:
        """Per-element range-bin outputs of dwell ``i`` at absolute bin ``k``, ``(N_c, N_rh, N_rv)`` (the
        snapshot draw of :func:`synthesize_fast`)."""
        n_c = cfg.chirps_per_dwell
        n_r = cfg.rx_elements_h * cfg.rx_elements_v
        g = _cn(rng, (n_c, n_r), self.var_bin)
        row = k - int(self.k0[i])
        if 0 <= row < self.n_rows:
            _condition_snapshots(g, self.targets[i], self.beams[i], cfg, self.noise_rows[i, row],
                                 self.alpha[i] * self.tone[i, row], self.slow[i])
        return g.reshape(n_c, cfg.rx_elements_h, cfg.rx_elements_v)


@functools.lru_cache(maxsize=16)
def _periodic_hann_ro(n: int) -> np.ndarray:
    w = periodic_hann(n)
    w.flags.writeable = False
    return w


def synthesize_fast_batch(targets, beams, cfg: EchoConfig, rcfg: RadarConfig, rng: np.random.Generator,
                          keep_states: bool = True) -> FastBatch:
    """:func:`synthesize_fast` of every ``(targets[i], beams[i])`` in order (:class:`FastBatch`); the beams
    share one level. ``keep_states``: record the generator's state after each dwell's draws."""
    b = len(beams)
    if b == 0 or len(targets) != b:
        raise ValueError(f"synthesize_fast_batch: expected as many targets as beams (>= 1), got {len(targets)}, {b}")
    level = beams[0].level
    if any(x.level != level for x in beams):
        raise ValueError("synthesize_fast_batch: the beams of a batch share one level")
    fm = FmcwParams(cfg)
    n_c, n_s = cfg.chirps_per_dwell, cfg.samples_per_chirp
    psi_h = np.array([t.psi_h_rad for t in targets])
    psi_v = np.array([t.psi_v_rad for t in targets])
    d = np.array([t.range_m for t in targets])
    mu = fm.doppler_hz(np.array([t.radial_velocity_mps for t in targets]))
    nu_r = fm.range_bin(d, mu)
    half_r, _ = cfar_half_extent(rcfg)
    margin = FAST_SEARCH_HALF_BINS + half_r
    k_center = np.array([int(round(float(x))) for x in nu_r])
    k0 = k_center - margin
    n_rows = 2 * margin + 1
    k = (k0[:, None] + np.arange(n_rows)[None, :]).astype(float)  # (B, n_rows): k_abs[1:-1] of each dwell
    tone = _hann_dft_of_tone(k, nu_r[:, None], n_s, 1.0)  # (B, n_rows): every dwell in one call

    sigma2 = noise_variance(cfg)
    var_bin = sigma2 * HANN_NOISE_FACTOR * n_s
    n = array_side(level)
    centres = np.array([x.center_psi for x in beams])  # (B, 2)
    # Beam.gain and rx_combiner_gain of every dwell: the ULA kernels as arrays (elementwise ufuncs), their
    # complex products as scalars, as the per-beam path forms them (numpy's vectorised complex multiply
    # rounds differently from its scalar one).
    g_h, g_v = ula_inner(psi_h, centres[:, 0], n), ula_inner(psi_v, centres[:, 1], n)
    n_h, n_v = min(cfg.rx_elements_h, n), min(cfg.rx_elements_v, n)
    n_r = cfg.rx_elements_h * cfg.rx_elements_v
    r_h, r_v = ula_inner(centres[:, 0], psi_h, n_h), ula_inner(centres[:, 1], psi_v, n_v)
    refl = reflection_coefficient(d, cfg.rcs_coefficient)
    sqrt_tx = math.sqrt(cfg.tx_elements_h * cfg.tx_elements_v * transmit_power(cfg))
    sqrt_sub, sqrt_nr = math.sqrt(n_h * n_v / n_r), math.sqrt(n_r)

    # The draws, dwell by dwell, in synthesize_fast's order.
    alpha = np.empty(b, np.complex128)
    ac = np.empty(b, np.complex128)
    white = np.empty((b, n_c, n_rows + 2), np.complex128)
    fas_all, states = [], []
    for i in range(b):
        a = complex(sqrt_tx * refl[i] * (g_h[i] * g_v[i]))  # element_amplitude
        a *= np.exp(1j * rng.uniform(0.0, 2.0 * np.pi))
        alpha[i] = a
        ac[i] = a * (complex(sqrt_sub * r_h[i] * r_v[i]) * sqrt_nr)  # alpha * comb
        white[i] = _cn(rng, (n_c, n_rows + 2), sigma2 * n_s)
        fas_all.append(gate_false_alarms(rng, fm, rcfg, var_bin * HANN_NOISE_FACTOR * n_c,
                                         (int(k0[i]) + half_r, int(k0[i]) + n_rows - 1 - half_r)))
        if keep_states:
            states.append(rng.bit_generator.state)
    slow = np.exp((2j * np.pi * mu * cfg.chirp_period_s)[:, None] * np.arange(n_c)[None, :])  # (B, N_c)
    # In (B, rows, chirps) layout, so that the Doppler FFT runs along the contiguous last axis: the same
    # per-element operations as synthesize_fast's (chirps, rows) arrays, transposed.
    wt = white.transpose(0, 2, 1)
    noise_rows = 0.5 * wt[:, 1:-1] - 0.25 * wt[:, :-2] - 0.25 * wt[:, 2:]  # (B, n_rows, N_c)
    z = (ac[:, None] * slow)[:, None, :] * tone[:, :, None] + noise_rows
    spec = np.fft.fft(_periodic_hann_ro(n_c) * z, axis=-1)
    h = n_c // 2  # fftshift along the Doppler axis
    cells = np.concatenate([spec[..., n_c - h:], spec[..., :n_c - h]], axis=-1)
    return FastBatch(list(targets), list(beams), k0, cells, cells.real**2 + cells.imag**2, noise_rows, tone, slow,
                     alpha, fas_all, states, half_r, n_rows, var_bin * HANN_NOISE_FACTOR * n_c, var_bin)
