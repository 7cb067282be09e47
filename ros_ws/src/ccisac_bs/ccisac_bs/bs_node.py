"""``bs_node``: the ISAC base station. One sensing slot per camera frame (paper Sec. III).

Wiring only; the algorithm is :class:`ccisac_bs.tracker.CcIsacTracker` (search / track /
lost), the physics :class:`ccisac_bs.radar.EchoSimulator` (eq. (1) echoes, range-Doppler,
CFAR, MUSIC) and the predictor :class:`ccisac_bs.models.robust.Predictor`.

Timing. The slot of frame k runs when the VSI of frame k has arrived, or ``vsi_wait_s``
after the truth of frame k arrived without it (vision missing: the tracker falls back to
Echo-only). Slots run in frame order. A VSI that arrives after its slot ran (a loaded camera
host) is kept: while no target is known (IDLE / LOST), the next slot without a VSI of its own
searches around it if it is at most ``late_vsi_max_age_s`` older than that slot (the direction
moves well under one beam in that time: coherence time, Sec. III-D); otherwise a BS without
history would stay idle as long as the camera lags. The echo of every illuminated beam is synthesised
from the UAV's *true* state at the slot instant (``/ccisac/truth``), shifted by the
synchronisation offset of the robustness study (``sync_offset_mode``: none | delay
[-t, 0] | random [-t, t] | advance [0, t], t = ``sync_offset_max_s``), propagated at the
truth's velocity.

Fault injection (issue 9, ``ccisac_msgs_py.faults``; all off by default): ``fault.echo_loss_bursts``
windows (every slot's echo lost, as ``echo_loss_rate`` = 1), ``fault.snr_steps`` (the transmit SNR
changes during the flight), ``fault.clock_jitter_s`` (Gaussian jitter on the VSI/ESI offset). Times
are flight time since frame 0 (``fault.t0_ns``, 0 = the first truth seen). A respawned bs_node
starts with its history lost (IDLE, empty history). The configuration and the counts are in
``/diagnostics`` (``fault.*`` keys).

Subscribes ``/ccisac/truth``, ``/ccisac/vsi``; publishes ``/ccisac/bs/esi``, ``msi``,
``beam``, ``resources`` (stamp = the frame's capture time) and ``/diagnostics``.
"""

from __future__ import annotations

import time
from collections import OrderedDict

import numpy as np
from rclpy.node import Node

from ccisac_msgs_py import convert, faults, topics
from ccisac_msgs_py.node_runtime import (
    Diagnostics,
    InputGuard,
    Param,
    ParameterError,
    declare_parameters,
    node_defaults,
    node_main,
)
from ccisac_msgs_py.types import Method, Phase, UAVTruth

from . import physics_config as pc
from .echo import EchoTarget
from .physics_config import physics_config_from_parameters
from .radar import EchoSimulator
from .tracker import SYNC_OFFSET_MODES, CcIsacTracker, TrackerConfig, sync_offset_s

PHYSICS_PREFIXES = ("echo.", "radar.", "music.", "codebook.", "scan.")
NODE_PARAMS = (
    Param("method", "tracking predictor", choices=tuple(m.cli_name for m in Method)),
    Param("vsi_wait_s", "bounded wait for a frame's VSI after its truth [s]", lo=0.0, hi=1.0),
    Param("late_vsi_max_age_s", "oldest late VSI a search slot may use [s] (0 = never)", lo=0.0, hi=1.0),
    Param(
        "sync_offset_mode",
        "VSI/ESI time offset of the robustness study",
        choices=SYNC_OFFSET_MODES,
    ),
    Param("sync_offset_max_s", "largest VSI/ESI offset t [s] (paper: half a frame)", lo=0.0, hi=1.0),
    Param("echo_loss_rate", "probability that a slot's echo is lost (fault injection)", lo=0.0, hi=1.0),
    Param("min_vision_score", "detection score below which the VSI is unreliable", lo=0.0, hi=1.0),
    Param("seed", "seed of the echo noise and the fault injection", lo=0, hi=2**31 - 1),
    Param("weights_dir", "directory of the model weights ('' = the shipped ones)"),
    Param("truth_buffer", "frames of truth kept while waiting for their VSI", lo=2, hi=10_000),
    # fault injection (issue 9)
    Param("fault.t0_ns", "stamp of the flight's frame 0 for fault windows [ns] (0 = first truth seen)", lo=0,
          hi=2**63 - 1),
    Param("fault.echo_loss_bursts", "windows 'START:END,...' [s of flight time] of lost echoes ('' = none)"),
    Param("fault.snr_steps", "transmit SNR steps 'T:SNR_DB,...' [s, dB] ('' = none)"),
    Param("fault.clock_jitter_s", "std of a Gaussian jitter on the VSI/ESI offset [s]", lo=0.0, hi=1.0),
)
#: Range [dB] of the SNR values a fault.snr_steps step may set.
SNR_STEP_RANGE_DB = (-200.0, 100.0)
#: Shortest period [s] the VSI-wait deadline timer is armed with (a deadline already due fires this soon).
#: The timer fires at the oldest pending slot's deadline, not periodically: a periodic 2 ms timer cost
#: ~40 % of a core (idle bs_node) in executor wake-ups on this host, the deadline timer ~2 % (docs/perf.md).
MIN_TIMER_S = 0.0005
#: Period [s] of the deadline timer while nothing waits. It is never cancelled: a cancel from one callback
#: can meet the executor taking the same timer as ready ("timer is canceled", RCLError), which a
#: multi-threaded executor (ccisac-launch --single-process) hit; an idle wake-up per second costs nothing.
IDLE_TIMER_S = 1.0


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
        self.tracker = CcIsacTracker(
            TrackerConfig(level=self.physics.codebook.level, method=self.method), self.predictor
        )
        self.rng = np.random.default_rng(int(p["seed"]))
        self.vsi_wait_s = float(p["vsi_wait_s"])
        self.late_vsi_max_age_ns = int(round(float(p["late_vsi_max_age_s"]) * 1e9))
        self.late_vsi = None  # the newest valid VSI that arrived after its slot
        self.offset_mode = p["sync_offset_mode"]
        self.offset_max_s = float(p["sync_offset_max_s"])
        self.echo_loss_rate = float(p["echo_loss_rate"])
        self.truth_buffer = int(p["truth_buffer"])
        self._init_faults(p)
        self.pending: OrderedDict[int, tuple[UAVTruth, float]] = OrderedDict()  # stamp -> (truth, arrival)
        self.vsi: dict[int, object] = {}
        self.last_slot_stamp = -1
        self.diag = Diagnostics(self)
        self.guard = InputGuard(self.diag, self.get_logger())
        self.pubs = {
            t.name: self.create_publisher(t.msg_class, t.name, t.qos.to_rclpy())
            for t in (topics.ESI, topics.MSI, topics.BEAM, topics.RESOURCES)
        }
        self.create_subscription(topics.TRUTH.msg_class, topics.TRUTH.name, self._on_truth, topics.TRUTH.qos.to_rclpy())
        self.create_subscription(topics.VSI.msg_class, topics.VSI.name, self._on_vsi, topics.VSI.qos.to_rclpy())
        # One-shot style deadline timer: armed for the oldest pending slot's vsi_wait_s deadline (_arm_timer).
        self.wait_timer = self.create_timer(IDLE_TIMER_S, self._on_timer)
        self.get_logger().info(f"bs_node: level s={self.physics.codebook.level}, method {self.method.cli_name}")

    def _init_faults(self, p: dict) -> None:
        try:
            self.loss_bursts = faults.parse_windows("parameter 'fault.echo_loss_bursts'", p["fault.echo_loss_bursts"])
            self.snr_steps = faults.parse_steps("parameter 'fault.snr_steps'", p["fault.snr_steps"], *SNR_STEP_RANGE_DB)
        except ValueError as exc:
            raise ParameterError(str(exc)) from None
        self.clock_jitter_s = float(p["fault.clock_jitter_s"])
        self.fault_clock = faults.FaultClock(int(p["fault.t0_ns"]))
        self.base_snr_db = float(self.physics.echo.snr_db)
        self.sims = {self.base_snr_db: self.sim}  # one echo simulator per SNR the steps visit
        self.fault_config = {
            **faults.window_keys(faults.ECHO_LOSS_BURST, self.loss_bursts),
            **(faults.step_keys(faults.SNR_STEP, self.snr_steps, self.base_snr_db) if self.snr_steps else {}),
        }
        if self.clock_jitter_s > 0:
            self.fault_config["fault.clock_jitter_s"] = self.clock_jitter_s
        self.faults_on = bool(self.fault_config)

    def _fault_state(self, stamp_ns: int) -> tuple[bool, EchoSimulator, float]:
        """(echo lost by a burst, the echo simulator at this slot's SNR, offset jitter [s]) of a slot."""
        t = self.fault_clock.t_s(stamp_ns)
        if not self.faults_on:
            return False, self.sim, 0.0
        if faults.T0_KEY not in self.diag.counters:  # the configuration, once frame 0 is known
            self.diag.counters.update(self.fault_config)
            self.diag.counters[faults.T0_KEY] = self.fault_clock.t0_ns
        burst = faults.in_windows(self.loss_bursts, t)
        snr = faults.step_value(self.snr_steps, t, self.base_snr_db)
        if snr not in self.sims:
            self.sims[snr] = EchoSimulator(pc.replace(self.physics, echo={"snr_db": snr}))
        if snr != self.base_snr_db:
            self.diag.count("fault.snr_step_slots")
        self.diag.counters["fault.snr_db_now"] = snr
        jitter = float(self.rng.normal(0.0, self.clock_jitter_s)) if self.clock_jitter_s > 0 else 0.0
        return burst, self.sims[snr], jitter

    # --- inputs ---------------------------------------------------------------------------------
    def _on_truth(self, msg) -> None:
        truth = self.guard.decode(topics.TRUTH, msg, "received_truth")
        if truth is None:
            return
        if truth.stamp_ns <= self.last_slot_stamp or truth.stamp_ns in self.pending:
            self.diag.count("stale_or_duplicate_truth")
            return
        self.pending[truth.stamp_ns] = (truth, time.monotonic())
        while len(self.pending) > self.truth_buffer:
            self.pending.popitem(last=False)
            self.diag.count("truth_overflow")
        self._run_ready()

    def _on_vsi(self, msg) -> None:
        vsi = self.guard.decode(topics.VSI, msg, "received_vsi")
        if vsi is None:
            return
        if vsi.stamp_ns <= self.last_slot_stamp:
            self.diag.count("late_vsi")
            if vsi.valid and (self.late_vsi is None or vsi.stamp_ns > self.late_vsi.stamp_ns):
                self.late_vsi = vsi
            return
        self.vsi[vsi.stamp_ns] = vsi
        if len(self.vsi) > self.truth_buffer:
            for s in sorted(self.vsi)[: len(self.vsi) - self.truth_buffer]:
                del self.vsi[s]
        self._run_ready()

    def _on_timer(self) -> None:
        self._run_ready()

    def _arm_timer(self) -> None:
        """Arm the wait timer for the oldest pending slot's deadline (arrival + vsi_wait_s); idle when none."""
        if not self.pending:
            self.wait_timer.timer_period_ns = int(IDLE_TIMER_S * 1e9)
            self.wait_timer.reset()
            return
        _, arrived = next(iter(self.pending.values()))
        remaining = arrived + self.vsi_wait_s - time.monotonic()
        self.wait_timer.timer_period_ns = int(max(remaining, MIN_TIMER_S) * 1e9)
        self.wait_timer.reset()

    # --- slots ----------------------------------------------------------------------------------
    def _run_ready(self) -> None:
        """Run, in frame order, every pending slot whose VSI is here or whose wait expired; then re-arm the
        wait timer."""
        try:
            self._run_ready_slots()
        finally:
            self._arm_timer()

    def _run_ready_slots(self) -> None:
        now = time.monotonic()
        while self.pending:
            stamp, (truth, arrived) = next(iter(self.pending.items()))
            later_vsi = any(s > stamp for s in self.vsi)
            if stamp not in self.vsi and now - arrived < self.vsi_wait_s and not later_vsi:
                return
            del self.pending[stamp]
            vsi = self.vsi.pop(stamp, None)
            if vsi is None:
                self.diag.count("vsi_missing")
                vsi = self._late_vsi_for_search(stamp)
            self._slot(stamp, truth, vsi)

    def _late_vsi_for_search(self, stamp: int):
        """The kept late VSI, if no target is known and it is recent enough (module docstring)."""
        late = self.late_vsi
        if late is None or self.tracker.phase not in (Phase.IDLE, Phase.LOST):
            return None
        if not 0 <= stamp - late.stamp_ns <= self.late_vsi_max_age_ns:
            return None
        self.diag.count("late_vsi_used")
        return late

    def _slot(self, stamp: int, truth: UAVTruth, vsi) -> None:
        t0 = time.perf_counter()
        burst, sim, jitter = self._fault_state(stamp)
        dt = sync_offset_s(self.offset_mode, self.offset_max_s, self.rng) + jitter
        pos = np.asarray(truth.position_enu_m) + dt * np.asarray(truth.velocity_enu_mps)
        target = EchoTarget.from_enu(pos, truth.velocity_enu_mps)

        def illuminate(beam):
            return sim.dwell(target, beam, self.rng, stamp_ns=stamp)

        lost = burst or (self.echo_loss_rate > 0 and self.rng.random() < self.echo_loss_rate)
        if burst:
            self.diag.count("fault.echo_loss_burst_slots")
        out = self.tracker.step(stamp, vsi, illuminate, echo_lost=lost)
        self.last_slot_stamp = stamp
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
