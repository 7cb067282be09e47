"""The batched dwell path (echo.synthesize_fast_batch, radar.cfar_detect_batch, EchoSimulator.dwells, the slot
core's planned batches) against the per-beam path on seeded inputs: the same draws, the same maps and peaks
bitwise, the same decisions; MUSIC's BLAS power iteration equal to the einsum one to float precision."""

from __future__ import annotations

import numpy as np
import pytest

from ccisac_bs import music, scanning
from ccisac_bs.codebook import Beam
from ccisac_bs.echo import EchoTarget, synthesize_fast, synthesize_fast_batch
from ccisac_bs.physics_config import load_physics_config
from ccisac_bs.radar import EchoSimulator, cfar_detect, cfar_detect_batch
from ccisac_bs.slot_physics import SlotCore, bs_from_parameters, planned_beams

CFG = load_physics_config()


def _scene(seed: int, level: int, n: int | None = None):
    """A random target near the camera's window, the diffusive scan around its beam, one target per beam."""
    rs = np.random.default_rng(seed)
    theta, phi, d, v = rs.uniform(1.8, 4.4), rs.uniform(0.05, 1.2), rs.uniform(20.0, 400.0), rs.uniform(-20, 20)
    t0 = EchoTarget.from_angles(theta, phi, d, v)
    center = Beam.from_psi(t0.psi_h_rad, t0.psi_v_rad, level)
    beams = [b for s in scanning.diffusive_sets(center) for b in s][:n]
    targets = [EchoTarget.from_angles(theta + 1e-4 * j, phi, d, v) for j in range(len(beams))]
    return targets, beams


@pytest.mark.parametrize("seed", range(12))
def test_batch_synthesis_and_cfar_equal_the_per_beam_path_bitwise(seed):
    targets, beams = _scene(seed, 2 + seed % 5)
    r1, r2 = np.random.default_rng(seed), np.random.default_rng(seed)
    batch = synthesize_fast_batch(targets, beams, CFG.echo, CFG.radar, r2)
    peaks = cfar_detect_batch(batch, CFG)
    for i, (t, b) in enumerate(zip(targets, beams)):
        rd = synthesize_fast(t, b, CFG.echo, CFG.radar, r1)
        assert np.array_equal(rd.cells, batch.cells[i])
        assert rd.outside_false_alarms == batch.outside_false_alarms[i]
        assert cfar_detect(rd, CFG) == peaks[i]
        assert r1.bit_generator.state == batch.states[i]  # the same draws, dwell by dwell
    # the snapshots of a dwell: the same draw and values, on and off the patch
    t, b = targets[0], beams[0]
    for k_off in (margin := batch.n_rows // 2, batch.n_rows + 5):
        g1, g2 = np.random.default_rng(11), np.random.default_rng(11)
        rd = synthesize_fast(t, b, CFG.echo, CFG.radar, g1)
        one = synthesize_fast_batch([t], [b], CFG.echo, CFG.radar, g2)
        k = rd.k0 + k_off
        assert np.array_equal(rd.snapshots(k), one.snapshots(0, k, CFG.echo, g2))
    assert margin > 0


@pytest.mark.parametrize("shortcut", [False, True])
@pytest.mark.parametrize("seed", range(8))
def test_dwells_equal_consecutive_dwell_calls(seed, shortcut):
    """dwells() returns the results of dwell() called beam after beam, up to the first detection, and leaves the
    generator where those calls leave it; the decisions are identical and the angles equal to float precision.
    With the noise shortcut the noise-only dwells of a scan are drawn in place, between the batched ones."""
    targets, beams = _scene(100 + seed, 3 + seed % 4)
    ref, new = EchoSimulator(CFG, reference=True, noise_shortcut=shortcut), EchoSimulator(CFG, noise_shortcut=shortcut)
    assert sum(map(new.noise_only, targets, beams)) == (sum(map(EchoSimulator(CFG).noise_only, targets, beams))
                                                      if shortcut else 0)
    r1, r2 = np.random.default_rng(seed), np.random.default_rng(seed)
    i = 0
    while i < len(beams):
        out = new.dwells(targets[i:], beams[i:], r2, stamp_ns=5)
        assert all(res.detected is False for res, _ in out[:-1])
        for res, state in out:
            want = ref.dwell(targets[i], beams[i], r1, stamp_ns=5)
            assert (res.beam, res.detected, res.hit, res.esi.valid, res.esi.stamp_ns) == (
                want.beam, want.detected, want.hit, want.esi.valid, want.esi.stamp_ns)
            for f in ("theta_rad", "phi_rad", "range_m", "radial_velocity_mps", "snr_db"):
                assert getattr(res.esi, f) == pytest.approx(getattr(want.esi, f), rel=0, abs=1e-6)
            if state is not None:
                assert state == r1.bit_generator.state
            i += 1
        assert r1.bit_generator.state == r2.bit_generator.state


def test_the_dwells_scenes_mix_noise_only_and_synthesised_dwells():
    """The scenes of test_dwells_equal_consecutive_dwell_calls exercise both kinds of dwell in dwells()."""
    sim = EchoSimulator(CFG)
    kinds = [sim.noise_only(t, b) for seed in range(8) for t, b in zip(*_scene(100 + seed, 3 + seed % 4))]
    assert 0 < sum(kinds) < len(kinds)


def test_dwells_refuses_the_reference_simulator():
    targets, beams = _scene(1, 4, 2)
    with pytest.raises(ValueError, match="batched path"):
        EchoSimulator(CFG, reference=True).dwells(targets, beams, np.random.default_rng(0))


@pytest.mark.parametrize("seed", range(6))
def test_blas_power_iteration_equals_the_einsum_one(seed):
    rs = np.random.default_rng(seed)
    y = rs.normal(size=(128, 64)) + 1j * rs.normal(size=(128, 64))
    y += 6.0 * np.outer(rs.normal(size=128) + 1j * rs.normal(size=128), np.exp(1j * rs.uniform(0, 6, 64)))
    init = y[int(rs.integers(128))]
    u1, l1 = music.dominant_eigenvector(y, 8, init)
    u2, l2 = music.dominant_eigenvector_blas(y, 8, init)
    assert np.allclose(u1, u2, rtol=0, atol=1e-9) and l2 == pytest.approx(l1, rel=1e-12)
    w = rs.normal(size=128) + 1j * rs.normal(size=128)
    assert np.allclose(music.stacked_vecmat(w, y), w @ y, rtol=1e-13, atol=1e-12)


def test_planned_beams_follow_the_scan_order():
    center = Beam(4, 6, 7)
    flat = [b for s in scanning.diffusive_sets(center) for b in s]
    assert planned_beams(center, center, 0) == [center]  # I1
    assert planned_beams(flat[1], center, 1) == flat[1:5]  # I2 from its first beam
    assert planned_beams(flat[3], center, 3) == flat[3:5]
    roots = [Beam(1, 1, 1), Beam(1, 2, 1), Beam(1, 1, 2), Beam(1, 2, 2)]
    assert planned_beams(roots[1], center, len(flat) + 1) == roots[1:]
    children = Beam(1, 2, 1).children()  # (3,1), (4,1), (3,2), (4,2)
    assert planned_beams(children[1], center, len(flat) + 4) == list(children[1:])
    assert planned_beams(Beam(4, 1, 16), center, 30) == list(Beam(3, 1, 8).children()[2:])  # the last level


def _slot_records(batch: bool, level: int, vsi_offset: float, seed: int):
    from ccisac_bs.slots import Slot
    from ccisac_msgs_py.config import package_parameters
    from ccisac_msgs_py.types import VSI, UAVTruth

    p = {**package_parameters("ccisac_bs", "bs_node"), "codebook.level": level, "latency_ms": 0.0, "seed": seed,
         "method": "echo-only"}
    bs = bs_from_parameters(p)
    core = SlotCore(bs)
    core.batch_beams = batch
    calls = []
    dwells = bs.sim.dwells
    bs.sim.dwells = lambda *a, **kw: calls.append(len(a[1])) or dwells(*a, **kw)
    out = []
    pos, vel = np.array([-40.0, -120.0, 35.0]), (3.0, 1.0, 0.5)
    for k in range(25):
        stamp = (k + 1) * 33_333_333
        truth = UAVTruth(stamp, tuple(pos + k * 0.033 * np.array(vel)), vel, (0.0, 0.0, 0.0, 1.0))
        theta = 3.45 + vsi_offset * (k % 3)
        run = core.run(Slot(stamp, truth, VSI(stamp, True, theta, 0.27, 0.9)))
        out.append(run)
    return out, bs.rng.bit_generator.state, calls


@pytest.mark.parametrize("level,offset", [(4, 0.0), (6, 0.08), (5, 0.2)])
def test_slot_core_batched_equals_one_dwell_per_beam(level, offset):
    """The slot core's planned batches give the slots of one dwell per beam: the same beams lit at the same
    instants, the same decisions, the generator in the same state."""
    a, sa, calls = _slot_records(True, level, offset, 3)
    b, sb, none = _slot_records(False, level, offset, 3)
    assert sa == sb
    assert calls and max(calls) >= 2 and not none  # batches ran on one side only
    for x, y in zip(a, b):
        assert x.outcome.beam == y.outcome.beam and x.lit == y.lit
        assert x.outcome.esi.valid == y.outcome.esi.valid
        assert x.outcome.esi.theta_rad == pytest.approx(y.outcome.esi.theta_rad, abs=1e-6)
    assert sum(r.outcome.beam.beams_scanned for r in a) > len(a)  # the scans did light several beams
