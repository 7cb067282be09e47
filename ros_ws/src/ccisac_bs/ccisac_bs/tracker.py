"""The CC-ISAC state machine of the BS, one sensing slot per camera frame (paper Sec. III).

Pure Python (no rclpy): ``bs_node`` and the offline study drive the same object.

Phases (``ccisac_msgs_py.types.Phase``) and what a slot does in each::

    IDLE   no target known. With a valid VSI: a SEARCH slot (Task B). Without: nothing is
           illuminated (vision is the airspace monitor; the BS spends no beams).
    SEARCH diffusive scan I1 -> I4 around the VSI's beam (eq. (12)-(13)), then the adaptive
           hierarchical fallback (``scanning.scan``). Found -> TRACK, else back to IDLE.
           (``scan_mode: posterior``, beyond the paper: every scan is ``scanning.posterior_scan``
           instead, see :data:`SCAN_MODES`.)
    TRACK  Task C: the predictor (MMFE by default, or a baseline) turns the last P (VSI, ESI)
           pairs and the current VSI into the predicted angle; the same scan runs around its
           beam. Missing or unreliable vision -> the predictor falls back to Echo-only from the
           history ESI (Sec. V-B). Found -> TRACK (the new ESI joins the history), else LOST.
    LOST   re-search: with a valid VSI a SEARCH slot; without, the history (Echo-only) still
           predicts for ``lost_slots_before_idle`` slots (hierarchical fallback included), then IDLE.

The slot's illumination is a callable ``illuminate(beam) -> DwellResult | bool`` supplied by
the caller: the BS synthesises each beam's echo from the UAV's *true* state at that instant
(never from the VSI), so what the scan finds is physics, not vision.
"""

from __future__ import annotations

import dataclasses
import functools
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from ccisac_msgs_py import frames
from ccisac_msgs_py.types import ESI, MSI, VSI, BeamDecision, Method, Phase, ScanStage, SlotResources

from .codebook import Beam
from .resources import slot_resources
from .scanning import ScanResult, posterior_scan, scan_around_angles

#: Slots a lost track keeps predicting from the echo history before giving up (documented
#: choice: 3 frames = 0.1 s at 30 fps, shorter than the coherence time of s <= 5 at 100 m).
DEFAULT_LOST_SLOTS_BEFORE_IDLE = 3


#: How a slot scans (bs_node.yaml ``scan_mode``): ``diffusive``: eq. (13)'s I1 -> I4 around the beam of the VSI /
#: predicted MSI, then the hierarchical fallback (the paper's scan, the default); ``posterior``: beyond the paper,
#: ``scanning.posterior_scan`` in the order of a posterior's mass per cell (``vsi.ScanPosteriors``: the VSI's in a
#: SEARCH slot, the predictor's in a TRACK / LOST slot; docs/models.md "Posterior-ordered scanning").
SCAN_MODES = ("diffusive", "posterior")
#: The default scan mode: the paper's.
DEFAULT_SCAN_MODE = "diffusive"


#: VSI/ESI synchronisation offsets of the robustness study (paper Sec. VI-B, docs/reference.md section 2).
SYNC_OFFSET_MODES = ("none", "delay", "random", "advance")


def sync_offset_s(mode: str, max_offset_s: float, rng) -> float:
    """Echo instant minus frame instant [s]: delay [-t, 0], random [-t, t], advance [0, t], none 0."""
    t = float(max_offset_s)
    if mode == "delay":
        return -rng.uniform(0.0, t)
    if mode == "advance":
        return rng.uniform(0.0, t)
    if mode == "random":
        return rng.uniform(-t, t)
    if mode == "none":
        return 0.0
    raise ValueError(f"sync offset mode: expected one of {SYNC_OFFSET_MODES}, got {mode!r}")


@functools.lru_cache(maxsize=512)
def _resources_of(beams: int) -> SlotResources:
    """``resources.slot_resources(beams)`` at stamp 0, computed once per beam count (both numerologies)."""
    return slot_resources(beams, 0)


def resources_of_slot(beams: int, stamp_ns: int) -> SlotResources:
    """``resources.slot_resources(beams, stamp_ns)`` from the per-count table (the same values; the FR2 symbol
    table is not rebuilt every slot)."""
    return dataclasses.replace(_resources_of(int(beams)), stamp_ns=stamp_ns)


@dataclass(frozen=True)
class TrackerConfig:
    """Level s of the codebook, history length P, the tracking predictor's method, and the scan mode
    (:data:`SCAN_MODES`)."""

    level: int = 4
    history: int = 6
    method: Method = Method.MMFE
    lost_slots_before_idle: int = DEFAULT_LOST_SLOTS_BEFORE_IDLE
    scan_mode: str = DEFAULT_SCAN_MODE

    def __post_init__(self) -> None:
        if not 2 <= self.level <= 6:
            raise ValueError(f"TrackerConfig.level: expected 2..6, got {self.level}")
        if self.history < 1:
            raise ValueError(f"TrackerConfig.history: expected >= 1, got {self.history}")
        if self.lost_slots_before_idle < 0:
            raise ValueError(f"TrackerConfig.lost_slots_before_idle: expected >= 0, got {self.lost_slots_before_idle}")
        if self.scan_mode not in SCAN_MODES:
            raise ValueError(f"scan_mode: expected one of {SCAN_MODES}, got {self.scan_mode!r}")


@dataclass(frozen=True)
class SlotOutcome:
    """What one slot produced: the four published records and the scan behind them."""

    beam: BeamDecision
    esi: ESI
    msi: MSI
    resources: SlotResources
    scan: ScanResult | None
    next_phase: Phase


class CcIsacTracker:
    """Search / track / lost state machine over a codebook level, with a pluggable predictor.

    ``predictor``: an object with ``predict_one(vsi_hist, esi_hist, vsi_now) ->
    (theta, phi, Method, fallback, valid)`` (``ccisac_bs.models.robust.Predictor``). ``posteriors``: the
    ``vsi.ScanPosteriors`` of ``scan_mode: posterior`` (required there, unused by the default ``diffusive``).
    """

    def __init__(self, cfg: TrackerConfig, predictor, posteriors=None) -> None:
        if cfg.scan_mode == "posterior" and posteriors is None:
            raise ValueError("scan_mode 'posterior': expected the scan posteriors (vsi.ScanPosteriors), got None")
        self.cfg = cfg
        self.predictor = predictor
        self.posteriors = posteriors
        self.phase = Phase.IDLE
        self.history: deque[tuple[VSI, ESI]] = deque(maxlen=cfg.history)
        self.lost_slots = 0
        self.last_beam = Beam(cfg.level, 1, 1)

    def reset(self) -> None:
        """Forget the track (e.g. a BS restart): back to IDLE with an empty history."""
        self.phase = Phase.IDLE
        self.history.clear()
        self.lost_slots = 0

    def _padded_history(self) -> tuple[list[VSI], list[ESI]]:
        """The last P pairs, oldest first; missing steps as invalid pairs (the predictor imputes them)."""
        pairs = list(self.history)
        pad = self.cfg.history - len(pairs)
        stamp = pairs[0][0].stamp_ns if pairs else 0
        blank = (VSI(stamp, False), ESI(stamp, False))
        pairs = [blank] * pad + pairs
        return [v for v, _ in pairs], [e for _, e in pairs]

    def _scan(self, theta: float, phi: float, illuminate: Callable, msi: MSI | None = None) -> ScanResult:
        """The slot's scan around ``(theta, phi)`` [rad]: the VSI's (``msi`` None, SEARCH) or the predicted MSI's."""
        level = self.cfg.level
        if self.cfg.scan_mode == "diffusive":
            return scan_around_angles(theta, phi, level, illuminate)
        if msi is None:
            cells, mass, bound = self.posteriors.search_cells(theta, phi, level)
            return posterior_scan(cells, mass, level, illuminate, bound)
        cells, mass, bound = self.posteriors.track_cells(theta, phi, level, self.cfg.method.cli_name, msi.fallback)
        return posterior_scan(cells, mass, level, illuminate, bound,
                              then_diffusive=self.posteriors.track_then_diffusive)

    def step(self, stamp_ns: int, vsi: VSI | None, illuminate: Callable, *, echo_lost: bool = False) -> SlotOutcome:
        """Run one sensing slot at frame ``stamp_ns``.

        ``vsi``: the frame's VSI, or None when it did not arrive in time. ``echo_lost``: the
        slot's echo is lost after the scan (fault injection, paper Sec. VI-B "few/many lost"):
        the beam is still found, but no ESI enters the history.
        """
        vsi = vsi if vsi is not None else VSI(stamp_ns, False)
        slot_phase = self.phase
        msi = MSI(stamp_ns, False)
        result: ScanResult | None = None

        if self.phase in (Phase.IDLE, Phase.LOST) and vsi.valid:
            slot_phase = Phase.SEARCH
            msi = MSI(stamp_ns, True, Method.VISION_ONLY, vsi.theta_rad, vsi.phi_rad)
            result = self._scan(vsi.theta_rad, vsi.phi_rad, illuminate)
        elif self.phase in (Phase.TRACK, Phase.LOST) and self.history:
            vh, eh = self._padded_history()
            theta, phi, method, fallback, valid = self.predictor.predict_one(vh, eh, vsi)
            if valid:  # an extrapolation past the zenith still names a beam: as a real direction (eq. (6))
                theta, phi = frames.physical_direction(theta, phi)
                msi = MSI(stamp_ns, True, method, theta, phi, fallback)
                result = self._scan(theta, phi, illuminate, msi)

        found = result is not None and result.found
        esi = ESI(stamp_ns, False)
        if found:
            payload = result.payload
            esi_payload = getattr(payload, "esi", None)
            if esi_payload is not None and esi_payload.valid and not echo_lost:
                esi = esi_payload
            self.last_beam = result.beam
            if slot_phase is Phase.SEARCH:
                self.history.clear()
            self.history.append((vsi, esi))
            self.phase = Phase.TRACK
            self.lost_slots = 0
        elif slot_phase is Phase.SEARCH:
            self.phase = Phase.IDLE if not self.history else Phase.LOST
        elif slot_phase in (Phase.TRACK, Phase.LOST):
            self.history.append((vsi, esi))
            self.lost_slots += 1
            self.phase = Phase.LOST if self.lost_slots <= self.cfg.lost_slots_before_idle else Phase.IDLE
            if self.phase is Phase.IDLE:
                self.history.clear()

        beams = result.beams_scanned if result is not None else 0
        beam = (
            result.beam
            if found
            else (Beam.from_angles(msi.theta_rad, msi.phi_rad, self.cfg.level) if msi.valid else self.last_beam)
        )
        decision = BeamDecision(
            stamp_ns,
            self.cfg.level,
            beam.m_h,
            beam.m_v,
            beams,
            slot_phase,
            found,
            result.stage if result is not None else ScanStage.NONE,
        )
        return SlotOutcome(decision, esi, msi, resources_of_slot(beams, stamp_ns), result, self.phase)
