"""``bs_node``: the ISAC base station. One sensing slot per camera frame (paper Sec. III).

Wiring only; the algorithm is :class:`ccisac_bs.tracker.CcIsacTracker` (search / track /
lost), the physics :class:`ccisac_bs.radar.EchoSimulator` (eq. (1) echoes, range-Doppler,
CFAR, MUSIC), the predictor :class:`ccisac_bs.models.robust.Predictor`, the slot timing
:class:`ccisac_bs.slots.SlotScheduler` and the fault injection :class:`ccisac_bs.bs_faults.BsFaults`.

Timing (``ccisac_bs.slots``, the rules there): the slot of frame k runs when the VSI of frame k has
arrived, when a later VSI has, or ``vsi_wait_s`` after the truth of frame k arrived (vision missing:
Echo-only), in frame order; while no target is known, a slot without a VSI searches around a late VSI
at most ``late_vsi_max_age_s`` older. The echo of every illuminated beam is synthesised from the UAV's
*true* state at the slot instant (``/ccisac/truth``), shifted by the synchronisation offset of the
robustness study (``sync_offset_mode``: none | delay [-t, 0] | random [-t, t] | advance [0, t],
t = ``sync_offset_max_s``), propagated at the truth's velocity.

Fault injection (docs/reliability.md, ``ccisac_bs.bs_faults``; all off by default): echo-loss bursts,
SNR steps, clock jitter, over flight time since frame 0 (``fault.t0_ns``); the configuration and the
counts are in ``/diagnostics`` (``fault.*`` keys). A respawned bs_node starts with its history lost
(IDLE, empty history).

Subscribes ``/ccisac/truth``, ``/ccisac/vsi``; publishes ``/ccisac/bs/esi``, ``msi``,
``beam``, ``resources`` (stamp = the frame's capture time) and ``/diagnostics``.
"""

from __future__ import annotations

import time

import numpy as np
from rclpy.node import Node

from ccisac_msgs_py import convert, topics
from ccisac_msgs_py.node_runtime import (
    DeadlineTimer,
    Diagnostics,
    InputGuard,
    Param,
    ParameterError,
    declare_parameters,
    node_defaults,
    node_main,
)
from ccisac_msgs_py.timing import MonotonicClock
from ccisac_msgs_py.types import Method

from .bs_faults import BsFaults
from .echo import EchoTarget
from .physics_config import physics_config_from_parameters
from .radar import EchoSimulator
from .slots import Slot, SlotConfig, SlotScheduler
from .tracker import SYNC_OFFSET_MODES, CcIsacTracker, TrackerConfig, sync_offset_s

PHYSICS_PREFIXES = ("echo.", "radar.", "music.", "codebook.", "scan.")
NODE_PARAMS = (
    Param("method", "tracking predictor", choices=tuple(m.cli_name for m in Method)),
    Param("vsi_wait_s", "bounded wait for a frame's VSI after its truth [s]", lo=0.0, hi=1.0),
    Param("late_vsi_max_age_s", "oldest late VSI a search slot may use [s] (0 = never)", lo=0.0, hi=1.0),
    Param("sync_offset_mode", "VSI/ESI time offset of the robustness study", choices=SYNC_OFFSET_MODES),
    Param("sync_offset_max_s", "largest VSI/ESI offset t [s] (paper: half a frame)", lo=0.0, hi=1.0),
    Param("echo_loss_rate", "probability that a slot's echo is lost (fault injection)", lo=0.0, hi=1.0),
    Param("min_vision_score", "detection score below which the VSI is unreliable", lo=0.0, hi=1.0),
    Param("seed", "seed of the echo noise and the fault injection", lo=0, hi=2**31 - 1),
    Param("weights_dir", "directory of the model weights ('' = the shipped ones)"),
    Param("truth_buffer", "frames of truth kept while waiting for their VSI", lo=2, hi=10_000),
    # fault injection (docs/reliability.md)
    Param("fault.t0_ns", "stamp of the flight's frame 0 for fault windows [ns] (0 = first truth seen)", lo=0,
          hi=2**63 - 1),
    Param("fault.echo_loss_bursts", "windows 'START:END,...' [s of flight time] of lost echoes ('' = none)"),
    Param("fault.snr_steps", "transmit SNR steps 'T:SNR_DB,...' [s, dB] ('' = none)"),
    Param("fault.clock_jitter_s", "std of a Gaussian jitter on the VSI/ESI offset [s]", lo=0.0, hi=1.0),
)


class BsNode(Node):
    """The CC-ISAC base station node (see the module docstring)."""

    def __init__(self, overrides: dict | None = None, **node_kwargs):
        super().__init__("bs_node", **node_kwargs)
        defaults = {**node_defaults("ccisac_bs", "bs_node"), **(overrides or {})}
        physics_keys = sorted(k for k in defaults if k.startswith(PHYSICS_PREFIXES))
        specs = (*NODE_PARAMS, *(Param(k, "physics parameter, see docs/physics.md") for k in physics_keys))
        p = declare_parameters(self, specs, defaults)
        try:
            self.physics = physics_config_from_parameters({k: p[k] for k in physics_keys})
        except (ValueError, TypeError) as exc:
            raise ParameterError(f"physics parameters: {exc}") from None
        from .models.robust import Predictor

        self.method = Method.from_cli_name(p["method"])
        try:
            self.predictor = Predictor.from_weights(
                self.method, p["weights_dir"] or None, min_vision_score=float(p["min_vision_score"])
            )
        except (FileNotFoundError, ValueError) as exc:
            raise ParameterError(f"parameter 'weights_dir': cannot load the {p['method']} weights: {exc}") from None
        self.sim = EchoSimulator(self.physics)
        try:
            self.faults = BsFaults(p, self.physics, self.sim)
        except ValueError as exc:
            raise ParameterError(str(exc)) from None
        self.tracker = CcIsacTracker(
            TrackerConfig(level=self.physics.codebook.level, method=self.method), self.predictor
        )
        self.rng = np.random.default_rng(int(p["seed"]))
        self.offset_mode = p["sync_offset_mode"]
        self.offset_max_s = float(p["sync_offset_max_s"])
        self.echo_loss_rate = float(p["echo_loss_rate"])
        self.diag = Diagnostics(self)
        self.guard = InputGuard(self.diag, self.get_logger())
        self.clock = MonotonicClock()  # the clock of the VSI waits (RosClock(self): the ROS clock)
        slot_config = SlotConfig(float(p["vsi_wait_s"]), float(p["late_vsi_max_age_s"]), int(p["truth_buffer"]))
        self.slots = SlotScheduler(slot_config, self.clock, self._slot, lambda: self.tracker.phase, self.diag.counters)
        self.pubs = {
            t.name: self.create_publisher(t.msg_class, t.name, t.qos.to_rclpy())
            for t in (topics.ESI, topics.MSI, topics.BEAM, topics.RESOURCES)
        }
        self.create_subscription(topics.TRUTH.msg_class, topics.TRUTH.name, self._on_truth, topics.TRUTH.qos.to_rclpy())
        self.create_subscription(topics.VSI.msg_class, topics.VSI.name, self._on_vsi, topics.VSI.qos.to_rclpy())
        self.wait_timer = DeadlineTimer(self, self._on_timer)  # at the oldest waiting slot's vsi_wait_s deadline
        self.get_logger().info(f"bs_node: level s={self.physics.codebook.level}, method {self.method.cli_name}")

    @property
    def base_snr_db(self) -> float:
        return self.faults.base_snr_db

    def _fault_state(self, stamp_ns: int):
        """(echo lost by a burst, the echo simulator at this slot's SNR, offset jitter [s]) of a slot."""
        return self.faults.slot_state(stamp_ns, self.rng, self.diag.counters)

    # --- inputs ---------------------------------------------------------------------------------------
    def _on_truth(self, msg) -> None:
        truth = self.guard.decode(topics.TRUTH, msg, "received_truth")
        if truth is not None:
            self._scheduled(self.slots.add_truth, truth)

    def _on_vsi(self, msg) -> None:
        vsi = self.guard.decode(topics.VSI, msg, "received_vsi")
        if vsi is not None:
            self._scheduled(self.slots.add_vsi, vsi)

    def _on_timer(self) -> None:
        self._scheduled(self.slots.poll)

    def _scheduled(self, step, *args) -> None:
        """Hand the input to the scheduler (it runs the ready slots), then re-arm the deadline timer."""
        try:
            step(*args)
        finally:
            self.wait_timer.arm(self.slots.next_deadline(), self.clock.now_ns())

    # --- slots ----------------------------------------------------------------------------------------
    def _slot(self, slot: Slot) -> None:
        t0 = time.perf_counter()
        stamp = slot.stamp_ns
        # The order of the draws from self.rng is part of a seeded run: jitter, sync offset, echo loss, dwells.
        burst, sim, jitter = self._fault_state(stamp)
        dt = sync_offset_s(self.offset_mode, self.offset_max_s, self.rng) + jitter
        pos = np.asarray(slot.truth.position_enu_m) + dt * np.asarray(slot.truth.velocity_enu_mps)
        target = EchoTarget.from_enu(pos, slot.truth.velocity_enu_mps)

        def illuminate(beam):
            return sim.dwell(target, beam, self.rng, stamp_ns=stamp)

        lost = burst or (self.echo_loss_rate > 0 and self.rng.random() < self.echo_loss_rate)
        if burst:
            self.diag.count("fault.echo_loss_burst_slots")
        out = self.tracker.step(stamp, slot.vsi, illuminate, echo_lost=lost)
        self.pubs[topics.ESI.name].publish(convert.esi_to_msg(out.esi))
        self.pubs[topics.MSI.name].publish(convert.msi_to_msg(out.msi))
        self.pubs[topics.RESOURCES.name].publish(convert.resources_to_msg(out.resources))
        self.pubs[topics.BEAM.name].publish(convert.beam_to_msg(out.beam))
        self.diag.count("slots")
        self.diag.count("published", 4)
        self.diag.count("beams", out.beam.beams_scanned)
        if out.msi.fallback:
            self.diag.count("fallbacks")
        if lost:
            self.diag.count("echo_lost")
        self.diag.latency("slot", time.perf_counter() - t0)


#: The node class, for running several nodes in one process (ccisac-launch --single-process).
NODE_CLASS = BsNode


def main(argv: list[str] | None = None) -> int:
    return node_main(
        BsNode, "bs_node", "CC-ISAC base station: vision-guided beam search, MMFE tracking, echo processing.", argv
    )


if __name__ == "__main__":
    raise SystemExit(main())
