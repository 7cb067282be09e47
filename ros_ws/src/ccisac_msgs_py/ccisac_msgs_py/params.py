"""Node parameters without rclpy: the specification of one parameter, and the validated run-time changes.

* :class:`Param`: one node parameter (name, description, allowed ``[lo, hi]`` for numbers or ``choices``
  for strings, and whether it is ``dynamic``). The defaults are in the node's YAML file (one per node, in
  its package's ``config/``); the table of :class:`Param` beside the node's code says what is allowed and
  what may change while the node runs. Every value is checked at start-up (:meth:`Param.check`) and on
  every ``set_parameters`` (:class:`ParameterChanges`).
* :class:`ParameterChanges`: the run-time side (docs/graph.md, "Run-time parameters"). A set request is
  accepted only when every parameter in it is ``dynamic`` and valid (alone, then all together through the
  node's ``validate`` hook); otherwise it is refused as a whole, with a reason that names the parameter and
  what is allowed. The accepted values wait in :meth:`ParameterChanges.take`: the node applies them at its
  next slot or frame boundary, never in the middle of one. A parameter that is not dynamic is declared
  ``read_only`` (``ccisac_msgs_py.node_runtime.declare_parameters``), so rclpy refuses it before this
  class sees it; :meth:`ParameterChanges.propose` refuses it too (a node without rclpy's check).

The rclpy side (the descriptors, the set-parameters callback) is ``ccisac_msgs_py.node_runtime``.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass


class ParameterError(ValueError):
    """An invalid node parameter (name, value and the allowed range in the message)."""


@dataclass(frozen=True)
class Param:
    """One node parameter: allowed ``[lo, hi]`` for numbers, ``choices`` for strings; ``dynamic``: it may be
    set while the node runs (it takes effect at the node's next slot or frame), else it is read-only."""

    name: str
    description: str
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] | None = None
    dynamic: bool = False

    def check(self, value):
        """``value`` if allowed, else :class:`ParameterError` naming the parameter and what is allowed."""
        if self.choices is not None:
            if value not in self.choices:
                raise ParameterError(f"parameter '{self.name}': expected one of {list(self.choices)}, got {value!r}")
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            if self.lo is None and self.hi is None:
                return value
            raise ParameterError(f"parameter '{self.name}': expected a number in [{self.lo}, {self.hi}], got {value!r}")
        if (
            not math.isfinite(value)
            or (self.lo is not None and value < self.lo)
            or (self.hi is not None and value > self.hi)
        ):
            raise ParameterError(f"parameter '{self.name}': expected a value in [{self.lo}, {self.hi}], got {value!r}")
        return value

    def constraints(self) -> str:
        """The allowed values as text (``ros2 param describe``: additional constraints)."""
        if self.choices is not None:
            text = f"one of {list(self.choices)}"
        elif self.lo is not None or self.hi is not None:
            text = f"[{self.lo}, {self.hi}]"
        else:
            text = ""
        when = "dynamic: takes effect at the next slot/frame" if self.dynamic else "read-only: set at start-up"
        return f"{text}; {when}" if text else when


def read_only_reason(name: str) -> str:
    """Why a set of a parameter that is not dynamic is refused."""
    return f"parameter '{name}': read-only (set at start-up with --ros-args -p or --params-file)"


class ParameterChanges:
    """Validated run-time changes of one node's parameters (module docstring).

    ``specs``: the node's parameters; ``values``: their start-up values (validated); ``validate(values,
    changed)``: the node's check of a whole candidate set (``values`` with the changes in, ``changed`` the
    names), raising ``ValueError`` naming what is wrong (e.g. a fault window that does not parse), or None.
    Names that are not in ``specs`` (rclpy's own ``use_sim_time``) are not this class's business: ignored.
    Thread-safe: a set request may come on another executor thread than the slots.
    """

    def __init__(self, specs: Sequence[Param], values: Mapping[str, object],
                 validate: Callable[[dict, frozenset], None] | None = None):
        self.specs = {s.name: s for s in specs}
        self.values = dict(values)
        self.validate = validate
        self._pending: dict[str, object] = {}
        self._lock = threading.Lock()

    @property
    def dynamic(self) -> tuple[str, ...]:
        """Names of the parameters that may change while the node runs."""
        return tuple(n for n, s in self.specs.items() if s.dynamic)

    def propose(self, changes: Mapping[str, object]) -> str | None:
        """Accept ``changes`` (name -> value) as a whole, or refuse them: None, or the reason (one line)."""
        ours = {n: v for n, v in changes.items() if n in self.specs}
        try:
            for name, value in ours.items():
                spec = self.specs[name]
                if not spec.dynamic:
                    return read_only_reason(name)
                spec.check(value)
            with self._lock:
                candidate = {**self.values, **ours}
                if ours and self.validate is not None:
                    self.validate(candidate, frozenset(ours))
                self.values = candidate
                self._pending.update(ours)
        except ValueError as exc:  # ParameterError included
            return str(exc)
        return None

    def take(self) -> dict[str, object]:
        """The accepted changes since the last call (name -> value), for the node's next slot or frame."""
        with self._lock:
            out, self._pending = self._pending, {}
        return out

    @property
    def pending(self) -> bool:
        with self._lock:
            return bool(self._pending)
