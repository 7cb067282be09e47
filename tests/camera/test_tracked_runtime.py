"""The tracked pass's stage 2 exported to ONNX (``detector.tracked_runtime``, camera_node's ``track.runtime``): the
same score and box as the folded torch pass to float rounding, in onnxruntime and in OpenCV DNN."""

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
    """(scene, [(truth, rgb)]) of 8 frames with the UAV in view, spread over one flight."""
    scene = Scene(replace(SceneConfig.from_yaml(), seed=SEED))
    renderer = Renderer(scene, noise_seed=SEED)
    ks = [k for k in range(0, scene.frames_per_flight, 5) if scene.truth(k).in_view][:8]
    assert len(ks) == 8
    return scene, [(scene.truth(k), renderer.render(scene.truth(k))) for k in ks]


@pytest.fixture(scope="module")
def folded():
    det = Detector(fold_tracked=True)
    return det.model


@pytest.mark.parametrize("runtime", ["onnxruntime", "opencv"])
def test_the_exported_tracked_pass_equals_the_folded_torch_pass(runtime, folded, frames):
    scene, seq = frames
    fast = TwoStageDetector()
    fast.load_state_dict(folded.state_dict())
    fast.eval()
    fast.compile_tracked_pass(runtime)
    assert fast.__dict__["_tracked_runtime"].runtime == runtime
    for truth, rgb in seq:
        gt = gt_box_px(truth, scene.camera.width_px, scene.camera.height_px)
        for dx, dy in ((0.0, 0.0), (12.0, -7.0), (-40.0, 25.0), (5000.0, 0.0)):  # the last: clamped to the edge
            cx, cy = (gt[0] + gt[2]) / 2 + dx, (gt[1] + gt[3]) / 2 + dy
            s_fast, b_fast = fast.detect_at(rgb, cx, cy)
            s_ref, b_ref = folded.detect_at(rgb, cx, cy)
            assert s_fast == pytest.approx(s_ref, abs=1e-5)
            assert np.allclose(b_fast, b_ref, atol=1e-3)
            # two passes: the second (re-centred, flip-averaged) stays in torch, from the same first pass
            assert np.allclose(fast.detect_at(rgb, cx, cy, refine_passes=2)[1],
                               folded.detect_at(rgb, cx, cy, refine_passes=2)[1], atol=1e-3)
    fast.train()  # new weights may follow: the exported copy goes with the folded one
    assert "_tracked_runtime" not in fast.__dict__ and "_tracked_refine" not in fast.__dict__
    assert set(fast.state_dict()) == set(folded.state_dict())  # nothing of the copies in the weights


def test_a_bad_runtime_is_named():
    with pytest.raises(ValueError, match="tracked runtime 'tensorrt'"):
        TwoStageDetector().compile_tracked_pass("tensorrt")


def test_the_default_detector_keeps_the_eager_pass():
    det = Detector()
    assert "_tracked_runtime" not in det.model.__dict__ and "_tracked_refine" not in det.model.__dict__
    torch_folded = Detector(tracked_runtime="torch", fold_tracked=True)
    assert "_tracked_runtime" not in torch_folded.model.__dict__ and "_tracked_refine" in torch_folded.model.__dict__


def test_camera_node_offers_exactly_the_runtimes_the_detector_has():
    from ccisac_camera.camera_node import NODE_PARAMS as PARAMS
    from ccisac_camera.detector.tracked_runtime import RUNTIMES

    spec = next(p for p in PARAMS if p.name == "track.runtime")
    assert tuple(spec.choices) == RUNTIMES


def test_stable_sigmoid_does_not_overflow():
    from ccisac_camera.detector.model import stable_sigmoid

    assert stable_sigmoid(0.0) == 0.5 and stable_sigmoid(800.0) == 1.0 and stable_sigmoid(-800.0) == 0.0
    assert stable_sigmoid(2.0) == pytest.approx(1 / (1 + np.exp(-2.0))) == 1 - stable_sigmoid(-2.0)
