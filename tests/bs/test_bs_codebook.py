"""Steering vectors (eqs. (2)-(5)), the hierarchical codebook (eqs. (6)-(8)) and the eq. (12) map."""

import math

import numpy as np
import pytest

from ccisac_bs import codebook
from ccisac_bs.array import UPA, ula_inner, ula_steering
from ccisac_bs.codebook import Beam, beam_index, beamwidth
from ccisac_msgs_py import frames


def test_ula_inner_closed_form_matches_explicit_sum_including_grating_points():
    rng = np.random.default_rng(0)
    a = rng.uniform(-np.pi, np.pi, 50)
    b = np.concatenate([rng.uniform(-np.pi, np.pi, 45), a[:5] + 2 * np.pi * np.array([0, 1, -1, 2, 0])])
    for n in (1, 4, 8, 16):
        explicit = np.sum(np.conj(ula_steering(a, n)) * ula_steering(b, n), axis=-1)
        np.testing.assert_allclose(ula_inner(a, b, n), explicit, atol=1e-9)


def test_upa_steering_is_the_kronecker_product_of_eqs_4_5_and_unit_norm():
    upa = UPA(4, 8)
    theta, phi = math.radians(128.0), math.radians(33.0)
    v, u = upa.factors(theta, phi)
    psi_h, psi_v = np.pi * math.sin(theta) * math.cos(phi), np.pi * math.sin(phi)
    np.testing.assert_allclose(v, np.exp(1j * psi_h * np.arange(4)) / 2.0)
    np.testing.assert_allclose(u, np.exp(1j * psi_v * np.arange(8)) / math.sqrt(8))
    a = upa.steering_vector(theta, phi)
    np.testing.assert_allclose(a, np.kron(v, u))
    assert np.linalg.norm(a) == pytest.approx(1.0)
    b = upa.steering_vector(math.radians(140.0), math.radians(20.0))
    assert complex(upa.inner_psi(psi_h, psi_v, *frames.spatial_frequencies(math.radians(140.0), math.radians(20.0)))) \
        == pytest.approx(complex(np.vdot(a, b)))


def test_beam_gain_is_a_hermitian_f_with_unit_peak():
    beam = Beam(3, 5, 2)
    f_h, f_v = beam.weights()
    f = np.kron(f_h, f_v)
    arr = beam.array
    assert (arr.n_h, arr.n_v) == (16, 16)
    rng = np.random.default_rng(1)
    for psi_h, psi_v in rng.uniform(0, np.pi, (20, 2)):
        a = arr.steering_vector(*frames.angles_from_spatial_frequencies(psi_h * 0.7, psi_v * 0.7))
        ph, pv = frames.spatial_frequencies(*frames.angles_from_spatial_frequencies(psi_h * 0.7, psi_v * 0.7))
        assert complex(beam.gain(ph, pv)) == pytest.approx(complex(np.vdot(a, f)), abs=1e-9)
    for level in range(1, 7):  # equal-EIRP codebook: unit peak gain at every level
        b = Beam(level, 1, 2**level)
        assert abs(complex(b.gain(*b.center_psi))) == pytest.approx(1.0)


@pytest.mark.parametrize("level", [1, 2, 3, 4, 5, 6])
def test_each_level_tiles_the_domain_and_main_lobes_sit_where_the_index_says(level):
    rng = np.random.default_rng(level)
    pts = rng.uniform(0.0, np.pi, (400, 2))
    beams = codebook.all_beams(level)
    assert len(beams) == 4**level
    owners = sum(b.contains_psi(pts[:, 0], pts[:, 1]).astype(int) for b in beams)
    assert np.all(owners == 1)  # every direction in exactly one cell: complete, no overlap
    corner = codebook.cell_edge_gain(level) ** 2  # two edges: the deepest point of the tiling
    for h, v in pts[:150]:
        own = Beam.from_psi(h, v, level)
        g_own = abs(complex(own.gain(h, v)))
        assert g_own >= corner - 1e-12
        # the owner beam is the strongest of its 3x3 neighbourhood (its main lobe covers its own cell)
        for dh in (-1, 0, 1):
            for dv in (-1, 0, 1):
                mh, mv = own.m_h + dh, own.m_v + dv
                if (dh or dv) and 1 <= mh <= 2**level and 1 <= mv <= 2**level:
                    assert abs(complex(Beam(level, mh, mv).gain(h, v))) <= g_own + 1e-12


@pytest.mark.parametrize("level", [2, 4, 6])
def test_eq12_index_map_at_the_boundaries(level):
    dpsi = beamwidth(level)
    assert dpsi == pytest.approx(np.pi / 2**level)
    m = np.arange(1, 2**level + 1)
    lo = (m - 1) * dpsi
    np.testing.assert_array_equal(beam_index(lo, level)[0], m)  # lower edge belongs to the cell
    np.testing.assert_array_equal(beam_index(lo + dpsi * (1 - 1e-6), level)[0], m)  # just below the upper edge
    np.testing.assert_array_equal(beam_index(codebook.beam_center_psi(m, level), level)[0], m)  # inverse
    idx, inside = beam_index(np.array([-0.1, 0.0, np.pi, np.pi + 0.1]), level)
    np.testing.assert_array_equal(idx, [1, 1, 2**level, 2**level])
    np.testing.assert_array_equal(inside, [False, True, True, False])
    # The literal reading of eq. (12) is the same partition shifted by half a bin (index 0 exists).
    assert codebook.eq12_literal_index(0.25 * dpsi, level) == 0
    assert codebook.eq12_literal_index(0.75 * dpsi, level) == 1


def test_geometric_hit_uses_the_same_map_as_eq12():
    rng = np.random.default_rng(5)
    for h, v in rng.uniform(0, np.pi, (200, 2)):
        b = Beam.from_psi(h, v, 5)
        assert b.contains_psi(h, v)
        assert not Beam(5, b.m_h % 32 + 1, b.m_v).contains_psi(h, v)


def test_hierarchy_children_tile_the_parent_and_ancestors_agree_with_the_index_map():
    rng = np.random.default_rng(7)
    for h, v in rng.uniform(0, np.pi, (200, 2)):
        fine = Beam.from_psi(h, v, 6)
        for level in range(1, 6):
            assert fine.ancestor(level) == Beam.from_psi(h, v, level)
        parent = Beam.from_psi(h, v, 3)
        kids = parent.children()
        assert sum(bool(k.contains_psi(h, v)) for k in kids) == 1
        assert all(k.parent() == parent for k in kids)
    # eq. (8): m = 2 (k - 1) + b
    assert Beam(2, 3, 1).children() == (Beam(3, 5, 1), Beam(3, 6, 1), Beam(3, 5, 2), Beam(3, 6, 2))


def test_bad_beams_are_rejected_with_the_field_named():
    with pytest.raises(ValueError, match="m_h"):
        Beam(2, 5, 1)
    with pytest.raises(ValueError, match="level"):
        Beam(7, 1, 1)
    with pytest.raises(ValueError, match="psi_rad"):
        beam_index(np.nan, 3)
