"""The batch-1 numpy forward passes (models/numpy_forward.py) against torch: the frozen TorchScript program and the
eager model, on random and on realistic inputs, for every shipped tracking predictor and both output forms; the
Predictor's decisions with either."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ccisac_bs.models import example_inputs
from ccisac_bs.models.baselines import EchoOnly, EchoOnlyConfig
from ccisac_bs.models.inference import freeze_for_inference
from ccisac_bs.models.mmfe import MMFE, MMFEConfig, esi_features, vsi_features
from ccisac_bs.models.numpy_forward import NumpyEchoOnly, NumpyMMFE, numpy_forward
from ccisac_bs.models.robust import Predictor
from ccisac_bs.models.weights import load_weights
from ccisac_msgs_py import frames
from ccisac_msgs_py.types import ESI, VSI, Method

#: float32 rounding of outputs in [0, 1] through ~20 operations in another order.
TOL = 2e-6
SHIPPED = ("mmfe", "mmfe-nofuse", "echo-only")


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_models_equal_torchscript_and_eager_on_random_inputs(name):
    model = load_weights(name)[0].eval()
    fn = numpy_forward(model)
    frozen = freeze_for_inference(model, name)
    worst = 0.0
    for seed in range(60):
        x = example_inputs(name, 1, seed)
        if seed % 3 == 1:  # angles far from the newest echo, off the window: large relative inputs
            x = tuple(t * 3.0 - 1.0 for t in x)
        with torch.inference_mode():
            a, e = frozen(*x).numpy(), model(*x).numpy()
        b = fn(*(t.numpy() for t in x))
        assert b.shape == (1, 2) and b.dtype == np.float32
        worst = max(worst, float(np.abs(a - b).max()), float(np.abs(e - b).max()))
    assert worst < TOL


def _realistic_windows(n: int, seed: int):
    """Windows of a UAV drifting through the FoV window: VSI = truth + 0.5 deg noise, ESI = truth + 0.02 deg, radial
    velocity and range of the scenario's order; model units (mmfe.vsi_features / esi_features)."""
    rs = np.random.default_rng(seed)
    w = frames.FOV_WINDOW
    out = []
    for _ in range(n):
        a = np.clip(rs.uniform(0.05, 0.95) + np.cumsum(rs.normal(0, 0.01, 7)), 0.0, 1.0)
        b = np.clip(rs.uniform(0.05, 0.95) + np.cumsum(rs.normal(0, 0.01, 7)), 0.0, 1.0)
        theta, phi = frames.denormalise_angles(a, b, w)
        vsi = vsi_features(theta + rs.normal(0, 0.009, 7), phi + rs.normal(0, 0.009, 7))
        esi = esi_features(theta[:6] + rs.normal(0, 3e-4, 6), phi[:6] + rs.normal(0, 3e-4, 6),
                           rs.normal(0, 8, 6), rs.uniform(30, 150) + np.arange(6))
        out.append((vsi[None, :6], esi[None], vsi[None, 6]))
    return out


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_models_equal_torchscript_on_realistic_windows(name):
    model = load_weights(name)[0].eval()
    fn = numpy_forward(model)
    frozen = freeze_for_inference(model, name)
    for vsi_h, esi_h, now in _realistic_windows(40, 1):
        inputs = (esi_h,) if name == "echo-only" else (vsi_h, esi_h, now)
        with torch.inference_mode():
            want = frozen(*(torch.from_numpy(x) for x in inputs)).numpy()
        assert np.abs(fn(*inputs) - want).max() < TOL


@pytest.mark.parametrize("residual", [True, False])
@pytest.mark.parametrize("fusion", ["grif", "mean"])
def test_untrained_models_of_both_output_forms_equal_torch(fusion, residual):
    torch.manual_seed(3)
    mmfe = MMFE(MMFEConfig(fusion=fusion, residual=residual)).eval()
    for p in mmfe.head[2].parameters():  # the residual head starts at zero: give it weights
        torch.nn.init.normal_(p, std=0.5)
    echo = EchoOnly(EchoOnlyConfig(residual=residual)).eval()
    for p in echo.head[2].parameters():
        torch.nn.init.normal_(p, std=0.5)
    for seed in range(10):
        x = example_inputs("mmfe", 1, seed)
        with torch.inference_mode():
            want_m, want_e = mmfe(*x).numpy(), echo(x[1]).numpy()
        assert np.abs(NumpyMMFE(mmfe)(*(t.numpy() for t in x)) - want_m).max() < TOL
        assert np.abs(NumpyEchoOnly(echo)(x[1].numpy()) - want_e).max() < TOL


def test_bad_inputs_and_models_are_refused():
    fn = numpy_forward(load_weights("mmfe")[0])
    x = [t.numpy() for t in example_inputs("mmfe", 2, 0)]
    with pytest.raises(ValueError, match="NumpyMMFE: expected shapes"):
        fn(*x)
    with pytest.raises(ValueError, match="NumpyEchoOnly: expected shape"):
        numpy_forward(load_weights("echo-only")[0])(x[1])
    with pytest.raises(TypeError, match="MMFE or EchoOnly"):
        numpy_forward(torch.nn.Linear(2, 2))


def _messages(rs, n_missing_echo: int, vision_ok: bool):
    w = frames.FOV_WINDOW
    a0, b0 = rs.uniform(0.1, 0.9, 2)
    a = a0 + np.cumsum(rs.normal(0, 0.01, 7))
    b = b0 + np.cumsum(rs.normal(0, 0.01, 7))
    th, ph = frames.denormalise_angles(np.clip(a, 0, 1), np.clip(b, 0, 1), w)
    miss = set(rs.choice(6, n_missing_echo, replace=False).tolist())
    vsi = [VSI(i, bool(rs.random() > 0.1), th[i] + rs.normal(0, 0.009), ph[i] + rs.normal(0, 0.009), 0.9)
           for i in range(6)]
    esi = [ESI(i, i not in miss, th[i] + rs.normal(0, 3e-4), ph[i] + rs.normal(0, 3e-4), rs.normal(0, 8),
               rs.uniform(30, 150)) for i in range(6)]
    now = VSI(6, vision_ok, th[6], ph[6], 0.9 if vision_ok else 0.0)
    return vsi, esi, now


@pytest.mark.parametrize("method", [Method.MMFE, Method.MMFE_NOFUSE, Method.ECHO_ONLY])
def test_predictor_decisions_are_the_same_with_either_forward_pass(method):
    pred = Predictor.from_weights(method)
    rs = np.random.default_rng(int(method))
    for k in range(60):
        msgs = _messages(rs, k % 4, k % 5 != 0)
        pred.numpy_forward = True
        a = pred.predict_one(*msgs)
        pred.numpy_forward = False
        b = pred.predict_one(*msgs)
        assert a[2:] == b[2:]  # method, fallback, valid
        assert a[0] == pytest.approx(b[0], abs=1e-6) and a[1] == pytest.approx(b[1], abs=1e-6)  # rad
    assert Predictor.NUMPY_FORWARD_DEFAULT and Predictor.from_weights(method).numpy_forward is None
