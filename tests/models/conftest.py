"""Shared fixtures of the learning-module tests: a tiny synthetic FrameTable (seeded)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ccisac_bs.training.datasets import FrameTable
from ccisac_msgs_py import frames


def make_toy_table(n_flights: int = 4, n_frames: int = 20, seed: int = 0) -> FrameTable:
    """Flights whose true angles drift inside the FoV window; box ~ angles, VSI/ESI = truth + noise."""
    rng = np.random.default_rng(seed)
    w = frames.FOV_WINDOW
    rows = []
    for f in range(n_flights):
        a = np.clip(rng.uniform(0.2, 0.8) + np.cumsum(rng.normal(0, 0.01, n_frames)), 0.05, 0.95)
        b = np.clip(rng.uniform(0.2, 0.8) + np.cumsum(rng.normal(0, 0.01, n_frames)), 0.05, 0.95)
        theta, phi = frames.denormalise_angles(a, b)
        d = rng.uniform(80, 300) + np.arange(n_frames)
        rows.append(dict(
            stamp_ns=(f * n_frames + np.arange(n_frames)) * 33_333_333,
            flight_id=np.full(n_frames, f), frame_index=np.arange(n_frames),
            truth=np.stack([theta, phi, d], -1), det_valid=np.ones(n_frames, bool),
            box=np.stack([a, 1 - b, np.full(n_frames, 0.02), np.full(n_frames, 0.02)], -1),
            score=np.full(n_frames, 0.9),
            crop=rng.integers(0, 256, (n_frames, 64, 64, 3), dtype=np.uint8), crop_valid=np.ones(n_frames, bool),
            vsi=np.stack([theta + rng.normal(0, 0.01, n_frames), phi + rng.normal(0, 0.02, n_frames)], -1),
            vsi_valid=np.ones(n_frames, bool),
            esi=np.stack([theta + rng.normal(0, 0.005, n_frames), phi + rng.normal(0, 0.005, n_frames),
                          rng.normal(0, 5, n_frames), d], -1),
            esi_valid=np.ones(n_frames, bool),
        ))
    assert w.contains(rows[0]["truth"][:, 0], rows[0]["truth"][:, 1]).all()
    return FrameTable(**{k: np.concatenate([r[k] for r in rows]) for k in rows[0]})


@pytest.fixture
def toy_table() -> FrameTable:
    return make_toy_table()


@pytest.fixture
def make_table():
    """The factory :func:`make_toy_table` (``make_table(n_flights, n_frames, seed)``)."""
    return make_toy_table


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)
    torch.manual_seed(0)
