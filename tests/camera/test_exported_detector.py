"""The detector's networks exported to ONNX and run by onnxruntime (``detector.exported``, camera_node's
``runtime``): the same scores and boxes as torch to float rounding, for the tracked pass and the full detection."""

from dataclasses import replace

import numpy as np
import pytest

from ccisac_camera.detector.infer import Detector
from ccisac_camera.detector.model import TwoStageDetector
from ccisac_camera.detector.train import gt_box_px
from ccisac_camera.render import Renderer
from ccisac_camera.scene import Scene, SceneConfig

#: A validation seed (never a held-out one).
SEED = 8002


@pytest.fixture(scope="module")
def frames():
    """(scene, [(truth, rgb)]) of 8 frames with the UAV in view and 2 without, spread over one flight."""
    scene = Scene(replace(SceneConfig.from_yaml(), seed=SEED))
    renderer = Renderer(scene, noise_seed=SEED)
    ks = [k for k in range(0, scene.frames_per_flight, 5) if scene.truth(k).in_view][:8]
    ks += [k for k in range(scene.frames_per_flight) if not scene.truth(k).in_view][:2]
    assert len(ks) == 10
    return scene, [(scene.truth(k), renderer.render(scene.truth(k))) for k in ks]


@pytest.fixture(scope="module")
def pair():
    """(torch with the folded tracked pass, onnxruntime) on the shipped weights."""
    folded = Detector(fold_tracked=True).model
    fast = TwoStageDetector()
    fast.load_state_dict(folded.state_dict())
    fast.eval()
    fast.compile_runtime("onnxruntime")
    return folded, fast


def test_the_exported_tracked_pass_equals_the_folded_torch_pass(pair, frames):
    folded, fast = pair
    scene, seq = frames
    assert fast.__dict__["_exported"].runtime == "onnxruntime"
    for truth, rgb in seq:
        gt = gt_box_px(truth, scene.camera.width_px, scene.camera.height_px)
        if gt is None:
            continue
        for dx, dy in ((0.0, 0.0), (12.0, -7.0), (-40.0, 25.0), (5000.0, 0.0)):  # the last: clamped to the edge
            cx, cy = (gt[0] + gt[2]) / 2 + dx, (gt[1] + gt[3]) / 2 + dy
            s_fast, b_fast = fast.detect_at(rgb, cx, cy)
            s_ref, b_ref = folded.detect_at(rgb, cx, cy)
            assert s_fast == pytest.approx(s_ref, abs=1e-5)
            assert np.allclose(b_fast, b_ref, atol=1e-3)
            s2_fast, b2_fast = fast.detect_at(rgb, cx, cy, refine_passes=2)  # + the re-centred flip pass
            s2_ref, b2_ref = folded.detect_at(rgb, cx, cy, refine_passes=2)
            assert s2_fast == pytest.approx(s2_ref, abs=1e-5) and np.allclose(b2_fast, b2_ref, atol=1e-3)


def test_the_exported_full_detection_equals_the_torch_one(pair, frames):
    folded, fast = pair
    _, seq = frames
    found = 0
    for _truth, rgb in seq:
        s_fast, b_fast = fast.detect_boxes(rgb)
        s_ref, b_ref = folded.detect_boxes(rgb)  # the full detection in torch keeps the unfolded modules
        assert s_fast == pytest.approx(s_ref, abs=1e-5)
        assert (b_fast is None) == (b_ref is None)
        if b_ref is not None:
            assert np.allclose(b_fast, b_ref, atol=1e-3)
            found += s_ref > 0.5
    assert found >= 6  # the frames with the UAV in view are found, so the boxes compared are real ones
    small = np.ascontiguousarray(seq[0][1][:300, :500])  # another frame size: stage 1's graph takes any
    assert fast.detect_boxes(small)[0] == pytest.approx(folded.detect_boxes(small)[0], abs=1e-5)


def test_train_drops_the_exported_networks(pair):
    _, fast = pair
    m = TwoStageDetector()
    m.load_state_dict(fast.state_dict())
    m.compile_runtime("onnxruntime")
    m.train()  # new weights may follow: the exported copy goes with the folded one
    assert "_exported" not in m.__dict__ and "_tracked_refine" not in m.__dict__
    assert set(m.state_dict()) == set(fast.state_dict())  # nothing of the copies in the weights


def test_a_bad_runtime_is_named():
    with pytest.raises(ValueError, match="detector runtime 'tensorrt'"):
        TwoStageDetector().compile_runtime("tensorrt")


def test_the_default_detector_keeps_torch():
    det = Detector()
    assert "_exported" not in det.model.__dict__ and "_tracked_refine" not in det.model.__dict__
    torch_folded = Detector(runtime="torch", fold_tracked=True)
    assert "_exported" not in torch_folded.model.__dict__ and "_tracked_refine" in torch_folded.model.__dict__


def test_camera_node_offers_exactly_the_runtimes_the_detector_has():
    from ccisac_camera.camera_node import NODE_PARAMS
    from ccisac_camera.detector.exported import RUNTIMES

    spec = next(p for p in NODE_PARAMS if p.name == "runtime")
    assert tuple(spec.choices) == RUNTIMES


def test_stable_sigmoid_does_not_overflow():
    from ccisac_camera.detector.model import stable_sigmoid

    assert stable_sigmoid(0.0) == 0.5 and stable_sigmoid(800.0) == 1.0 and stable_sigmoid(-800.0) == 0.0
    assert stable_sigmoid(2.0) == pytest.approx(1 / (1 + np.exp(-2.0))) == 1 - stable_sigmoid(-2.0)
