"""Fault-injection schedules shared by the nodes and the launcher (docs/reliability.md; pure Python, no rclpy).

A fault is active over *windows* of flight time ``t`` [s], the time since the flight's first
truth instant: ``t = (stamp_ns - t0_ns) / 1e9`` with ``t0_ns`` the stamp of frame 0. A node
learns ``t0_ns`` from the first truth it receives, or from its ``fault.t0_ns`` parameter
(the launcher passes it to a respawned node, so its windows keep their place in the flight).

Text forms (ROS string parameters and ``ccisac-launch --fault`` values):

* windows ``"START:END[,START:END...]"`` [s], ``0 <= START < END <= MAX_FAULT_TIME_S``, sorted
  and disjoint, e.g. ``"2:4,6:7"``; ``""`` = none;
* steps ``"T:VALUE[,T:VALUE...]"`` (T [s] strictly increasing), e.g. ``"4:-60,6:0"``: from T on,
  the value is VALUE (an SNR [dB]); before the first step the node's configured value holds.

Every fault a node is configured with is written to its ``/diagnostics`` status (so the MCAP
has it) under ``fault.<kind>.<i>.start_s`` / ``.end_s`` for windows, ``fault.<kind>.<i>.t_s`` /
``.value`` for steps, ``fault.<kind>.period_s`` / ``.duration_s`` for periodic windows and
``fault.t0_ns``; :func:`faults_from_diagnostics` reads them back (``ccisac_bringup.study.recovery``).

:class:`FaultPlan` is a node's whole schedule (its windows, periodic windows, steps and scalar
faults over one :class:`FaultClock`) and writes that record, once frame 0 is known.
"""

from __future__ import annotations

import math
import re
from collections.abc import MutableMapping
from dataclasses import dataclass

#: Latest fault time [s] accepted (a day: longer than any flight this graph runs).
MAX_FAULT_TIME_S = 86_400.0
#: The diagnostics key prefix of fault-injection records.
KEY_PREFIX = "fault."
T0_KEY = "fault.t0_ns"

#: Window kinds (``fault.<kind>.<i>.start_s``) and step kinds the nodes record.
CAMERA_BLACKOUT = "camera_blackout"
CAMERA_BLACKOUT_PERIODIC = f"{CAMERA_BLACKOUT}_periodic"  # fault.camera_blackout_periodic.period_s / .duration_s
OCCLUSION = "occlusion"
ECHO_LOSS_BURST = "echo_loss_burst"
SNR_STEP = "snr_step"
KILL = "kill"  # fault.kill.<node>.<i>.start_s (SIGKILL) / .end_s (respawn), written by ccisac-launch


def parse_number(name: str, text: str, what: str) -> float:
    """``text`` as a finite float; errors are headed by ``name`` (a parameter or a launcher flag)."""
    try:
        x = float(text)
    except ValueError:
        raise ValueError(f"{name}: expected {what} as a number, got {text!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{name}: expected a finite {what}, got {text!r}")
    return x


def _text(name: str, text, example: str) -> str:
    if text is None:
        return ""
    if not isinstance(text, str):  # e.g. YAML 1.1 reads an unquoted 2:4 as the base-60 integer 124
        raise ValueError(f"{name}: expected a string like \"{example}\" (quote it in YAML), got {text!r}")
    return text.strip()


def parse_windows(name: str, text: str) -> tuple[tuple[float, float], ...]:
    """``"2:4,6:7"`` -> ((2.0, 4.0), (6.0, 7.0)); ``name`` (the parameter or flag) heads every error."""
    text = _text(name, text, "2:4")
    if not text:
        return ()
    spans = []
    for part in text.split(","):
        bits = part.strip().split(":")
        if len(bits) != 2:
            raise ValueError(f"{name}: expected START:END [s] (e.g. 2:4), got {part.strip()!r}")
        s, e = (parse_number(name, b, "time [s]") for b in bits)
        if not 0.0 <= s < e <= MAX_FAULT_TIME_S:
            raise ValueError(f"{name}: expected 0 <= START < END <= {MAX_FAULT_TIME_S:g} s, got {part.strip()!r}")
        spans.append((s, e))
    spans.sort()
    for (s0, e0), (s1, e1) in zip(spans, spans[1:]):
        if s1 < e0:
            raise ValueError(f"{name}: windows {s0:g}:{e0:g} and {s1:g}:{e1:g} overlap")
    return tuple(spans)


def parse_steps(name: str, text: str, lo: float = -math.inf, hi: float = math.inf) -> tuple[tuple[float, float], ...]:
    """``"4:-60,6:0"`` -> ((4.0, -60.0), (6.0, 0.0)); times strictly increasing, values in [lo, hi]."""
    text = _text(name, text, "4:-60")
    if not text:
        return ()
    steps = []
    for part in text.split(","):
        bits = part.strip().split(":")
        if len(bits) != 2:
            raise ValueError(f"{name}: expected T:VALUE (e.g. 4:-60), got {part.strip()!r}")
        t = parse_number(name, bits[0], "time [s]")
        v = parse_number(name, bits[1], "value")
        if not 0.0 <= t <= MAX_FAULT_TIME_S:
            raise ValueError(f"{name}: expected 0 <= T <= {MAX_FAULT_TIME_S:g} s, got {part.strip()!r}")
        if not lo <= v <= hi:
            raise ValueError(f"{name}: expected VALUE in [{lo:g}, {hi:g}], got {part.strip()!r}")
        steps.append((t, v))
    for (t0, _), (t1, _) in zip(steps, steps[1:]):
        if t1 <= t0:
            raise ValueError(f"{name}: step times must increase, got {t0:g} then {t1:g}")
    return tuple(steps)


def in_windows(spans, t_s: float) -> bool:
    """True when ``t_s`` lies in one of the ``[start, end)`` spans."""
    return any(s <= t_s < e for s, e in spans)


def in_periodic(period_s: float, duration_s: float, t_s: float) -> bool:
    """Periodic windows ``[k P, k P + D)`` for k >= 1 (P = ``period_s``, D = ``duration_s``; P = 0: never)."""
    if period_s <= 0.0 or duration_s <= 0.0 or t_s < period_s:
        return False
    return math.fmod(t_s, period_s) < duration_s


def periodic_spans(period_s: float, duration_s: float, horizon_s: float) -> tuple[tuple[float, float], ...]:
    """The spans of :func:`in_periodic` that start before ``horizon_s``."""
    if period_s <= 0.0 or duration_s <= 0.0:
        return ()
    n = int(horizon_s // period_s)
    return tuple((k * period_s, k * period_s + duration_s) for k in range(1, n + 1) if k * period_s < horizon_s)


def step_value(steps, t_s: float, base: float) -> float:
    """The value of a step schedule at ``t_s`` (``base`` before the first step)."""
    v = base
    for t, x in steps:
        if t_s >= t:
            v = x
        else:
            break
    return v


def step_spans(steps, base: float, horizon_s: float = MAX_FAULT_TIME_S) -> tuple[tuple[float, float], ...]:
    """Spans over which a step schedule differs from ``base`` (the fault is active), merged."""
    spans: list[tuple[float, float]] = []
    edges = [*steps, (horizon_s, base)]
    for (t, v), (t_next, _) in zip(edges, edges[1:]):
        if v != base and t_next > t:
            if spans and spans[-1][1] == t:
                spans[-1] = (spans[-1][0], t_next)
            else:
                spans.append((t, t_next))
    return tuple(spans)


class FaultClock:
    """Flight time [s] of a stamp. ``t0_ns`` > 0 fixes frame 0's stamp; 0 = the first stamp seen."""

    def __init__(self, t0_ns: int = 0):
        self.t0_ns = int(t0_ns) if t0_ns and t0_ns > 0 else None

    def t_s(self, stamp_ns: int) -> float:
        if self.t0_ns is None:
            self.t0_ns = int(stamp_ns)
        return (int(stamp_ns) - self.t0_ns) / 1e9


class FaultPlan:
    """The fault schedule of one node over flight time [s] (all faults off when nothing is added).

    Built from the node's ``fault.*`` parameters (the ``add_*`` methods parse and validate them and raise
    ``ValueError`` naming the parameter); asked per frame with the frame's stamp [ns]:
    :meth:`flight_time_s`, then :meth:`active` (windows, periodic windows) and :meth:`value` (steps).
    :attr:`config` is the diagnostics record of the plan (module docstring); :meth:`flight_time_s` writes
    it, with ``fault.t0_ns``, into the node's counters once frame 0 is known.
    """

    def __init__(self, t0_ns: int = 0):
        self.clock = FaultClock(t0_ns)
        self.windows: dict[str, tuple[tuple[float, float], ...]] = {}
        self.periodic: dict[str, tuple[float, float]] = {}
        self.steps: dict[str, tuple[tuple[tuple[float, float], ...], float]] = {}
        self.config: dict[str, float] = {}

    @property
    def on(self) -> bool:
        """True when any fault is configured."""
        return bool(self.config)

    def add_windows(self, kind: str, name: str, text) -> tuple[tuple[float, float], ...]:
        """Windows [s] of ``kind`` from the text of parameter ``name`` (:func:`parse_windows`)."""
        spans = parse_windows(name, text)
        self.windows[kind] = spans
        self.config.update(window_keys(kind, spans))
        return spans

    def add_periodic(self, kind: str, period_s: float, duration_s: float, period_name: str,
                     duration_name: str) -> None:
        """Periodic windows ``[k P, k P + D)`` [s] of ``kind`` (:func:`in_periodic`); P = 0 is off, else
        0 < D < P is required (``duration_name`` heads the error, ``period_name`` is cited in it)."""
        period_s, duration_s = float(period_s), float(duration_s)
        if period_s > 0 and not 0 < duration_s < period_s:
            raise ValueError(
                f"{duration_name}: expected 0 < duration < {period_name} = {period_s:g} s, got {duration_s:g}"
            )
        self.periodic[kind] = (period_s, duration_s)
        self.config.update(periodic_keys(kind, period_s, duration_s))

    def add_steps(self, kind: str, name: str, text, base: float, lo: float = -math.inf,
                  hi: float = math.inf) -> tuple[tuple[float, float], ...]:
        """Steps (T [s], value) of ``kind`` from the text of parameter ``name`` (:func:`parse_steps`); ``base``
        holds before the first step (recorded only when there are steps)."""
        steps = parse_steps(name, text, lo, hi)
        self.steps[kind] = (steps, float(base))
        if steps:
            self.config.update(step_keys(kind, steps, base))
        return steps

    def add_value(self, key: str, value: float) -> float:
        """A scalar fault (a rate, a jitter [s]) under diagnostics ``key``; recorded when > 0."""
        value = float(value)
        if value > 0:
            self.config[key] = value
        return value

    def flight_time_s(self, stamp_ns: int, counters: MutableMapping | None = None) -> float:
        """Flight time [s] of ``stamp_ns`` [ns] (the first stamp asked is frame 0 unless ``t0_ns`` was given);
        with faults on, writes :attr:`config` and ``fault.t0_ns`` into ``counters`` the first time."""
        t = self.clock.t_s(stamp_ns)
        if counters is not None and self.on and T0_KEY not in counters:
            counters.update(self.config)
            counters[T0_KEY] = self.clock.t0_ns
        return t

    def active(self, kind: str, t_s: float) -> bool:
        """True when a window or a periodic window of ``kind`` covers flight time ``t_s`` [s]."""
        if in_windows(self.windows.get(kind, ()), t_s):
            return True
        period = self.periodic.get(kind)
        return period is not None and in_periodic(period[0], period[1], t_s)

    def value(self, kind: str, t_s: float) -> float:
        """The value of the steps of ``kind`` at flight time ``t_s`` [s] (their base before the first)."""
        steps, base = self.steps[kind]
        return step_value(steps, t_s, base)


# --- diagnostics records --------------------------------------------------------------------------

def window_keys(kind: str, spans) -> dict[str, float]:
    """``{fault.<kind>.<i>.start_s: s, fault.<kind>.<i>.end_s: e}`` of ``spans``."""
    out: dict[str, float] = {}
    for i, (s, e) in enumerate(spans):
        out[f"{KEY_PREFIX}{kind}.{i}.start_s"] = float(s)
        out[f"{KEY_PREFIX}{kind}.{i}.end_s"] = float(e)
    return out


def step_keys(kind: str, steps, base: float) -> dict[str, float]:
    """``fault.<kind>.<i>.t_s`` / ``.value`` of the steps and ``fault.<kind>.base`` (the configured value)."""
    out: dict[str, float] = {f"{KEY_PREFIX}{kind}.base": float(base)}
    for i, (t, v) in enumerate(steps):
        out[f"{KEY_PREFIX}{kind}.{i}.t_s"] = float(t)
        out[f"{KEY_PREFIX}{kind}.{i}.value"] = float(v)
    return out


def periodic_keys(kind: str, period_s: float, duration_s: float) -> dict[str, float]:
    if period_s <= 0.0 or duration_s <= 0.0:
        return {}
    return {f"{KEY_PREFIX}{kind}.period_s": float(period_s), f"{KEY_PREFIX}{kind}.duration_s": float(duration_s)}


_INDEXED = re.compile(r"^fault\.(?P<kind>[a-z_][a-z0-9_.]*?)\.(?P<i>\d+)\.(?P<field>start_s|end_s|t_s|value)$")
_PERIODIC = re.compile(r"^fault\.(?P<kind>[a-z_][a-z0-9_.]*?)\.(?P<field>period_s|duration_s|base)$")


@dataclass(frozen=True)
class RecordedFaults:
    """Fault windows read back from diagnostics: kind -> spans [s] of flight time, and ``t0_ns``."""

    t0_ns: int | None
    windows: dict[str, tuple[tuple[float, float], ...]]


def faults_from_diagnostics(values: dict[str, str], horizon_s: float) -> RecordedFaults:
    """Windows of every fault recorded in ``values`` (diagnostics key -> value text, all nodes merged).

    Periodic windows are expanded up to ``horizon_s``; a step schedule becomes the spans where it
    differs from its base. Unparseable values are skipped (a recording is evidence, not config).
    """
    idx: dict[str, dict[int, dict[str, float]]] = {}
    per: dict[str, dict[str, float]] = {}
    t0 = None
    for key, text in values.items():
        try:
            x = float(text)
        except (TypeError, ValueError):
            continue
        if key == T0_KEY:
            t0 = int(x) if x > 0 else None
            continue
        m = _INDEXED.match(key)
        if m:
            idx.setdefault(m["kind"], {}).setdefault(int(m["i"]), {})[m["field"]] = x
            continue
        m = _PERIODIC.match(key)
        if m:
            per.setdefault(m["kind"], {})[m["field"]] = x
    windows: dict[str, tuple[tuple[float, float], ...]] = {}
    for kind, items in idx.items():
        rows = [items[i] for i in sorted(items)]
        if all("start_s" in r for r in rows):
            windows[kind] = tuple((r["start_s"], r.get("end_s", horizon_s)) for r in rows)
        elif all("t_s" in r and "value" in r for r in rows):
            base = per.get(kind, {}).get("base")
            if base is not None:
                windows[kind] = step_spans([(r["t_s"], r["value"]) for r in rows], base, horizon_s)
    for kind, f in per.items():
        if "period_s" in f and "duration_s" in f:
            windows[kind] = periodic_spans(f["period_s"], f["duration_s"], horizon_s)
    return RecordedFaults(t0, {k: v for k, v in windows.items() if v})
