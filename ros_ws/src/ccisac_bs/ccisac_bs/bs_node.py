"""``bs_node``: the ISAC base station. One sensing slot per camera frame (paper Sec. III).

Wiring only; the algorithm is :class:`ccisac_bs.tracker.CcIsacTracker` (search / track /
lost), the physics :class:`ccisac_bs.radar.EchoSimulator` (eq. (1) echoes, range-Doppler,
CFAR, MUSIC), the predictor :class:`ccisac_bs.models.robust.Predictor`, the slot timing
:class:`ccisac_bs.slots.SlotScheduler` and the fault injection :class:`ccisac_bs.bs_faults.BsFaults`.

Timing (``ccisac_bs.slots``, the rules there): the slot of frame k runs when the VSI of frame k has
arrived, when a later VSI has, or ``vsi_wait_s`` after the truth of frame k arrived (vision missing:
Echo-only), in frame order; while no target is known, a slot without a VSI searches around a late VSI
at most ``late_vsi_max_age_s`` older. The slot is :class:`ccisac_bs.slot_physics.SlotCore`: the echo of
every illuminated beam is synthesised from the UAV's *true* state (``/ccisac/truth``) at the instant that
beam is lit, capture + ``latency_ms`` (-1: measured on the node clock) + its SSB position (``beam_timing``),
shifted by the synchronisation offset of the robustness study (``sync_offset_mode``: none | delay [-t, 0] |
random [-t, t] | advance [0, t], t = ``sync_offset_max_s``), propagated at the truth's velocity.

Fault injection (docs/reliability.md, ``ccisac_bs.bs_faults``; all off by default): echo-loss bursts,
SNR steps, clock jitter, over flight time since frame 0 (``fault.t0_ns``); the configuration and the
counts are in ``/diagnostics`` (``fault.*`` keys). A respawned bs_node starts with its history lost
(IDLE, empty history).

Run-time parameters (docs/graph.md, "Run-time parameters"; ``ccisac_bs.bs_params``): ``method``,
``min_vision_score``, the waits, ``echo_loss_rate``, the sync offset, ``echo.snr_db`` and the ``fault.*``
windows, steps and jitter may be set while the node runs (validated, refused with a reason otherwise) and
hold from the next scheduler step's slots on (counted ``parameter_changes``); the rest is read-only.

Subscribes ``/ccisac/truth``, ``/ccisac/vsi``; publishes ``/ccisac/bs/esi``, ``msi``,
``beam``, ``resources``, ``markers`` (the slot in 3-D, :mod:`ccisac_bs.slot_markers`; docs/graph.md, "Spatial
topics") (stamp = the frame's capture time) and ``/diagnostics``.
"""

from __future__ import annotations

import time

from rclpy.node import Node

from ccisac_msgs_py import convert, topics
from ccisac_msgs_py.node_runtime import (
    DeadlineTimer,
    Diagnostics,
    DynamicParameters,
    InputGuard,
    Param,
    ParameterError,
    RosClock,
    declare_parameters,
    node_defaults,
    node_main,
)
from ccisac_msgs_py.types import Method

from .bs_faults import SNR_STEP_RANGE_DB
from .bs_params import BsRetuner
from .slot_markers import slot_marker_cdr
from .slot_physics import (
    BEAM_TIMINGS,
    MAX_FIXED_LATENCY_MS,
    PHYSICS_PREFIXES,
    BsParameterError,
    SlotCore,
    bs_from_parameters,
)
from .slots import Slot, SlotConfig, SlotScheduler
from .tracker import SCAN_MODES, SYNC_OFFSET_MODES

NODE_PARAMS = (
    Param("method", "tracking predictor", choices=tuple(m.cli_name for m in Method), dynamic=True),
    Param("vsi_wait_s", "bounded wait for a frame's VSI after its truth [s]", lo=0.0, hi=1.0, dynamic=True),
    Param("late_vsi_max_age_s", "oldest late VSI a search slot may use [s] (0 = never)", lo=0.0, hi=1.0,
          dynamic=True),
    Param("sync_offset_mode", "VSI/ESI time offset of the robustness study", choices=SYNC_OFFSET_MODES,
          dynamic=True),
    Param("sync_offset_max_s", "largest VSI/ESI offset t [s] (paper: half a frame)", lo=0.0, hi=1.0, dynamic=True),
    Param("echo_loss_rate", "probability that a slot's echo is lost (fault injection)", lo=0.0, hi=1.0,
          dynamic=True),
    Param("latency_ms", "capture -> slot start L [ms] of the echo physics (-1 = measured on the node clock)",
          lo=-1.0, hi=MAX_FIXED_LATENCY_MS),
    Param("beam_timing", "instant of the j-th beam in a slot: SSB positions of a numerology (none = slot start)",
          choices=BEAM_TIMINGS),
    Param("min_vision_score", "detection score below which the VSI is unreliable", lo=0.0, hi=1.0, dynamic=True),
    Param("scan_mode", "beam scan of a slot: diffusive (eq. (13) I1 -> I4, the paper's) or posterior (beyond the "
          "paper: posterior-ordered, docs/models.md)", choices=SCAN_MODES),
    Param("seed", "seed of the echo noise and the fault injection", lo=0, hi=2**31 - 1),
    Param("weights_dir", "directory of the model weights ('' = the shipped ones)"),
    Param("truth_buffer", "frames of truth kept while waiting for their VSI", lo=2, hi=10_000),
    # fault injection (docs/reliability.md)
    Param("fault.t0_ns", "stamp of the flight's frame 0 for fault windows [ns] (0 = first truth seen)", lo=0,
          hi=2**63 - 1),
    Param("fault.echo_loss_bursts", "windows 'START:END,...' [s of flight time] of lost echoes ('' = none)",
          dynamic=True),
    Param("fault.snr_steps", "transmit SNR steps 'T:SNR_DB,...' [s, dB] ('' = none)", dynamic=True),
    Param("fault.clock_jitter_s", "std of a Gaussian jitter on the VSI/ESI offset [s]", lo=0.0, hi=1.0, dynamic=True),
)
#: Physics parameters that may change between slots (the rest shape what the BS built at start-up).
DYNAMIC_PHYSICS = {
    "echo.snr_db": Param("echo.snr_db", "transmit SNR p/sigma^2 [dB] (paper Table 'Simulation Parameters')",
                         lo=SNR_STEP_RANGE_DB[0], hi=SNR_STEP_RANGE_DB[1], dynamic=True),
}


class BsNode(Node):
    """The CC-ISAC base station node (see the module docstring)."""

    def __init__(self, overrides: dict | None = None, **node_kwargs):
        super().__init__("bs_node", **node_kwargs)
        defaults = {**node_defaults("ccisac_bs", "bs_node"), **(overrides or {})}
        physics_keys = sorted(k for k in defaults if k.startswith(PHYSICS_PREFIXES))
        specs = (*NODE_PARAMS, *(DYNAMIC_PHYSICS.get(k) or Param(k, "physics parameter, see docs/physics.md")
                                 for k in physics_keys))
        p = declare_parameters(self, specs, defaults)
        try:  # physics, predictor, echo simulator, faults, tracker, seeded generator (the slot core's BS)
            self.bs = bs_from_parameters(p)
        except BsParameterError as exc:
            raise ParameterError(str(exc)) from None
        self.physics, self.method, self.predictor = self.bs.physics, self.bs.method, self.bs.predictor
        self.sim, self.faults, self.tracker, self.rng = self.bs.sim, self.bs.faults, self.bs.tracker, self.bs.rng
        self.diag = Diagnostics(self)
        self.diag.info[topics.CONFIG_SCAN_MODE_KEY] = self.tracker.cfg.scan_mode  # read-only: ccisac-eval reads it
        self.guard = InputGuard(self.diag, self.get_logger())
        self.clock = RosClock(self)  # the VSI waits: the node's clock (use_sim_time: /clock, docs/graph.md Clocks)
        slot_config = SlotConfig(float(p["vsi_wait_s"]), float(p["late_vsi_max_age_s"]), int(p["truth_buffer"]))
        self.slots = SlotScheduler(slot_config, self.clock, self._slot, lambda: self.tracker.phase, self.diag.counters)
        # the slot's physics; a measured latency_ms reads the node clock when the slot runs (stamps are on it)
        self.slot_core = SlotCore(self.bs, lambda: self.clock.now_ns(), self.diag.counters)
        self.pubs = {
            t.name: self.create_publisher(t.msg_class, t.name, t.qos.to_rclpy())
            for t in (topics.ESI, topics.MSI, topics.BEAM, topics.RESOURCES, topics.BS_MARKERS)
        }
        self.create_subscription(topics.TRUTH.msg_class, topics.TRUTH.name, self._on_truth, topics.TRUTH.qos.to_rclpy())
        self.create_subscription(topics.VSI.msg_class, topics.VSI.name, self._on_vsi, topics.VSI.qos.to_rclpy())
        self.wait_timer = DeadlineTimer(self, self._on_timer)  # at the oldest waiting slot's vsi_wait_s deadline
        # run-time parameters (bs_params): validated on set, applied before the next scheduler step's slots
        self.retuner = BsRetuner(self.bs, self.slot_core, self.slots, self.diag.counters)
        self.params = DynamicParameters(self, specs, p, self.retuner.validate)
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
        """Apply the accepted parameter changes, hand the input to the scheduler (it runs the ready slots),
        then re-arm the deadline timer."""
        try:
            self._retune()
            step(*args)
        finally:
            self.wait_timer.arm(self.slots.next_deadline(), self.clock.now_ns())

    def _retune(self) -> None:
        """The accepted run-time parameter changes, applied between two slots (a failure is counted and
        logged: the BS goes on with what it had)."""
        changes = self.params.take()
        if not changes:
            return
        try:
            self.retuner.apply(changes, self.params.changes.values)
        except Exception as exc:  # noqa: BLE001 - a change that cannot be applied must not stop the BS
            self.diag.count("parameter_errors")
            self.guard.rlog.warn("params", f"parameters {sorted(changes)} not applied: {type(exc).__name__}: {exc}")
            return
        self.method, self.predictor = self.bs.method, self.bs.predictor
        self.physics, self.sim = self.bs.physics, self.bs.sim
        self.diag.count("parameter_changes", len(changes))

    # --- slots ----------------------------------------------------------------------------------------
    def _slot(self, slot: Slot) -> None:
        t0 = time.perf_counter()
        try:
            run = self.slot_core.run(slot)  # faults, offsets, echo loss, the tracker's scan (slot_physics)
        except Exception as exc:  # noqa: BLE001 - one failed slot must not stop the BS (docs/reliability.md)
            self.diag.count("slot_errors")
            self.guard.rlog.warn("slot", f"slot of frame {slot.stamp_ns} ns failed ({type(exc).__name__}: {exc}); "
                                 "no decision for this frame")
            return
        out = run.outcome
        # serialised straight from templates (docs/graph.md, "Per-message cost"): the messages *_to_msg builds
        self.pubs[topics.ESI.name].publish(convert.esi_to_cdr(out.esi))
        self.pubs[topics.MSI.name].publish(convert.msi_to_cdr(out.msi))
        self.pubs[topics.RESOURCES.name].publish(convert.resources_to_cdr(out.resources))
        try:  # the slot in 3-D (docs/graph.md, "Spatial topics"), before the decision that ends the slot
            self.pubs[topics.BS_MARKERS.name].publish(slot_marker_cdr(run, slot.vsi))
        except Exception as exc:  # noqa: BLE001 - a view must never cost a decision
            self.diag.count("marker_errors")
            self.guard.rlog.warn("markers", f"markers of frame {slot.stamp_ns} ns: {type(exc).__name__}: {exc}")
        self.pubs[topics.BEAM.name].publish(convert.beam_to_cdr(out.beam))
        self.diag.count("slots")
        self.diag.count("published", 4)
        self.diag.count("beams", out.beam.beams_scanned)
        if out.msi.fallback:
            self.diag.count("fallbacks")
        if run.burst:
            self.diag.count("fault.echo_loss_burst_slots")
        if run.echo_lost:
            self.diag.count("echo_lost")
        self.diag.latency("slot", time.perf_counter() - t0)
        self.diag.latency("capture_to_slot", run.latency_s)


#: The node class, for running several nodes in one process (ccisac-launch --single-process).
NODE_CLASS = BsNode


def main(argv: list[str] | None = None) -> int:
    return node_main(
        BsNode, "bs_node", "CC-ISAC base station: vision-guided beam search, MMFE tracking, echo processing.", argv
    )


if __name__ == "__main__":
    raise SystemExit(main())
