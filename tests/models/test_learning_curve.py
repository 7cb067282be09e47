"""The V2EDA learning curve (training/learning_curve.py): nested pools, the fixed split, the parallax lever,
the report and its verdict, the CLI end to end on a toy table (1 epoch)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ccisac_bs.training import datasets
from ccisac_bs.training import learning_curve as lc
from ccisac_msgs_py import frames


def test_pools_are_nested_and_use_extra_flights_only_beyond_the_split():
    base, extra = np.arange(0, 40), np.arange(100, 140)
    pools = lc.nested_training_flights(base, extra, [5, 20, 40, 60, 80], seed=3)
    sizes = sorted(pools)
    for a, b in zip(sizes, sizes[1:]):
        assert set(pools[a]) < set(pools[b])
    for s in sizes:
        assert len(pools[s]) == s == len(np.unique(pools[s]))
        assert (pools[s] < 100).all() if s <= 40 else set(base) <= set(pools[s])
    assert set(pools[40]) == set(base) and set(pools[80]) == set(base) | set(extra)
    again = lc.nested_training_flights(base, extra, [20], seed=3)
    other = lc.nested_training_flights(base, extra, [20], seed=4)
    assert np.array_equal(again[20], pools[20]) and not np.array_equal(other[20], pools[20])


@pytest.mark.parametrize(("sizes", "extra", "match"), [
    ([0], [], "sizes"), ([41], [], "1..40"), ([5, 5], [], "distinct"), ([5], [3], "outside the split")])
def test_bad_pools_are_refused(sizes, extra, match):
    with pytest.raises(ValueError, match=match):
        lc.nested_training_flights(np.arange(40), np.asarray(extra, int), sizes)


def test_the_split_is_that_of_ccisac_train_on_the_first_table():
    base = np.arange(288)
    s = lc.split_flights(base, datasets.SPLIT_FRACTIONS, 0)
    masks = datasets.split_by_flight(base, datasets.SPLIT_FRACTIONS, 0, base)
    assert (len(s["train"]), len(s["val"]), len(s["test"])) == (201, 29, 58)
    for k, m in zip(("train", "val", "test"), masks):
        assert np.array_equal(s[k], base[m])
    with pytest.raises(ValueError, match="at least 3"):
        lc.split_flights([1, 2], datasets.SPLIT_FRACTIONS, 0)


def test_parallax_lever_matches_a_finite_slide_along_the_camera_ray():
    theta, phi, d = np.radians([130.0, 120.0]), np.radians([45.0, 20.0]), np.array([85.0, 150.0])
    lever = lc.parallax_lever(theta, phi, d)
    p = frames.bs_polar_to_enu(theta, phi, d)
    c = np.asarray(frames.CAMERA_POSITION_ENU_M)
    th, ph, _ = frames.enu_to_bs_polar(c + 1.01 * (p - c))
    assert np.allclose(lever[:, 1] * 0.01, np.degrees(ph - phi), rtol=0.02)
    assert np.allclose(lever[:, 0] * 0.01, np.degrees(th - theta), rtol=0.02, atol=1e-3)
    at_bs = lc.parallax_lever(theta, phi, d, camera_enu_m=(0.0, 0.0, 0.0))  # no baseline, no parallax
    assert np.allclose(at_bs, 0.0, atol=1e-6)


def test_error_by_height_bins_and_implied_range_error():
    h = np.array([25.0, 30.0, 55.0, 85.0, 95.0])  # 95 m falls in the open top bin
    phi = np.radians(np.full(5, 40.0))
    truth = np.stack([np.radians(np.full(5, 130.0)), phi, h / np.sin(phi)], -1)
    lever = lc.parallax_lever(truth[:, 0], truth[:, 1], truth[:, 2])
    err = 0.05 * lever  # every error a 5 % slide along the camera ray
    box = np.tile([0.5, 0.5, 0.02, 0.03], (5, 1))
    rows = lc.error_by_height(err, truth, box)
    assert [r["n"] for r in rows] == [2, 0, 1, 0, 2]
    for r in rows:
        if r["n"]:
            assert r["implied_range_error"] == pytest.approx(0.05)
            assert r["box_width"] == pytest.approx(0.02)
    with pytest.raises(ValueError, match="error_by_height"):
        lc.error_by_height(err[:, :1], truth, box)


def _result(n, flights, test, rec=None):
    rmse = {"azimuth_rmse_deg": test[0], "elevation_rmse_deg": test[1], "n": 10}
    return {"n_flights": n, "flights": flights, "n_samples": 10 * n, "recipe": rec or {"epochs": 3},
            "train_cpu_seconds": 1.0, "best_epoch": 2, "best_val_loss": 1e-3, "train": rmse, "val": rmse,
            "test": rmse, "test_by_height": []}


def test_summary_verdict_and_its_checks():
    a, b = _result(2, [1, 2], (1.5, 3.5)), _result(4, [1, 2, 3, 4], (1.2, 3.4))
    s = lc.summarise([a, b], spread=(0.1, 0.2))
    assert s["data_limited"] and s["last_step"]["fall_az_deg"] == pytest.approx(0.3)
    assert [r["n_flights"] for r in s["table"]] == [2, 4]
    flat = lc.summarise([a, _result(4, [1, 2, 3, 4], (1.45, 3.4))], spread=(0.1, 0.2))
    assert not flat["data_limited"]
    assert "data_limited" not in lc.summarise([a])
    assert "| 4 | 40 | 1.200 / 3.400 |" in lc.format_table(s)
    with pytest.raises(ValueError, match="not inside"):
        lc.summarise([a, _result(4, [1, 3, 4, 5], (1.2, 3.4))])
    with pytest.raises(ValueError, match="different recipes"):
        lc.summarise([a, _result(4, [1, 2, 3, 4], (1.2, 3.4), rec={"epochs": 4})])
    with pytest.raises(ValueError, match="none"):
        lc.summarise([])


def test_cli_trains_nested_sizes_keeps_done_ones_and_reports(tmp_path, make_table, capsys):
    base = make_table(n_flights=10, n_frames=6, seed=4)
    new = make_table(n_flights=3, n_frames=6, seed=5)
    new.flight_id[:] += 10
    datasets.save_table(base, tmp_path / "a.npz")
    datasets.save_table(new, tmp_path / "b.npz")
    out = tmp_path / "lc"
    args = ["--data", str(tmp_path / "a.npz"), "--extra-data", str(tmp_path / "b.npz"), "--epochs", "1", "--out",
            str(out), "--quiet"]
    assert lc.main([*args, "--sizes", "3", "10"]) == 0  # 7 training flights of the split + 3 new
    first = json.loads((out / "size_10.json").read_text())
    assert set(first["flights"]) >= set(range(10, 13))
    assert lc.main([*args, "--sizes", "3"]) == 0
    assert "exists with this recipe and pool, kept" in capsys.readouterr().out
    summary = json.loads((out / "learning_curve.json").read_text())
    assert [r["n_flights"] for r in summary["table"]] == [3, 10] and "data_limited" in summary
    from ccisac_bringup.figures import learning_curve as figure

    assert figure.main([str(out / "learning_curve.json"), "--out", str(tmp_path / "f.png")]) == 0
    assert (tmp_path / "f.png").stat().st_size > 0
    with pytest.raises(SystemExit):
        figure.main([str(out / "size_3.json"), "--out", str(tmp_path / "g.png")])  # not a summary
    split = lc.split_flights(np.arange(10), summary["recipe"]["split_fractions"], summary["recipe"]["split_seed"])
    assert set(first["flights"]).isdisjoint(set(split["val"]) | set(split["test"]))
    with pytest.raises(SystemExit):
        lc.main([*args, "--sizes", "11"])
    with pytest.raises(SystemExit):  # the new flights must not be flights of the split
        lc.main(["--data", str(tmp_path / "a.npz"), "--extra-data", str(tmp_path / "a.npz"), "--sizes", "3",
                 "--out", str(out)])
