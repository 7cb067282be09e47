"""Detector: forward shapes, a deterministic training step, detection/crop contract, AP and IoU helpers."""

from pathlib import Path

import numpy as np
import pytest
import torch

from ccisac_camera.detector import evaluate, model, train
from ccisac_camera.detector.infer import Detector
from ccisac_msgs_py.types import Detection


def test_forward_shapes():
    net = model.TwoStageDetector()
    x = torch.zeros(2, 3, *model.COARSE_INPUT_HW)
    assert net.coarse(x).shape == (2, 1, model.COARSE_INPUT_HW[0] // 8, model.COARSE_INPUT_HW[1] // 8)
    score, box = net.refine(torch.zeros(5, 3, model.PATCH_PX, model.PATCH_PX))
    assert score.shape == (5,) and box.shape == (5, 4)
    dense = net.refine.forward_dense(torch.zeros(5, 3, model.PATCH_PX, model.PATCH_PX))
    assert dense["edge_logits"].shape == (5, 4, model.EDGE_BINS)
    assert dense["mask_logits"].shape == (5, model.PATCH_PX // 2, model.PATCH_PX // 2)
    rgb = np.zeros((540, 960, 3), np.uint8)
    assert model.TwoStageDetector.coarse_input(rgb).shape == (1, 3, *model.COARSE_INPUT_HW)
    assert model.TwoStageDetector.patch_at(rgb, 3.0, 530.0).shape == (96, 96, 3)


def _tiny_run(tmp_path: Path, name: str, steps: int):
    torch.set_num_threads(1)
    cfg = train.TrainConfig(seed=1, steps=steps, frames_per_step=2, seed_first=1, seed_last=1)
    from ccisac_camera.scene import SceneConfig

    sc = SceneConfig(frames_per_flight=30)
    train.train(cfg, tmp_path / name, scene_config=sc, progress=False, checkpoint_every=1)
    return torch.load(tmp_path / name, weights_only=True)


def test_flip_averaged_pass_is_mirror_equivariant():
    """The re-centred pass averages the patch and its 3 flips: on a mirrored frame it gives the mirrored box
    and the same score (the 4 flips are the same set), whatever the weights."""
    torch.manual_seed(3)
    net = model.TwoStageDetector().eval()
    rgb = np.random.default_rng(3).integers(0, 255, (540, 960, 3), dtype=np.uint8)
    mirror = np.ascontiguousarray(rgb[:, ::-1])
    with torch.no_grad():
        s, (dx, dy, w, h) = net._recentred_pass(rgb, 300.0, 200.0, flips=True)
        sm, (dxm, dym, wm, hm) = net._recentred_pass(mirror, 960 - 300.0, 200.0, flips=True)
        s1, (dx1, _, _, _) = net._recentred_pass(rgb, 300.0, 200.0, flips=False)
        s1m, (dx1m, _, _, _) = net._recentred_pass(mirror, 960 - 300.0, 200.0, flips=False)
    assert sm == pytest.approx(s, abs=1e-6) and 0.0 <= s <= 1.0
    assert dxm == pytest.approx(-dx, abs=1e-4) and (dym, wm, hm) == pytest.approx((dy, w, h), abs=1e-4)
    assert np.isnan(s1) and np.isnan(s1m)  # without flips the first pass's score is kept
    assert abs(dx1m + dx1) > 1e-4  # the single patch is not equivariant: the averaging is what makes it so


def test_detect_boxes_with_and_without_flips():
    """Without flips: the first pass's score and the single re-centred patch's box (the earlier detector);
    with flips: the score of the flip-averaged re-centred pass."""
    torch.manual_seed(4)
    net = model.TwoStageDetector().eval()
    rgb = np.random.default_rng(4).integers(0, 255, (540, 960, 3), dtype=np.uint8)
    s0, b0 = net.detect_boxes(rgb, flips=False)
    s1, b1 = net.detect_boxes(rgb, flips=True)
    first = net.detect_boxes(rgb, refine_passes=1)  # no re-centred pass: the first pass alone
    assert s0 == pytest.approx(first[0])
    cx, cy = round((first[1][0] + first[1][2]) / 2), round((first[1][1] + first[1][3]) / 2)
    s_ref, (dx, dy, w, h) = net._recentred_pass(rgb, float(cx), float(cy), flips=True)
    assert s1 == pytest.approx(s_ref)
    assert b1 == pytest.approx((cx + dx - max(w, 1) / 2, cy + dy - max(h, 1) / 2,
                                cx + dx + max(w, 1) / 2, cy + dy + max(h, 1) / 2))
    assert b0 != pytest.approx(b1)


def test_training_step_is_deterministic_and_resumable(tmp_path):
    a = _tiny_run(tmp_path, "a.pt", 2)
    b = _tiny_run(tmp_path, "b.pt", 2)
    init = model.TwoStageDetector().state_dict()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert any(not torch.equal(a[k], init[k]) for k in a if a[k].dtype.is_floating_point)
    # resume 1 -> 2 steps gives the same weights as 2 steps in one go
    torch.set_num_threads(1)
    cfg1 = train.TrainConfig(seed=1, steps=2, frames_per_step=2, seed_first=1, seed_last=1)
    from ccisac_camera.scene import SceneConfig

    sc = SceneConfig(frames_per_flight=30)
    c1 = train.TrainConfig(**{**cfg1.__dict__, "steps": 2})
    # run one step, stop (a 2-step schedule interrupted after step 1), then resume
    train.train(c1, tmp_path / "c.pt", scene_config=sc, progress=False, checkpoint_every=1, max_steps=1)
    train.train(c1, tmp_path / "c.pt", resume=tmp_path / "c.ckpt", scene_config=sc, progress=False)
    c = torch.load(tmp_path / "c.pt", weights_only=True)
    for k in a:
        assert torch.allclose(a[k].float(), c[k].float(), atol=1e-6), k


def test_detector_contract(tmp_path):
    torch.save(model.TwoStageDetector().state_dict(), tmp_path / "w.pt")
    det = Detector(tmp_path / "w.pt", score_threshold=0.0)
    rgb = np.full((540, 960, 3), 150, np.uint8)
    d, crop = det.detect(rgb, stamp_ns=7)
    assert isinstance(d, Detection) and d.stamp_ns == 7
    if d.detected:
        assert crop is not None and crop.image.shape == (64, 64, 3)
    strict = Detector(tmp_path / "w.pt", score_threshold=1.0)
    d2, crop2 = strict.detect(rgb, stamp_ns=7)
    assert not d2.detected and crop2 is None
    with pytest.raises(ValueError, match="score_threshold"):
        Detector(tmp_path / "w.pt", score_threshold=2.0)
    (tmp_path / "bad.pt").write_bytes(b"nonsense")
    with pytest.raises(ValueError, match="not detector weights"):
        Detector(tmp_path / "bad.pt")


def test_iou_and_average_precision():
    assert evaluate.iou((0, 0, 10, 10), (0, 0, 10, 10)) == 1.0
    assert evaluate.iou((0, 0, 10, 10), (5, 0, 15, 10)) == pytest.approx(50 / 150)
    assert evaluate.average_precision([0.9, 0.8], [True, True], 2) == pytest.approx(1.0)
    # a false positive ranked first halves the precision at full recall of a single object
    assert evaluate.average_precision([0.9, 0.8], [False, True], 1) == pytest.approx(0.5)
    assert evaluate.average_precision([0.9], [True], 2) == pytest.approx(0.5)


def test_finetune_from_init_weights_is_deterministic(tmp_path):
    """Fine-tuning (init weights, extra positives, hard examples, warm-up) is seeded and starts from --init."""
    torch.set_num_threads(1)
    from ccisac_camera.scene import SceneConfig

    torch.manual_seed(3)
    init = model.TwoStageDetector()
    torch.save(init.state_dict(), tmp_path / "init.pt")
    sc = SceneConfig(frames_per_flight=30)
    cfg = train.TrainConfig(seed=2, steps=2, frames_per_step=2, seed_first=1, seed_last=1,
                            init=str(tmp_path / "init.pt"), positives_per_frame=3, hard_share=1.0,
                            iou_loss_start=0, warmup_steps=2)
    outs = []
    for name in ("a.pt", "b.pt"):
        train.train(cfg, tmp_path / name, scene_config=sc, progress=False, checkpoint_every=1)
        outs.append(torch.load(tmp_path / name, weights_only=True))
    for k in outs[0]:
        assert torch.equal(outs[0][k], outs[1][k]), k
    fresh = model.TwoStageDetector().state_dict()
    w = "refine.mlp.3.weight"
    # started from the init weights (small steps away from them), not from a fresh random init
    assert (outs[0][w] - init.state_dict()[w]).abs().max() < (outs[0][w] - fresh[w]).abs().max()


def _fake_frame(visible_fraction: float, w_px: float, h_px: float):
    """A truth (UAV in view at the frame centre, a w x h px box) and a flight setup without birds."""
    truth = type("_T", (), {"frame_index": 0, "in_view": True, "visible_fraction": visible_fraction,
                            "box_xywh": (0.5, 0.5, w_px / 960, h_px / 540)})
    return truth, type("_S", (), {"birds": ()})


def test_refine_samples_extra_positives_and_hardness():
    rng = np.random.default_rng(0)
    rgb = np.zeros((540, 960, 3), np.uint8)
    _T, _S = _fake_frame(1.0, 20, 6)

    box = train.gt_box_px(_T, 960, 540)
    patches, labels, targets = train.refine_samples(rng, rgb, _T, _S, box, [], positives=3)
    assert labels[:3] == [1.0, 1.0, 1.0] and 0.0 in labels[3:]
    for t in targets[:3]:
        assert t[2] == pytest.approx(20 / model.BOX_UNIT_PX) and t[3] == pytest.approx(6 / model.BOX_UNIT_PX)
        assert max(abs(t[0]), abs(t[1])) * model.BOX_UNIT_PX <= train.POSITIVE_JITTER_PX + 0.5
    assert all(p.shape == (model.PATCH_PX, model.PATCH_PX, 3) for p in patches)
    # a flat, partly hidden UAV is harder than a large clean one; a mostly hidden one is no UAV to find
    flat = type("F", (_T,), {"visible_fraction": 0.6})
    big = type("B", (_T,), {"box_xywh": (0.5, 0.5, 60 / 960, 50 / 540)})
    hidden = type("H", (_T,), {"visible_fraction": 0.1})
    assert train.hardness(flat, 960, 540) > train.hardness(big, 960, 540) > train.hardness(hidden, 960, 540)


def test_summarise_size_and_visibility_breakdown():
    row = {"gt": True, "difficult": False, "score": 0.9, "has_cand": True, "cand_iou": 0.7, "det": True,
           "det_iou": 0.7, "cats": ["clean"], "short_px": 8.0, "visible": 1.0}
    miss = {**row, "det_iou": 0.2, "cand_iou": 0.2, "short_px": 30.0, "visible": 0.5}
    res = evaluate.summarise([row, miss])
    assert set(res["by_short_side_px"]) == {"6-10", "20-40"}
    assert res["by_short_side_px"]["6-10"]["recall"] == 1.0 and res["by_short_side_px"]["20-40"]["recall"] == 0.0
    assert set(res["by_visible_fraction"]) == {"0.99-1", "0.3-0.6"}
    assert res["by_visible_fraction"]["0.3-0.6"]["median_iou"] == pytest.approx(0.2)


def test_dense_box_head_targets_decode_to_the_box():
    """A two-hot edge distribution (the DFL target) decodes to the true box; the mask covers the box area."""
    tgt = torch.tensor([[0.3, -0.2, 24 / 16, 4 / 16], [-1.0, 0.5, 6 / 16, 7 / 16]])
    pos = model.edge_positions_px()
    assert len(pos) == model.EDGE_BINS and float(pos[1] - pos[0]) == model.EDGE_BIN_PX
    edges = train._edges_px(tgt)
    u = (edges - pos[0]) / model.EDGE_BIN_PX
    lo = u.floor().long()
    w = lo + 1 - u
    p = torch.zeros(2, 4, model.EDGE_BINS)
    p.scatter_(2, lo[..., None], w[..., None])
    p.scatter_add_(2, (lo + 1)[..., None], (1 - w)[..., None])
    assert torch.allclose((p * pos).sum(2), edges, atol=1e-4)
    logits = torch.log(p + 1e-12)
    good, bad = train.edge_dfl_loss(logits, tgt), train.edge_dfl_loss(logits.flip(2), tgt)
    assert good < bad
    mask = train.box_mask_target(tgt)
    assert mask.shape == (2, train.MASK_CELLS, train.MASK_CELLS)
    assert float(mask[0].sum()) * model.EDGE_BIN_PX**2 == pytest.approx(24 * 4, rel=1e-4)


def test_load_compatible_takes_the_score_row_of_the_earlier_refiner():
    net = model.TwoStageDetector()
    state = {k: v.clone() for k, v in net.state_dict().items()}
    state["refine.mlp.3.weight"] = torch.randn(5, 128)
    state["refine.mlp.3.bias"] = torch.randn(5)
    del state["refine.fuse.0.weight"]
    fresh = model.load_compatible(net, state)
    assert fresh == ["refine.fuse.0.weight"]
    assert torch.equal(net.state_dict()["refine.mlp.3.weight"], state["refine.mlp.3.weight"][:1])


def test_stage2_only_run_keeps_stage1_frozen(tmp_path):
    """A --refine run (stage 2 only) is deterministic, leaves stage 1 and the frozen stage-2 layers unchanged."""
    torch.set_num_threads(1)
    from ccisac_camera.scene import SceneConfig

    torch.manual_seed(4)
    init = model.TwoStageDetector()
    torch.save(init.state_dict(), tmp_path / "init.pt")
    sc = SceneConfig(frames_per_flight=30)
    cfg = train.TrainConfig(seed=2, steps=2, frames_per_step=2, seed_first=1, seed_last=1,
                            init=str(tmp_path / "init.pt"), positives_per_frame=2, iou_loss_start=0,
                            stage2_only=True)
    outs = []
    for name in ("a.pt", "b.pt"):
        train.train(cfg, tmp_path / name, scene_config=sc, progress=False, checkpoint_every=1)
        outs.append(torch.load(tmp_path / name, weights_only=True))
    ref = init.state_dict()
    for k in outs[0]:
        assert torch.equal(outs[0][k], outs[1][k]), k
        frozen = k.startswith("coarse.") or any(
            k.startswith(f"refine.features.{i}.") for i in range(train.STAGE2_FROZEN_LAYERS))
        if frozen:
            assert torch.equal(outs[0][k], ref[k]), k
    assert not torch.equal(outs[0]["refine.edge_x.net.4.weight"], ref["refine.edge_x.net.4.weight"])
    with pytest.raises(ValueError, match="stage2_only"):
        train.train(train.TrainConfig(stage2_only=True), tmp_path / "c.pt", scene_config=sc, progress=False)


def test_train_cli_rejects_a_bad_occlusion_rate(tmp_path):
    with pytest.raises(SystemExit, match="--occlusion-rate"):
        train.main(["--out", str(tmp_path / "w.pt"), "--occlusion-rate", "1.5", "--steps", "1"])


def test_train_cli_rejects_a_bad_occluded_share(tmp_path):
    with pytest.raises(SystemExit, match="--occluded-share"):
        train.main(["--out", str(tmp_path / "w.pt"), "--occluded-share", "-0.1", "--steps", "1"])


def test_occluder_frames_are_the_frames_at_the_occluder():
    alpha = np.zeros((540, 960), np.float32)
    alpha[200:260, 400:420] = 1.0  # a pole segment
    setup = type("S", (), {"occluder_alpha": alpha})
    edge = 419.0  # last occluded column
    uv = np.array([[410.0, 230.0], [edge + train.OCCLUDER_NEAR_PX - 2, 230.0],
                   [edge + train.OCCLUDER_NEAR_PX + 4, 230.0], [100.0, 100.0], [410.0, 230.0]])
    on = np.array([0, 1, 2, 3])  # frame 4 is not on the image
    assert train.occluder_frames(setup, uv, on).tolist() == [0, 1]
    assert len(train.occluder_frames(type("N", (), {"occluder_alpha": None}), uv, on)) == 0


def test_frames_with_occluded_share_come_from_the_occluder():
    from ccisac_camera.scene import SceneConfig

    src = train.FrameSource(SceneConfig(frames_per_flight=120, occlusion_rate=1.0, bird_rate=0.0), 3, 3)
    rng = np.random.default_rng(4)
    hidden = [t.visible_fraction < 0.99 for _ in range(3)
              for _, t, _ in src.frames(rng, 8, on_image_share=1.0, occluded_share=1.0) if t.in_view]
    base = [t.visible_fraction < 0.99 for _ in range(3)
            for _, t, _ in src.frames(rng, 8, on_image_share=1.0) if t.in_view]
    assert np.mean(hidden) > np.mean(base) + 0.2


def test_refine_samples_keep_negatives_off_a_difficult_uav():
    """A mostly hidden UAV (no box to find) is neither a positive nor a negative, as in the evaluation."""
    rgb = np.zeros((540, 960, 3), np.uint8)
    _T, _S = _fake_frame(0.1, 20, 10)

    assert train.gt_box_px(_T, 960, 540) is None
    peaks = [(480.0, 270.0), (490.0, 262.0), (100.0, 100.0)]
    for seed in range(5):
        rng = np.random.default_rng(seed)
        patches, labels, _ = train.refine_samples(rng, rgb, _T, _S, None, peaks)
        assert labels and set(labels) == {0.0}
        # the two peaks on the hidden UAV are skipped; the far one is a negative
        assert len(patches) >= 1
    rgb2 = rgb.copy()
    rgb2[265:275, 470:490] = 255  # mark the hidden UAV: no negative patch may hold it at its centre
    patches, _, _ = train.refine_samples(np.random.default_rng(0), rgb2, _T, _S, None, peaks)
    c = model.PATCH_PX // 2
    assert all(p[c, c].max() == 0 for p in patches)


def test_average_weights_cli(tmp_path):
    torch.manual_seed(0)
    a, b = model.TwoStageDetector().state_dict(), model.TwoStageDetector().state_dict()
    torch.save(a, tmp_path / "a.pt")
    torch.save(b, tmp_path / "b.pt")
    assert train.main(["average", str(tmp_path / "a.pt"), str(tmp_path / "b.pt"), "--out", str(tmp_path / "s.pt")]) == 0
    soup = torch.load(tmp_path / "s.pt", weights_only=True)
    w = "refine.mlp.3.weight"
    assert torch.allclose(soup[w], (a[w] + b[w]) / 2) and not torch.equal(a[w], b[w])
    Detector(tmp_path / "s.pt")  # loads as detector weights
    with pytest.raises(SystemExit, match="at least 2"):
        train.main(["average", str(tmp_path / "a.pt"), "--out", str(tmp_path / "t.pt")])
    torch.save({"x": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(SystemExit, match="other.pt: not the same detector layout"):
        train.main(["average", str(tmp_path / "a.pt"), str(tmp_path / "other.pt"), "--out", str(tmp_path / "t.pt")])


def test_eval_cli_rejects_bad_stride_and_track():
    with pytest.raises(SystemExit, match="--stride"):
        evaluate.main(["--stride", "0", "--frames", "1"])
    with pytest.raises(SystemExit, match="--track"):
        evaluate.main(["--track", "0", "--frames", "1"])
