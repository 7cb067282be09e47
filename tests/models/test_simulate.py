"""Simulated training data through the live graph's code path (camera scene/renderer/detector, BS echo)."""

from __future__ import annotations

import numpy as np
import pytest

from ccisac_bs.models import build_model
from ccisac_msgs_py import frames


def test_simulated_table_and_vsi():
    pytest.importorskip("ccisac_camera.detector.infer")
    from ccisac_bringup.study.simulate import add_vsi, simulate_table

    try:
        table = simulate_table(flights=1, frame_stride=60, seed=0, snr_db=0.0, progress=False)
    except FileNotFoundError as exc:  # detector weights not shipped in this checkout
        pytest.skip(str(exc))
    assert len(table) == 4 and np.array_equal(table.frame_index, np.arange(4))
    # the echo of the on-target beam measures the true direction closely where CFAR detects it
    ok = table.esi_valid
    assert ok.any()
    assert np.all(np.abs(table.esi[ok, :2] - table.truth[ok, :2]) < np.radians(2.0))
    add_vsi(table, build_model("v2eda").eval())
    assert np.array_equal(table.vsi_valid, table.det_valid & table.crop_valid)
    assert frames.FOV_WINDOW.contains(table.vsi[table.vsi_valid, 0], table.vsi[table.vsi_valid, 1]).all()
