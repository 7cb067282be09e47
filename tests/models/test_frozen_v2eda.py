"""The frozen batch-1 V2EDA of the live node gives the eager model's angles."""

import numpy as np
import pytest

from ccisac_bs.models import build_model
from ccisac_bs.models.inference import FrozenV2EDA


@pytest.mark.parametrize("name", ["v2eda", "v2eda-nocrop"])
def test_frozen_matches_eager(name):
    import torch

    torch.manual_seed(0)
    model = build_model(name).eval()
    rng = np.random.default_rng(1)
    frozen = FrozenV2EDA(model, name)
    for _ in range(3):
        box = np.array([[rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.8), 0.03, 0.02]])
        crop = rng.integers(0, 256, (1, 64, 64, 3), dtype=np.uint8)
        eager = model.predict_angles(box, crop if name == "v2eda" else None)
        fast = frozen.predict_angles(box, crop)
        np.testing.assert_allclose(fast, eager, atol=1e-5)
    with pytest.raises(ValueError, match="batch 1"):
        frozen.predict_angles(np.zeros((2, 4)) + 0.1, None)
