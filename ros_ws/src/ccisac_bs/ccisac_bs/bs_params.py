"""bs_node's run-time parameters, without rclpy: a set request validated, applied between two slots.

Which parameters are dynamic is bs_node's parameter table (``Param(..., dynamic=True)`` in bs_node.py);
the defaults are bs_node.yaml. :class:`BsRetuner` is the BS side of ``ccisac_msgs_py.params``:

* :meth:`BsRetuner.validate` checks a candidate set as a whole before it is accepted (the predictor of a new
  ``method`` / ``min_vision_score`` is loaded here, so a missing weights file refuses the request; the fault
  plan and the base SNR parse; the slot physics and the scheduler's waits are valid);
* :meth:`BsRetuner.apply` runs at the node's next scheduler step, before any slot of it: the waits of the
  slot scheduler (``vsi_wait_s``, ``late_vsi_max_age_s``), the predictor (``method``, ``min_vision_score``:
  the track's history is kept), the fault plan and the base SNR (``fault.echo_loss_bursts``,
  ``fault.snr_steps``, ``fault.clock_jitter_s``, ``echo.snr_db``; flight time goes on from the same frame 0)
  and the slot physics (``echo_loss_rate``, ``sync_offset_mode``, ``sync_offset_max_s``).

Everything else (the codebook level, the waveform, the seed, the latency model, ...) shapes what the BS
built at start-up and is read-only.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, MutableMapping

from ccisac_msgs_py.types import Method

from .bs_faults import BsFaults
from .slot_physics import BsSide, SlotCore, SlotPhysicsConfig, load_predictor
from .slots import SlotConfig, SlotScheduler

#: The slot scheduler's waits.
SCHEDULER_KEYS = frozenset({"vsi_wait_s", "late_vsi_max_age_s"})
#: The tracking predictor.
PREDICTOR_KEYS = frozenset({"method", "min_vision_score"})
#: The fault plan and the SNR it starts from.
FAULT_KEYS = frozenset({"echo.snr_db", "fault.echo_loss_bursts", "fault.snr_steps", "fault.clock_jitter_s"})
#: The slot core's physics (``slot_physics.SlotPhysicsConfig``).
SLOT_KEYS = frozenset({"echo_loss_rate", "sync_offset_mode", "sync_offset_max_s"})
#: Every parameter bs_node can change between slots (bs_node's table marks the same ones dynamic; tested).
DYNAMIC_KEYS = SCHEDULER_KEYS | PREDICTOR_KEYS | FAULT_KEYS | SLOT_KEYS


class BsRetuner:
    """Validates and applies bs_node's run-time changes (module docstring). ``load`` builds a predictor from
    parameter values (default :func:`ccisac_bs.slot_physics.load_predictor`)."""

    def __init__(self, bs: BsSide, slot_core: SlotCore, scheduler: SlotScheduler,
                 counters: MutableMapping[str, int] | None = None, load: Callable = load_predictor):
        self.bs = bs
        self.slot_core = slot_core
        self.scheduler = scheduler
        self.counters = counters
        self._load = load
        self._predictors = {(bs.method.cli_name, float(bs.predictor.min_vision_score)): bs.predictor}

    def validate(self, values: dict, changed: frozenset) -> None:
        """``ValueError`` naming what is wrong with the candidate ``values`` (``changed``: the names set)."""
        unknown = changed - DYNAMIC_KEYS
        if unknown:
            raise ValueError(f"parameters {sorted(unknown)}: bs_node cannot change them while it runs")
        if changed & SCHEDULER_KEYS:
            SlotConfig(float(values["vsi_wait_s"]), float(values["late_vsi_max_age_s"]),
                       self.scheduler.config.truth_buffer)
        if changed & FAULT_KEYS:
            BsFaults.check(values)
        if changed & SLOT_KEYS:
            SlotPhysicsConfig.from_parameters(values)
        if changed & PREDICTOR_KEYS:
            key = (str(values["method"]), float(values["min_vision_score"]))
            if key not in self._predictors:
                Method.from_cli_name(key[0])
                self._predictors[key] = self._load(values)  # BsParameterError (a ValueError) names the weights

    def apply(self, changes: dict, values: dict) -> None:
        """Apply ``changes`` (accepted, validated) with ``values`` the node's parameter values after them."""
        names = frozenset(changes)
        if names & SCHEDULER_KEYS:
            self.scheduler.retune(float(values["vsi_wait_s"]), float(values["late_vsi_max_age_s"]))
        if names & PREDICTOR_KEYS:
            key = (str(values["method"]), float(values["min_vision_score"]))
            predictor = self._predictors.get(key) or self._load(values)
            method = Method.from_cli_name(key[0])
            tracker = self.bs.tracker
            tracker.predictor = predictor
            tracker.cfg = dataclasses.replace(tracker.cfg, method=method)
            self.bs.predictor, self.bs.method = predictor, method
        if names & FAULT_KEYS:
            self.bs.faults.retune(values, self.counters)
            self.bs.physics, self.bs.sim = self.bs.faults.physics, self.bs.faults.sim
        if names & SLOT_KEYS:
            config = SlotPhysicsConfig.from_parameters(values)
            self.slot_core.config = config
            self.bs.config = config
