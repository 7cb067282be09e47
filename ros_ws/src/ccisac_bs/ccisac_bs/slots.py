"""The BS slot scheduler: when the sensing slot of a frame runs, and with which VSI (pure Python, no rclpy).

One slot per frame, keyed by the frame's stamp [ns] (the capture time). Truths (``/ccisac/truth``)
and VSIs (``/ccisac/vsi``) arrive on their own; the rules (bs_node's docstring, docs/graph.md):

* the slot of frame k runs when the VSI of frame k is here, when the VSI of a later frame is here,
  or ``vsi_wait_s`` [s] after the truth of frame k arrived (vision missing, counted ``vsi_missing``:
  the tracker falls back to Echo-only). Slots run in frame order, each at most once;
* a truth at or before the last slot's stamp, or one already waiting, is dropped
  (``stale_or_duplicate_truth``); at most ``truth_buffer`` truths wait, the oldest is dropped first
  (``truth_overflow``); at most ``truth_buffer`` VSIs wait for their truth (the oldest dropped, not counted);
* a VSI at or before the last slot's stamp is late (``late_vsi``): the newest valid one is kept. A slot
  without a VSI of its own, while no target is known (IDLE / LOST), searches around it if it is at most
  ``late_vsi_max_age_s`` [s] older than the slot (``late_vsi_used``; the direction moves well under one
  beam in that time: coherence time, paper Sec. III-D); otherwise a BS without history would stay idle
  as long as the camera lags.

The scheduler takes a clock (``ccisac_msgs_py.timing``: deadlines [ns] on it), the slot runner
``run_slot(Slot)`` (called in order, from inside :meth:`SlotScheduler.add_truth`, :meth:`add_vsi` and
:meth:`poll`) and ``phase()``, the tracker's phase as each slot is about to run. :meth:`next_deadline`
says when :meth:`poll` must be called next (the node's ``DeadlineTimer``).
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Callable, MutableMapping
from dataclasses import dataclass

from ccisac_msgs_py.timing import Clock, StampJoin, seconds_to_ns
from ccisac_msgs_py.types import VSI, Phase, UAVTruth

#: Phases in which no target is known: a slot without a VSI of its own may search around a late one.
NO_TARGET_PHASES = (Phase.IDLE, Phase.LOST)
#: Parts of a slot in the stamp join.
TRUTH, VISION = "truth", "vsi"


@dataclass(frozen=True)
class SlotConfig:
    """``vsi_wait_s`` [s], ``late_vsi_max_age_s`` [s] (0 = never use a late VSI), ``truth_buffer`` [frames]."""

    vsi_wait_s: float
    late_vsi_max_age_s: float
    truth_buffer: int

    def __post_init__(self) -> None:
        if self.vsi_wait_s < 0 or self.late_vsi_max_age_s < 0:
            raise ValueError(f"SlotConfig: expected waits >= 0 s, got {self.vsi_wait_s}, {self.late_vsi_max_age_s}")
        if self.truth_buffer < 1:
            raise ValueError(f"SlotConfig.truth_buffer: expected >= 1, got {self.truth_buffer}")


@dataclass(frozen=True)
class Slot:
    """One slot to run: the frame's stamp [ns], its truth, and the VSI to use (None: vision missing).
    ``late``: the VSI is a late one of an earlier frame (a search around it)."""

    stamp_ns: int
    truth: UAVTruth
    vsi: VSI | None
    late: bool = False


class SlotScheduler:
    """Decides which slots run, in frame order (module docstring); counts into ``counters``."""

    def __init__(
        self,
        config: SlotConfig,
        clock: Clock,
        run_slot: Callable[[Slot], None],
        phase: Callable[[], Phase],
        counters: MutableMapping[str, int] | None = None,
    ):
        self.config = config
        self.clock = clock
        self.run_slot = run_slot
        self.phase = phase
        self.counters: MutableMapping[str, int] = Counter() if counters is None else counters
        self.late_vsi_max_age_ns = seconds_to_ns(config.late_vsi_max_age_s)
        self.late_vsi: VSI | None = None  # the newest valid VSI that arrived after its slot
        self._join = StampJoin(
            (TRUTH, VISION), config.truth_buffer, clock, wait_s=config.vsi_wait_s, deadline_parts=(TRUTH,),
            on_overflow=self._on_overflow,
        )

    def retune(self, vsi_wait_s: float | None = None, late_vsi_max_age_s: float | None = None) -> None:
        """New waits [s] (None: unchanged), between two slots (run-time parameters of bs_node): they hold for
        every slot that runs from now on, the deadlines of the slots already waiting included
        (``ccisac_msgs_py.timing.StampJoin.set_wait_s``). ``ValueError`` for a negative wait, nothing changed."""
        config = dataclasses.replace(
            self.config,
            vsi_wait_s=self.config.vsi_wait_s if vsi_wait_s is None else float(vsi_wait_s),
            late_vsi_max_age_s=self.config.late_vsi_max_age_s if late_vsi_max_age_s is None
            else float(late_vsi_max_age_s),
        )
        self._join.set_wait_s(config.vsi_wait_s)
        self.config = config
        self.late_vsi_max_age_ns = seconds_to_ns(config.late_vsi_max_age_s)

    @property
    def last_slot_ns(self) -> int | None:
        """Stamp [ns] of the last slot run (None before the first)."""
        return self._join.released_ns

    @property
    def waiting_truths(self) -> int:
        return self._join.count(TRUTH)

    def _on_overflow(self, part: str, _stamp_ns: int) -> None:
        if part == TRUTH:
            self.counters["truth_overflow"] += 1

    # --- inputs ---------------------------------------------------------------------------------------
    def add_truth(self, truth: UAVTruth) -> None:
        """A frame's truth: stored (or dropped as stale / duplicate), then every ready slot runs."""
        stamp = truth.stamp_ns
        if self._join.is_stale(stamp) or self._join.has(TRUTH, stamp):
            self.counters["stale_or_duplicate_truth"] += 1
            return
        self._run_ready(self._join.add(TRUTH, stamp, truth))

    def add_vsi(self, vsi: VSI) -> None:
        """A frame's VSI: kept as late if its slot already ran, else stored; then every ready slot runs."""
        if self._join.is_stale(vsi.stamp_ns):
            self.counters["late_vsi"] += 1
            if vsi.valid and (self.late_vsi is None or vsi.stamp_ns > self.late_vsi.stamp_ns):
                self.late_vsi = vsi
            return
        self._run_ready(self._join.add(VISION, vsi.stamp_ns, vsi))

    def poll(self) -> None:
        """Run the slots whose ``vsi_wait_s`` expired (the deadline timer's callback)."""
        self._run_ready(None)

    def next_deadline(self) -> int | None:
        """Instant [ns] at which the oldest waiting slot stops waiting for its VSI; None when none waits."""
        oldest = self._join.oldest(TRUTH)
        return None if oldest is None else self._join.deadline(oldest)

    # --- slots ----------------------------------------------------------------------------------------
    def _run_ready(self, done: tuple[UAVTruth, VSI] | None) -> None:
        """Run, in frame order, every waiting slot that is ready; ``done``: a frame whose truth and VSI just
        met (it left the join; every older waiting slot is ready, since a later VSI is here)."""
        now = self.clock.now_ns()
        while True:
            oldest = self._join.oldest(TRUTH)
            if done is not None and (oldest is None or oldest > done[0].stamp_ns):
                truth, vsi = done
                done = None
                self.run_slot(Slot(truth.stamp_ns, truth, vsi))
                continue
            if oldest is None:
                return
            newest_vsi = self._join.newest(VISION)
            later_vsi = done is not None or (newest_vsi is not None and newest_vsi > oldest)
            if not later_vsi and now < self._join.deadline(oldest):
                return
            truth = self._join.pop(oldest)[TRUTH]
            self.counters["vsi_missing"] += 1
            late = self._late_vsi_for_search(oldest)
            self.run_slot(Slot(oldest, truth, late, late=late is not None))

    def _late_vsi_for_search(self, stamp_ns: int) -> VSI | None:
        """The kept late VSI, if no target is known and it is at most ``late_vsi_max_age_s`` older."""
        late = self.late_vsi
        if late is None or self.phase() not in NO_TARGET_PHASES:
            return None
        if not 0 <= stamp_ns - late.stamp_ns <= self.late_vsi_max_age_ns:
            return None
        self.counters["late_vsi_used"] += 1
        return late
