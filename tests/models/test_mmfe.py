"""MMFE (Alg. 2-3): shapes, FoV scaling, GRIF weights follow the cleaner modality, inference form."""

from __future__ import annotations

import pytest
import torch

from ccisac_bs.models import build_model, example_inputs, mmfe
from ccisac_bs.models.inference import freeze_for_inference
from ccisac_bs.models.mmfe import GRIF, MMFE, MMFEConfig


@pytest.mark.parametrize("name", ["mmfe", "mmfe-nofuse", "echo-only"])
def test_shapes_and_range(name):
    model = build_model(name).eval()
    out = model(*example_inputs(name, batch=7))
    assert out.shape == (7, 2) and torch.all((out > 0) & (out < 1))


def test_fused_tokens():
    model = MMFE().eval()
    vsi, esi, _ = example_inputs("mmfe", batch=3)
    tokens = model.fuse(vsi, esi)
    assert tokens.shape == (3, 6, 6)
    assert torch.equal(tokens[..., 2:], esi)  # [theta_f, phi_f | theta_e, phi_e, v_e, d_e]
    # the GRIF output is a convex combination of the two inputs
    lo, hi = torch.minimum(vsi, esi[..., :2]), torch.maximum(vsi, esi[..., :2])
    assert torch.all(tokens[..., :2] >= lo - 1e-6) and torch.all(tokens[..., :2] <= hi + 1e-6)
    nofuse = MMFE(MMFEConfig(fusion="mean")).fuse(vsi, esi)
    assert torch.allclose(nofuse[..., :2], 0.5 * (vsi + esi[..., :2]))


def test_grif_costs_twelve_parameters():
    n = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert n(build_model("mmfe")) - n(build_model("mmfe-nofuse")) == 12  # paper Table 1: 2.665 K vs 2.653 K


def _train_grif(sigma_v: float, sigma_e: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    grif = GRIF()
    opt = torch.optim.Adam(grif.parameters(), lr=0.05)
    for _ in range(300):
        truth = torch.rand(256, generator=g)
        v = truth + sigma_v * torch.randn(256, generator=g)
        e = truth + sigma_e * torch.randn(256, generator=g)
        loss = torch.mean((grif(v, e) - truth) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        t = torch.rand(512, generator=g)
        w = grif.weights(t + sigma_v * torch.randn(512, generator=g), t + sigma_e * torch.randn(512, generator=g))
    return w.mean(0)  # mean (w_vision, w_echo)


def test_grif_weights_follow_the_cleaner_modality():
    w_noisy_vision = _train_grif(sigma_v=0.2, sigma_e=0.01, seed=0)
    w_noisy_echo = _train_grif(sigma_v=0.01, sigma_e=0.2, seed=0)
    share = lambda w: (w[1] / w.sum()).item()  # noqa: E731 - share of the echo
    assert share(w_noisy_vision) > 0.7
    assert share(w_noisy_echo) < 0.3


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match="esi_hist"):
        MMFE()(torch.zeros(1, 6, 2), torch.zeros(1, 5, 4), torch.zeros(1, 2))


@pytest.mark.parametrize("name", ["mmfe", "echo-only"])
def test_frozen_inference_form_matches_eager(name):
    model = build_model(name).eval()
    fast = freeze_for_inference(model, name)
    x = example_inputs(name, seed=5)
    with torch.no_grad():
        assert torch.allclose(fast(*x), model(*x), atol=1e-5)


@pytest.mark.parametrize("name", ["mmfe", "echo-only"])
def test_untrained_relative_form_holds_the_last_echo(name):
    model = build_model(name).eval()
    x = example_inputs(name, batch=4, seed=2)
    esi = x[-2] if name == "mmfe" else x[0]
    with torch.no_grad():
        assert torch.allclose(model(*x), esi[:, -1, :2].clamp(mmfe.LOGIT_CLAMP, 1 - mmfe.LOGIT_CLAMP), atol=1e-6)


def test_literal_paper_form_is_available():
    model = build_model("mmfe", {"residual": False}).eval()
    assert not model.config.residual
    out = model(*example_inputs("mmfe", batch=3))
    assert out.shape == (3, 2) and torch.all((out > 0) & (out < 1))
