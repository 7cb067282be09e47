"""V2EDA (Alg. 1): shapes, FoV scaling, real attention, ablations, inference form."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ccisac_bs.models import V2EDA_NAMES, build_model, example_inputs
from ccisac_bs.models.inference import freeze_for_inference
from ccisac_bs.models.v2eda import V2EDA, V2EDAConfig, cell_offsets
from ccisac_msgs_py import frames


@pytest.mark.parametrize("name", V2EDA_NAMES)
def test_output_shape_and_range(name):
    model = build_model(name).eval()
    out = model(*example_inputs(name, batch=5))
    assert out.shape == (5, 2)
    assert torch.all((out > 0) & (out < 1))


def test_predict_angles_lie_in_the_fov_window():
    model = V2EDA().eval()
    rng = np.random.default_rng(1)
    box = np.column_stack([rng.uniform(0, 1, (20, 2)), rng.uniform(0.005, 0.1, (20, 2))])
    crops = rng.integers(0, 256, (20, 64, 64, 3), dtype=np.uint8)
    theta, phi = model.predict_angles(box, crops)
    assert theta.shape == phi.shape == (20,)
    assert frames.FOV_WINDOW.contains(theta, phi).all()
    # eqs. (26)-(27): a = 0 -> theta_min, a = 1 -> theta_max
    t, p = frames.denormalise_angles(np.array([0.0, 1.0]), np.array([0.0, 1.0]))
    w = frames.FOV_WINDOW
    assert np.allclose(t, [w.theta_min_rad, w.theta_max_rad]) and np.allclose(p, [w.phi_min_rad, w.phi_max_rad])


def test_full_attention_is_not_constant_across_tokens():
    model = V2EDA().eval()
    with torch.no_grad():
        model(*example_inputs("v2eda", batch=3))
    attn1, attn2 = model.last_attention
    t = cell_offsets(4).shape[0] + 1  # 16 cell tokens + the global token
    assert attn1.shape == attn2.shape == (3, 1, t)
    assert torch.allclose(attn1.sum(-1), torch.ones(3, 1)) and torch.allclose(attn2.sum(-1), torch.ones(3, 1))
    # a softmax over many tokens that really attends: weights differ across keys
    assert attn1.std(dim=-1).min() > 1e-4 and attn2.std(dim=-1).min() > 1e-4


def test_full_tokens_are_the_global_token_then_the_cells():
    model = V2EDA().eval()
    box, crop = example_inputs("v2eda", batch=2)
    with torch.no_grad():
        geo, sem = model.geo_tokens(box), model.sem_tokens(crop)
        assert geo.shape == sem.shape == (2, 17, 16)
        # token 0 is the single-token form of each stream (the whole box; the cell-averaged crop feature)
        assert torch.allclose(geo[:, 0], model.geo_mlp(model.box_embedding(box)))
        cells = model.cnn(crop).flatten(2).transpose(1, 2)
        assert torch.allclose(sem[:, 0], model.sem_mlp(cells.mean(dim=1)), atol=1e-6)


def test_full_fusion_is_eq_25_of_the_residual_global_readouts():
    """With a hard softmax (all weight on one key j), f_1 = g_0 + V1_j1 and f_2 = c_0 + V2_j2 (eqs. (23)-(24)
    read at the global queries, with residuals), and f_fuse = f_1 * f_2 (eq. (25))."""
    model = V2EDA().eval()
    box, crop = example_inputs("v2eda", batch=2)
    with torch.no_grad():
        geo, sem = model.geo_tokens(box), model.sem_tokens(crop)
        model.attention.scale = 1e6
        f = model.fuse(geo, sem)
        attn1, attn2 = model.last_attention
        assert torch.allclose(attn1.amax(-1), torch.ones(2, 1)) and torch.allclose(attn2.amax(-1), torch.ones(2, 1))
        b = torch.arange(2)
        j1, j2 = attn1[:, 0].argmax(-1), attn2[:, 0].argmax(-1)
        f1 = geo[:, 0] + model.w_v_sem(sem)[b, j1]
        f2 = sem[:, 0] + model.w_v_geo(geo)[b, j2]
        assert torch.allclose(f, f1 * f2, atol=1e-6)


def test_single_token_attention_collapses_to_one():
    model = V2EDA(V2EDAConfig(variant="single-token")).eval()
    with torch.no_grad():
        model(*example_inputs("v2eda-single-token", batch=2))
    attn1, attn2 = model.last_attention
    assert attn1.shape == (2, 1, 1) and torch.all(attn1 == 1) and torch.all(attn2 == 1)


def test_query_and_key_weights_get_gradients_only_when_there_are_several_tokens():
    for variant, expect in (("full", True), ("single-token", False)):
        model = V2EDA(V2EDAConfig(variant=variant))
        model(*example_inputs("v2eda" if variant == "full" else "v2eda-single-token", batch=4)).sum().backward()
        g = model.w_q_geo.weight.grad.abs().max().item()
        assert (g > 0) is expect, variant


def test_cell_footprints_tile_the_box():
    model = V2EDA()
    box = torch.tensor([[0.5, 0.4, 0.08, 0.04]])
    cells = model.cell_boxes(box)[0]
    assert cells.shape == (16, 4)
    assert torch.allclose(cells[:, :2].mean(0), box[0, :2])
    assert torch.allclose(cells[:, 2:], torch.tensor([0.02, 0.01]).expand(16, 2))
    assert torch.isclose(cells[:, 0].min(), torch.tensor(0.5 - 0.03))


def test_bad_inputs_are_named():
    model = V2EDA()
    with pytest.raises(ValueError, match="box"):
        model(torch.zeros(2, 3), torch.zeros(2, 3, 64, 64))
    with pytest.raises(ValueError, match="crop"):
        model(torch.zeros(2, 4), torch.zeros(2, 3, 32, 32))
    with pytest.raises(ValueError, match="variant"):
        V2EDAConfig(variant="bogus")


@pytest.mark.parametrize("name", ["v2eda", "v2eda-nocrop"])
def test_frozen_inference_form_matches_eager(name):
    model = build_model(name).eval()
    fast = freeze_for_inference(model, name)
    x = example_inputs(name, batch=1, seed=3)
    with torch.no_grad():
        assert torch.allclose(fast(*x), model(*x), atol=1e-5)


def test_parameter_count_is_near_the_paper():
    n = sum(p.numel() for p in V2EDA().parameters())
    assert 7_000 < n < 11_000  # paper Table 1: 9.226 K
