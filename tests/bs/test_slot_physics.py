"""The BS slot core (``ccisac_bs.slot_physics``): the slot before the latency physics bitwise, the beam instants,
the measured latency, constant-velocity propagation and its bound, the config pinned to bs_node.yaml."""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from dataclasses import dataclass

import numpy as np
import pytest

from ccisac_bs import resources
from ccisac_bs import slot_physics as sp
from ccisac_bs.echo import EchoTarget
from ccisac_bs.slots import Slot
from ccisac_bs.tracker import CcIsacTracker, TrackerConfig, sync_offset_s
from ccisac_msgs_py import frames
from ccisac_msgs_py.config import package_parameters
from ccisac_msgs_py.timing import FakeClock
from ccisac_msgs_py.types import ESI, VSI, Method, UAVTruth

T0_NS = 1_000_000_000
FRAME_NS = 33_333_333


@pytest.fixture(scope="module")
def bs_yaml() -> dict:
    return package_parameters("ccisac_bs", "bs_node")


def slots_of_a_flight(n: int, seed: int = 11, miss: float = 0.2) -> list[Slot]:
    """A UAV at ~60-110 m crossing the FoV window, with a noisy VSI (missing for a share of frames)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        theta, phi, d = math.radians(118.0 + 0.4 * k), math.radians(35.0 + 0.2 * k), 60.0 + 0.5 * k
        pos = frames.bs_polar_to_enu(theta, phi, d)
        stamp = T0_NS + k * FRAME_NS
        truth = UAVTruth(stamp, tuple(pos), (4.0, -3.0, 1.0))
        vsi = None if rng.random() < miss else VSI(stamp, True, theta + rng.normal(0, 0.01),
                                                   phi + rng.normal(0, 0.01), 0.9)
        out.append(Slot(stamp, truth, vsi))
    return out


def old_slot(bs: sp.BsSide, slot: Slot, counters) -> tuple:
    """bs_node's slot before the latency physics, re-implemented: every beam's echo from the truth at the
    frame's stamp (+ the sync offset), one target per slot; the draws: jitter, offset, loss, dwells."""
    c = bs.config
    stamp = slot.stamp_ns
    burst, sim, jitter = bs.faults.slot_state(stamp, bs.rng, counters)
    dt = sync_offset_s(c.sync_offset_mode, c.sync_offset_max_s, bs.rng) + jitter
    pos = np.asarray(slot.truth.position_enu_m) + dt * np.asarray(slot.truth.velocity_enu_mps)
    target = EchoTarget.from_enu(pos, slot.truth.velocity_enu_mps)
    lost = burst or (c.echo_loss_rate > 0 and bs.rng.random() < c.echo_loss_rate)
    out = bs.tracker.step(stamp, slot.vsi, lambda beam: sim.dwell(target, beam, bs.rng, stamp_ns=stamp),
                          echo_lost=lost)
    return out, lost, burst


def params(bs_yaml, **kw) -> dict:
    return {**bs_yaml, **kw}


@pytest.mark.parametrize("extra", [
    {},
    {"sync_offset_mode": "random", "echo_loss_rate": 0.3, "fault.clock_jitter_s": 0.002,
     "fault.snr_steps": "0.5:-60,0.8:0", "codebook.level": 5},
], ids=["plain", "faults"])
def test_latency_zero_without_beam_timing_is_the_old_slot_bitwise(bs_yaml, extra):
    p = params(bs_yaml, seed=5, latency_ms=0.0, beam_timing="none", **extra)
    old, new = sp.bs_from_parameters(p), sp.bs_from_parameters(p)
    core, c_old = sp.SlotCore(new, None, Counter()), Counter()
    outs = []
    for slot in slots_of_a_flight(40):
        a, lost, burst = old_slot(old, slot, c_old)
        run = core.run(slot)
        outs.append((run.outcome.beam, run.outcome.esi))
        assert (run.outcome.beam, run.outcome.esi, run.outcome.msi, run.outcome.resources) == \
            (a.beam, a.esi, a.msi, a.resources)
        assert (run.echo_lost, run.burst, run.latency_s) == (lost, burst, 0.0)
    assert dict(c_old) == dict(core.counters)
    assert old.rng.random() == new.rng.random()  # the same number of draws
    assert sum(b.beams_scanned for b, _ in outs) >= 30 and any(e.valid for _, e in outs)
    if extra:  # the faults: searches of many beams, lost echoes
        assert max(b.beams_scanned for b, _ in outs) > 5 and core.counters["fault.snr_step_slots"] > 0


def test_latency_and_beam_timing_change_only_the_echo_instant(bs_yaml):
    # Same seed, same draws: with latency the slot sees the UAV later; the first beam's echo is the truth
    # propagated by L exactly (t_ssb(0) = 0), the next beams' by L + 4 j / 15 ms.
    p = params(bs_yaml, seed=2, latency_ms=100.0, beam_timing="paper", **{"codebook.level": 6})
    core = sp.SlotCore(sp.bs_from_parameters(p), None, Counter())
    runs = [core.run(s) for s in slots_of_a_flight(12, miss=0.0)]
    lit = [t for r in runs for t in r.lit]
    assert all(r.latency_s == 0.1 for r in runs)
    for r in runs:
        assert [t for _, t in r.lit] == [0.1 + sp.ssb_start_s(j, "paper") for j in range(len(r.lit))]
    assert len(lit) > len(runs)  # some slot lit more than one beam


@dataclass
class _Dwell:
    hit: bool
    esi: ESI


class _RecordingSim:
    """An echo simulator that records the target of each dwell and hits on the j-th call only."""

    def __init__(self, hit_at: int):
        self.targets, self.hit_at = [], hit_at

    def dwell(self, target, beam, rng, stamp_ns=0):
        self.targets.append(target)
        hit = len(self.targets) - 1 == self.hit_at
        return _Dwell(hit, ESI(stamp_ns, True, 2.2, 0.6, 0.0, 100.0, 20.0) if hit else ESI(stamp_ns, False))


class _NoFaults:
    def __init__(self, sim):
        self.sim = sim

    def slot_state(self, stamp_ns, rng, counters):
        return False, self.sim, 0.0


@pytest.mark.parametrize("timing", sp.BEAM_TIMINGS)
def test_each_beam_is_lit_at_capture_plus_latency_plus_its_ssb_start(timing):
    sim = _RecordingSim(hit_at=6)
    cfg = sp.SlotPhysicsConfig(latency_ms=66.0, beam_timing=timing, sync_offset_mode="none")
    tracker = CcIsacTracker(TrackerConfig(level=4, method=Method.MMFE), predictor=None)
    bs = sp.BsSide(None, Method.MMFE, None, sim, _NoFaults(sim), tracker, np.random.default_rng(0), cfg)
    theta, phi = math.radians(130.0), math.radians(40.0)
    p, v = np.asarray(frames.bs_polar_to_enu(theta, phi, 80.0)), np.array([12.0, -5.0, 2.0])
    slot = Slot(T0_NS, UAVTruth(T0_NS, tuple(p), tuple(v)), VSI(T0_NS, True, theta, phi, 0.9))
    run = sp.SlotCore(bs).run(slot)
    assert run.outcome.beam.hit and run.outcome.beam.beams_scanned == 7 == len(run.lit) == len(sim.targets)
    expect = [cfg.latency_ms * 1e-3 + sp.ssb_start_s(j, timing) for j in range(7)]
    assert [t for _, t in run.lit] == expect
    assert [b for b, _ in run.lit] == list(run.outcome.scan.illuminated)  # in scan order
    for target, t in zip(sim.targets, expect):
        assert target == EchoTarget.from_enu(p + t * v, tuple(v))


def test_ssb_starts_follow_the_numerologies_of_resources():
    # paper: beam j starts where the T_sens of the j beams before it ends (4 symbols of 1/15 ms each)
    for j in range(40):
        assert sp.ssb_start_s(j, "paper") == pytest.approx(resources.paper_times_ms(j)[0] * 1e-3, abs=1e-15)
    # FR2 case D: SSB j ends where fr2_times(j + 1) says the last SSB ends; the 65th opens the next half-frame
    dur = resources.fr2_symbol_durations_s()
    for j in range(64):
        end = sp.ssb_start_s(j, "fr2") + dur[resources.CASE_D_FIRST_SYMBOLS[j]:][:4].sum()
        assert end * 1e3 == pytest.approx(resources.fr2_times(j + 1).last_ssb_end_ms, abs=1e-9)
    assert sp.ssb_start_s(64, "fr2") == pytest.approx(5e-3 + sp.ssb_start_s(0, "fr2"))
    assert sp.ssb_start_s(0, "fr2") == pytest.approx(dur[:4].sum())  # case D: the first SSB at symbol 4
    assert sp.ssb_start_s(5, "none") == 0.0 and sp.ssb_start_s(1, "paper") == pytest.approx(4 / 15 * 1e-3)
    with pytest.raises(ValueError, match="beam timing"):
        sp.ssb_start_s(1, "fr1")
    with pytest.raises(ValueError, match="beam index"):
        sp.ssb_start_s(-1)


def test_measured_latency_is_the_stamp_clock_now_minus_the_stamp():
    sim = _RecordingSim(hit_at=0)
    cfg = sp.SlotPhysicsConfig(latency_ms=sp.MEASURED_LATENCY, beam_timing="none")
    bs = sp.BsSide(None, Method.MMFE, None, sim, _NoFaults(sim), CcIsacTracker(TrackerConfig(level=3), None),
                   np.random.default_rng(0), cfg)
    clock, counters = FakeClock(T0_NS + 120_000_000), Counter()
    core = sp.SlotCore(bs, clock, counters)
    assert core.latency_s(T0_NS) == pytest.approx(0.12)
    assert core.latency_s(T0_NS + 200_000_000) == 0.0  # a stamp ahead of the clock: not a latency
    assert core.latency_s(T0_NS - 10**10) == 0.0  # 10 s: stamps not on this clock (a replay, a test)
    assert counters["latency_unmeasured"] == 2
    assert sp.SlotCore(bs, lambda: T0_NS + 5_000_000).latency_s(T0_NS) == pytest.approx(0.005)
    assert sp.SlotCore(bs, None).latency_s(T0_NS) == 0.0


def test_constant_velocity_propagation_and_its_error_bound():
    # Exact for constant velocity; on the scenario's flights the position error after dt stays under
    # a_max dt^2 / 2 (x (1 + 1/m) for the sampled trajectories' Euler step), the velocity error under a_max dt.
    from ccisac_camera.scene import SceneConfig
    from ccisac_camera.trajectories import FAMILIES, generate_flight
    from ccisac_camera.world import design_camera

    assert np.allclose(sp.propagate((1.0, 2.0, 3.0), (4.0, -2.0, 0.5), 0.25), (2.0, 1.5, 3.125))
    assert np.array_equal(sp.propagate((1.0, 2.0, 3.0), (4.0, -2.0, 0.5), 0.0), (1.0, 2.0, 3.0))
    cfg = SceneConfig()
    cam = design_camera(reference_altitude_m=cfg.reference_altitude_m)
    a_max, dt = cfg.max_accel_mps2, 1.0 / cfg.fps
    worst = 0.0
    for i, family in enumerate(FAMILIES):
        fl = generate_flight(np.random.default_rng((3, i)), family, 120, cfg.fps, cam, cfg.envelope, cfg.limits)
        p, v = fl.position_enu_m, fl.velocity_enu_mps
        for m in (1, 3, 6):  # 33, 100, 200 ms
            err = np.linalg.norm(p[m:] - sp.propagate(p[:-m], v[:-m], m * dt), axis=1)
            bound = 0.5 * a_max * (m * dt) ** 2 * (1 + 1 / m)
            assert err.max() <= bound + 1e-9, (family, m, err.max(), bound)
            assert np.linalg.norm(v[m:] - v[:-m], axis=1).max() <= a_max * m * dt + 1e-9
            worst = max(worst, err.max() / bound)
    assert worst > 0.1  # the bound is not vacuous: some flight accelerates hard


def test_slot_physics_config_defaults_equal_bs_node_yaml(bs_yaml):
    default = sp.SlotPhysicsConfig()
    for f in dataclasses.fields(sp.SlotPhysicsConfig):
        value = bs_yaml[f.name]
        assert type(getattr(default, f.name)) is type(value) and getattr(default, f.name) == value, f.name
    assert sp.SlotPhysicsConfig.from_parameters(bs_yaml) == default
    assert default.measured and default.beam_timing == sp.DEFAULT_BEAM_TIMING


@pytest.mark.parametrize(("kw", "match"), [({"latency_ms": -0.5}, "latency_ms"),
                                           ({"latency_ms": math.nan}, "latency_ms"),
                                           ({"beam_timing": "fr1"}, "beam_timing"),
                                           ({"sync_offset_mode": "late"}, "sync_offset_mode")])
def test_slot_physics_config_rejects_bad_values_by_name(kw, match):
    with pytest.raises(ValueError, match=match):
        sp.SlotPhysicsConfig(**kw)


def test_bs_from_parameters_names_a_bad_parameter(bs_yaml):
    with pytest.raises(sp.BsParameterError, match="physics parameters"):
        sp.bs_from_parameters(params(bs_yaml, **{"echo.nonsense": 1}))
    with pytest.raises(sp.BsParameterError, match="weights_dir"):
        sp.bs_from_parameters(params(bs_yaml, weights_dir="/nonexistent/weights"))
    with pytest.raises(sp.BsParameterError, match="beam_timing"):
        sp.bs_from_parameters(params(bs_yaml, beam_timing="fr1"))
