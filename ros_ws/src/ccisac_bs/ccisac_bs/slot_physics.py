"""One BS sensing slot with latency-true physics (pure Python, no rclpy): the slot core of bs_node and of the
offline closed-loop engine (docs/physics.md section 12, docs/graph.md).

:class:`SlotCore` runs the slot of one frame (a :class:`ccisac_bs.slots.Slot`: the frame's truth and VSI):

1. the slot's faults (:meth:`ccisac_bs.bs_faults.BsFaults.slot_state`: echo-loss burst, the echo simulator
   at the slot's SNR, clock jitter), the VSI/ESI synchronisation offset (:func:`ccisac_bs.tracker.sync_offset_s`)
   and the random echo loss (``echo_loss_rate``);
2. the tracker's slot (:meth:`ccisac_bs.tracker.CcIsacTracker.step`) with an ``illuminate(beam)`` that
   synthesises and processes one dwell (:meth:`ccisac_bs.radar.EchoSimulator.dwell`) per beam (with
   ``SlotCore.batch_beams``, the beams the scan will ask for next as one batch, :func:`planned_beams`: the
   same draws and results).

The draws from the BS generator keep one order, part of a seeded run: jitter, sync offset, echo loss, then
the dwells inside ``tracker.step``. With ``latency_ms = 0`` and ``beam_timing = "none"`` a seeded run is
bitwise the slot bs_node ran before the latency physics (tested against a re-implementation of it).

**Latency-true physics.** The slot of the frame captured at ``t_k`` starts at ``t_k + L``: ``L`` is the
processing latency (camera, V2EDA, transport, the scheduler's wait). ``latency_ms >= 0`` fixes it (lockstep
graph, offline engine); ``latency_ms = -1`` measures it (wall clock): the stamp clock's now minus the frame's
stamp when the slot runs. A measurement outside ``[0, MAX_MEASURED_LATENCY_S]`` (stamps not on the node's
clock: a replay, a test, a clock that steps) is not a processing latency: the slot uses 0 and counts
``latency_unmeasured``. The j-th beam the slot illuminates (0-based, in scan order: ``tracker.step`` calls
``illuminate`` once per beam) is lit at ``t_k + L + t_ssb(j)``, the start of the j-th SSB position
(:func:`ssb_start_s`, ``beam_timing``), and its echo comes from the truth at that instant plus the sync
offset: the frame's truth propagated at constant velocity (:func:`propagate`), a named simplification
(docs/physics.md section 12: its error is at most ``a_max dt^2 / 2``).
"""

from __future__ import annotations

import functools
import math
from collections import Counter
from collections.abc import Callable, Mapping, MutableMapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ccisac_msgs_py.timing import NS_PER_S, Clock

from . import resources as res
from . import scanning
from .codebook import LEVEL_ROOT, Beam, beams_per_axis
from .echo import EchoTarget
from .slots import Slot
from .tracker import SYNC_OFFSET_MODES, SlotOutcome, sync_offset_s

#: ``latency_ms`` value that asks for the measured latency (wall mode).
MEASURED_LATENCY = -1.0
#: A measured latency [s] above this is not this graph's processing latency (camera ``max_frame_age_s``
#: 0.1 s, ``vsi_wait_s`` 0.1 s, ``late_vsi_max_age_s`` 0.2 s; the default graph's p99 is ~0.3 s, README).
MAX_MEASURED_LATENCY_S = 1.0
#: Largest fixed ``latency_ms`` (bs_node parameter range).
MAX_FIXED_LATENCY_MS = 10_000.0

#: When within a slot the j-th beam is lit (:func:`ssb_start_s`):
#: ``paper``: the paper's 15 kHz numerology (Sec. III-E, eq. (22); ``resources.paper_times_ms``): the SSB beams
#: back to back, 4 symbols of 1/15 ms each, so beam j starts at ``4 j / 15`` ms, the T_sens of the j beams
#: before it (beyond 17 beams the sensing time runs on, as ``paper_times_ms`` counts it);
#: ``fr2``: 3GPP FR2 SSB case D (120 kHz; ``resources.CASE_D_FIRST_SYMBOLS``, docs/reference.md section 3): beam j
#: at the first symbol of SSB ``j mod 64`` of half-frame ``j // 64`` (``resources.fr2_times`` counts the same);
#: ``none``: every beam at the slot start (the model before the latency physics).
BEAM_TIMINGS = ("paper", "fr2", "none")
#: The default: the paper's numerology, the T_sens of the paper's own comparisons (Table 2 and Fig. 11 work in
#: it, and ``SlotResources`` reports it first); it is also the slower one (267 us per beam vs 35.7 us in FR2),
#: so it bounds the beam-to-beam motion from above. bs_node.yaml ``beam_timing``.
DEFAULT_BEAM_TIMING = "paper"

#: Prefixes of bs_node's physics parameters (``physics_config``'s stages).
PHYSICS_PREFIXES = ("echo.", "radar.", "music.", "codebook.", "scan.")


# ---- beam instants ----------------------------------------------------------------------------
def _fr2_ssb_starts_s() -> tuple[float, ...]:
    """Start [s] of each of the 64 case-D SSBs from the start of its half-frame (real symbol durations)."""
    starts = np.concatenate([[0.0], np.cumsum(res.fr2_symbol_durations_s())])
    return tuple(float(starts[f]) for f in res.CASE_D_FIRST_SYMBOLS)


#: Start [s] of case-D SSB i (0..63) within its half-frame.
FR2_SSB_STARTS_S = _fr2_ssb_starts_s()
#: Duration [s] of one SSB beam in the paper's numerology (4 symbols of 1/15 ms).
PAPER_SSB_S = res.SYMBOLS_PER_SSB * res.PAPER_SYMBOL_MS * 1e-3
#: Half-frame [s].
HALF_FRAME_S = res.HALF_FRAME_MS * 1e-3


def ssb_start_s(j: int, timing: str = DEFAULT_BEAM_TIMING) -> float:
    """Start [s] of the j-th beam (0-based) of a slot from the slot start, in ``timing`` (:data:`BEAM_TIMINGS`)."""
    if isinstance(j, bool) or not isinstance(j, (int, np.integer)) or j < 0:
        raise ValueError(f"j: expected a beam index >= 0, got {j!r}")
    if timing == "paper":
        return int(j) * PAPER_SSB_S
    if timing == "fr2":
        half, i = divmod(int(j), res.FR2_L_MAX)
        return half * HALF_FRAME_S + FR2_SSB_STARTS_S[i]
    if timing == "none":
        return 0.0
    raise ValueError(f"beam timing: expected one of {BEAM_TIMINGS}, got {timing!r}")


def propagate(position_enu_m, velocity_enu_mps, dt_s: float) -> np.ndarray:
    """Position [m] ``dt_s`` [s] after (before, if negative) the one given, at constant velocity.

    The named simplification of the latency physics (docs/physics.md section 12): the true position differs
    by at most ``max_accel dt^2 / 2`` (trajectories' acceleration limit), the velocity by ``max_accel |dt|``."""
    return np.asarray(position_enu_m, dtype=float) + dt_s * np.asarray(velocity_enu_mps, dtype=float)


# ---- the beams a scan will light next (batched dwells) ----------------------------------------
#: Most dwells synthesised as one batch: a batch ends at its first detection (a sidelobe detection next to
#: the UAV is common) and the dwells after it are drawn again, and larger arrays lose the cache (measured on
#: the 2-core VM, docs/perf.md section 7: 8 beams per batch cost more than 8 dwells one at a time).
MAX_BATCH_BEAMS = 4


@functools.lru_cache(maxsize=8192)
def _diffusive_runs(center: Beam) -> tuple[tuple[Beam, ...], tuple[int, ...]]:
    """The diffusive scan of ``center`` flattened (I1..I4, eq. (13)) and, per position, where its set ends."""
    flat, ends = [], []
    for cand in scanning.diffusive_sets(center):
        flat += cand
        ends += [len(flat)] * len(cand)
    return tuple(flat), tuple(ends)


def planned_beams(beam: Beam, first: Beam, j: int) -> list[Beam]:
    """``beam`` (the ``j``-th of the slot, ``first`` the slot's first) and the beams ``scanning.scan`` lights
    after it while they miss, to the end of its candidate set: the rest of its diffusive set (eq. (13)) around
    ``first``, or of its hierarchical level (the root beams, or the four children of its parent, in
    ``Beam.children`` order). A prediction only: the slot core checks every beam the scan asks for against it
    (a scan that leaves it gets the draws of the unused dwells back), so it decides speed, never results."""
    if beam.level == LEVEL_ROOT:
        cands = _root_beams()
    else:
        flat, ends = _diffusive_runs(first)
        if j < len(flat) and flat[j] == beam and first.level == beam.level:
            return list(flat[j:ends[j]])
        cands = beam.parent().children()
    if beam not in cands:
        return [beam]
    return list(cands[cands.index(beam):])


@functools.lru_cache(maxsize=1)
def _root_beams() -> tuple[Beam, ...]:
    """The root level's beams in ``scanning.hierarchical_search``'s order (``m_v`` major)."""
    n = beams_per_axis(LEVEL_ROOT)
    return tuple(Beam(LEVEL_ROOT, m_h, m_v) for m_v in range(1, n + 1) for m_h in range(1, n + 1))


# ---- configuration ----------------------------------------------------------------------------
@dataclass(frozen=True)
class SlotPhysicsConfig:
    """The slot core's parameters (bs_node.yaml; the defaults are its values, pinned by test).

    ``latency_ms``: processing latency L [ms] (>= 0), or :data:`MEASURED_LATENCY` (-1: measured on the stamp
    clock); ``beam_timing``: :data:`BEAM_TIMINGS`; ``sync_offset_mode`` / ``sync_offset_max_s``: the VSI/ESI
    offset of the robustness study (``tracker.sync_offset_s``); ``echo_loss_rate``: P(a slot's echo is lost).
    """

    latency_ms: float = MEASURED_LATENCY
    beam_timing: str = DEFAULT_BEAM_TIMING
    sync_offset_mode: str = "none"
    sync_offset_max_s: float = 0.0166667
    echo_loss_rate: float = 0.0

    def __post_init__(self) -> None:
        lat = self.latency_ms
        if not (isinstance(lat, (int, float)) and math.isfinite(lat)
                and (lat == MEASURED_LATENCY or 0.0 <= lat <= MAX_FIXED_LATENCY_MS)):
            raise ValueError(f"latency_ms: expected -1 (measured) or 0..{MAX_FIXED_LATENCY_MS:g} ms, got {lat!r}")
        if self.beam_timing not in BEAM_TIMINGS:
            raise ValueError(f"beam_timing: expected one of {BEAM_TIMINGS}, got {self.beam_timing!r}")
        if self.sync_offset_mode not in SYNC_OFFSET_MODES:
            raise ValueError(f"sync_offset_mode: expected one of {SYNC_OFFSET_MODES}, got {self.sync_offset_mode!r}")
        if not 0.0 <= self.sync_offset_max_s <= 1.0:
            raise ValueError(f"sync_offset_max_s: expected 0..1 s, got {self.sync_offset_max_s!r}")
        if not 0.0 <= self.echo_loss_rate <= 1.0:
            raise ValueError(f"echo_loss_rate: expected 0..1, got {self.echo_loss_rate!r}")

    @property
    def measured(self) -> bool:
        return self.latency_ms == MEASURED_LATENCY

    @classmethod
    def from_parameters(cls, p: Mapping) -> SlotPhysicsConfig:
        """From bs_node's parameter values (the keys of the fields)."""
        return cls(float(p["latency_ms"]), str(p["beam_timing"]), str(p["sync_offset_mode"]),
                   float(p["sync_offset_max_s"]), float(p["echo_loss_rate"]))


class BsParameterError(ValueError):
    """A bs_node parameter that cannot build the BS (the message names it)."""


@dataclass
class BsSide:
    """The BS of one run, built from bs_node's parameters (:func:`bs_from_parameters`): physics, predictor,
    echo simulator, fault plan, tracker, the seeded generator of the echo noise and the faults, the slot config."""

    physics: object
    method: object
    predictor: object
    sim: object
    faults: object
    tracker: object
    rng: np.random.Generator
    config: SlotPhysicsConfig


def load_predictor(p: Mapping):
    """bs_node's tracking predictor (``models.robust.Predictor``: ``method``, ``weights_dir``,
    ``min_vision_score``); :class:`BsParameterError` when its weights cannot be loaded."""
    from ccisac_msgs_py.types import Method

    from .models.robust import Predictor

    try:
        return Predictor.from_weights(Method.from_cli_name(p["method"]), p["weights_dir"] or None,
                                      min_vision_score=float(p["min_vision_score"]))
    except (FileNotFoundError, ValueError) as exc:
        raise BsParameterError(f"parameter 'weights_dir': cannot load the {p['method']} weights: {exc}") from None


def load_scan_posteriors(p: Mapping):
    """The ``vsi.ScanPosteriors`` of ``scan_mode: posterior`` from ``weights_dir`` ('' = the shipped weights):
    ``vsi_posterior.json`` (SEARCH) and ``vsi_posterior_track.json`` (TRACK / LOST), checked for the level and the
    method; :class:`BsParameterError` naming what cannot be loaded."""
    from .models.weights import default_weights_dir
    from .training.vsi_posterior import POSTERIOR_NAME, TRACK_POSTERIOR_NAME, load_posterior, load_track_posteriors
    from .vsi import ScanPosteriors

    def path(name):
        return Path(p["weights_dir"]) / f"{name}.json" if p["weights_dir"] else (
            default_weights_dir(name) / f"{name}.json")

    try:
        search = load_posterior(path(POSTERIOR_NAME))
        track = load_track_posteriors(path(TRACK_POSTERIOR_NAME))
        post = ScanPosteriors(search["posterior"], search["mass_bound"],
                              {m: (v["posterior"], v["mass_bound"]) for m, v in track.items()})
        post.check(int(p["codebook.level"]), str(p["method"]))
    except (FileNotFoundError, ValueError) as exc:
        raise BsParameterError(f"parameter 'scan_mode' posterior: {exc}") from None
    return post


def bs_from_parameters(p: Mapping, predictor=None) -> BsSide:
    """bs_node's BS from its parameter values ``p`` (every bs_node.yaml key), in bs_node's construction order;
    :class:`BsParameterError` naming a bad parameter. ``predictor``: one :func:`load_predictor` built for the
    same ``method`` / ``weights_dir`` / ``min_vision_score`` (it keeps no state between calls: a run may reuse
    another's), None: loaded here."""
    from ccisac_msgs_py.types import Method

    from .bs_faults import BsFaults
    from .physics_config import physics_config_from_parameters
    from .radar import EchoSimulator
    from .tracker import DEFAULT_SCAN_MODE, SCAN_MODES, CcIsacTracker, TrackerConfig

    try:
        physics = physics_config_from_parameters({k: v for k, v in p.items() if k.startswith(PHYSICS_PREFIXES)})
    except (ValueError, TypeError) as exc:
        raise BsParameterError(f"physics parameters: {exc}") from None
    method = Method.from_cli_name(p["method"])
    if predictor is None:
        predictor = load_predictor(p)
    elif predictor.method is not method or predictor.min_vision_score != float(p["min_vision_score"]):
        raise BsParameterError(f"predictor: built for {predictor.method.cli_name} / min_vision_score "
                               f"{predictor.min_vision_score}, the parameters say {p['method']} / "
                               f"{p['min_vision_score']}")
    sim = EchoSimulator(physics)
    try:
        faults = BsFaults(p, physics, sim)
        config = SlotPhysicsConfig.from_parameters(p)
    except ValueError as exc:
        raise BsParameterError(str(exc)) from None
    scan_mode = str(p.get("scan_mode", DEFAULT_SCAN_MODE))
    if scan_mode not in SCAN_MODES:
        raise BsParameterError(f"parameter 'scan_mode': expected one of {SCAN_MODES}, got {scan_mode!r}")
    posteriors = load_scan_posteriors(p) if scan_mode == "posterior" else None
    tracker = CcIsacTracker(TrackerConfig(level=physics.codebook.level, method=method, scan_mode=scan_mode),
                            predictor, posteriors)
    return BsSide(physics, method, predictor, sim, faults, tracker, np.random.default_rng(int(p["seed"])), config)


# ---- the slot ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class SlotRun:
    """One slot as the core ran it: the tracker's outcome (the four records), the echo-loss flags, the latency
    L [s] used, and every beam lit with its instant [s] after the frame's capture (L + t_ssb(j) + offset)."""

    outcome: SlotOutcome
    echo_lost: bool
    burst: bool
    latency_s: float
    lit: tuple = field(default=(), repr=False)  # ((Beam, instant after capture [s]), ...) in scan order


class SlotCore:
    """Runs the slots of one BS (module docstring). ``stamp_clock``: the clock of the frame stamps (its
    ``now_ns`` is read for the measured latency only; None: a measured latency is always 0); ``counters``:
    the node's counters (the fault plan records into them; ``latency_unmeasured`` counted here)."""

    #: Light the beams a scan will ask for next, after a slot's first, as one batch (:func:`planned_beams`,
    #: ``EchoSimulator.dwells``: the same draws, maps and decisions as one dwell per beam). Off by default:
    #: measured on the 2-core VM it does not pay (docs/perf.md section 7: the dwells are bound by their noise
    #: draws and array arithmetic, not by Python overhead, and a batch ends at the first sidelobe detection).
    batch_beams = False

    def __init__(self, bs: BsSide, stamp_clock: Clock | Callable[[], int] | None = None,
                 counters: MutableMapping[str, int] | None = None):
        self.bs = bs
        self.config = bs.config
        self._now_ns = stamp_clock.now_ns if hasattr(stamp_clock, "now_ns") else stamp_clock
        self.counters: MutableMapping[str, int] = Counter() if counters is None else counters
        self._fixed_latency_s = None if self.config.measured else self.config.latency_ms * 1e-3
        timing = self.config.beam_timing
        #: t_ssb(j) [s] of the first beams (one slot illuminates at most 25 + 8 s of them; beyond: computed).
        self._ssb = tuple(ssb_start_s(j, timing) for j in range(128))

    @property
    def tracker(self):
        return self.bs.tracker

    def latency_s(self, stamp_ns: int) -> float:
        """L [s] of the slot of ``stamp_ns``: the fixed one, or now minus the stamp on the stamp clock."""
        if self._fixed_latency_s is not None:
            return self._fixed_latency_s
        if self._now_ns is None:
            return 0.0
        lat = (int(self._now_ns()) - int(stamp_ns)) / NS_PER_S
        if not 0.0 <= lat <= MAX_MEASURED_LATENCY_S:
            self.counters["latency_unmeasured"] += 1
            return 0.0
        return lat

    def _ssb_s(self, j: int) -> float:
        return self._ssb[j] if j < len(self._ssb) else ssb_start_s(j, self.config.beam_timing)

    def run(self, slot: Slot) -> SlotRun:
        """Run the slot of ``slot`` (its faults, offsets, losses, the tracker's scan with one dwell per beam)."""
        bs, cfg = self.bs, self.config
        stamp = slot.stamp_ns
        latency = self.latency_s(stamp)
        # The order of the draws from bs.rng is part of a seeded run: jitter, sync offset, echo loss, dwells.
        burst, sim, jitter = bs.faults.slot_state(stamp, bs.rng, self.counters)
        dt = sync_offset_s(cfg.sync_offset_mode, cfg.sync_offset_max_s, bs.rng) + jitter
        p0 = np.asarray(slot.truth.position_enu_m, dtype=float)
        v = slot.truth.velocity_enu_mps
        v0 = np.asarray(v, dtype=float)
        rng = bs.rng
        # planned_beams follows eq. (13)'s order: no batches for a posterior scan (a tracker without cfg: diffusive)
        diffusive = getattr(getattr(bs.tracker, "cfg", None), "scan_mode", "diffusive") == "diffusive"
        lit: list = []
        cache: list = [None, None]  # (instant [s], EchoTarget) of the last beam: equal instants share the target
        # Batched results of the beams predicted to come next: (beam, result, the generator's state after the
        # dwell before it: where the draws of a result not used are given back from).
        pending: list = []

        def target_at(t):
            if cache[0] != t or cache[1] is None:
                cache[0], cache[1] = t, EchoTarget.from_enu(p0 + t * v0, v)
            return cache[1]

        def illuminate(beam):
            j = len(lit)
            t = dt + (latency + self._ssb_s(j))  # beam j: capture + L + t_ssb(j), shifted by the offset
            lit.append((beam, t))
            if pending:
                b, res, state_before = pending.pop(0)
                if b == beam:
                    return res
                give_back(state_before)
            if j == 0 or not (self.batch_beams and getattr(sim, "batched", False) and diffusive):  # a first beam
                return sim.dwell(target_at(t), beam, rng, stamp_ns=stamp)
            plan = planned_beams(beam, lit[0][0], j)[:MAX_BATCH_BEAMS]
            if len(plan) == 1:
                return sim.dwell(target_at(t), beam, rng, stamp_ns=stamp)
            instants = np.array([dt + (latency + self._ssb_s(j + i)) for i in range(len(plan))])
            targets = EchoTarget.many_from_enu(p0[None, :] + instants[:, None] * v0[None, :], v)
            out = sim.dwells(targets, plan, rng, stamp)
            pending.extend((plan[i], out[i][0], out[i - 1][1]) for i in range(1, len(out)))
            return out[0][0]

        def give_back(state_after_last_used):
            """The draws of the batched dwells not used go back to the generator."""
            pending.clear()
            rng.bit_generator.state = state_after_last_used

        lost = burst or (cfg.echo_loss_rate > 0 and rng.random() < cfg.echo_loss_rate)
        out = bs.tracker.step(stamp, slot.vsi, illuminate, echo_lost=lost)
        if pending:  # the scan stopped before the batched dwells it did not use: give back their draws
            give_back(pending[0][2])
        return SlotRun(out, bool(lost), bool(burst), latency, tuple(lit))
