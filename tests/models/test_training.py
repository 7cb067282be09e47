"""Training data and ccisac-train: windows, splits, MCAP pairing, determinism for a seed, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ccisac_bs.models.weights import load_weights
from ccisac_bs.training import datasets, train


def test_windows_stay_inside_one_flight_on_consecutive_frames(toy_table):
    rows = datasets.window_rows(toy_table, 6)
    assert rows.shape == (4 * (20 - 6), 7)
    assert np.all(toy_table.flight_id[rows] == toy_table.flight_id[rows[:, :1]])
    assert np.all(np.diff(toy_table.frame_index[rows], axis=1) == 1)
    w = datasets.mmfe_windows(toy_table)
    assert w["window"].vsi_hist.shape == (len(rows), 6, 2) and w["target"].shape == (len(rows), 2)


def test_incomplete_windows_are_left_out_for_training(toy_table):
    toy_table.esi_valid[5] = False
    full = datasets.mmfe_windows(toy_table, complete=False)
    clean = datasets.mmfe_windows(toy_table, complete=True)
    assert len(clean["target"]) == len(full["target"]) - 6  # the 6 windows whose history holds row 5


def test_split_by_flight_is_disjoint_and_complete():
    fid = np.repeat(np.arange(10), 5)
    tr, va, te = datasets.split_by_flight(fid, seed=3)
    assert not (tr & va).any() and not (tr & te).any() and not (va & te).any() and (tr | va | te).all()
    for m in (tr, va, te):
        assert m.any()
        assert set(np.unique(fid[m])).isdisjoint(set(np.unique(fid[~m])))
    tr2, va2, te2 = datasets.split_by_frame(50, seed=3)
    assert (tr2 | va2 | te2).all() and va2.sum() == 5 and te2.sum() == 10


def test_split_over_all_flights_gives_every_model_the_same_test_flights():
    everything = np.arange(20)
    subset = np.repeat(np.arange(0, 20, 2), 3)  # a model that has samples on even flights only
    full = datasets.split_by_flight(np.repeat(everything, 3), seed=1, flights=everything)
    part = datasets.split_by_flight(subset, seed=1, flights=everything)
    test_full = set(np.repeat(everything, 3)[full[2]])
    assert set(subset[part[2]]) <= test_full
    assert set(subset[part[0]]).isdisjoint(test_full)


def test_table_round_trip(tmp_path, toy_table):
    datasets.save_table(toy_table, tmp_path / "t.npz")
    back = datasets.load_table(tmp_path / "t.npz")
    assert np.array_equal(back.crop, toy_table.crop) and np.array_equal(back.esi, toy_table.esi)


@pytest.mark.parametrize("name", ["v2eda", "mmfe"])
def test_training_is_deterministic_for_a_seed(name, make_table):
    table = make_table(n_flights=3, n_frames=16, seed=1)
    data = train.prepare(name, table)
    masks = datasets.split_by_flight(data["flight_id"], seed=0)
    runs = []
    for _ in range(2):
        model, metrics = train.train_model(name, data, masks, epochs=2, lr=1e-3, batch_size=8, seed=7,
                                           progress=False)
        runs.append((model.state_dict(), metrics))
    (s1, m1), (s2, m2) = runs
    assert all(torch.equal(s1[k], s2[k]) for k in s1)
    assert m1["val_loss"] == m2["val_loss"] and m1["test"] == m2["test"]
    _, m3 = train.train_model(name, data, masks, epochs=2, lr=1e-3, batch_size=8, seed=8, progress=False)
    assert m3["val_loss"] != m1["val_loss"]


def test_training_reduces_the_loss(make_table):
    table = make_table(n_flights=4, n_frames=20, seed=2)
    data = train.prepare("mmfe", table)
    masks = datasets.split_by_flight(data["flight_id"], seed=0)
    _, metrics = train.train_model("mmfe", data, masks, epochs=15, lr=1e-3, batch_size=16, seed=0, progress=False)
    assert metrics["best_val_loss"] < metrics["val_loss"][0]


@pytest.mark.parametrize(("name", "modality_aware"), [("mmfe", True), ("echo-only", False)])
def test_echo_loss_augmentation_imputes_one_echo_per_window_as_the_predictor(name, modality_aware, make_table):
    table = make_table(n_flights=3, n_frames=16, seed=3)
    w = datasets.mmfe_windows(table)["window"]
    lost = train.with_one_echo_imputed(w, modality_aware=modality_aware, seed=5)
    changed = np.any(lost.esi_hist != w.esi_hist, axis=-1)  # (B, P)
    assert np.all(changed.sum(axis=1) <= 1) and changed.sum() >= 0.8 * w.batch  # (a step may equal its copy)
    b, p = np.nonzero(changed)
    if modality_aware:  # MMFE: the azimuth of the lost echo is the VSI's
        assert np.allclose(lost.esi_hist[b, p, 0], w.vsi_hist[b, p, 0])
    prev = np.maximum(p - 1, 0)
    col = slice(1, 4) if modality_aware else slice(0, 4)
    ok = p > 0  # the rest from the last valid echo (the first step takes the next valid one)
    assert np.allclose(lost.esi_hist[b[ok], p[ok], col], w.esi_hist[b[ok], prev[ok], col])
    data = train.prepare(name, table, seed=5)
    masks = datasets.split_by_flight(data["flight_id"], seed=0)
    idx = np.flatnonzero(masks[0])[:16]
    gen = torch.Generator().manual_seed(0)
    clean = train._batch(name, data["inputs"], idx, True, False, gen, data["inputs_lost"], 0.0)
    mixed = train._batch(name, data["inputs"], idx, True, False, gen, data["inputs_lost"], 1.0)
    evaluation = train._batch(name, data["inputs"], idx, False, False, gen, data["inputs_lost"], 1.0)
    assert not all(torch.equal(a, c) for a, c in zip(clean, mixed))
    assert all(torch.equal(a, c) for a, c in zip(clean, evaluation))  # never at validation / test
    with pytest.raises(ValueError, match="echo_loss_augment"):
        train.train_model(name, data, masks, epochs=1, lr=1e-3, batch_size=8, seed=0, echo_loss_augment=1.5,
                          progress=False)


def test_augmentation_keeps_pixels_in_range():
    crop = torch.rand(16, 3, 64, 64)
    out = train.augment_crops(crop.clone(), torch.Generator().manual_seed(0))
    assert out.shape == crop.shape and out.min() >= 0 and out.max() <= 1 and not torch.equal(out, crop)


def test_cli_writes_weights_and_metrics(tmp_path, make_table):
    datasets.save_table(make_table(n_flights=3, n_frames=12), tmp_path / "t.npz")
    assert train.main(["echo-only", "--data", str(tmp_path / "t.npz"), "--epochs", "2", "--out",
                       str(tmp_path / "w"), "--quiet"]) == 0
    metrics = json.loads((tmp_path / "w" / "echo-only.metrics.json").read_text())
    assert metrics["split"] == "flight" and len(metrics["val_loss"]) == 2
    model, meta = load_weights("echo-only", tmp_path / "w")
    assert meta["training"]["epochs"] == 2


def test_table_from_mcap(tmp_path, toy_table):
    pytest.importorskip("rclpy")
    from ccisac_msgs_py import convert, topics
    from ccisac_msgs_py.mcap_io import McapWriter
    from ccisac_msgs_py.types import ESI, VSI, Crop, Detection, UAVTruth

    path = tmp_path / "log.mcap"
    rows = range(8)
    with McapWriter(path) as w:
        for i in rows:
            s = int(toy_table.stamp_ns[i])
            theta, phi, d = toy_table.truth[i]
            from ccisac_msgs_py.frames import bs_polar_to_enu

            truth = UAVTruth(stamp_ns=s, position_enu_m=tuple(bs_polar_to_enu(theta, phi, d)),
                             velocity_enu_mps=(1.0, 0.0, 0.0), in_view=True, box_xywh=tuple(toy_table.box[i]),
                             visible_fraction=1.0, flight_id=int(toy_table.flight_id[i]), frame_index=i)
            odom, cam = convert.truth_to_msgs(truth)
            w.write(topics.TRUTH, odom, s)
            w.write(topics.TRUTH_CAMERA, cam, s)
            if i != 3:  # frame 3: no detection, no crop, no VSI
                w.write(topics.DETECTION, convert.detection_to_msg(Detection(s, True, *toy_table.box[i], 0.9)), s)
                w.write(topics.CROP, convert.crop_to_msg(Crop(s, toy_table.crop[i])), s)
                w.write(topics.VSI, convert.vsi_to_msg(VSI(s, True, *toy_table.vsi[i], 0.9)), s)
            w.write(topics.ESI, convert.esi_to_msg(ESI(s, True, *toy_table.esi[i], 10.0)), s)
    t = datasets.table_from_mcap(path)
    assert len(t) == 8 and not t.det_valid[3] and not t.vsi_valid[3] and t.det_valid[[0, 1, 2, 4]].all()
    np.testing.assert_allclose(t.truth, toy_table.truth[:8], atol=1e-6)
    np.testing.assert_allclose(t.esi, toy_table.esi[:8], atol=1e-9)
    assert np.array_equal(t.crop[0], toy_table.crop[0])


def test_cross_fit_folds_cover_the_training_flights_only():
    fid = np.repeat(np.arange(20), 3)
    tr, va, te = datasets.split_by_flight(fid, seed=0)
    folds = datasets.training_flight_folds(fid, 2, seed=0)
    assert set(folds) == set(np.unique(fid[tr]).tolist())  # no validation or test flight in a fold
    assert sorted(np.bincount(list(folds.values()))) == [7, 7]
    assert folds == datasets.training_flight_folds(fid, 2, seed=0)
    with pytest.raises(ValueError, match="folds"):
        datasets.training_flight_folds(fid, 1)


def test_cross_fitted_vsi_comes_from_the_model_that_did_not_see_the_flight(make_table):
    from ccisac_bringup.study.simulate import add_vsi, add_vsi_cross_fitted
    from ccisac_bs.models import build_model

    table = make_table(n_flights=9, n_frames=6, seed=4)
    torch.manual_seed(1)
    full, f0, f1 = (build_model("v2eda-nocrop") for _ in range(3))
    for i, m in enumerate((full, f0, f1)):  # three different constant-ish predictors
        torch.nn.init.constant_(m.head[2].bias, -1.0 + i)
    out = add_vsi_cross_fitted(table.select(np.ones(len(table), bool)), full, [f0, f1],
                               fractions=datasets.SPLIT_FRACTIONS, seed=0)
    folds = datasets.training_flight_folds(table.flight_id, 2, seed=0, flights=np.unique(table.flight_id))
    ref = {k: add_vsi(table.select(np.ones(len(table), bool)), m).vsi for k, m in (("full", full), (0, f0), (1, f1))}
    for row, f in enumerate(table.flight_id):
        assert np.allclose(out.vsi[row], ref[folds.get(int(f), "full")][row])
    assert out.vsi_valid.all() and len(set(folds.values())) == 2


def test_cli_cross_fit_fold_trains_without_its_fold(tmp_path, make_table):
    table = make_table(n_flights=9, n_frames=8, seed=5)
    datasets.save_table(table, tmp_path / "t.npz")
    assert train.main(["v2eda-nocrop", "--data", str(tmp_path / "t.npz"), "--epochs", "1", "--out",
                       str(tmp_path / "f0"), "--cross-fit-fold", "0/2", "--quiet"]) == 0
    metrics = json.loads((tmp_path / "f0" / "v2eda-nocrop.metrics.json").read_text())
    folds = datasets.training_flight_folds(table.flight_id, 2, seed=0, flights=np.unique(table.flight_id))
    n_fold1 = int(np.isin(table.flight_id, [f for f, i in folds.items() if i == 1]).sum())
    assert metrics["cross_fit_fold"] == [0, 2] and metrics["train"]["n"] == n_fold1
    with pytest.raises(SystemExit):
        train.main(["v2eda-nocrop", "--data", str(tmp_path / "t.npz"), "--cross-fit-fold", "2/2", "--quiet"])
