"""Time for the node cores: an injected clock and a bounded join of messages by stamp (pure Python, no rclpy).

* :class:`Clock`: anything with ``now_ns() -> int`` [ns]. :class:`MonotonicClock` (``time.monotonic_ns``),
  :class:`WallClock` (``time.time_ns``) and :class:`FakeClock` (tests: set and advanced by hand, no
  sleeps). Every node hands its cores its ROS clock (``ccisac_msgs_py.node_runtime.RosClock``: system time,
  or simulated time from ``/clock`` with ``use_sim_time``), the clock of its header stamps too, so stamps,
  waits and deadlines share one time base (docs/graph.md, "Clocks"); the timing policy of a node is tested
  on a fake clock, without DDS and without a host's load deciding the outcome.
* Arrivals (:func:`arrival_ns`): a message's arrival is its clock's now; a clock that simulates time may
  say otherwise (``arrival_ns(stamp_ns)``: the ROS clock under ``use_sim_time`` never puts an arrival before
  the message's stamp, since a node can take a message before the ``/clock`` tick of its own instant).
* The lockstep clock (docs/graph.md, "Clocks"): frame k is captured at :func:`lockstep_stamp_ns` ``(k, fps)``
  = :data:`LOCKSTEP_T0_NS` + k / fps, on every machine and at any load.
* :class:`StampJoin`: the parts of one frame that arrive on different topics (odometry + camera truth,
  detection + crop, truth + VSI), keyed by the frame's stamp [ns]. Bounded per part (the oldest stamps
  are dropped first, counted), with a deadline per entry (arrival of a deadline part + ``wait_s``), and
  the stamp of the last released frame for stale / duplicate checks.

Units: stamps, instants and deadlines in integer nanoseconds (``*_ns``), durations given in seconds
(``*_s``, float) are converted once with :func:`seconds_to_ns`.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from typing import Protocol, runtime_checkable

#: Nanoseconds per second.
NS_PER_S = 1_000_000_000
#: Simulated time [ns] of frame 0 under the lockstep clock: 1 s, not 0 (ROS time 0 means "not set yet").
LOCKSTEP_T0_NS = NS_PER_S


def seconds_to_ns(seconds: float) -> int:
    """``seconds`` [s] as integer nanoseconds (rounded to the nearest ns)."""
    return int(round(float(seconds) * NS_PER_S))


def lockstep_stamp_ns(k: int, fps: float, t0_ns: int = LOCKSTEP_T0_NS) -> int:
    """Capture time [ns] of frame ``k`` (global frame index, >= 0) at ``fps`` [1/s] under the lockstep clock:
    ``t0_ns + k / fps``, rounded to the nearest ns (deterministic: a function of k and fps alone)."""
    if k < 0 or not fps > 0:
        raise ValueError(f"lockstep_stamp_ns: expected k >= 0 and fps > 0, got k={k}, fps={fps}")
    return int(t0_ns) + int(round(int(k) * NS_PER_S / float(fps)))


@runtime_checkable
class Clock(Protocol):
    """A source of the current instant [ns]."""

    def now_ns(self) -> int:
        """The current instant [ns]."""
        ...


class MonotonicClock:
    """``time.monotonic_ns()`` [ns]: never jumps (tools that time themselves; the nodes use their ROS clock)."""

    def now_ns(self) -> int:
        return time.monotonic_ns()


class WallClock:
    """``time.time_ns()`` [ns since the Unix epoch]: system time, what a node's ROS clock reads without
    ``use_sim_time`` (the capture times of a wall-clock run)."""

    def now_ns(self) -> int:
        return time.time_ns()


def arrival_ns(clock: Clock, stamp_ns: int) -> int:
    """Arrival instant [ns] on ``clock`` of a message stamped ``stamp_ns`` [ns] that is taken now: the clock's
    ``arrival_ns(stamp_ns)`` where it defines one (a simulated clock: never before the stamp), else its now."""
    arrival = getattr(clock, "arrival_ns", None)
    return int(arrival(int(stamp_ns))) if callable(arrival) else clock.now_ns()


class FakeClock:
    """A clock for tests: it stands still until :meth:`advance` or :meth:`set` moves it.

    ``simulated=True`` models a node on simulated time (:func:`arrival_ns`: never before the stamp)."""

    def __init__(self, t_ns: int = 0, simulated: bool = False):
        self.t_ns = int(t_ns)
        self.simulated = bool(simulated)

    def now_ns(self) -> int:
        return self.t_ns

    def arrival_ns(self, stamp_ns: int) -> int:
        """:func:`arrival_ns`: now; with ``simulated``, not before ``stamp_ns``."""
        return max(self.t_ns, int(stamp_ns)) if self.simulated else self.t_ns

    def advance(self, seconds: float) -> int:
        """Move forward by ``seconds`` [s] (>= 0); return the new instant [ns]."""
        if seconds < 0:
            raise ValueError(f"FakeClock.advance: expected seconds >= 0, got {seconds}")
        self.t_ns += seconds_to_ns(seconds)
        return self.t_ns

    def set(self, t_ns: int) -> None:
        """Jump to ``t_ns`` [ns] (backwards too: tests of a clock that steps)."""
        self.t_ns = int(t_ns)


class _Entry:
    """The parts of one stamp that are here: part -> value, part -> arrival instant [ns]."""

    __slots__ = ("values", "arrived_ns")

    def __init__(self) -> None:
        self.values: dict[str, object] = {}
        self.arrived_ns: dict[str, int] = {}


class StampJoin:
    """Joins the named ``parts`` of a frame by its stamp [ns]; bounded, with deadlines.

    * :meth:`add` stores one part; when every part of that stamp is here, the entry leaves the join and
      the values come back as a tuple in the order of ``parts`` (the stamp counts as released). A part
      that is already here is replaced (it keeps its first arrival instant).
    * Each part holds at most ``capacity`` stamps: past it the oldest stamp of that part loses the part
      (counted in :attr:`overflows` per part, and ``on_overflow(part, stamp_ns)`` is called).
    * Deadline of an entry: the earliest arrival [ns] (:func:`arrival_ns` on the clock) of one of its
      ``deadline_parts`` + ``wait_s`` [s];
      an entry without one of them has none. :meth:`expired` pops the entries whose deadline has come,
      :meth:`next_deadline` says when the next one comes (for a deadline timer). ``wait_s = None``: no
      deadlines at all.
    * :attr:`released_ns`: the newest stamp completed, expired, popped or :meth:`release`-d; with
      :meth:`is_stale` a caller rejects stale or duplicate input, as its contract requires.
    """

    def __init__(
        self,
        parts: Sequence[str],
        capacity: int,
        clock: Clock,
        wait_s: float | None = None,
        deadline_parts: Sequence[str] | None = None,
        on_overflow: Callable[[str, int], None] | None = None,
    ):
        self.parts = tuple(parts)
        if not self.parts or len(set(self.parts)) != len(self.parts):
            raise ValueError(f"StampJoin: expected distinct part names, got {parts!r}")
        if capacity < 1:
            raise ValueError(f"StampJoin: expected capacity >= 1, got {capacity}")
        if wait_s is not None and wait_s < 0:
            raise ValueError(f"StampJoin: expected wait_s >= 0 [s], got {wait_s}")
        self.capacity = int(capacity)
        self.clock = clock
        self.wait_ns = None if wait_s is None else seconds_to_ns(wait_s)
        self.deadline_parts = self.parts if deadline_parts is None else tuple(deadline_parts)
        unknown = set(self.deadline_parts) - set(self.parts)
        if unknown:
            raise ValueError(f"StampJoin: deadline parts {sorted(unknown)} are not among the parts {self.parts}")
        self.on_overflow = on_overflow
        self.overflows: Counter[str] = Counter()
        self.released_ns: int | None = None
        self._entries: dict[int, _Entry] = {}

    def set_wait_s(self, wait_s: float | None) -> None:
        """A new ``wait_s`` [s] (None: no deadlines), between two calls of the owner (a run-time parameter,
        ``ccisac_msgs_py.params``): every deadline from now on, those of the entries waiting included, is
        their earliest arrival + the new wait."""
        if wait_s is not None and not wait_s >= 0:
            raise ValueError(f"StampJoin: expected wait_s >= 0 [s], got {wait_s}")
        self.wait_ns = None if wait_s is None else seconds_to_ns(wait_s)

    # --- input ----------------------------------------------------------------------------------------
    def add(self, part: str, stamp_ns: int, value) -> tuple | None:
        """Store ``value`` as ``part`` of ``stamp_ns``; the completed tuple (order of ``parts``) or None."""
        if part not in self.parts:
            raise KeyError(f"StampJoin: unknown part {part!r} (parts: {self.parts})")
        stamp_ns = int(stamp_ns)
        entry = self._entries.setdefault(stamp_ns, _Entry())
        entry.values[part] = value
        if part not in entry.arrived_ns:
            entry.arrived_ns[part] = arrival_ns(self.clock, stamp_ns)
        self._trim(part)
        entry = self._entries.get(stamp_ns)
        if entry is None or len(entry.values) < len(self.parts):
            return None
        self.pop(stamp_ns)
        return tuple(entry.values[p] for p in self.parts)

    def _trim(self, part: str) -> None:
        holding = [s for s, e in self._entries.items() if part in e.values]
        if len(holding) <= self.capacity:
            return
        for stamp in sorted(holding)[: len(holding) - self.capacity]:
            entry = self._entries[stamp]
            del entry.values[part]
            del entry.arrived_ns[part]
            if not entry.values:
                del self._entries[stamp]
            self.overflows[part] += 1
            if self.on_overflow is not None:
                self.on_overflow(part, stamp)

    # --- output ---------------------------------------------------------------------------------------
    def pop(self, stamp_ns: int) -> dict[str, object]:
        """Take the entry of ``stamp_ns`` out, whatever is here (part -> value); the stamp counts as released."""
        entry = self._entries.pop(int(stamp_ns))
        self.release(stamp_ns)
        return entry.values

    def expired(self, now_ns: int | None = None) -> list[tuple[int, dict[str, object]]]:
        """Pop every entry whose deadline is at or before ``now_ns`` [ns] (default: the clock's now), in stamp
        order: ``[(stamp_ns, {part: value})]``."""
        now = self.clock.now_ns() if now_ns is None else int(now_ns)
        due = sorted(s for s in self._entries if (d := self.deadline(s)) is not None and d <= now)
        return [(s, self.pop(s)) for s in due]

    def prune(self, horizon_ns: int) -> int:
        """Drop every part whose stamp is more than ``horizon_ns`` [ns] older than the newest stamp waiting with
        that part (it will never be joined: the flow has moved on); return how many were dropped."""
        dropped = 0
        for part in self.parts:
            newest = self.newest(part)
            if newest is None:
                continue
            for stamp in [s for s, e in self._entries.items() if part in e.values and s < newest - horizon_ns]:
                entry = self._entries[stamp]
                del entry.values[part]
                del entry.arrived_ns[part]
                if not entry.values:
                    del self._entries[stamp]
                dropped += 1
        return dropped

    def release(self, stamp_ns: int) -> None:
        """Record that the frame of ``stamp_ns`` was handled (outside the join too, e.g. published at once)."""
        stamp_ns = int(stamp_ns)
        if self.released_ns is None or stamp_ns > self.released_ns:
            self.released_ns = stamp_ns

    # --- queries --------------------------------------------------------------------------------------
    def is_stale(self, stamp_ns: int) -> bool:
        """True when ``stamp_ns`` is at or before the newest released stamp (its frame was handled)."""
        return self.released_ns is not None and int(stamp_ns) <= self.released_ns

    def has(self, part: str, stamp_ns: int) -> bool:
        entry = self._entries.get(int(stamp_ns))
        return entry is not None and part in entry.values

    def get(self, stamp_ns: int) -> Mapping[str, object] | None:
        """The parts of ``stamp_ns`` that are here (read only), or None."""
        entry = self._entries.get(int(stamp_ns))
        return None if entry is None else dict(entry.values)

    def count(self, part: str) -> int:
        """How many stamps hold ``part``."""
        return sum(part in e.values for e in self._entries.values())

    def oldest(self, part: str | None = None) -> int | None:
        """The oldest stamp [ns] waiting (with ``part``, if given), or None."""
        return min((s for s, e in self._entries.items() if part is None or part in e.values), default=None)

    def newest(self, part: str | None = None) -> int | None:
        """The newest stamp [ns] waiting (with ``part``, if given), or None."""
        return max((s for s, e in self._entries.items() if part is None or part in e.values), default=None)

    def deadline(self, stamp_ns: int) -> int | None:
        """Deadline [ns] of the entry of ``stamp_ns``: earliest arrival of a deadline part + ``wait_s``; None
        without one (or without deadlines, or when the stamp is not waiting)."""
        entry = self._entries.get(int(stamp_ns))
        if entry is None or self.wait_ns is None:
            return None
        arrivals = [entry.arrived_ns[p] for p in self.deadline_parts if p in entry.arrived_ns]
        return min(arrivals) + self.wait_ns if arrivals else None

    def next_deadline(self) -> int | None:
        """The earliest deadline [ns] of any waiting entry, or None (nothing to wake up for)."""
        return min((d for s in self._entries if (d := self.deadline(s)) is not None), default=None)

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, stamp_ns: object) -> bool:
        return stamp_ns in self._entries
