"""Vision-guided diffusive beam scanning, paper eq. (13), the hierarchical fallback, and overheads.

One slot (Task B search, and Task C tracking around a predicted angle)::

    centre beam (eq. (12)) -> I1 -> I2 -> I3 -> I4 (eq. (13), out-of-range beams removed)
    -> all failed: adaptive hierarchical search, levels 1 .. s, 4 children per level,
       illuminated one by one until one hits (Zhong et al. 2020, the paper's [zhong2020novel])

Each beam is illuminated through a caller-supplied ``illuminate(beam)``; it returns a bool
or an object with a ``hit`` attribute (e.g. :class:`ccisac_bs.radar.DwellResult`), so the
same scanner serves both hit criteria:

* geometric (:func:`geometric_illuminator`): the UAV's (psi_h, psi_v) lies in the beam's
  cell (eq. (12) map; the paper's Fig. 10 statistics);
* physical (:func:`physical_illuminator`): CFAR detection in that dwell plus the MUSIC
  angle gate (the live default).

Overhead accountings of one slot, side by side (:func:`overheads`):

(a) ``simulation``: the beams actually illuminated;
(b) ``paper``: eq. (over), ``q_1 = 1``, ``q_i = sum_{j<i} |I_j| + |I_i| / 2`` with the
    truncated sizes, ``q_end = sum_j |I_j| + H`` (H = hierarchical cost: 2.5 s expected
    scans, Table 2, or log2 K = 2 s);
(c) ``authors``: 1, 3.5, 7.5, 17.5 for I1..I4 and 2.5 s on a miss (docs/reference.md section 2;
    untruncated sets, (n + 1)/2 for the expected position, no charge for the 25 beams).

Beyond the paper, :func:`posterior_scan` illuminates beams in the order of a VSI posterior's mass per
cell (``vsi.VsiPosterior``), stops at the first hit and falls back to the hierarchical search once the
mass tried passes a bound; the I1 -> I4 diffusion stays the default everywhere (the tracker runs the posterior scan
with bs_node.yaml ``scan_mode: posterior``, ``tracker.SCAN_MODES``).

The mean of (b) over slots is eq. (over)'s ``sum p_i q_i``. A perfect VSI costs exactly one
beam in every accounting.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

from ccisac_msgs_py import types

from .codebook import LEVEL_ROOT, Beam, beams_per_axis

#: Eq. (13): index offsets (d_h, d_v) of the candidate sets I1..I4 around the centre beam.
DIFFUSIVE_OFFSETS: tuple[tuple[tuple[int, int], ...], ...] = (
    ((0, 0),),
    ((1, 0), (-1, 0), (0, 1), (0, -1)),
    ((1, 1), (-1, 1), (1, -1), (-1, -1)),
    tuple([(s * 2, s2 * u) for s in (1, -1) for u in (0, 1, 2) for s2 in ((1,) if u == 0 else (1, -1))]
          + [(s2 * u, s * 2) for s in (1, -1) for u in (0, 1) for s2 in ((1,) if u == 0 else (1, -1))]),
)
#: Set sizes of eq. (13) without truncation.
FULL_SET_SIZES = tuple(len(o) for o in DIFFUSIVE_OFFSETS)  # (1, 4, 4, 16)
#: Expected scans per hierarchical level: 4 children, uniform position -> (1+2+3+4)/4 (Table 2).
HIERARCHICAL_SCANS_PER_LEVEL = 2.5
#: The authors' per-stage costs (docs/reference.md section 2).
AUTHORS_STAGE_COST = {types.ScanStage.I1: 1.0, types.ScanStage.I2: 3.5, types.ScanStage.I3: 7.5,
                      types.ScanStage.I4: 17.5}


def diffusive_sets(center: Beam) -> tuple[tuple[Beam, ...], ...]:
    """Eq. (13) around ``center``, beams outside ``[1, 2^s]^2`` removed: four tuples I1..I4."""
    return _diffusive_sets(center.level, center.m_h, center.m_v)


@functools.lru_cache(maxsize=8192)
def _diffusive_sets(level: int, m_h: int, m_v: int) -> tuple[tuple[Beam, ...], ...]:
    """:func:`diffusive_sets` of the beam ``(level, m_h, m_v)``, built once per centre (immutable: the slots of a
    run share them; at most 4^6 centres per level)."""
    n = beams_per_axis(level)
    out = []
    for offsets in DIFFUSIVE_OFFSETS:
        out.append(tuple(Beam(level, m_h + dh, m_v + dv) for dh, dv in offsets
                         if 1 <= m_h + dh <= n and 1 <= m_v + dv <= n))
    return tuple(out)


def _is_hit(result) -> bool:
    if isinstance(result, bool):
        return result
    hit = getattr(result, "hit", None)
    if hit is None:
        raise TypeError(f"illuminate: expected a bool or an object with .hit, got {type(result).__name__}")
    return bool(hit)


def _estimate_psi(result) -> tuple[float, float] | None:
    """The echo direction (psi_h, psi_v) [rad] of a detecting physical dwell (the gate's estimate), else None."""
    if isinstance(result, bool) or not getattr(result, "detected", False):
        return None
    for names in (("psi_h_focused_rad", "psi_v_focused_rad"), ("psi_h_rad", "psi_v_rad")):
        if hasattr(result, names[0]) and hasattr(result, names[1]):
            return float(getattr(result, names[0])), float(getattr(result, names[1]))
    return None


@dataclass(frozen=True)
class ScanResult:
    """One slot's scan: the beam found (level s) or None, the stage, and the bookkeeping.

    ``illuminated``: every beam illuminated, in order (diffusive then hierarchical);
    ``set_sizes``: the truncated sizes |I1|..|I4|; ``sets_scanned``: how many sets were
    (partly) scanned; ``hierarchical_beams``: beams illuminated by the fallback;
    ``payload``: what ``illuminate`` returned for the hit (e.g. the DwellResult with the ESI).
    """

    level: int
    found: bool
    beam: Beam | None
    stage: types.ScanStage
    illuminated: tuple[Beam, ...]
    set_sizes: tuple[int, int, int, int]
    sets_scanned: int
    hierarchical_beams: int = 0
    payload: object = field(default=None, compare=False, repr=False)

    @property
    def beams_scanned(self) -> int:
        return len(self.illuminated)


def hierarchical_search(level: int, illuminate: Callable, start_level: int = LEVEL_ROOT):
    """Adaptive hierarchical search from ``start_level`` (4 beams) down to ``level``.

    At each level the four children of the previous level's hit are illuminated in the
    order of :meth:`Beam.children` until one hits. Returns ``(beam or None, illuminated, payload)``.

    With physical dwells (a result carrying ``detected`` and the MUSIC ``psi_h_rad, psi_v_rad``)
    the descent continues below the beam of the level that contains the echo's direction
    rather than below the beam that hit: the angle gate accepts a beam next to the UAV's cell,
    and descending below it would leave the UAV outside every child. Where the two readings
    differ and none of the first four children hits, the children of the beam that hit are
    tried too (a MUSIC outlier near its threshold), so a level costs 4 dwells or, rarely, 8.
    """
    illuminated: list[Beam] = []
    n = beams_per_axis(start_level)
    candidates = tuple(Beam(start_level, m_h, m_v) for m_v in range(1, n + 1) for m_h in range(1, n + 1))
    alternative: tuple[Beam, ...] = ()
    payload = None
    found: Beam | None = None
    for lvl in range(start_level, level + 1):
        hit_beam = None
        for beam in candidates + alternative:
            illuminated.append(beam)
            res = illuminate(beam)
            if _is_hit(res):
                hit_beam, payload = beam, res
                break
        if hit_beam is None:
            return None, illuminated, None
        found = hit_beam
        if lvl < level:
            est = _estimate_psi(payload)
            parent = Beam.from_psi(est[0], est[1], lvl) if est is not None else hit_beam
            candidates = parent.children()
            # Children of the other reading (the beam that hit), tried only if all of these fail.
            alternative = hit_beam.children() if parent != hit_beam else ()
    return found, illuminated, payload


def scan(center: Beam, illuminate: Callable, hierarchical: bool = True) -> ScanResult:
    """Diffusive scan I1 -> I4 around ``center`` (eq. (13)), then the hierarchical fallback."""
    if not isinstance(center, Beam):
        raise TypeError(f"center: expected codebook.Beam, got {type(center).__name__}")
    sets = diffusive_sets(center)
    sizes = tuple(len(s) for s in sets)
    illuminated: list[Beam] = []
    for i, cand in enumerate(sets):
        for beam in cand:
            illuminated.append(beam)
            res = illuminate(beam)
            if _is_hit(res):
                return ScanResult(center.level, True, beam, types.ScanStage(i + 1), tuple(illuminated), sizes, i + 1,
                                  0, res)
    if not hierarchical:
        return ScanResult(center.level, False, None, types.ScanStage.NONE, tuple(illuminated), sizes, 4)
    beam, h_ill, payload = hierarchical_search(center.level, illuminate)
    illuminated += h_ill
    stage = types.ScanStage.HIERARCHICAL if beam is not None else types.ScanStage.NONE
    return ScanResult(center.level, beam is not None, beam, stage, tuple(illuminated), sizes, 4, len(h_ill), payload)


#: Default bound of :func:`posterior_scan`: the posterior mass tried before the hierarchical fallback
#: (documented choice; ``ccisac-paper`` chooses it per level on the validation flights, docs/models.md
#: "Posterior-ordered scanning").
DEFAULT_POSTERIOR_MASS_BOUND = 0.9


def posterior_scan(cells, masses, level: int, illuminate: Callable, mass_bound: float = DEFAULT_POSTERIOR_MASS_BOUND,
                   hierarchical: bool = True, max_beams: int | None = None, then_diffusive: bool = False) -> ScanResult:
    """Posterior-ordered scan (beyond the paper; docs/models.md "Posterior-ordered scanning"): illuminate the beams
    of ``cells`` ((K, 2) indices (m_h, m_v) at ``level``, most probable first, e.g. ``vsi.VsiPosterior.cell_masses``)
    one by one and stop at the first hit; once the mass ``masses`` (K,) of the beams tried reaches ``mass_bound``
    (or ``max_beams`` were tried, or the cells run out) without a hit, fall back to the hierarchical search.
    ``then_diffusive``: before that fallback, the beams of eq. (13)'s I1 -> I4 around the first cell not yet
    illuminated, in eq. (13)'s order (the posterior then only reorders and extends the paper's neighbourhood: what
    the closed loop's tracking posterior does, ``vsi.ScanPosteriors``).

    The result's ``stage`` is the eq. (13) set of the hit beam around the first (most probable) cell, ``I4`` for
    a posterior hit outside those sets, ``HIERARCHICAL`` for the fallback's; ``set_sizes`` are eq. (13)'s around
    that cell, ``sets_scanned`` the posterior beams tried. Only the simulation accounting (beams illuminated)
    applies to it."""
    if not 0.0 < mass_bound <= 1.0:
        raise ValueError(f"mass_bound: expected a value in (0, 1], got {mass_bound}")
    cells = [(int(h), int(v)) for h, v in cells]
    masses = [float(m) for m in masses]
    if len(cells) != len(masses) or not cells:
        raise ValueError(f"posterior_scan: expected one mass per cell and at least one cell, got {len(cells)} cells "
                         f"and {len(masses)} masses")
    first = Beam(level, *cells[0])
    sets = diffusive_sets(first)
    sizes = tuple(len(x) for x in sets)
    stage_of = {(b.m_h, b.m_v): types.ScanStage(i + 1) for i, cand in enumerate(sets) for b in cand}
    illuminated: list[Beam] = []
    tried = 0.0
    for (m_h, m_v), p in zip(cells, masses):
        beam = Beam(level, m_h, m_v)
        illuminated.append(beam)
        res = illuminate(beam)
        if _is_hit(res):
            return ScanResult(level, True, beam, stage_of.get((m_h, m_v), types.ScanStage.I4), tuple(illuminated),
                              sizes, len(illuminated), 0, res)
        tried += p
        if tried >= mass_bound or (max_beams is not None and len(illuminated) >= max_beams):
            break
    if then_diffusive:
        lit = set((b.m_h, b.m_v) for b in illuminated)
        for i, cand in enumerate(sets):
            for beam in cand:
                if (beam.m_h, beam.m_v) in lit:
                    continue
                illuminated.append(beam)
                res = illuminate(beam)
                if _is_hit(res):
                    return ScanResult(level, True, beam, types.ScanStage(i + 1), tuple(illuminated), sizes,
                                      len(illuminated), 0, res)
    n_post = len(illuminated)
    if not hierarchical:
        return ScanResult(level, False, None, types.ScanStage.NONE, tuple(illuminated), sizes, n_post)
    beam, h_ill, payload = hierarchical_search(level, illuminate)
    illuminated += h_ill
    stage = types.ScanStage.HIERARCHICAL if beam is not None else types.ScanStage.NONE
    return ScanResult(level, beam is not None, beam, stage, tuple(illuminated), sizes, n_post, len(h_ill), payload)


def geometric_posterior_scans(pred_theta, pred_phi, true_theta, true_phi, level: int, posterior, mass_bound: float,
                              max_beams: int | None = None, then_diffusive: bool = False) -> list[ScanResult]:
    """One :func:`posterior_scan` per sample with the geometric hit (the truth's cell): the cells of ``posterior``
    (``vsi.VsiPosterior``) around the predicted ``(theta, phi)``. Angles [rad], (N,) each."""
    import numpy as np

    from ccisac_msgs_py import frames

    pt, pp, tt, tp = (np.asarray(a, dtype=float).reshape(-1) for a in (pred_theta, pred_phi, true_theta, true_phi))
    if not len(pt) == len(pp) == len(tt) == len(tp):
        raise ValueError(f"angles: expected four arrays of one length, got {len(pt)}, {len(pp)}, {len(tt)}, {len(tp)}")
    psi_h, psi_v = frames.spatial_frequencies(tt, tp)
    out = []
    for a, b, h, v in zip(pt, pp, psi_h, psi_v):
        cells, mass = posterior.cell_masses(float(a), float(b), level)
        out.append(posterior_scan(cells, mass, level, geometric_illuminator(float(h), float(v)), mass_bound,
                                  max_beams=max_beams, then_diffusive=then_diffusive))
    return out


def scan_around_angles(theta_rad: float, phi_rad: float, level: int, illuminate: Callable,
                       hierarchical: bool = True) -> ScanResult:
    """Search (VSI) or tracking (predicted MSI): the scan around the eq. (12) beam of (theta, phi) [rad]."""
    return scan(Beam.from_angles(theta_rad, phi_rad, level), illuminate, hierarchical)


# ---- hit criteria -----------------------------------------------------------------------------
def geometric_illuminator(psi_h_rad: float, psi_v_rad: float) -> Callable[[Beam], bool]:
    """Geometric hit: the UAV's (psi_h, psi_v) [rad] lies in the beam's cell (same map as eq. (12))."""
    return lambda beam: bool(beam.contains_psi(psi_h_rad, psi_v_rad))


def physical_illuminator(simulator, target, rng, stamp_ns: int = 0) -> Callable:
    """Physical hit: synthesise and process a dwell per beam (``radar.EchoSimulator.dwell``)."""
    return lambda beam: simulator.dwell(target, beam, rng, stamp_ns=stamp_ns)


# ---- overhead accountings ---------------------------------------------------------------------
def hierarchical_cost(level: int, kind: str = "expected") -> float:
    """Cost H of the hierarchical fallback: 2.5 s ("expected", Table 2) or log2 K = 2 s ("log2k")."""
    if kind == "expected":
        return HIERARCHICAL_SCANS_PER_LEVEL * level
    if kind == "log2k":
        return math.log2(4**level)
    raise ValueError(f"kind: expected 'expected' or 'log2k', got {kind!r}")


def paper_q(stage: types.ScanStage, set_sizes, level: int, kind: str = "expected") -> float:
    """Eq. (over)'s q for a slot that ended in ``stage``, with the truncated ``set_sizes``."""
    stage = types.ScanStage(stage)
    if stage == types.ScanStage.I1:
        return 1.0
    if stage in (types.ScanStage.I2, types.ScanStage.I3, types.ScanStage.I4):
        i = int(stage) - 1
        return float(sum(set_sizes[:i]) + 0.5 * set_sizes[i])
    return float(sum(set_sizes) + hierarchical_cost(level, kind))


def authors_q(stage: types.ScanStage, level: int) -> float:
    """The authors' per-slot cost (docs/reference.md section 2)."""
    stage = types.ScanStage(stage)
    return AUTHORS_STAGE_COST.get(stage, HIERARCHICAL_SCANS_PER_LEVEL * level)


@dataclass(frozen=True)
class Overheads:
    simulation: int
    paper: float
    authors: float


def overheads(result: ScanResult, hierarchical_kind: str = "expected") -> Overheads:
    """The three accountings of one slot (module docstring)."""
    return Overheads(result.beams_scanned, paper_q(result.stage, result.set_sizes, result.level, hierarchical_kind),
                     authors_q(result.stage, result.level))
