"""Inference robustness (Sec. V-B): echo imputation, Echo-only fallback, the Predictor API."""

from __future__ import annotations

import numpy as np
import pytest

from ccisac_bs.models import build_model
from ccisac_bs.models.robust import Predictor, Window, impute_echo, last_valid_index
from ccisac_msgs_py import frames
from ccisac_msgs_py.types import ESI, VSI, Method

P = 6
THETA0, PHI0 = np.radians(130.0), np.radians(40.0)


def _window(b: int = 1, seed: int = 0) -> Window:
    rng = np.random.default_rng(seed)
    theta = THETA0 + np.cumsum(rng.normal(0, 1e-3, (b, P)), axis=1)
    phi = PHI0 + np.cumsum(rng.normal(0, 1e-3, (b, P)), axis=1)
    vsi = np.stack([theta + 0.01, phi + 0.02], -1)
    esi = np.stack([theta, phi, np.full((b, P), 3.0), np.full((b, P), 150.0)], -1)
    return Window(vsi, np.ones((b, P), bool), esi, np.ones((b, P), bool), vsi[:, -1], np.ones(b, bool),
                  np.full(b, 0.9))


def _replace(w: Window, **kw) -> Window:
    d = {k: getattr(w, k).copy() for k in ("vsi_hist", "vsi_valid", "esi_hist", "esi_valid", "vsi_now", "now_valid",
                                            "now_score")}
    d.update(kw)
    return Window(**d)


@pytest.fixture(scope="module")
def models():
    return {n: build_model(n).eval() for n in ("mmfe", "mmfe-nofuse", "echo-only")}


def test_last_valid_index():
    valid = np.array([[False, True, False, False, True, False]])
    assert last_valid_index(valid).tolist() == [[1, 1, 1, 1, 4, 4]]


def test_missing_echo_is_imputed_modality_aware():
    w = _window()
    esi_valid = w.esi_valid.copy()
    esi_valid[0, 3] = False
    w = _replace(w, esi_valid=esi_valid)
    aware = impute_echo(w, modality_aware=True)
    plain = impute_echo(w, modality_aware=False)
    # MMFE: azimuth from the VSI of that step, elevation (and v, d) from the last valid ESI (step 2)
    assert aware[0, 3, 0] == w.vsi_hist[0, 3, 0]
    assert np.array_equal(aware[0, 3, 1:], w.esi_hist[0, 2, 1:])
    # Echo-only / KF: everything from the last valid ESI
    assert np.array_equal(plain[0, 3], w.esi_hist[0, 2])
    # valid steps untouched
    assert np.array_equal(np.delete(aware[0], 3, 0), np.delete(w.esi_hist[0], 3, 0))


def test_complete_window_uses_the_method(models):
    p = Predictor(Method.MMFE, models).predict(_window(b=3))
    assert p.valid.all() and not p.fallback.any() and (p.method == int(Method.MMFE)).all()
    assert frames.FOV_WINDOW.contains(p.theta_rad, p.phi_rad).all()


@pytest.mark.parametrize("case", ["no_detection", "low_score", "out_of_fov"])
def test_unreliable_vision_falls_back_to_echo_only(models, case):
    w = _window()
    if case == "no_detection":
        w = _replace(w, now_valid=np.array([False]), now_score=np.array([0.0]))
    elif case == "low_score":
        w = _replace(w, now_score=np.array([0.1]))
    else:
        esi = w.esi_hist.copy()
        esi[0, :, 0] = np.radians(160.0)  # the echo says the UAV has left the camera's window
        w = _replace(w, esi_hist=esi)
    mmfe = Predictor(Method.MMFE, models).predict(w)
    echo = Predictor(Method.ECHO_ONLY, models).predict(w)
    assert mmfe.valid[0] and mmfe.fallback[0] and mmfe.method[0] == int(Method.ECHO_ONLY)
    assert mmfe.theta_rad[0] == pytest.approx(echo.theta_rad[0]) and mmfe.phi_rad[0] == pytest.approx(echo.phi_rad[0])
    vis = Predictor(Method.VISION_ONLY, models).predict(w)
    assert vis.fallback[0] and vis.method[0] == int(Method.ECHO_ONLY)


def test_echo_methods_ignore_vision_quality(models):
    w = _replace(_window(), now_valid=np.array([False]), now_score=np.array([0.0]))
    for m in (Method.ECHO_ONLY, Method.KF):
        p = Predictor(m, models).predict(w)
        assert p.valid[0] and not p.fallback[0] and p.method[0] == int(m)


def test_no_echo_at_all(models):
    w = _replace(_window(), esi_valid=np.zeros((1, P), bool))
    p = Predictor(Method.MMFE, models).predict(w)
    assert p.valid[0] and p.fallback[0] and p.method[0] == int(Method.VISION_ONLY)
    assert p.theta_rad[0] == pytest.approx(w.vsi_now[0, 0])
    w = _replace(w, now_valid=np.array([False]), now_score=np.array([0.0]))
    assert not Predictor(Method.MMFE, models).predict(w).valid[0]


def test_missing_echo_changes_the_mmfe_input_not_the_path(models):
    w = _window()
    esi_valid = w.esi_valid.copy()
    esi_valid[0, 4] = False
    p = Predictor(Method.MMFE, models).predict(_replace(w, esi_valid=esi_valid))
    assert p.valid[0] and not p.fallback[0] and p.imputed_echoes[0] == 1


def test_predict_one_from_contract_objects(models):
    w = _window()
    vsi = [VSI(stamp_ns=i, valid=True, theta_rad=t, phi_rad=f, score=0.9) for i, (t, f) in enumerate(w.vsi_hist[0])]
    esi = [ESI(stamp_ns=i, valid=i != 2, theta_rad=e[0], phi_rad=e[1], radial_velocity_mps=e[2], range_m=e[3])
           for i, e in enumerate(w.esi_hist[0])]
    theta, phi, method, fallback, valid = Predictor(Method.MMFE, models).predict_one(vsi, esi, vsi[-1])
    assert valid and method is Method.MMFE and not fallback
    batch = Predictor(Method.MMFE, models).predict(Window.from_messages(vsi, esi, vsi[-1]))
    assert theta == pytest.approx(batch.theta_rad[0], abs=1e-6)


def test_window_rejects_bad_shapes():
    w = _window()
    with pytest.raises(ValueError, match="esi_hist"):
        Window(w.vsi_hist, w.vsi_valid, w.esi_hist[:, :, :3], w.esi_valid, w.vsi_now, w.now_valid)


def test_predictor_needs_its_models():
    with pytest.raises(ValueError, match="echo-only"):
        Predictor(Method.KF, {})


def test_kf_settings_tuned_authors_and_a_folder_without_kf_json(models, tmp_path):
    from ccisac_bs.models.baselines import KFSettings
    from ccisac_bs.models.weights import SOURCE_WEIGHTS_DIR, load_kf_settings, save_weights

    w = _window(8, seed=3)
    authors = Predictor(Method.KF, models)  # the default: the authors' Q = 1e-4 I, R = 1e-2
    assert authors.kf_settings == KFSettings.authors()
    tuned_settings = KFSettings(((1e-8, 1e-9), (1e-8, 1e-9)), (1e-6, 1e-6))
    tuned = Predictor(Method.KF, models, kf=tuned_settings)
    assert not np.allclose(tuned.predict(w).theta_rad, authors.predict(w).theta_rad)
    shipped = load_kf_settings()
    assert shipped == KFSettings.load(SOURCE_WEIGHTS_DIR / "kf.json")
    assert Predictor.from_weights(Method.KF).kf_settings == shipped
    assert Predictor.from_weights(Method.KF, kf_settings="authors").kf_settings == KFSettings.authors()
    # a folder of retrained models without kf.json keeps the shipped tuning; one with its own uses that
    save_weights(models["echo-only"], "echo-only", tmp_path)
    assert Predictor.from_weights(Method.KF, tmp_path).kf_settings == shipped
    tuned_settings.save(tmp_path)
    assert Predictor.from_weights(Method.KF, tmp_path).kf_settings.measurement_noise == (1e-6, 1e-6)
    with pytest.raises(ValueError, match="kf_settings"):
        Predictor.from_weights(Method.KF, kf_settings="best")
