"""Typed defaults of the BS physics, loaded from ``config/bs_node.yaml`` (the one source).

The YAML is in the ROS parameter format ``bs_node: ros__parameters: {stage.key: value}``;
:func:`load_physics_config` groups the dotted names by stage (``echo``, ``radar``,
``music``, ``codebook``, ``scan``) into the frozen dataclasses below. The bs_node and the
offline tools read the same file (located by ``ccisac_msgs_py.paths.share_file``: the installed
share dir, else the source tree; read by ``ccisac_msgs_py.config.read_parameters``). The field
defaults below are the YAML's, pinned equal to it by ``tests/contract/test_config_defaults.py``
(partial constructions such as ``RadarConfig(cfar="os")`` and ``MusicConfig()`` rely on them).
Unknown keys of a known stage are an error (a typo must not silently fall back to a default).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

from ccisac_msgs_py.config import read_parameters
from ccisac_msgs_py.paths import config_file

PACKAGE = "ccisac_bs"
NODE_NAME = "bs_node"


@dataclass(frozen=True)
class EchoConfig:
    """Eq. (1) and the FMCW waveform. Hz, s, dB; element counts per UPA axis."""

    carrier_hz: float = 28.0e9
    bandwidth_hz: float = 128.0e6
    sample_rate_hz: float = 20.0e6
    samples_per_chirp: int = 1024
    chirps_per_dwell: int = 128
    chirp_period_s: float = 55.2e-6
    rcs_coefficient: float = 10.0
    tx_elements_h: int = 8
    tx_elements_v: int = 8
    rx_elements_h: int = 8
    rx_elements_v: int = 8
    snr_db: float = 0.0
    link_gain_db: float = 20.0
    fast_path: bool = True

    def __post_init__(self) -> None:
        for name in ("carrier_hz", "bandwidth_hz", "sample_rate_hz", "chirp_period_s", "rcs_coefficient"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"echo.{name}: expected a positive finite number, got {v!r}")
        for name in ("samples_per_chirp", "chirps_per_dwell", "tx_elements_h", "tx_elements_v",
                     "rx_elements_h", "rx_elements_v"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 2):
                raise ValueError(f"echo.{name}: expected an integer >= 2, got {v!r}")
        adc_window_s = self.samples_per_chirp / self.sample_rate_hz
        if adc_window_s > self.chirp_period_s:
            raise ValueError(
                f"echo.chirp_period_s ({self.chirp_period_s}) must be >= the ADC window "
                f"samples_per_chirp / sample_rate_hz = {adc_window_s}"
            )
        for name in ("snr_db", "link_gain_db"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"echo.{name}: expected a finite number of dB, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class RadarConfig:
    """Range-Doppler processing and CFAR."""

    cfar: str = "ca"
    cfar_pfa: float = 1.0e-7
    cfar_guard_range: int = 2
    cfar_train_range: int = 8
    cfar_guard_doppler: int = 2
    cfar_train_doppler: int = 4
    os_rank_fraction: float = 0.75
    min_range_m: float = 10.0
    max_range_m: float = 1100.0
    subbin: bool = True

    def __post_init__(self) -> None:
        if self.cfar not in ("ca", "os"):
            raise ValueError(f"radar.cfar: expected 'ca' or 'os', got {self.cfar!r}")
        if not 0.0 < self.cfar_pfa < 1.0:
            raise ValueError(f"radar.cfar_pfa: expected a probability in (0, 1), got {self.cfar_pfa!r}")
        for name in ("cfar_guard_range", "cfar_train_range", "cfar_guard_doppler", "cfar_train_doppler"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 0):
                raise ValueError(f"radar.{name}: expected an integer >= 0, got {v!r}")
        if self.cfar_train_range + self.cfar_train_doppler == 0:
            raise ValueError("radar.cfar_train_range + radar.cfar_train_doppler: need at least one training cell")
        if not 0.0 < self.os_rank_fraction < 1.0:
            raise ValueError(f"radar.os_rank_fraction: expected a value in (0, 1), got {self.os_rank_fraction!r}")
        if not 0.0 <= self.min_range_m < self.max_range_m:
            raise ValueError(
                f"radar.min_range_m, max_range_m: need 0 <= min < max, got {self.min_range_m}, {self.max_range_m}"
            )


@dataclass(frozen=True)
class MusicConfig:
    """2-D MUSIC on the receive UPA."""

    grid_points: int = 64
    power_iterations: int = 8
    newton_iterations: int = 3
    #: ESI quality gate (docs/physics.md section 6, "ESI quality"): a hit's ESI is valid only when MUSIC's
    #: direction lies within this many CRB standard deviations (the CRB at the ESI's own SNR) of the
    #: Doppler-focused ML direction; inf = no gate (every detection valid).
    max_focus_disagreement_sigma: float = 1.75

    def __post_init__(self) -> None:
        for name, lo in (("grid_points", 4), ("power_iterations", 1), ("newton_iterations", 0)):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= lo):
                raise ValueError(f"music.{name}: expected an integer >= {lo}, got {v!r}")
        k = self.max_focus_disagreement_sigma
        if not (isinstance(k, (int, float)) and not isinstance(k, bool) and k > 0):  # NaN fails k > 0
            raise ValueError(f"music.max_focus_disagreement_sigma: expected a number > 0 (inf = no gate), got {k!r}")


@dataclass(frozen=True)
class CodebookConfig:
    level: int = 4

    def __post_init__(self) -> None:
        if not (isinstance(self.level, int) and 1 <= self.level <= 6):
            raise ValueError(f"codebook.level: expected an integer in [1, 6], got {self.level!r}")


@dataclass(frozen=True)
class ScanConfig:
    hit_criterion: str = "physical"
    angle_gate_cells: float = 0.5
    hierarchical_cost: str = "expected"

    def __post_init__(self) -> None:
        if self.hit_criterion not in ("physical", "geometric"):
            raise ValueError(f"scan.hit_criterion: expected 'physical' or 'geometric', got {self.hit_criterion!r}")
        if not (math.isfinite(self.angle_gate_cells) and self.angle_gate_cells >= 0):
            raise ValueError(f"scan.angle_gate_cells: expected a number >= 0, got {self.angle_gate_cells!r}")
        if self.hierarchical_cost not in ("expected", "log2k"):
            raise ValueError(
                f"scan.hierarchical_cost: expected 'expected' or 'log2k', got {self.hierarchical_cost!r}"
            )


@dataclass(frozen=True)
class PhysicsConfig:
    echo: EchoConfig = field(default_factory=EchoConfig)
    radar: RadarConfig = field(default_factory=RadarConfig)
    music: MusicConfig = field(default_factory=MusicConfig)
    codebook: CodebookConfig = field(default_factory=CodebookConfig)
    scan: ScanConfig = field(default_factory=ScanConfig)


_STAGES = {"echo": EchoConfig, "radar": RadarConfig, "music": MusicConfig, "codebook": CodebookConfig,
           "scan": ScanConfig}


def default_config_path() -> Path:
    """The installed ``share/ccisac_bs/config/bs_node.yaml``, else the source tree's (``paths.share_file``)."""
    return config_file(PACKAGE, NODE_NAME)


def _coerce(cls, name: str, value):
    ftype = {f.name: f.type for f in dataclasses.fields(cls)}[name]
    if ftype in ("float", float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def physics_config_from_parameters(params: dict) -> PhysicsConfig:
    """``{'echo.bandwidth_hz': ..., ...}`` (ROS parameter names) -> :class:`PhysicsConfig`.

    Keys of other stages (a node's own parameters) are ignored; an unknown key of a
    physics stage raises ``ValueError`` naming it.
    """
    grouped: dict[str, dict] = {k: {} for k in _STAGES}
    for key, value in params.items():
        stage, _, name = str(key).partition(".")
        if stage not in _STAGES or not name:
            continue
        cls = _STAGES[stage]
        if name not in {f.name for f in dataclasses.fields(cls)}:
            raise ValueError(f"{key}: unknown parameter of stage '{stage}' (known: "
                             f"{sorted(f.name for f in dataclasses.fields(cls))})")
        grouped[stage][name] = _coerce(cls, name, value)
    return PhysicsConfig(**{stage: cls(**grouped[stage]) for stage, cls in _STAGES.items()})


def load_physics_config(path: str | Path | None = None, **overrides) -> PhysicsConfig:
    """Read ``bs_node.yaml`` (default: :func:`default_config_path`) into a :class:`PhysicsConfig`.

    ``overrides``: ROS-style names with ``__`` for the dot, e.g. ``echo__snr_db=-2.0``.
    """
    path = Path(path) if path is not None else default_config_path()
    params = read_parameters(path, NODE_NAME)  # ParameterFileError (a ValueError) without that mapping
    params.update({k.replace("__", "."): v for k, v in overrides.items()})
    return physics_config_from_parameters(params)


def replace(cfg: PhysicsConfig, **stage_changes) -> PhysicsConfig:
    """``replace(cfg, echo={'snr_db': -2.0})``: a copy with some fields of some stages changed."""
    changes = {}
    for stage, fields_ in stage_changes.items():
        if stage not in _STAGES:
            raise ValueError(f"replace: unknown stage {stage!r}, expected one of {sorted(_STAGES)}")
        changes[stage] = dataclasses.replace(getattr(cfg, stage), **fields_)
    return dataclasses.replace(cfg, **changes)
