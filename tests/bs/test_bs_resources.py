"""T_sens / T_comm per half-frame in both numerologies, and the coherence time of Sec. III-D."""

import math

import numpy as np
import pytest

from ccisac_bs import resources
from ccisac_msgs_py import types


def test_paper_numerology_is_the_authors_formula():
    for beams in (0, 1, 5, 17):
        t_sens, t_comm = resources.paper_times_ms(beams)
        assert t_comm == pytest.approx((70 - 4 * beams) / 15)
        assert t_sens == pytest.approx(4 * beams / 15)
    assert resources.paper_times_ms(18)[1] == 0.0  # 72 symbols do not fit in 70
    with pytest.raises(ValueError, match="beams"):
        resources.paper_times_ms(-1)


def test_fr2_case_d_symbol_positions_and_durations():
    first = resources.CASE_D_FIRST_SYMBOLS
    assert len(first) == resources.FR2_L_MAX == 64
    occupied = [f + i for f in first for i in range(4)]
    assert len(set(occupied)) == 256 and max(occupied) < resources.FR2_SYMBOLS_PER_HALF_FRAME
    assert first[:4] == (4, 8, 16, 20) and first[4] == 32  # {4, 8, 16, 20} + 28 n
    assert 116 not in first and 4 + 28 * 5 in first  # n = 4 is skipped
    dur = resources.fr2_symbol_durations_s()
    assert dur.sum() == pytest.approx(5e-3, rel=1e-12)
    assert dur[1] == pytest.approx((2048 + 144) / 2048 / 120e3, rel=1e-9)  # 8.92 us with normal CP


def test_fr2_times_and_the_64_ssb_limit():
    one = resources.fr2_times(1)
    assert one.half_frames == 1
    assert one.t_sens_ms == pytest.approx(4 * 8.92e-3, rel=2e-3)
    assert one.t_sens_ms + one.t_comm_ms == pytest.approx(5.0)
    full = resources.fr2_times(64)
    assert full.half_frames == 1 and full.t_sens_ms == pytest.approx(64 * one.t_sens_ms, rel=2e-3)
    assert full.last_ssb_end_ms < 5.0
    over = resources.fr2_times(65)
    assert over.half_frames == 2 and over.t_sens_ms + over.t_comm_ms == pytest.approx(10.0)
    assert resources.fr2_times(0).t_comm_ms == pytest.approx(5.0)
    # per beam the paper's 15 kHz symbols (1/15 ms) cost ~7.5x the 120 kHz ones (8.92 us)
    ratio = resources.paper_times_ms(10)[0] / resources.fr2_times(10).t_sens_ms
    assert ratio == pytest.approx((1 / 15) / 8.92e-3, rel=5e-3)


def test_slot_resources_is_a_contract_object():
    r = resources.slot_resources(70, stamp_ns=3)
    assert isinstance(r, types.SlotResources)
    assert r.half_frames_fr2 == 2 and r.t_comm_paper_ms == 0.0 and r.beams == 70


def test_coherence_time_matches_the_papers_figures():
    # Sec. III-D: d = 100 m, v_perp < 30 m/s: s = 5 -> >= 50 ms, s = 4 -> > 100 ms; doubles at 200 m.
    assert resources.coherence_time_s(5, 100.0, 30.0) >= 0.050
    assert resources.coherence_time_s(4, 100.0, 30.0) > 0.100
    assert resources.coherence_time_s(5, 200.0, 30.0) == pytest.approx(2 * resources.coherence_time_s(5, 100.0, 30.0))
    t = resources.coherence_time_s(3, 150.0, 12.0)
    assert resources.angular_variation_rad(t, 12.0, 150.0) == pytest.approx(1 / 2**4)
    assert math.isinf(float(resources.coherence_time_s(3, 100.0, 0.0)))
    np.testing.assert_allclose(resources.misalignment_bound_rad([2, 6]), [1 / 8, 1 / 128])
