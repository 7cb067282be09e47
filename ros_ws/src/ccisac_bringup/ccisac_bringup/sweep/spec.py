"""The sweep file of ``ccisac-sweep`` (docs/sweeps.md, "The sweep file"): parsed, validated, expanded to cells and
(cell, flight) tasks.

A sweep file is YAML::

    name: latency_level          # default: the file's stem
    seed: 0                      # the sweep seed: every task's random streams derive from it
    scenario:
      seed: 0                    # scene seed (scene_node and camera_node ``seed``)
      flights: {held_out: 4}     # a list of ids | {held_out: N or all} | {range: [start, stop]}
      duration_s: null           # closed loop, camera engine: seconds of each flight (null: the whole flight)
      camera: engine             # the closed loop's camera part: engine (camera_part) | study (the paper's table)
      closed_loop_flights: null  # the closed loop on the first N of the flights only (null: all)
    protocol: closed_loop        # paper | closed_loop | both
    fixed: {bs_node.latency_ms: 0.0}         # NODE.PARAM: value, in every cell
    axes:                                    # the grid: every combination is a cell
      bs_node.latency_ms: [0, 33, 100]       # a parameter axis: a list, {range: [a, b(, step)]}, {linspace: [a, b, n]}
      case:                                  # a labelled axis: each value sets several parameters
        snr0: {bs_node.echo.snr_db: 0.0}
        few_lost: {bs_node.echo_loss_rate: 0.2}
    common_random_numbers: [bs_node.latency_ms]   # axes whose cells share random streams
    metrics: [closed_loop.track_beams, paper.rmse_az_deg]

Parameters are ``NODE.PARAM`` of the engine's nodes (``engine.closed_loop.NODES``: scene_node, camera_node,
v2eda_node, bs_node; the names of their YAML files), checked against those defaults (name and type) so a typo
fails here with the key named, not after an hour of running the defaults. Every error is a :class:`SweepError`
whose message starts with the key path.

Seeds (docs/sweeps.md, "Seeds"): a task's seed is drawn from (sweep seed, flight, the cell's labels without the
``common_random_numbers`` axes), so it depends on neither the worker nor the grid's order.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

#: The protocols (docs/paper.md, "Two protocols").
PROTOCOLS = ("paper", "closed_loop")
#: The closed loop's camera parts: the engine's (camera_part: render, detect, crop, V2EDA at the scene's fps) or the
#: paper study's table (its samples every ``frame_stride`` frames, its VSI), as ``ccisac-paper``'s closed loop.
CAMERAS = ("engine", "study")
TOP_KEYS = ("name", "description", "seed", "scenario", "protocol", "fixed", "axes", "common_random_numbers", "metrics")
SCENARIO_KEYS = ("seed", "flights", "duration_s", "camera", "closed_loop_flights")
#: bs_node parameters the paper protocol reads (the case: SNR, echo losses, offsets; the level and method pick the
#: metrics; ``seed``: the offsets' and losses' streams). Any other parameter changes only the closed loop.
PAPER_KEYS = ("bs_node.echo.snr_db", "bs_node.echo_loss_rate", "bs_node.sync_offset_mode",
              "bs_node.sync_offset_max_s", "bs_node.codebook.level", "bs_node.method", "bs_node.seed")
#: Keys the sweep sets itself (the flight, the scenario seed).
RESERVED_KEYS = ("scene_node.start_frame", "scene_node.seed", "camera_node.seed")
#: Metrics when the file names none.
DEFAULT_METRICS = {
    "closed_loop": ("closed_loop.track_beams", "closed_loop.search_beams", "closed_loop.track_fraction",
                    "closed_loop.hit_fraction", "closed_loop.losses_per_min", "closed_loop.reacquire_ms_p50",
                    "closed_loop.rmse_deg_fov.az", "closed_loop.t_comm_ms"),
    "paper": ("paper.rmse_az_deg", "paper.rmse_el_deg", "paper.track_beams", "paper.search_beams",
              "paper.hit_rate_I1"),
}


class SweepError(ValueError):
    """A bad sweep file; the message starts with the key path (``axes.bs_node.latency_ms: ...``)."""


@dataclass(frozen=True)
class Axis:
    """One axis: its name (``NODE.PARAM`` or a label), its value labels and each value's parameters."""

    name: str
    labels: tuple
    settings: tuple  # per label: {"node.param": value}

    @property
    def numeric(self) -> bool:
        return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in self.labels)


@dataclass(frozen=True)
class Cell:
    """One point of the grid: ``labels`` axis -> value label; ``overrides`` {node: {param: value}} (fixed + axes)."""

    index: int
    labels: dict
    overrides: dict

    @property
    def key(self) -> str:
        return json.dumps(self.labels, sort_keys=True)

    @property
    def cell_id(self) -> str:
        return hashlib.sha256(self.key.encode()).hexdigest()[:10]


@dataclass(frozen=True)
class Sweep:
    """A validated sweep file (module docstring)."""

    name: str
    description: str
    seed: int
    scene_seed: int
    flights: tuple
    duration_s: float | None
    camera: str
    closed_loop_flights: int | None
    protocols: tuple
    fixed: dict
    axes: tuple
    common_random_numbers: tuple
    metrics: tuple
    source: dict = field(default_factory=dict, compare=False)

    def cells(self) -> list[Cell]:
        """Every combination of the axes' values (the last axis varies fastest)."""
        out = []
        for i, combo in enumerate(itertools.product(*(range(len(a.labels)) for a in self.axes))):
            labels, flat = {}, dict(self.fixed)
            for axis, j in zip(self.axes, combo):
                labels[axis.name] = axis.labels[j]
                flat.update(axis.settings[j])
            out.append(Cell(i, labels, nest(flat)))
        return out

    def protocols_of(self, flight_position: int) -> tuple:
        """The protocols that run on the flight at this position of :attr:`flights`."""
        return tuple(p for p in self.protocols if p != "closed_loop" or self.closed_loop_flights is None
                     or flight_position < self.closed_loop_flights)

    def tasks(self) -> list[dict]:
        """The (cell, flight) tasks, cell by cell (plain dicts: they travel to the workers)."""
        out = []
        for cell in self.cells():
            for pos, flight in enumerate(self.flights):
                out.append({"id": f"{cell.cell_id}_f{int(flight):04d}", "cell": cell.index, "cell_id": cell.cell_id,
                            "labels": cell.labels, "overrides": cell.overrides, "flight": int(flight),
                            "seed": task_seed(self.seed, cell.labels, self.common_random_numbers, int(flight)),
                            "protocols": list(self.protocols_of(pos)), "scene_seed": self.scene_seed,
                            "duration_s": self.duration_s, "camera": self.camera, "metrics": list(self.metrics)})
        return out

    def digest(self) -> str:
        """Hash of what the results depend on (a resumed run must be the same sweep)."""
        d = {k: getattr(self, k) for k in ("seed", "scene_seed", "flights", "duration_s", "camera",
                                           "closed_loop_flights", "protocols", "fixed", "common_random_numbers",
                                           "metrics")}
        d["axes"] = [(a.name, a.labels, a.settings) for a in self.axes]
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=repr).encode()).hexdigest()[:16]

    def summary(self) -> dict:
        return {"name": self.name, "description": self.description, "seed": self.seed, "scene_seed": self.scene_seed,
                "flights": list(self.flights), "duration_s": self.duration_s, "camera": self.camera,
                "closed_loop_flights": self.closed_loop_flights, "protocols": list(self.protocols),
                "fixed": self.fixed, "axes": {a.name: list(a.labels) for a in self.axes},
                "common_random_numbers": list(self.common_random_numbers), "metrics": list(self.metrics),
                "digest": self.digest()}


def nest(flat: Mapping[str, object]) -> dict:
    """``{"node.param": v}`` -> ``{node: {param: v}}``."""
    out: dict = {}
    for k, v in flat.items():
        node, _, param = k.partition(".")
        out.setdefault(node, {})[param] = v
    return out


def task_seed(sweep_seed: int, labels: Mapping, common_axes, flight: int) -> int:
    """The task's seed (< 2^31): ``SeedSequence((sweep seed, flight, sha256 of the labels of the other axes))``."""
    key = json.dumps({k: v for k, v in labels.items() if k not in set(common_axes)}, sort_keys=True)
    words = np.frombuffer(hashlib.sha256(key.encode()).digest()[:16], dtype=np.uint32)
    return int(np.random.SeedSequence((int(sweep_seed), int(flight), *(int(w) for w in words)))
               .generate_state(1)[0] >> 1)


# --- parsing ------------------------------------------------------------------------------------------------

def _defaults() -> dict[str, dict]:
    from ..engine.closed_loop import engine_parameters

    return engine_parameters()


def _methods() -> tuple:
    from ..study.recording import METHODS
    from ..study.report import HIERARCHICAL_ONLY

    return (*METHODS, HIERARCHICAL_ONLY)


def _int(path: str, v, minimum: int | None = 0) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or (minimum is not None and v < minimum):
        raise SweepError(f"{path}: expected an integer{'' if minimum is None else f' >= {minimum}'}, got {v!r}")
    return int(v)


def check_key(path: str, key: str, defaults: dict[str, dict]) -> None:
    """``key`` is ``NODE.PARAM`` of an engine node's parameters, and not one the sweep sets itself."""
    node, dot, param = key.partition(".")
    if not dot or node not in defaults:
        raise SweepError(f"{path}: expected NODE.PARAM with NODE one of {sorted(defaults)}, got {key!r}")
    if param not in defaults[node]:
        raise SweepError(f"{path}: {node} has no parameter {param!r} (see its YAML file)")
    if key in RESERVED_KEYS:
        raise SweepError(f"{path}: {key} is set by the sweep (scenario.seed, scenario.flights)")


def check_value(path: str, key: str, value, defaults: dict[str, dict]):
    """``value`` for parameter ``key`` (``NODE.PARAM``), of the default's type (an int is a float's value)."""
    check_key(path, key, defaults)
    node, _, param = key.partition(".")
    d = defaults[node][param]
    ok = (isinstance(value, bool) if isinstance(d, bool) else
          isinstance(value, int) and not isinstance(value, bool) if isinstance(d, int) else
          isinstance(value, (int, float)) and not isinstance(value, bool) if isinstance(d, float) else
          isinstance(value, str) if isinstance(d, str) else
          isinstance(value, list) if isinstance(d, list) else True)
    if not ok:
        raise SweepError(f"{path}: {key} expects a {type(d).__name__} (default {d!r}), got {value!r}")
    if isinstance(d, float):
        value = float(value)
        if not math.isfinite(value):
            raise SweepError(f"{path}: {key} expects a finite number, got {value!r}")
    if key == "bs_node.method" and value not in _methods():
        raise SweepError(f"{path}: bs_node.method expects one of {list(_methods())}, got {value!r}")
    return value


def _range_values(path: str, spec: Mapping) -> list:
    if len(spec) != 1 or next(iter(spec)) not in ("range", "linspace", "values"):
        raise SweepError(f"{path}: expected a list or one of {{range: [start, stop(, step)]}}, "
                         f"{{linspace: [start, stop, n]}}, {{values: [...]}}, got {dict(spec)!r}")
    kind, args = next(iter(spec.items()))
    if kind == "values":
        if not isinstance(args, list):
            raise SweepError(f"{path}.values: expected a list, got {args!r}")
        return args
    if not isinstance(args, list) or not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in args):
        raise SweepError(f"{path}.{kind}: expected a list of numbers, got {args!r}")
    if kind == "range":
        if len(args) not in (2, 3) or (len(args) == 3 and args[2] == 0):
            raise SweepError(f"{path}.range: expected [start, stop] or [start, stop, step != 0], got {args!r}")
        step = args[2] if len(args) == 3 else 1
        if all(isinstance(a, int) for a in args):
            return list(range(args[0], args[1], step))
        n = int(math.ceil((args[1] - args[0]) / step - 1e-9))
        return [round(args[0] + i * step, 12) for i in range(max(n, 0))]
    if len(args) != 3 or not isinstance(args[2], int) or args[2] < 1:
        raise SweepError(f"{path}.linspace: expected [start, stop, n >= 1], got {args!r}")
    return [float(x) for x in np.linspace(args[0], args[1], args[2])]


def _axis(name: str, spec, defaults: dict) -> Axis:
    path = f"axes.{name}"
    if "." in name:  # a parameter axis
        check_key(path, name, defaults)
        values = spec if isinstance(spec, list) else _range_values(path, spec) if isinstance(spec, Mapping) else None
        if values is None:
            raise SweepError(f"{path}: expected a list of values or a range, got {spec!r}")
        values = [check_value(f"{path}[{i}]", name, v, defaults) for i, v in enumerate(values)]
        labels = tuple(values)
        settings = tuple({name: v} for v in values)
    else:  # a labelled axis
        if not isinstance(spec, Mapping):
            raise SweepError(f"{path}: a labelled axis (no '.') expects label: {{NODE.PARAM: value}}, got {spec!r}")
        labels, settings = [], []
        for label, params in spec.items():
            if not isinstance(params, Mapping):
                raise SweepError(f"{path}.{label}: expected {{NODE.PARAM: value}}, got {params!r}")
            labels.append(str(label))
            settings.append({k: check_value(f"{path}.{label}.{k}", str(k), v, defaults) for k, v in params.items()})
        labels, settings = tuple(labels), tuple(settings)
    if not labels:
        raise SweepError(f"{path}: expected at least one value")
    if len({json.dumps(v, sort_keys=True) for v in labels}) != len(labels):
        raise SweepError(f"{path}: repeated values {list(labels)}")
    return Axis(name, labels, settings)


def _flights(spec) -> tuple:
    path = "scenario.flights"
    if isinstance(spec, list):
        flights = [_int(f"{path}[{i}]", f) for i, f in enumerate(spec)]
    elif isinstance(spec, Mapping) and list(spec) == ["held_out"]:
        n = spec["held_out"]
        from ..study.paper import held_out_flights, load_config

        cfg = load_config()
        held = [int(f) for f in held_out_flights(cfg["n_flights"], cfg["split_fractions"], cfg["split_seed"])]
        flights = held if n == "all" else held[: _int(f"{path}.held_out", n, 1)]
    elif isinstance(spec, Mapping) and list(spec) == ["range"]:
        r = spec["range"]
        if not (isinstance(r, list) and len(r) == 2):
            raise SweepError(f"{path}.range: expected [start, stop], got {r!r}")
        flights = list(range(_int(f"{path}.range[0]", r[0]), _int(f"{path}.range[1]", r[1])))
    else:
        raise SweepError(f"{path}: expected a list of flight ids, {{held_out: N or all}} or {{range: [start, stop]}}, "
                         f"got {spec!r}")
    if not flights:
        raise SweepError(f"{path}: expected at least one flight")
    if len(set(flights)) != len(flights):
        raise SweepError(f"{path}: repeated flights {flights}")
    return tuple(flights)


def parse(doc, name: str = "sweep") -> Sweep:
    """A :class:`Sweep` from the file's YAML document (module docstring); :class:`SweepError` naming the key."""
    from .tasks import metric_names

    if not isinstance(doc, Mapping):
        raise SweepError(f"(top level): expected a mapping of {list(TOP_KEYS)}, got {type(doc).__name__}")
    bad = sorted(set(doc) - set(TOP_KEYS))
    if bad:
        raise SweepError(f"{bad[0]}: unknown key; expected {list(TOP_KEYS)}")
    for k in ("scenario", "axes"):
        if k not in doc:
            raise SweepError(f"{k}: missing")
    defaults = _defaults()
    seed = _int("seed", doc.get("seed", 0))
    sc = doc["scenario"]
    if not isinstance(sc, Mapping):
        raise SweepError(f"scenario: expected a mapping of {list(SCENARIO_KEYS)}, got {sc!r}")
    bad = sorted(set(sc) - set(SCENARIO_KEYS))
    if bad:
        raise SweepError(f"scenario.{bad[0]}: unknown key; expected {list(SCENARIO_KEYS)}")
    if "flights" not in sc:
        raise SweepError("scenario.flights: missing")
    scene_seed = _int("scenario.seed", sc.get("seed", 0))
    flights = _flights(sc["flights"])
    duration = sc.get("duration_s")
    if duration is not None and (isinstance(duration, bool) or not isinstance(duration, (int, float))
                                 or not duration > 0):
        raise SweepError(f"scenario.duration_s: expected seconds > 0 or null, got {duration!r}")
    camera = sc.get("camera", "engine")
    if camera not in CAMERAS:
        raise SweepError(f"scenario.camera: expected one of {list(CAMERAS)}, got {camera!r}")
    clf = sc.get("closed_loop_flights")
    clf = None if clf is None else _int("scenario.closed_loop_flights", clf, 1)
    proto = doc.get("protocol", "closed_loop")
    protocols = PROTOCOLS if proto == "both" else (proto,) if proto in PROTOCOLS else None
    if protocols is None:
        raise SweepError(f"protocol: expected paper, closed_loop or both, got {proto!r}")

    fixed_doc = doc.get("fixed") or {}
    if not isinstance(fixed_doc, Mapping):
        raise SweepError(f"fixed: expected {{NODE.PARAM: value}}, got {fixed_doc!r}")
    fixed = {str(k): check_value(f"fixed.{k}", str(k), v, defaults) for k, v in fixed_doc.items()}
    axes_doc = doc["axes"]
    if not isinstance(axes_doc, Mapping) or not axes_doc:
        raise SweepError(f"axes: expected a mapping of at least one axis, got {axes_doc!r}")
    axes = tuple(_axis(str(k), v, defaults) for k, v in axes_doc.items())
    seen: dict[str, str] = {}
    for a in axes:
        for k in {k for s in a.settings for k in s}:
            if k in seen:
                raise SweepError(f"axes.{a.name}: sets {k}, which axis {seen[k]} sets too")
            seen[k] = a.name
    keys = set(fixed) | set(seen)

    study_camera = "paper" in protocols or ("closed_loop" in protocols and camera == "study")
    if study_camera:
        for k in sorted(keys):
            if not k.startswith("bs_node."):
                where = f"axes.{seen[k]}" if k in seen else f"fixed.{k}"
                raise SweepError(f"{where}: {k} changes the camera part, which the paper protocol and the closed "
                                 "loop on the study's camera take from the study's table; use protocol closed_loop "
                                 "with scenario.camera engine")
        if duration is not None:
            raise SweepError("scenario.duration_s: the paper protocol and the study's camera run whole flights; "
                             "expected null")
    if protocols == ("paper",):
        for k in sorted(keys - set(PAPER_KEYS)):
            where = f"axes.{seen[k]}" if k in seen else f"fixed.{k}"
            raise SweepError(f"{where}: the paper protocol does not read {k} (it reads {list(PAPER_KEYS)}); use "
                             "protocol closed_loop or both")
    if clf is not None and "closed_loop" not in protocols:
        raise SweepError("scenario.closed_loop_flights: the sweep runs no closed loop (protocol)")

    crn = doc.get("common_random_numbers") or []
    names = [a.name for a in axes]
    if not isinstance(crn, list):
        raise SweepError(f"common_random_numbers: expected a list of axis names, got {crn!r}")
    for i, a in enumerate(crn):
        if a not in names:
            raise SweepError(f"common_random_numbers[{i}]: {a!r} is not an axis (axes: {names})")

    known = metric_names()
    metrics = doc.get("metrics")
    if metrics is None:
        metrics = [m for p in protocols for m in DEFAULT_METRICS[p]]
    if not isinstance(metrics, list) or not metrics:
        raise SweepError(f"metrics: expected a non-empty list of metric names, got {metrics!r}")
    for i, m in enumerate(metrics):
        proto_of = str(m).partition(".")[0]
        if proto_of not in PROTOCOLS or m not in known[proto_of]:
            near = [k for p in PROTOCOLS for k in known[p] if str(m).split(".")[-1] in k][:6]
            raise SweepError(f"metrics[{i}]: unknown metric {m!r}; expected paper.NAME or closed_loop.NAME "
                             f"(docs/sweeps.md, \"Metrics\"){f', e.g. {near}' if near else ''}")
        if proto_of not in protocols:
            raise SweepError(f"metrics[{i}]: {m} is a {proto_of} metric but the protocol is {proto}")
    if len(set(metrics)) != len(metrics):
        raise SweepError(f"metrics: repeated names {metrics}")
    desc = doc.get("description", "")
    return Sweep(str(doc.get("name", name)), str(desc or ""), seed, scene_seed, flights,
                 None if duration is None else float(duration), camera, clf, tuple(protocols), fixed, axes,
                 tuple(crn), tuple(metrics), dict(doc))


def shipped(name: str) -> Path:
    """The path of a sweep file shipped with the package (``config/sweeps/<name>.yaml``)."""
    from ccisac_msgs_py.paths import share_file

    return share_file("ccisac_bringup", "config", "sweeps", f"{name}.yaml")


def load(path: str | Path) -> Sweep:
    """Read and :func:`parse` a sweep file (a path, or the name of a shipped one: ``paper``, ``latency_level``)."""
    p = Path(path)
    if not p.is_file() and p.suffix == "" and "/" not in str(path):
        try:
            p = shipped(str(path))
        except (FileNotFoundError, LookupError):
            pass
    try:
        doc = yaml.safe_load(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SweepError(f"(file): {path} does not exist") from None
    except yaml.YAMLError as exc:
        raise SweepError(f"(file): not YAML: {' '.join(str(exc).split())}") from None
    return parse(doc, p.stem)
