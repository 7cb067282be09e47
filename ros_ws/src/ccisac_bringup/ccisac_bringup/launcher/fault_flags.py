"""``ccisac-launch --fault KIND=VALUE``: one row of :data:`FAULT_FLAGS` per kind (docs/reliability.md).

A row names the node whose fault parameters the kind sets, those parameters, the parser of its
VALUE and an example (the ``--fault`` help is made of the examples). Window and step kinds append
to the list already given (``--fault`` is repeatable; the union is validated), the other kinds set
their value (the last one given wins). ``kill`` is for the launcher itself: a :class:`KillFault`.
Every error names the flag as given (``--fault KIND=VALUE``) and the syntax expected.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from ccisac_bs.tracker import SYNC_OFFSET_MODES
from ccisac_msgs_py import faults

from .graph import GRAPH, NodeSpec, processes

#: Nodes ``--fault kill=`` may not name: the flight's clock and the recording restart from scratch.
UNKILLABLE = ("scene_node", "recorder_node")


@dataclass(frozen=True)
class KillFault:
    """SIGKILL ``node`` at flight time ``t_s`` [s] (``--fault kill=NODE@T``)."""

    node: str
    t_s: float


@dataclass(frozen=True)
class FaultFlag:
    """One ``--fault`` kind: ``parse(flag, value, row, section)`` checks VALUE (``flag``, the flag as
    given, heads every error) and returns the parameter values it sets, given the ``section`` of
    parameters the earlier ``--fault`` flags set on ``node`` (or, for ``kill``, a :class:`KillFault`)."""

    kind: str
    node: str  # "" for the launcher itself
    params: tuple[str, ...]
    parse: Callable[[str, str, FaultFlag, dict], dict | KillFault]
    example: str  # KIND=VALUE, as in the help
    note: str = ""  # after the example in the help

    @property
    def help(self) -> str:
        return f"{self.example} ({self.note})" if self.note else self.example


def _windows(flag: str, value: str, row: FaultFlag, section: dict) -> dict:
    """``START:END[,...]`` [s], appended to the earlier windows of the kind (the union must be disjoint)."""
    (key,) = row.params
    merged = ",".join(x for x in (section.get(key, ""), value) if x)
    faults.parse_windows(flag, merged)
    return {key: merged}


def _steps(flag: str, value: str, row: FaultFlag, section: dict) -> dict:
    """``T:VALUE[,...]``, appended to the earlier steps of the kind (the times must increase)."""
    (key,) = row.params
    merged = ",".join(x for x in (section.get(key, ""), value) if x)
    faults.parse_steps(flag, merged)
    return {key: merged}


def _rate(flag: str, value: str, row: FaultFlag, section: dict) -> dict:
    """A probability in [0, 1]."""
    x = faults.parse_number(flag, value, "a probability, e.g. 0.3")
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"{flag}: expected a probability in [0, 1], got {value!r}")
    return {row.params[0]: x}


def _seconds(flag: str, value: str, row: FaultFlag, section: dict) -> dict:
    """A time in [0, 1] s."""
    x = faults.parse_number(flag, value, "a time [s], e.g. 0.005")
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"{flag}: expected a time in [0, 1] s, got {value!r}")
    return {row.params[0]: x}


def _period(flag: str, value: str, row: FaultFlag, section: dict) -> dict:
    """``PERIOD:DURATION`` [s], 0 < DURATION < PERIOD: params (period, duration)."""
    bits = value.split(":")
    if len(bits) != 2:
        raise ValueError(f"{flag}: expected PERIOD:DURATION [s], e.g. {row.example}")
    period, duration = (faults.parse_number(flag, b, "PERIOD:DURATION [s]") for b in bits)
    if not 0.0 < duration < period:
        raise ValueError(f"{flag}: expected 0 < DURATION < PERIOD, got {value!r}")
    return dict(zip(row.params, (period, duration)))


def _sync_offset(flag: str, value: str, row: FaultFlag, section: dict) -> dict:
    """``MODE[:MAX_S]``, MODE of ``ccisac_bs.tracker.SYNC_OFFSET_MODES``, MAX_S in [0, 1] s: params (mode, max)."""
    mode_key, max_key = row.params
    mode, _, t = value.partition(":")
    if mode not in SYNC_OFFSET_MODES:
        raise ValueError(f"{flag}: expected MODE[:MAX_S] with MODE one of {list(SYNC_OFFSET_MODES)}")
    out: dict = {mode_key: mode}
    if t:
        x = faults.parse_number(flag, t, "MAX_S [s]")
        if not 0.0 <= x <= 1.0:
            raise ValueError(f"{flag}: expected MAX_S in [0, 1] s, got {t!r}")
        out[max_key] = x
    return out


def _kill(flag: str, value: str, row: FaultFlag, section: dict) -> KillFault:
    """``NODE@T``: a node of the graph but :data:`UNKILLABLE`, T in [0, MAX_FAULT_TIME_S] s."""
    name, at, t = value.partition("@")
    if not at or not name:
        raise ValueError(f"{flag}: expected NODE@T (e.g. {row.example})")
    known = [s.name for s in GRAPH if s.name not in UNKILLABLE]
    if name not in known:
        raise ValueError(f"{flag}: expected a node of {known} ({', '.join(UNKILLABLE)} cannot be killed)")
    x = faults.parse_number(flag, t, "T [s]")
    if not 0.0 <= x <= faults.MAX_FAULT_TIME_S:
        raise ValueError(f"{flag}: expected 0 <= T <= {faults.MAX_FAULT_TIME_S:g} s, got {t!r}")
    return KillFault(name, x)


#: ``--fault KIND=VALUE`` kinds, in the order of the help; times are seconds of flight time.
FAULT_FLAGS: dict[str, FaultFlag] = {
    row.kind: row
    for row in (
        FaultFlag("camera-blackout", "camera_node", ("fault.camera_blackout",), _windows, "camera-blackout=2:4"),
        FaultFlag("camera-blackout-every", "camera_node",
                  ("fault.camera_blackout_period_s", "fault.camera_blackout_duration_s"), _period,
                  "camera-blackout-every=5:1"),
        FaultFlag("occlusion", "camera_node", ("fault.occlusion",), _windows, "occlusion=3:4"),
        FaultFlag("detector-miss", "camera_node", ("fault.detector_miss_rate",), _rate, "detector-miss=0.3"),
        FaultFlag("echo-loss-burst", "bs_node", ("fault.echo_loss_bursts",), _windows, "echo-loss-burst=3:5"),
        FaultFlag("echo-loss", "bs_node", ("echo_loss_rate",), _rate, "echo-loss=0.2"),
        FaultFlag("snr-step", "bs_node", ("fault.snr_steps",), _steps, "snr-step=4:-60"),
        FaultFlag("clock-jitter", "bs_node", ("fault.clock_jitter_s",), _seconds, "clock-jitter=0.005"),
        FaultFlag("sync-offset", "bs_node", ("sync_offset_mode", "sync_offset_max_s"), _sync_offset,
                  "sync-offset=random:0.0167"),
        FaultFlag("kill", "", (), _kill, "kill=bs_node@5", note="needs --respawn"),
    )
}


def help_text() -> str:
    """The ``--fault`` help: every kind's example."""
    examples = ", ".join(row.help for row in FAULT_FLAGS.values())
    return f"inject a fault (repeatable; times in s of flight time): {examples}; see docs/reliability.md"


def parse_faults(values: list[str] | None) -> tuple[dict[str, dict], list[KillFault]]:
    """``--fault`` values -> (per-node parameter overrides, kills by time); errors name the flag and the syntax."""
    params: dict[str, dict] = {}
    kills: list[KillFault] = []
    for raw in values or []:
        flag = f"--fault {raw}"
        kind, sep, value = raw.partition("=")
        kind, value = kind.strip(), value.strip()
        if not sep or kind not in FAULT_FLAGS:
            raise ValueError(f"{flag}: expected KIND=VALUE with KIND one of {sorted(FAULT_FLAGS)}")
        row = FAULT_FLAGS[kind]
        section = params.setdefault(row.node, {}) if row.node else {}
        result = row.parse(flag, value, row, section)
        if isinstance(result, KillFault):
            kills.append(result)
        else:
            section.update(result)
    return params, sorted(kills, key=lambda k: k.t_s)


def check_kills(kills: list[KillFault], graph: tuple[NodeSpec, ...], *, respawn: bool, single_process: bool,
                layout: str = "per-node") -> None:
    """Kills need ``--respawn`` (to recover), processes (not ``--single-process``), their node in the graph, and
    under ``--layout hosts`` a node with a process of its own (a SIGKILL would take every node of a shared one)."""
    if kills and not respawn:
        raise ValueError(f"--fault kill={kills[0].node}@{kills[0].t_s:g}: needs --respawn (to recover)")
    if kills and (single_process or layout == "single"):
        raise ValueError("--fault kill=...: not with --single-process (there is no process to kill)")
    missing = sorted({k.node for k in kills} - {s.name for s in graph})
    if missing:
        raise ValueError(f"--fault kill={missing[0]}@...: {missing[0]} is not in the graph (--nodes)")
    if kills and layout != "per-node":
        shared = {n: p for p in processes(graph, layout) if p.shared for n in p.node_names}
        for k in kills:
            if k.node in shared:
                p = shared[k.node]
                raise ValueError(f"--fault kill={k.node}@{k.t_s:g}: under --layout {layout} {k.node} shares the "
                                 f"process {p.name} with {', '.join(n for n in p.node_names if n != k.node)} (a "
                                 f"SIGKILL would take them all); use --layout per-node")
