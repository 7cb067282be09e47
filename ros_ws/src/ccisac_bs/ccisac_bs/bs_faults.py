"""bs_node's fault injection per slot (pure Python, no rclpy; docs/reliability.md, ``ccisac_msgs_py.faults``).

All off by default: ``fault.echo_loss_bursts`` windows (every slot's echo lost, as ``echo_loss_rate`` = 1),
``fault.snr_steps`` (the transmit SNR changes during the flight: the slot's echoes come from an echo
simulator at that SNR) and ``fault.clock_jitter_s`` (Gaussian jitter [s] on the VSI/ESI offset). Times are
flight time since frame 0 (``fault.t0_ns``, 0 = the first truth seen).
"""

from __future__ import annotations

from collections.abc import MutableMapping

import numpy as np

from ccisac_msgs_py import faults

from . import physics_config as pc
from .radar import EchoSimulator

#: Range [dB] of the SNR values a fault.snr_steps step may set.
SNR_STEP_RANGE_DB = (-200.0, 100.0)
#: Diagnostics key of the jitter's standard deviation [s] (recorded when > 0).
CLOCK_JITTER_KEY = "fault.clock_jitter_s"


class BsFaults:
    """The faults of one slot: echo lost by a burst, the echo simulator at the slot's SNR, offset jitter [s].

    ``params``: bs_node's ``fault.*`` parameter values; ``physics`` and ``sim``: the configured physics and
    its echo simulator (the SNR the steps start from). Bad parameters raise ``ValueError`` naming them.
    """

    def __init__(self, params: dict, physics: pc.PhysicsConfig, sim: EchoSimulator | None):
        self.physics = physics
        self.base_snr_db = float(physics.echo.snr_db)
        self.plan = self._plan(params, self.base_snr_db)
        self.clock_jitter_s = float(params["fault.clock_jitter_s"])
        self.sims = {self.base_snr_db: sim}  # one echo simulator per SNR the steps visit

    @staticmethod
    def _plan(params: dict, base_snr_db: float) -> faults.FaultPlan:
        plan = faults.FaultPlan(int(params["fault.t0_ns"]))
        plan.add_windows(faults.ECHO_LOSS_BURST, "parameter 'fault.echo_loss_bursts'", params["fault.echo_loss_bursts"])
        plan.add_steps(faults.SNR_STEP, "parameter 'fault.snr_steps'", params["fault.snr_steps"], base_snr_db,
                       *SNR_STEP_RANGE_DB)
        plan.add_value(CLOCK_JITTER_KEY, params["fault.clock_jitter_s"])
        return plan

    @staticmethod
    def check(params: dict) -> None:
        """``ValueError`` naming the first bad ``fault.*`` / ``echo.snr_db`` value of ``params`` (nothing built)."""
        snr = float(params["echo.snr_db"])
        if not SNR_STEP_RANGE_DB[0] <= snr <= SNR_STEP_RANGE_DB[1]:
            raise ValueError(f"parameter 'echo.snr_db': expected a value in {list(SNR_STEP_RANGE_DB)} dB, got {snr!r}")
        BsFaults._plan(params, snr)

    def retune(self, params: dict, counters: MutableMapping[str, int] | None = None) -> None:
        """New ``fault.*`` windows, steps, jitter and base SNR ``echo.snr_db`` [dB] from ``params`` (bs_node's
        values), between two slots (run-time parameters). Frame 0 stays the one already known (flight time
        goes on); the plan's record in ``counters`` is replaced if it was written. ``ValueError`` naming a bad
        value, nothing changed."""
        snr = float(params["echo.snr_db"])
        self.check(params)
        plan = self._plan(params, snr)
        plan.clock = self.plan.clock
        if counters is not None and faults.T0_KEY in counters:
            for key in self.plan.config:
                counters.pop(key, None)
            counters.update(plan.config)
            if not plan.on:
                counters.pop(faults.T0_KEY, None)
        if snr != self.base_snr_db:
            self.physics = pc.replace(self.physics, echo={"snr_db": snr})
            self.base_snr_db = snr
        if snr not in self.sims:
            self.sims[snr] = EchoSimulator(pc.replace(self.physics, echo={"snr_db": snr}))
        self.plan = plan
        self.clock_jitter_s = float(params["fault.clock_jitter_s"])

    @property
    def sim(self) -> EchoSimulator:
        """The echo simulator at the base SNR (``echo.snr_db``)."""
        return self.sims[self.base_snr_db]

    def slot_state(self, stamp_ns: int, rng: np.random.Generator,
                   counters: MutableMapping[str, int]) -> tuple[bool, EchoSimulator, float]:
        """(echo lost by a burst, echo simulator, offset jitter [s]) of the slot of ``stamp_ns`` [ns].

        Draws the jitter from ``rng`` (one normal draw, only with ``fault.clock_jitter_s`` > 0); counts the
        SNR-step slots and records the plan and the current SNR [dB] in ``counters``.
        """
        t = self.plan.flight_time_s(stamp_ns, counters)
        if not self.plan.on:
            return False, self.sims[self.base_snr_db], 0.0
        burst = self.plan.active(faults.ECHO_LOSS_BURST, t)
        snr = self.plan.value(faults.SNR_STEP, t)
        if snr not in self.sims:
            self.sims[snr] = EchoSimulator(pc.replace(self.physics, echo={"snr_db": snr}))
        if snr != self.base_snr_db:
            counters["fault.snr_step_slots"] += 1
        counters["fault.snr_db_now"] = snr
        jitter = float(rng.normal(0.0, self.clock_jitter_s)) if self.clock_jitter_s > 0 else 0.0
        return burst, self.sims[snr], jitter
