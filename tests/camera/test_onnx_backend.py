"""The OpenCV-DNN backend: our exported detector gives the torch detector's boxes; any YOLO-format model runs."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ccisac_camera.detector import evaluate, onnx_backend, train
from ccisac_camera.detector.infer import Detector
from ccisac_camera.render import Renderer
from ccisac_camera.scene import Scene, SceneConfig
from ccisac_msgs_py.types import ContractError

#: Held-out seed; frames: the first IN_VIEW frames with the UAV in view at a STRIDE, and EMPTY frames without.
SEED, STRIDE, IN_VIEW, EMPTY = 9000, 30, 12, (0, 30, 60)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    return onnx_backend.export_onnx(None, tmp_path_factory.mktemp("onnx") / "detector.onnx")


def test_our_exported_detector_gives_the_torch_detectors_boxes(exported):
    torch.set_num_threads(1)
    ref, onnx = Detector(), onnx_backend.OnnxDetector(exported)
    scene = Scene(SceneConfig(seed=SEED))
    renderer = Renderer(scene, noise_seed=SEED)
    in_view = [k for k in range(0, 4000, STRIDE) if scene.truth(k).in_view][:IN_VIEW]
    assert not any(scene.truth(k).in_view for k in EMPTY)
    found = 0
    for j in [*in_view, *EMPTY]:
        truth = scene.truth(j)
        rgb = renderer.render(truth)
        (s_ref, b_ref), (s_onnx, b_onnx) = ref.detect_raw(rgb), onnx.detect_raw(rgb)
        d_ref, d_onnx = ref.detect(rgb, truth.stamp_ns)[0], onnx.detect(rgb, truth.stamp_ns)[0]
        assert d_ref.detected == d_onnx.detected, j
        if s_ref >= 0.05:  # a real candidate: the same winner, box and score (stage 1's input rounding aside)
            assert np.abs(np.subtract(b_ref, b_onnx)).max() < 0.01, (j, b_ref, b_onnx)
            assert abs(s_ref - s_onnx) < 1e-4, (j, s_ref, s_onnx)
        found += d_ref.detected
    assert found >= IN_VIEW - 2  # the comparison covered real detections


class _FixedRows(torch.nn.Module):
    """A stand-in 'foreign' detector: fixed output rows whatever the input (of a fixed size)."""

    def __init__(self, rows: np.ndarray):
        super().__init__()
        self.register_buffer("rows", torch.tensor(rows, dtype=torch.float32))

    def forward(self, x):
        return self.rows + 0.0 * x.mean()


def _onnx_model(tmp_path, rows: np.ndarray, input_hw: tuple[int, int]):
    import warnings

    path = tmp_path / "foreign.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript-based exporter's deprecation note
        torch.onnx.export(_FixedRows(rows), (torch.zeros(1, 3, *input_hw),), str(path), dynamo=False,
                          opset_version=17)
    return path


def test_a_yolov5_model_of_another_input_size_is_letterboxed_and_mapped_back(tmp_path):
    # 960x540 -> 320x320: scale 1/3, 180 px tall, 70 px grey above and below
    rows = np.array([[[160.0, 160.0, 32.0, 32.0, 0.9, 0.1, 0.8], [50.0, 50.0, 10.0, 10.0, 0.95, 0.9, 0.1]]])
    uav = onnx_backend.OnnxDetector(_onnx_model(tmp_path, rows, (320, 320)), (320, 320), "yolov5", class_index=1)
    rgb = np.full((540, 960, 3), 150, np.uint8)
    blob, scale, pad = uav.letterbox(rgb)
    assert blob.shape == (1, 3, 320, 320) and scale == pytest.approx(1 / 3) and pad == (0.0, 70.0)
    assert blob[0, :, 0, 0] == pytest.approx(onnx_backend.LETTERBOX_GREY / 255.0)
    score, box = uav.detect_raw(rgb)
    assert score == pytest.approx(0.9 * 0.8)  # objectness x class 1; row 2 scores 0.095 for class 1
    assert box == pytest.approx((432.0, 222.0, 528.0, 318.0), abs=1e-3)
    det, crop = uav.detect(rgb, stamp_ns=5)
    assert det.detected and det.x_c == pytest.approx(0.5) and crop.image.shape == (64, 64, 3)


def test_a_yolov8_layout_is_read_column_wise(tmp_path):
    cols = np.array([[[100.0, 300.0], [100.0, 200.0], [20.0, 40.0], [10.0, 30.0], [0.2, 0.7]]])  # (1, 4 + 1, N = 2)
    uav = onnx_backend.OnnxDetector(_onnx_model(tmp_path, cols, (540, 960)), (540, 960), "yolov8")
    score, box = uav.detect_raw(np.zeros((540, 960, 3), np.uint8))
    assert score == pytest.approx(0.7) and box == pytest.approx((280.0, 185.0, 320.0, 215.0))


def test_bad_models_and_outputs_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such ONNX file"):
        onnx_backend.OnnxDetector(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(ValueError, match="cannot read it as an ONNX model"):
        onnx_backend.OnnxDetector(tmp_path / "junk.onnx")
    path = _onnx_model(tmp_path, np.zeros((1, 1, 6)), (540, 960))
    with pytest.raises(ValueError, match="layout"):
        onnx_backend.OnnxDetector(path, layout="yolov3")
    uav = onnx_backend.OnnxDetector(path, class_index=0)
    with pytest.raises(ContractError, match=r"expected \(1, N, 5 \+ C\)"):
        uav.decode(np.zeros((2, 3, 4, 5)))
    with pytest.raises(ContractError, match="no column for class 3"):
        onnx_backend.OnnxDetector(path, class_index=3).decode(np.zeros((1, 2, 6)))
    with pytest.raises(ContractError, match="rgb"):
        uav.detect(np.zeros((540, 960), np.uint8))


def test_export_and_eval_clis(tmp_path, capsys):
    out = tmp_path / "d.onnx"
    assert train.main(["export-onnx", "--out", str(out)]) == 0
    assert out.is_file() and "yolov5 layout" in capsys.readouterr().out
    assert evaluate.main(["--onnx", str(out), "--seeds", f"{SEED}:{SEED}", "--frames", "4", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["backend"] == "onnx" and res["frames"] == 4 and {"recall", "precision", "map50"} <= set(res)
    with pytest.raises(SystemExit, match="--onnx"):
        evaluate.main(["--onnx", str(tmp_path / "none.onnx"), "--seeds", f"{SEED}:{SEED}", "--frames", "1"])
    with pytest.raises(SystemExit, match="not with --track"):
        evaluate.main(["--onnx", str(out), "--track", "10"])


def test_camera_node_runs_the_onnx_backend_and_names_a_missing_model(ros_context, exported):
    from ccisac_camera.camera_node import NODE_CLASS
    from ccisac_camera.detector.onnx_backend import OnnxDetector
    from ccisac_msgs_py.node_runtime import ParameterError

    node = NODE_CLASS({"backend": "onnx", "onnx.model": str(exported), "publish_image": "none"}, context=ros_context)
    try:
        assert isinstance(node.detector.detector, OnnxDetector) and node.detector.full_every == 1
    finally:
        node.destroy_node()
    with pytest.raises(ParameterError, match="onnx.model"):
        NODE_CLASS({"backend": "onnx"}, context=ros_context)
