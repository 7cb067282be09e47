"""Echo processing -> ESI (paper Sec. III-B, "Pipeline for echo sensing information").

Chain of one dwell (one illuminated beam):

1. IF mixing ``r = y s*`` (done in :func:`ccisac_bs.echo.synthesize_if`: the cube is IF).
2. Windowed range FFT per element and chirp: ``R[k] = sum_n w[n] r[n] e^{+j 2 pi k n / N_s}``
   (periodic Hann). With ``r = y s*`` the beat tone sits at the negative frequency
   ``-S tau``; the ``+j`` kernel (N_s times an inverse FFT) reads it at bin ``k = d / dr``.
3. Receive combining toward the illuminated beam (``echo.rx_combiner``) -> one channel.
4. Windowed Doppler FFT over the chirps (periodic Hann), fftshift: column N_c/2 = 0 Hz.
5. CFAR on ``|X|^2``: CA-CFAR (threshold ``N (Pfa^(-1/N) - 1) * mean of the training cells``)
   or OS-CFAR (k-th training cell times the factor solving
   ``Pfa = prod_{i<k} (N - i) / (N - i + alpha)``), 2-D window of guard and training
   cells, Doppler wraps around; detections only inside the range gate. N is the
   effective number of independent training cells (Hann-windowed cells are correlated:
   :func:`effective_training_cells`), so the false-alarm rate meets its setting.
6. The strongest detection gives range and radial velocity (optional parabolic sub-bin
   interpolation of the log power; the range is corrected for the range-Doppler coupling).
7. 2-D MUSIC (:mod:`ccisac_bs.music`) on the per-element range-bin snapshots -> angles.
8. ESI quality: MUSIC's direction against the Doppler-focused ML direction of the same dwell, in
   CRB standard deviations at the snapshot SNR the dwell measured (``music.disagreement_sigma``); a
   hit whose MUSIC estimate lies farther than ``music.max_focus_disagreement_sigma`` is an outlier
   of MUSIC's threshold region and its ESI is marked invalid (docs/physics.md section 6, "ESI quality").

:class:`EchoSimulator` runs echo synthesis (fast or full path) and this chain for a UAV
truth and one beam and returns a :class:`DwellResult` carrying the ESI of the contract.
The physical hit criterion of beam scanning is ``detected`` plus an angle gate: the echo's
direction must lie in the illuminated beam's cell grown by ``scan.angle_gate_cells`` (a
detection through a sidelobe is then not counted as that beam's hit). The gate uses the
Doppler-focused direction (the chirps summed coherently at the detected Doppler, then the
beamformer peak: the one-target ML estimate, whose threshold is ~N_c = 21 dB below MUSIC's,
docs/physics.md), because MUSIC's sample-covariance subspace breaks down below ~25 dB.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from ccisac_msgs_py import frames, types

from .codebook import Beam, array_side
from .echo import (
    HANN_NOISE_FACTOR,
    HANN_PROCESSING_GAIN_PER_SAMPLE,
    EchoTarget,
    FastBatch,
    FmcwParams,
    RangeDopplerData,
    cfar_half_extent,
    gate_bins,
    is_noise_only,
    noise_variance,
    periodic_hann,
    rx_combiner,
    synthesize_fast,
    synthesize_fast_batch,
    synthesize_if,
    synthesize_noise_only,
)
from .music import Music2D, MusicResult, disagreement_sigma, stacked_vecmat
from .physics_config import PhysicsConfig, RadarConfig


# ---- steps 2-4 on the full cube --------------------------------------------------------------
def range_fft(cube: np.ndarray) -> np.ndarray:
    """Step 2: windowed range transform along axis 1 of ``(N_c, N_s, ...)``; same shape."""
    n_s = cube.shape[1]
    w = periodic_hann(n_s).reshape((1, n_s) + (1,) * (cube.ndim - 2))
    return n_s * np.fft.ifft(cube * w, axis=1)


def doppler_fft(z: np.ndarray) -> np.ndarray:
    """Step 4: windowed Doppler FFT of ``z[c, k]`` -> map ``(N_s, N_c)``, fftshifted columns."""
    n_c = z.shape[0]
    return np.fft.fftshift(np.fft.fft(periodic_hann(n_c)[:, None] * z, axis=0), axes=0).T


def process_cube(cube: np.ndarray, beam: Beam, cfg: PhysicsConfig) -> RangeDopplerData:
    """Steps 2-4 on an IF cube ``(N_c, N_s, N_rh, N_rv)`` -> :class:`RangeDopplerData` (full map)."""
    rng_bins = range_fft(cube)
    w_h, w_v = rx_combiner(beam, cfg.echo)
    z = np.einsum("ckhv,h,v->ck", rng_bins, w_h.conj(), w_v.conj(), optimize=True)
    cells = doppler_fft(z)
    n_s, n_c = cfg.echo.samples_per_chirp, cfg.echo.chirps_per_dwell
    noise_cell = noise_variance(cfg.echo) * HANN_NOISE_FACTOR**2 * n_s * n_c
    return RangeDopplerData(cells=cells, k0=0, eval_rows=slice(0, n_s), full_map=True, noise_cell_power=noise_cell,
                            snapshot_fn=lambda k: rng_bins[:, k % n_s], outside_false_alarms=[])


# ---- step 5: CFAR ------------------------------------------------------------------------------
def ca_cfar_factor(pfa: float, n_train: float) -> float:
    """CA-CFAR: threshold = factor * (sum of N independent training powers), factor = Pfa^(-1/N) - 1."""
    return pfa ** (-1.0 / n_train) - 1.0


def os_cfar_factor(pfa: float, n_train: int, k: int) -> float:
    """OS-CFAR: threshold = alpha * (k-th smallest training power), alpha solves prod (N-i)/(N-i+alpha) = Pfa."""
    if not 1 <= k <= n_train:
        raise ValueError(f"k: expected 1 <= k <= n_train = {n_train}, got {k}")
    i = np.arange(k)

    def f(log_alpha: float) -> float:
        a = math.exp(log_alpha)
        return float(np.sum(np.log(n_train - i) - np.log(n_train - i + a))) - math.log(pfa)

    return math.exp(brentq(f, -20.0, 30.0))


@functools.lru_cache(maxsize=16)
def _n_eff_cached(rcfg: RadarConfig) -> float:
    """:func:`effective_training_cells` of the configuration's CFAR window, cached as :func:`cfar_geometry` is."""
    return effective_training_cells(cfar_geometry(rcfg)[2])


@functools.lru_cache(maxsize=16)
def cfar_geometry(rcfg: RadarConfig) -> tuple[int, int, np.ndarray]:
    """Half extents (range, Doppler) and the boolean training mask of the 2-D window (a read-only array, cached
    per configuration: ``RadarConfig`` is frozen)."""
    hr, hd = cfar_half_extent(rcfg)
    mask = np.ones((2 * hr + 1, 2 * hd + 1), bool)
    gr, gd = rcfg.cfar_guard_range, rcfg.cfar_guard_doppler
    mask[hr - gr:hr + gr + 1, hd - gd:hd + gd + 1] = False
    mask.flags.writeable = False
    return hr, hd, mask


#: Correlation |rho|^2 of the powers of two cells 0, 1, 2 bins apart after a periodic Hann window
#: (complex correlation 1, -2/3, 1/6 from the DFT kernel [-1/4, 1/2, -1/4]); 0 further away.
HANN_POWER_CORRELATION = (1.0, 4.0 / 9.0, 1.0 / 36.0)


def effective_training_cells(mask: np.ndarray) -> float:
    """N_eff = N^2 / sum_ij rho_ij^2 of the training cells under Hann correlation (both axes).

    The training mean of correlated cells fluctuates like the mean of N_eff independent cells;
    the CFAR factors are computed with N_eff so that the false-alarm rate meets its setting.
    """
    idx = np.argwhere(mask)
    c = np.zeros(5)
    c[2 + np.arange(-2, 3)] = [HANN_POWER_CORRELATION[abs(i)] for i in range(-2, 3)]
    dr = idx[:, None, 0] - idx[None, :, 0]
    dd = idx[:, None, 1] - idx[None, :, 1]
    rho2 = np.where((np.abs(dr) <= 2) & (np.abs(dd) <= 2), c[np.clip(dr + 2, 0, 4)] * c[np.clip(dd + 2, 0, 4)], 0.0)
    n = len(idx)
    return float(n * n / rho2.sum())


def _wrap_pad(x: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """``np.pad(x, ((rows, rows), (cols, cols)), mode="wrap")`` by concatenation (the same copy of the same
    values, without np.pad's generic machinery: it ran once per dwell)."""
    if rows > x.shape[0] or cols > x.shape[1]:
        return np.pad(x, ((rows, rows), (cols, cols)), mode="wrap")
    if cols:
        x = np.concatenate([x[:, x.shape[1] - cols:], x, x[:, :cols]], axis=1)
    if rows:
        x = np.concatenate([x[x.shape[0] - rows:], x, x[:rows]], axis=0)
    return x


def cfar_threshold(power: np.ndarray, rcfg: RadarConfig, wrap_range: bool) -> tuple[np.ndarray, np.ndarray]:
    """CFAR threshold and noise estimate for the cells of ``power`` ``(rows, N_c)`` whose window fits.

    ``wrap_range``: the map is the full circular range axis (else only rows ``hr .. rows-hr-1``
    are evaluated). Returns ``(threshold, noise_mean)``, shape ``(rows_eval, N_c)``.
    """
    hr, hd, mask = cfar_geometry(rcfg)
    n_train = int(mask.sum())
    n_eff = _n_eff_cached(rcfg)
    p = _wrap_pad(power, hr if wrap_range else 0, hd)
    if rcfg.cfar == "ca":
        c = np.zeros((p.shape[0] + 1, p.shape[1] + 1))
        c[1:, 1:] = np.cumsum(np.cumsum(p, axis=0), axis=1)

        rows, cols = p.shape[0] - 2 * hr, p.shape[1] - 2 * hd

        def box(h: int, d: int) -> np.ndarray:
            """Sum of p over [i+hr-h, i+hr+h] x [j+hd-d, j+hd+d] for every output cell (i, j)."""
            a0, a1 = hr - h, hr + h + 1
            b0, b1 = hd - d, hd + d + 1
            return (c[a1:a1 + rows, b1:b1 + cols] - c[a0:a0 + rows, b1:b1 + cols]
                    - c[a1:a1 + rows, b0:b0 + cols] + c[a0:a0 + rows, b0:b0 + cols])

        total = box(hr, hd) - box(rcfg.cfar_guard_range, rcfg.cfar_guard_doppler)
        mean = total / n_train
        return ca_cfar_factor(rcfg.cfar_pfa, n_eff) * n_eff * mean, mean
    # OS-CFAR: k-th order statistic of the training cells, in row chunks (memory).
    k = max(1, min(n_train, int(round(rcfg.os_rank_fraction * n_train))))
    n_os = max(2, int(round(n_eff)))
    alpha = os_cfar_factor(rcfg.cfar_pfa, n_os, max(1, min(n_os, int(round(rcfg.os_rank_fraction * n_os)))))
    win = np.lib.stride_tricks.sliding_window_view(p, mask.shape)  # (rows, N_c, 2hr+1, 2hd+1)
    out = np.empty(win.shape[:2])
    mean = np.empty(win.shape[:2])
    for r0 in range(0, win.shape[0], 32):
        t = win[r0:r0 + 32][:, :, mask]  # (chunk, N_c, n_train)
        out[r0:r0 + 32] = np.partition(t, k - 1, axis=-1)[..., k - 1]
        mean[r0:r0 + 32] = t.mean(axis=-1)
    return alpha * out, mean


@dataclass(frozen=True)
class Peak:
    """A CFAR detection: absolute range bin, Doppler column, power, noise estimate, sub-bin offsets."""

    k: int
    col: int
    power: float
    noise: float
    dk: float = 0.0
    dcol: float = 0.0


def _parabolic(lm: float, l0: float, lp: float) -> float:
    den = lm - 2.0 * l0 + lp
    return 0.0 if den >= 0 else float(np.clip(0.5 * (lm - lp) / den, -0.5, 0.5))


def cfar_detect(rd: RangeDopplerData, cfg: PhysicsConfig) -> Peak | None:
    """Step 5-6: strongest CFAR detection in the range gate (patch and outside false alarms), or None."""
    best: Peak | None = None
    if not rd.noise_only:  # a noise-only dwell (echo.synthesize_noise_only) has no map: its exceedances are listed
        best = _map_peak(rd, cfg)
    for k, col, p in rd.outside_false_alarms:
        if best is None or p > best.power:
            best = Peak(int(k), int(col), float(p), float(rd.noise_cell_power))
    return best


def _map_peak(rd: RangeDopplerData, cfg: PhysicsConfig) -> Peak | None:
    """The strongest CFAR detection of ``rd``'s map in the range gate, or None (:func:`cfar_detect`)."""
    rcfg = cfg.radar
    fm = FmcwParams(cfg.echo)
    n_s = cfg.echo.samples_per_chirp
    power = rd.power
    thr, noise = cfar_threshold(power, rcfg, wrap_range=rd.full_map)
    rows = np.arange(rd.eval_rows.start, rd.eval_rows.stop)
    k_abs = (rd.k0 + rows) % n_s
    k_lo, k_hi = gate_bins(fm, rcfg)
    in_gate = (k_abs >= k_lo) & (k_abs <= k_hi)
    pe = power[rd.eval_rows]
    det = (pe > thr) & in_gate[:, None]
    best: Peak | None = None
    if det.any():
        masked = np.where(det, pe, -1.0)
        r, col = np.unravel_index(int(np.argmax(masked)), masked.shape)
        row = int(rows[r])
        best = Peak(int(rd.k0 + row), int(col), float(pe[r, col]), float(noise[r, col]))
        if rcfg.subbin:
            lg = lambda x: math.log(max(x, 1e-300))  # noqa: E731
            n_c = power.shape[1]
            dcol = _parabolic(lg(power[row, (col - 1) % n_c]), lg(power[row, col]), lg(power[row, (col + 1) % n_c]))
            dk = 0.0
            if 0 < row < power.shape[0] - 1:
                dk = _parabolic(lg(power[row - 1, col]), lg(power[row, col]), lg(power[row + 1, col]))
            elif rd.full_map:
                dk = _parabolic(lg(power[row - 1, col]), lg(power[row, col]), lg(power[(row + 1) % n_s, col]))
            best = Peak(best.k, best.col, best.power, best.noise, dk, dcol)
    return best


def cfar_detect_batch(batch: FastBatch, cfg: PhysicsConfig) -> list[Peak | None]:
    """:func:`cfar_detect` of every dwell of a :class:`ccisac_bs.echo.FastBatch` (CA-CFAR), the maps processed
    together with a leading beam axis: the same operations per element as the per-dwell path (the
    cumulative sums run along the same axes in the same order), so the peaks are the same."""
    rcfg = cfg.radar
    if rcfg.cfar != "ca":
        raise ValueError(f"cfar_detect_batch: CA-CFAR only, got {rcfg.cfar!r}")
    fm = FmcwParams(cfg.echo)
    n_s = cfg.echo.samples_per_chirp
    power = batch.power  # (B, n_rows, N_c)
    b, n_rows, n_c = power.shape
    hr, hd, mask = cfar_geometry(rcfg)
    n_train = int(mask.sum())
    n_eff = _n_eff_cached(rcfg)
    p = np.concatenate([power[:, :, n_c - hd:], power, power[:, :, :hd]], axis=2) if hd else power
    c = np.zeros((b, p.shape[1] + 1, p.shape[2] + 1))
    c[:, 1:, 1:] = np.cumsum(np.cumsum(p, axis=1), axis=2)
    rows, cols = p.shape[1] - 2 * hr, p.shape[2] - 2 * hd

    def box(h: int, d: int) -> np.ndarray:
        a0, a1 = hr - h, hr + h + 1
        b0, b1 = hd - d, hd + d + 1
        return (c[:, a1:a1 + rows, b1:b1 + cols] - c[:, a0:a0 + rows, b1:b1 + cols]
                - c[:, a1:a1 + rows, b0:b0 + cols] + c[:, a0:a0 + rows, b0:b0 + cols])

    total = box(hr, hd) - box(rcfg.cfar_guard_range, rcfg.cfar_guard_doppler)
    noise = total / n_train
    thr = ca_cfar_factor(rcfg.cfar_pfa, n_eff) * n_eff * noise  # (B, rows_eval, N_c)
    r_lo, r_hi = batch.half_r, batch.n_rows - batch.half_r
    rows_abs = np.arange(r_lo, r_hi)
    k_abs = (batch.k0[:, None] + rows_abs[None, :]) % n_s
    k_lo, k_hi = gate_bins(fm, rcfg)
    in_gate = (k_abs >= k_lo) & (k_abs <= k_hi)
    pe = power[:, r_lo:r_hi]
    det = (pe > thr) & in_gate[:, :, None]
    any_det = det.reshape(b, -1).any(axis=1)
    flat = np.argmax(np.where(det, pe, -1.0).reshape(b, -1), axis=1)
    lg = lambda x: math.log(max(x, 1e-300))  # noqa: E731
    out: list[Peak | None] = []
    for i in range(b):
        best: Peak | None = None
        if any_det[i]:
            r, col = divmod(int(flat[i]), n_c)
            row = r_lo + r
            pw = power[i]
            best = Peak(int(batch.k0[i] + row), int(col), float(pe[i, r, col]), float(noise[i, r, col]))
            if rcfg.subbin:
                dcol = _parabolic(lg(pw[row, (col - 1) % n_c]), lg(pw[row, col]), lg(pw[row, (col + 1) % n_c]))
                dk = 0.0
                if 0 < row < n_rows - 1:
                    dk = _parabolic(lg(pw[row - 1, col]), lg(pw[row, col]), lg(pw[row + 1, col]))
                best = Peak(best.k, best.col, best.power, best.noise, dk, dcol)
        for kk, cc, pw_fa in batch.outside_false_alarms[i]:
            if best is None or pw_fa > best.power:
                best = Peak(int(kk), int(cc), float(pw_fa), float(batch.noise_cell_power))
        out.append(best)
    return out


# ---- the dwell ---------------------------------------------------------------------------------
def _median(x: np.ndarray) -> float:
    """``np.median(x)`` by one partition (its value: the mean of the two middle elements for an even count)."""
    f = x.reshape(-1)
    h = f.size // 2
    if f.size % 2:
        return float(np.partition(f, h)[h])
    p = np.partition(f, (h - 1, h))
    return float((p[h - 1] + p[h]) / 2.0)


def _visible(psi_h: float, psi_v: float) -> tuple[float, float]:
    """Spatial frequencies pulled radially into the visible disk ``psi_h^2 + psi_v^2 <= pi^2`` (as MUSIC's)."""
    r = math.hypot(psi_h, psi_v) / np.pi
    return (psi_h / r, psi_v / r) if r > 1.0 else (psi_h, psi_v)


@dataclass(frozen=True)
class DwellResult:
    """One illuminated beam, processed: detection, estimates, and the ESI of the contract.

    ``hit`` is the physical hit criterion (``detected`` and the Doppler-focused direction
    estimate inside the beam's cell grown by ``scan.angle_gate_cells``); ``psi_*_rad`` are
    MUSIC's (the ESI angles), ``psi_*_focused_rad`` the focused estimate. A detection that is
    not a hit skips MUSIC (``music = None``) and reports the focused direction instead, in an invalid ESI.
    ``snr_db``: detection SNR of the peak, 10 log10(peak power / noise floor), the floor =
    median map power / ln 2. ``quality_sigma``: the ESI quality of a hit, MUSIC's distance from the
    focused direction in CRB standard deviations (:meth:`EchoSimulator.esi_quality_sigma`; NaN without
    MUSIC); ``esi.valid`` is False for a hit beyond ``music.max_focus_disagreement_sigma`` (the ESI's
    other fields as for a valid one: the angles are MUSIC's). ``hit`` does not depend on it.
    """

    beam: Beam
    detected: bool
    hit: bool
    esi: types.ESI
    snr_db: float
    range_m: float = 0.0
    radial_velocity_mps: float = 0.0
    psi_h_rad: float = 0.0
    psi_v_rad: float = 0.0
    music: MusicResult | None = None
    psi_h_focused_rad: float = 0.0  # Doppler-focused (ML) direction: the angle gate's input
    psi_v_focused_rad: float = 0.0
    quality_sigma: float = math.nan  # MUSIC vs focused direction [CRB sigmas]; the ESI is valid up to the gate

    @classmethod
    def miss(cls, beam: Beam, stamp_ns: int) -> DwellResult:
        """A dwell of ``beam`` whose CFAR detected nothing: no detection, an invalid ESI, SNR -inf."""
        return cls(beam, False, False, types.ESI(stamp_ns=stamp_ns, valid=False), float("-inf"))


class EchoSimulator:
    """Eq. (1) echoes of a UAV for one beam, processed to an ESI (fast or full synthesis path).

    :meth:`dwell` synthesises one beam (:func:`ccisac_bs.echo.synthesize_fast` or the full path, then
    :func:`cfar_detect`); :meth:`dwells` several consecutive ones as a batch (fast path, CA-CFAR), with the same
    draws and the same values. After a detection, MUSIC's power iteration and the Doppler focus run as BLAS
    matrix-vector products (the same sums in another order: equal to float precision, docs/perf.md section 7);
    ``reference``: as before these changes (einsum products; :meth:`dwells` refused; no noise shortcut), the
    benchmark's baseline. ``noise_shortcut`` (default :attr:`NOISE_SHORTCUT_DEFAULT`, off with ``reference``): on
    the fast path a dwell whose echo is negligible (``echo.is_noise_only``) is drawn as its false-alarm process
    (``echo.synthesize_noise_only``, a named simplification: docs/physics.md section 5); the other dwells are
    unchanged, bit for bit."""

    #: The default of ``reference`` (a benchmark switches every simulator of a process with it).
    REFERENCE_DEFAULT = False
    #: The default of ``noise_shortcut`` (likewise).
    NOISE_SHORTCUT_DEFAULT = True

    def __init__(self, cfg: PhysicsConfig, reference: bool | None = None, noise_shortcut: bool | None = None) -> None:
        self.cfg = cfg
        self.fm = FmcwParams(cfg.echo)
        self.music = Music2D(cfg.echo.rx_elements_h, cfg.echo.rx_elements_v, cfg.music)
        self.reference = bool(self.REFERENCE_DEFAULT if reference is None else reference)
        self.noise_shortcut = bool(self.NOISE_SHORTCUT_DEFAULT and not self.reference
                                   if noise_shortcut is None else noise_shortcut)

    def noise_only(self, target: EchoTarget, beam: Beam, fast: bool | None = None) -> bool:
        """Whether :meth:`dwell` draws this dwell as noise only (fast path, ``noise_shortcut``, echo negligible)."""
        fast = self.cfg.echo.fast_path if fast is None else fast
        return fast and self.noise_shortcut and is_noise_only(target, beam, self.cfg.echo)

    def rd_data(self, target: EchoTarget, beam: Beam, rng: np.random.Generator,
                fast: bool | None = None) -> RangeDopplerData:
        """Synthesis + steps 1-4: the range-Doppler data of one dwell."""
        fast = self.cfg.echo.fast_path if fast is None else fast
        if fast:
            if self.noise_only(target, beam, fast=True):
                return synthesize_noise_only(self.cfg.echo, self.cfg.radar, rng)
            return synthesize_fast(target, beam, self.cfg.echo, self.cfg.radar, rng)
        return process_cube(synthesize_if(target, beam, self.cfg.echo, rng), beam, self.cfg)

    @property
    def batched(self) -> bool:
        """Whether :meth:`dwells` may batch (fast path, CA-CFAR, not ``reference``)."""
        return self.cfg.echo.fast_path and self.cfg.radar.cfar == "ca" and not self.reference

    def dwell(self, target, beam: Beam, rng: np.random.Generator, stamp_ns: int = 0,
              fast: bool | None = None) -> DwellResult:
        """Illuminate ``beam`` toward ``target`` (an :class:`EchoTarget` or a ``types.UAVTruth``)."""
        if isinstance(target, types.UAVTruth):
            target = EchoTarget.from_truth(target)
        if not isinstance(target, EchoTarget):
            raise TypeError(f"target: expected EchoTarget or types.UAVTruth, got {type(target).__name__}")
        if not isinstance(beam, Beam):
            raise TypeError(f"beam: expected codebook.Beam, got {type(beam).__name__}")
        rd = self.rd_data(target, beam, rng, fast)
        peak = cfar_detect(rd, self.cfg)
        if peak is None:
            return DwellResult.miss(beam, stamp_ns)
        return self._from_peak(beam, peak, rd, stamp_ns, reference=self.reference)

    def dwells(self, targets, beams, rng: np.random.Generator, stamp_ns: int = 0) -> list[tuple[DwellResult, object]]:
        """Consecutive dwells ``(targets[i], beams[i])`` (beams of one level), processed as one batch: the
        results of :meth:`dwell` called for each in turn, up to and including the first that detects (its
        snapshots are drawn next, so the dwells after it would draw other noise: they are not returned, and
        their draws are given back to ``rng``). Each result comes with the generator's state after its
        draws (``rng.bit_generator.state``), None for the last (the generator's current state), so a caller
        that stops early can give back the draws of the rest."""
        if not self.batched:
            raise ValueError("dwells: the batched path needs the fast path, CA-CFAR and reference=False")
        targets, beams = list(targets), list(beams)
        n = len(beams)
        if n == 0 or len(targets) != n:
            raise ValueError(f"dwells: expected as many targets as beams (>= 1), got {len(targets)}, {n}")
        out: list[tuple[DwellResult, object]] = []
        quiet = [self.noise_only(t, b) for t, b in zip(targets, beams)]
        i = 0
        while i < n:
            if quiet[i]:  # a noise-only dwell: dwell() draws it by its statistics
                res = self.dwell(targets[i], beams[i], rng, stamp_ns)
                if res.detected:
                    out.append((res, None))
                    return out
                out.append((res, rng.bit_generator.state if i < n - 1 else None))
                i += 1
                continue
            j = i + 1  # the run of consecutive dwells that are synthesised, as one batch
            while j < n and not quiet[j]:
                j += 1
            batch = synthesize_fast_batch(targets[i:j], beams[i:j], self.cfg.echo, self.cfg.radar, rng,
                                          keep_states=n > 1)
            for m, peak in enumerate(cfar_detect_batch(batch, self.cfg)):
                if peak is None:
                    out.append((DwellResult.miss(batch.beams[m], stamp_ns), batch.states[m] if i + m < n - 1 else None))
                    continue
                if m < len(batch) - 1:  # give back the draws of the dwells after this one
                    rng.bit_generator.state = batch.states[m]
                out.append((self._from_peak(batch.beams[m], peak, batch.rd_data(m, self.cfg.echo, rng), stamp_ns),
                            None))
                return out
            i = j
        return out

    def _from_peak(self, beam: Beam, peak: Peak, rd: RangeDopplerData, stamp_ns: int,
                   reference: bool = False) -> DwellResult:
        """Steps 6-8 of a dwell whose CFAR detected ``peak``: snapshots, focus, angle gate, MUSIC, the ESI.
        ``reference``: the einsum products of the per-beam chain (else BLAS: equal to float precision)."""
        n_c = self.cfg.echo.chirps_per_dwell
        mu = float(self.fm.doppler_from_bin(peak.col - n_c // 2 + peak.dcol))
        rng_m = float(self.fm.range_from_bin((peak.k % self.cfg.echo.samples_per_chirp) + peak.dk, mu))
        vel = float(self.fm.radial_velocity_mps(mu))
        snaps = rd.snapshots(peak.k)
        # Doppler-focused snapshot: coherent sum over the chirps at the detected Doppler (gain N_c);
        # its beamformer peak is the single-target ML direction, robust far below MUSIC's threshold.
        # It decides the angle gate and seeds MUSIC's power iteration; the ESI angles are MUSIC's.
        focus = np.exp(-2j * np.pi * mu * self.cfg.echo.chirp_period_s * np.arange(n_c))
        if reference:
            y_d = np.einsum("c,chv->hv", focus, snaps).reshape(-1)
        else:
            y_d = stacked_vecmat(focus, snaps.reshape(n_c, -1))
        u_d = y_d / max(math.sqrt(float((y_d.real**2 + y_d.imag**2).sum())), 1e-300)
        gate_h, gate_v, _ = self.music.peak_from_eigenvector(u_d)
        gate_h = (gate_h + np.pi) % (2 * np.pi) - np.pi  # the array's principal psi interval
        gate_v = (gate_v + np.pi) % (2 * np.pi) - np.pi
        hit = bool(beam.contains_psi(gate_h, gate_v, self.cfg.scan.angle_gate_cells))
        # Detection SNR: peak over the map's noise floor (median of exponential powers = ln 2 x mean);
        # robust to the target's own leakage, unlike the CFAR training mean.
        if rd.noise_only:  # no map: its expected noise power (the median's expectation over ln 2)
            floor = rd.noise_cell_power
        else:
            floor = (float(np.median(rd.power)) if reference else _median(rd.power)) / math.log(2.0)
        snr_db = 10.0 * math.log10(max(peak.power / max(floor, 1e-300), 1e-10))
        esi_snr_db = float(np.clip(snr_db, -99, 199))
        focused = _visible(gate_h, gate_v)
        quality, valid = math.nan, False  # a detection that is not this beam's hit carries no valid ESI
        if hit:
            mres = self.music.estimate(snaps, init_vector=u_d, reference=reference)
            psi_h, psi_v, theta, phi = mres.psi_h_rad, mres.psi_v_rad, mres.theta_rad, mres.phi_rad
            quality = self.esi_quality_sigma((psi_h, psi_v), focused, esi_snr_db, beam)
            valid = quality <= self.cfg.music.max_focus_disagreement_sigma
        else:  # not this beam's echo (sidelobe or false alarm): the scanner moves on, MUSIC is skipped, and
            # the ESI (the focused direction, outside the beam's gate) is invalid: nothing the BS can vouch for
            mres = None
            psi_h, psi_v = focused
            theta, phi = (float(x) for x in frames.angles_from_spatial_frequencies(psi_h, psi_v))
        esi = types.ESI(stamp_ns=stamp_ns, valid=valid, theta_rad=theta, phi_rad=phi,
                        radial_velocity_mps=vel, range_m=max(rng_m, 0.0), snr_db=esi_snr_db)
        return DwellResult(beam, True, hit, esi, snr_db, rng_m, vel, psi_h, psi_v, mres, gate_h, gate_v, quality)

    def snapshot_snr_from_detection(self, snr_db: float, beam: Beam) -> float:
        """The snapshots' coherent post-processing SNR (linear, the CRB's) estimated from a detection SNR.

        The detection cell sums the chirps through a Hann window (SNR gain 2/3 N_c instead of the focused
        sum's N_c) and the elements through the receive combiner of ``beam`` (n_sub of the M elements), so
        ``SNR_post = SNR_det * (3/2) * M / n_sub`` on the combiner's axis (docs/physics.md sections 3, 6);
        off axis and with Doppler scalloping the detection SNR is lower, so this errs low (a wider gate).
        """
        e = self.cfg.echo
        side = array_side(beam.level)
        n_sub = min(e.rx_elements_h, side) * min(e.rx_elements_v, side)
        m = e.rx_elements_h * e.rx_elements_v
        return 10.0 ** (snr_db / 10.0) / HANN_PROCESSING_GAIN_PER_SAMPLE * m / n_sub

    def esi_quality_sigma(self, psi_music: tuple[float, float], psi_focused: tuple[float, float], snr_db: float,
                          beam: Beam) -> float:
        """The ESI quality measure: MUSIC's distance from the Doppler-focused ML direction, in CRB sigmas.

        Both estimates come from the same dwell; the focused one is the single-target ML direction (at its
        CRB down to ~21 dB below MUSIC's threshold), so a MUSIC estimate many sigmas away from it is a
        threshold-region outlier. The sigma is the CRB at the snapshot SNR estimated from the detection SNR ``snr_db``
        (:meth:`snapshot_snr_from_detection`): no truth enters.
        """
        snr = self.snapshot_snr_from_detection(snr_db, beam)
        return disagreement_sigma(psi_music, psi_focused, snr, self.cfg.echo.rx_elements_h, self.cfg.echo.rx_elements_v)


# ---- Monte-Carlo check of the dwell (the figures of ccisac-echo-check) ----------------------------
def _off_target_beam(beam: Beam) -> Beam:
    """A beam three cells away on the horizontal axis (outside the on-target beam's main lobe and gate)."""
    n = 2**beam.level
    m_h = beam.m_h + 3 if beam.m_h + 3 <= n else beam.m_h - 3
    return Beam(beam.level, m_h, beam.m_v)


def echo_check(cfg: PhysicsConfig, snr_db: float | None = None, range_m: float = 300.0, trials: int = 200,
               seed: int = 0, fast: bool | None = None) -> dict:
    """Seeded Monte-Carlo of dwells on and off target at ``range_m`` [m] and transmit SNR ``snr_db``.

    Per trial a UAV at a uniform direction of the camera FoV window (``frames.FOV_WINDOW``) and
    a uniform radial velocity in +-20 m/s; the on-target beam is the level-s beam containing
    it, the off-target beam is three cells away. Returns ``pd`` (on-target detection), ``hit``
    (on-target physical hit), ``valid_fraction`` (on-target ESIs flagged valid, of all trials),
    ``pfa`` (off-target physical hit: detection plus angle gate), ``pfa_raw`` (off-target CFAR
    detection through sidelobes or noise), ``music_rmse_deg`` (RMSE of the valid ESIs' angles),
    ``music_rmse_all_deg`` (of every detection's, valid or not: the figure before the ESI quality
    gate), ``crb_deg`` (sqrt of the mean CRB over all trials) and ``crb_valid_deg`` (over the
    valid ones: the bound to compare ``music_rmse_deg`` with), ``rmse_over_crb`` (valid ESIs:
    az/el in degrees and psi_h/psi_v in spatial frequency, each RMSE over the root mean CRB of the
    same trials), all in degrees (``az``/``el``), range and velocity RMSE over the detections, and
    the median and p99 dwell time [ms] (includes synthesis).
    """
    import time

    from . import physics_config as pc
    from .echo import snapshot_post_snr
    from .music import crb_angles, crb_psi

    if snr_db is not None:
        cfg = pc.replace(cfg, echo={"snr_db": float(snr_db)})
    if trials < 1:
        raise ValueError(f"trials: expected >= 1, got {trials}")
    sim = EchoSimulator(cfg, noise_shortcut=False)  # every dwell synthesised: the check measures the chain itself
    rng = np.random.default_rng(seed)
    level = cfg.codebook.level
    win = frames.FOV_WINDOW
    n_h, n_v = cfg.echo.rx_elements_h, cfg.echo.rx_elements_v
    det = hit = fa = fa_raw = 0
    err_r, err_v, crb_az, crb_el, times = [], [], [], [], []
    ang = []  # per detection: (valid, err_az, err_el, err_psi_h, err_psi_v, crb_az, crb_el, crb_psi_h, crb_psi_v)
    for _ in range(trials):
        theta = rng.uniform(win.theta_min_rad, win.theta_max_rad)
        phi = rng.uniform(win.phi_min_rad, win.phi_max_rad)
        v = rng.uniform(-20.0, 20.0)
        target = EchoTarget.from_angles(theta, phi, range_m, v)
        beam = Beam.from_psi(target.psi_h_rad, target.psi_v_rad, level)
        t0 = time.perf_counter()
        res = sim.dwell(target, beam, rng, fast=fast)
        times.append(time.perf_counter() - t0)
        off = sim.dwell(target, _off_target_beam(beam), rng, fast=fast)
        fa += off.hit
        fa_raw += off.detected
        post = snapshot_post_snr(target, beam, cfg.echo)
        cov = crb_angles(theta, phi, post, n_h, n_v)
        c_h, c_v = crb_psi(post, n_h, n_v)
        crb_az.append(cov[0, 0])
        crb_el.append(cov[1, 1])
        if res.detected:
            det += 1
            hit += res.hit
            ang.append((res.esi.valid, (res.esi.theta_rad - theta + np.pi) % (2 * np.pi) - np.pi, res.esi.phi_rad - phi,
                        res.psi_h_rad - target.psi_h_rad, res.psi_v_rad - target.psi_v_rad, cov[0, 0], cov[1, 1],
                        float(c_h), float(c_v)))
            err_r.append(res.range_m - range_m)
            err_v.append(res.radial_velocity_mps - v)
    rms = lambda e: float(np.sqrt(np.mean(np.square(e)))) if len(e) else float("nan")  # noqa: E731
    a = np.asarray(ang, float).reshape(-1, 9)
    ok = a[:, 0] > 0
    deg = lambda x: float(np.degrees(x))  # noqa: E731
    root_mean = lambda x: float(np.sqrt(np.mean(x))) if len(x) else float("nan")  # noqa: E731
    ratio = lambda e, c: rms(e) / root_mean(c) if len(e) else float("nan")  # noqa: E731
    return {
        "snr_db": cfg.echo.snr_db, "range_m": range_m, "trials": trials, "seed": seed, "level": level,
        "pd": det / trials, "hit": hit / trials, "valid_fraction": int(ok.sum()) / trials,
        "pfa": fa / trials, "pfa_raw": fa_raw / trials,
        "music_rmse_deg": {"az": deg(rms(a[ok, 1])), "el": deg(rms(a[ok, 2]))},
        "music_rmse_all_deg": {"az": deg(rms(a[:, 1])), "el": deg(rms(a[:, 2]))},
        "crb_deg": {"az": deg(np.sqrt(np.mean(crb_az))), "el": deg(np.sqrt(np.mean(crb_el)))},
        "crb_valid_deg": {"az": deg(root_mean(a[ok, 5])), "el": deg(root_mean(a[ok, 6]))},
        "rmse_over_crb": {"az": ratio(a[ok, 1], a[ok, 5]), "el": ratio(a[ok, 2], a[ok, 6]),
                          "psi_h": ratio(a[ok, 3], a[ok, 7]), "psi_v": ratio(a[ok, 4], a[ok, 8])},
        "range_rmse_m": rms(err_r), "velocity_rmse_mps": rms(err_v),
        "dwell_ms": float(np.median(times) * 1e3), "dwell_p99_ms": float(np.percentile(times, 99) * 1e3),
    }
