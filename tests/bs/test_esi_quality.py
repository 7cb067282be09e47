"""The ESI quality gate (docs/physics.md section 6, "ESI quality"): a hit's ESI is valid only when MUSIC agrees
with the Doppler-focused ML direction of the same dwell within ``music.max_focus_disagreement_sigma`` CRB
standard deviations at the dwell's own SNR, and a detection that is not a hit carries no valid ESI."""

import dataclasses
import math

import numpy as np
import pytest

from ccisac_bs import physics_config as pc
from ccisac_bs.codebook import Beam
from ccisac_bs.echo import EchoTarget
from ccisac_bs.music import crb_psi, disagreement_sigma
from ccisac_bs.radar import EchoSimulator, echo_check

CFG = pc.load_physics_config()


def test_disagreement_is_the_crb_normalised_distance_of_the_reported_directions():
    snr = 1e3
    s_h, s_v = (math.sqrt(c) for c in crb_psi(snr, 8, 8))
    assert disagreement_sigma((0.3 + s_h, 0.5), (0.3, 0.5), snr, 8, 8) == pytest.approx(1.0)
    assert disagreement_sigma((0.3 + 3 * s_h, 0.5 - 4 * s_v), (0.3, 0.5), snr, 8, 8) == pytest.approx(5.0)
    # an estimate folded across +-pi is as far from the other as its angles (phi ~ -80 vs +80 deg)
    assert disagreement_sigma((0.0, -0.99 * math.pi), (0.0, 0.99 * math.pi), snr, 8, 8) > 100
    # the default is the measured gate; inf switches it off; zero, negative and NaN are refused
    assert CFG.music.max_focus_disagreement_sigma == pc.MusicConfig().max_focus_disagreement_sigma == 1.75
    pc.MusicConfig(max_focus_disagreement_sigma=math.inf)
    for bad in (0.0, -1.0, math.nan, True):
        with pytest.raises(ValueError, match="max_focus_disagreement_sigma"):
            pc.MusicConfig(max_focus_disagreement_sigma=bad)


def test_an_invalid_esi_keeps_its_fields_and_its_hit():
    """Beyond MUSIC's threshold some hits are outliers: their ESI is invalid, every other field as without the gate."""
    gated, open_ = EchoSimulator(CFG), EchoSimulator(pc.replace(CFG, music={"max_focus_disagreement_sigma": math.inf}))
    rng_a, rng_b, pick = np.random.default_rng(11), np.random.default_rng(11), np.random.default_rng(12)
    invalid = 0
    for _ in range(60):
        target = EchoTarget.from_angles(pick.uniform(2.0, 2.5), pick.uniform(0.3, 1.2), 200.0, pick.uniform(-20, 20))
        beam = Beam.from_psi(target.psi_h_rad, target.psi_v_rad, 4)
        a, b = gated.dwell(target, beam, rng_a), open_.dwell(target, beam, rng_b)
        assert (a.detected, a.hit, a.quality_sigma, a.esi.theta_rad, a.esi.snr_db) == (
            b.detected, b.hit, b.quality_sigma, b.esi.theta_rad, b.esi.snr_db)  # same draw, same estimates
        assert b.esi.valid == b.hit  # without the gate every hit is valid (a non-hit never is)
        if a.hit and not a.esi.valid:
            invalid += 1
            assert a.quality_sigma > CFG.music.max_focus_disagreement_sigma
            assert a.esi == dataclasses.replace(b.esi, valid=False)
            assert a.esi.theta_rad == a.music.theta_rad and a.esi.range_m > 0
        elif a.hit:
            assert a.quality_sigma <= CFG.music.max_focus_disagreement_sigma
    assert invalid >= 5  # 200 m at 0 dB: ~29 % of the hits are gated (docs/physics.md section 6)


def test_valid_esis_stay_near_the_crb_beyond_the_threshold_and_stay_valid_inside_the_envelope():
    # Inside the envelope (100 m, 0 dB): the gate keeps every echo (Monte-Carlo: 1.000 of 1000 at k = 1.75).
    inside = echo_check(CFG, snr_db=0.0, range_m=100.0, trials=120, seed=3)
    assert inside["valid_fraction"] >= 0.97 * inside["pd"] and inside["pd"] == 1.0
    assert all(inside["rmse_over_crb"][k] <= 1.5 for k in ("el", "psi_h", "psi_v"))
    # Beyond MUSIC's threshold (200 m, 0 dB: snapshot SNR ~19 dB): every detection's elevation RMSE is many
    # times the bound, the valid ESIs' stays near it, and the gate removes a large share of the echoes.
    beyond = echo_check(CFG, snr_db=0.0, range_m=200.0, trials=150, seed=3)
    assert beyond["music_rmse_all_deg"]["el"] > 4 * beyond["crb_deg"]["el"]
    assert all(beyond["rmse_over_crb"][k] <= 1.6 for k in ("el", "psi_h", "psi_v"))
    assert beyond["music_rmse_deg"]["el"] <= 1.6 * beyond["crb_valid_deg"]["el"]
    assert beyond["valid_fraction"] <= 0.75 * beyond["pd"]
