"""Detect-then-track (``TrackedDetector``): stage 2 alone at the predicted centre, full detection otherwise."""

from dataclasses import replace

import numpy as np
import pytest

from ccisac_camera.detector.evaluate import iou
from ccisac_camera.detector.infer import Detector, TrackedDetector
from ccisac_camera.detector.train import gt_box_px
from ccisac_camera.render import Renderer
from ccisac_camera.scene import Scene, SceneConfig

#: A validation seed (never a held-out one) and a run of consecutive frames with the UAV in full view.
SEED = 8001
FRAMES = 30


@pytest.fixture(scope="module")
def detector():
    return Detector()


@pytest.fixture(scope="module")
def sequence():
    """(truth, rgb) of FRAMES consecutive frames of one flight, the UAV fully visible in each."""
    scene = Scene(replace(SceneConfig.from_yaml(), seed=SEED))
    renderer = Renderer(scene, noise_seed=SEED)
    out = []
    for k in range(scene.frames_per_flight):
        truth = scene.truth(k)
        if truth.in_view and truth.visible_fraction > 0.99:
            out.append((truth, renderer.render(truth)))
            if len(out) == FRAMES:
                return scene, out
        else:
            out = []
    pytest.fail(f"seed {SEED}: no run of {FRAMES} frames with the UAV in view")


def _hits(dets, seq, cam) -> int:
    n = 0
    for det, (truth, _) in zip(dets, seq):
        gt = gt_box_px(truth, cam.width_px, cam.height_px)
        if det.detected and gt is not None:
            box = ((det.x_c - det.w / 2) * cam.width_px, (det.y_c - det.h / 2) * cam.height_px,
                   (det.x_c + det.w / 2) * cam.width_px, (det.y_c + det.h / 2) * cam.height_px)
            n += iou(box, gt) >= 0.5
    return n


def test_tracks_the_uav_with_stage2_and_redetects_every_n_frames(detector, sequence):
    scene, seq = sequence
    tracker = TrackedDetector(detector, full_every=10)
    dets = [tracker.detect(rgb, truth.stamp_ns)[0] for truth, rgb in seq]
    assert _hits(dets, seq, scene.camera) >= FRAMES - 1
    # frame 0 full, then tracked frames with a full detection at least every 10th frame
    assert tracker.counts["full"] >= FRAMES // 10
    assert tracker.counts["tracked"] >= FRAMES - FRAMES // 10 - 2
    assert tracker.counts["tracked"] + tracker.counts["full"] == FRAMES


def test_full_every_1_is_the_full_detection_on_every_frame(detector, sequence):
    _, seq = sequence
    tracker = TrackedDetector(detector, full_every=1)
    for truth, rgb in seq[:5]:
        det, crop = tracker.detect(rgb, truth.stamp_ns)
        ref, ref_crop = detector.detect(rgb, truth.stamp_ns)
        assert det == ref
        assert np.array_equal(crop.image, ref_crop.image)
    assert tracker.counts == {"tracked": 0, "full": 5, "fallbacks": 0}


def test_a_wrong_prediction_falls_back_to_the_full_detection_in_the_same_frame(detector, sequence):
    scene, seq = sequence
    tracker = TrackedDetector(detector, full_every=10)
    (t0, rgb0), (t1, rgb1) = seq[0], seq[1]
    assert tracker.detect(rgb0, t0.stamp_ns)[0].detected
    # move the held track 300 px away from the UAV: stage 2 there sees sky
    stamp, cx, cy = tracker._last
    tracker._last = (stamp, (cx + 300.0) % scene.camera.width_px, cy)
    det = tracker.detect(rgb1, t1.stamp_ns)[0]
    assert tracker.counts["fallbacks"] == 1 and tracker.last_raw[2] == "full"
    assert _hits([det], [seq[1]], scene.camera) == 1


def test_no_track_across_a_gap_or_a_stamp_going_back(detector, sequence):
    _, seq = sequence
    tracker = TrackedDetector(detector, full_every=10, max_gap_s=0.2)
    (t0, rgb0), (_, rgb1) = seq[0], seq[1]
    tracker.detect(rgb0, t0.stamp_ns)
    assert tracker.predicted_centre(t0.stamp_ns + 100_000_000) is not None
    assert tracker.predicted_centre(t0.stamp_ns + 300_000_000) is None  # older than max_gap_s
    assert tracker.predicted_centre(t0.stamp_ns - 1) is None  # a stamp before the track's
    tracker.detect(rgb1, t0.stamp_ns + 300_000_000)
    assert tracker.last_raw[2] == "full"


def test_constant_velocity_prediction():
    tracker = TrackedDetector(Detector(), full_every=10)
    tracker._prev, tracker._last = (0, 100.0, 50.0), (33_000_000, 110.0, 47.0)
    assert tracker.predicted_centre(66_000_000) == pytest.approx((120.0, 44.0))
    assert tracker.predicted_centre(49_500_000) == pytest.approx((115.0, 45.5))
    tracker.reset()
    assert tracker.predicted_centre(66_000_000) is None


@pytest.mark.parametrize("kwargs, name", [({"full_every": 0}, "full_every"), ({"passes": 0}, "passes"),
                                          ({"max_gap_s": 0.0}, "max_gap_s")])
def test_bad_parameters_are_named(detector, kwargs, name):
    with pytest.raises(ValueError, match=name):
        TrackedDetector(detector, **kwargs)


def test_detect_at_the_true_centre_finds_the_uav(detector, sequence):
    scene, seq = sequence
    truth, rgb = seq[3]
    gt = gt_box_px(truth, scene.camera.width_px, scene.camera.height_px)
    score, box = detector.model.detect_at(rgb, (gt[0] + gt[2]) / 2 + 7.0, (gt[1] + gt[3]) / 2 - 5.0)
    assert score >= 0.5 and iou(box, gt) >= 0.7


@pytest.mark.parametrize("cx, cy", [(-500.0, 200.0), (2000.0, 300.0), (400.0, -900.0), (5000.0, 5000.0),
                                    (990.0, 270.0), (-40.0, 560.0)])
def test_a_prediction_outside_the_frame_still_gives_a_patch(detector, sequence, cx, cy):
    """A UAV flying out of view makes the constant-velocity prediction leave the frame."""
    from ccisac_camera.detector.model import PATCH_PX, TwoStageDetector

    _, seq = sequence
    rgb = seq[0][1]
    assert TwoStageDetector.patch_at(rgb, cx, cy).shape == (PATCH_PX, PATCH_PX, 3)
    score, box = detector.model.detect_at(rgb, cx, cy, refine_passes=2)
    assert 0.0 <= score <= 1.0 and len(box) == 4


def test_the_tracker_follows_a_uav_out_of_the_frame(detector, sequence):
    _, seq = sequence
    tracker = TrackedDetector(detector, full_every=10)
    (t0, rgb), (t1, _) = seq[0], seq[1]
    h, w = rgb.shape[:2]
    # a held track racing to the right: the prediction for the next frame is far outside
    tracker._prev, tracker._last = (t0.stamp_ns - 33_000_000, w - 50.0, h / 2), (t0.stamp_ns, w + 400.0, h / 2)
    tracker.detect(rgb, t1.stamp_ns)  # no exception; falls back to the full detection if stage 2 sees no UAV
    assert tracker.counts["tracked"] + tracker.counts["full"] == 1


def test_the_folded_tracked_pass_equals_the_unfolded_one_to_float_rounding(detector, sequence):
    """``TwoStageDetector.fold_tracked_pass`` (``Detector(fold_tracked=True)``, camera_node's ``track.fold_bn``): the
    same score and box as the unfolded modules; the default Detector keeps the unfolded pass."""
    from ccisac_camera.detector.model import TwoStageDetector

    scene, seq = sequence
    assert "_tracked_refine" not in detector.model.__dict__  # off by default: the offline figures bit for bit
    fast = TwoStageDetector()
    fast.load_state_dict(detector.model.state_dict())
    fast.eval()
    fast.fold_tracked_pass()
    eager = TwoStageDetector()
    eager.load_state_dict(detector.model.state_dict())
    eager.eval()
    assert "_tracked_refine" in fast.__dict__ and "_tracked_refine" not in eager.__dict__
    for truth, rgb in seq[::6]:
        gt = gt_box_px(truth, scene.camera.width_px, scene.camera.height_px)
        for dx in (0.0, 9.0, -30.0):
            cx, cy = (gt[0] + gt[2]) / 2 + dx, (gt[1] + gt[3]) / 2
            s_fast, b_fast = fast.detect_at(rgb, cx, cy)
            s_ref, b_ref = eager.detect_at(rgb, cx, cy)
            assert s_fast == pytest.approx(s_ref, abs=1e-5)
            assert np.allclose(b_fast, b_ref, atol=1e-3)
    eager.fold_tracked_pass()
    assert "_tracked_refine" in eager.__dict__ and not any("_tracked_refine" in k for k in eager.state_dict())
    eager.train()  # new weights may follow: the folded copy is dropped
    assert "_tracked_refine" not in eager.__dict__
