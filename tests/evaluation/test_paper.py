"""``ccisac-paper``: the study tool of Sec. VI.

Unit tests on constructed inputs with known answers (held-out flights, cases, offsets and the
offset echo, window selection, the generated verdicts), then ``ccisac-paper --quick`` end to end
(a module fixture, one to two minutes on 2 cores, the closed loop included) and the determinism of a
rerun from the camera cache. The closed loop's own tests: test_closed_loop_metrics.py.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from dataclasses import fields

import numpy as np
import pytest

from ccisac_bringup.study import paper
from ccisac_bs.models.robust import Window
from ccisac_bs.training import datasets
from ccisac_msgs_py import frames
from ccisac_msgs_py.types import CROP_SIZE_PX

T_HALF_FRAME = 0.5 / 30.0
LEVEL_KEYS = [f"s{s}" for s in range(2, 7)]


# --- flights, cases, offsets ----------------------------------------------------------------------------

def test_held_out_flights_are_the_test_part_of_the_training_split():
    fr, seed = (0.7, 0.1, 0.2), 0
    held = paper.held_out_flights(144, fr, seed)
    ids = np.arange(144)
    train, val, test = datasets.split_by_flight(ids, fr, seed, ids)
    assert np.array_equal(held, np.sort(ids[test]))
    assert len(held) == round(0.2 * 144)
    assert not set(held) & (set(ids[train]) | set(ids[val]))


def test_parse_case_knows_every_case_and_names_a_bad_one():
    c = {n: paper.parse_case(n) for n in paper.ALL_CASES}
    assert c["snr-2"].snr_db == -2.0 and c["snr0"].snr_db == 0.0 and c["snr0"].echo_loss == 0.0
    assert c["few_lost"].echo_loss == 0.2 and c["many_lost"].echo_loss == 0.9
    assert [c[f"offset_{m}"].offset_mode for m in ("delay", "random", "advance")] == ["delay", "random", "advance"]
    assert c["few_lost"].echo_key == c["snr0"].echo_key  # losses reuse the base echo
    with pytest.raises(ValueError, match="offset_none"):
        paper.parse_case("offset_none")
    with pytest.raises(ValueError, match="snrx"):
        paper.parse_case("snrx")


@pytest.mark.parametrize("mode,lo,hi", [("delay", -T_HALF_FRAME, 0.0), ("advance", 0.0, T_HALF_FRAME),
                                        ("random", -T_HALF_FRAME, T_HALF_FRAME), ("none", 0.0, 0.0)])
def test_row_offsets_lie_in_the_mode_interval_and_are_seeded(mode, lo, hi):
    a = paper.row_offsets_s(mode, 500, T_HALF_FRAME, seed=0, flight=7)
    assert a.shape == (500,) and np.all(a >= lo) and np.all(a <= hi)
    assert np.array_equal(a, paper.row_offsets_s(mode, 500, T_HALF_FRAME, seed=0, flight=7))
    if mode != "none":
        assert not np.array_equal(a, paper.row_offsets_s(mode, 500, T_HALF_FRAME, seed=0, flight=8))
        assert np.ptp(a) > 0.8 * (hi - lo)  # covers the interval
    if mode == "random":
        assert (a < 0).any() and (a > 0).any()


def _truth_table(flight: int, n: int, stride: int = 3):
    """A FrameTable of the scene's truth (no rendering): stamps and angles of ``n`` samples of ``flight``."""
    from ccisac_camera.scene import Scene, SceneConfig

    scene = Scene(SceneConfig.from_yaml(seed=0))
    tr = [scene.truth(flight * scene.frames_per_flight + j * stride) for j in range(n)]
    z = lambda *s, dt=float: np.zeros((n, *s), dt)  # noqa: E731
    table = datasets.FrameTable(
        stamp_ns=np.array([u.stamp_ns for u in tr], np.int64), flight_id=np.full(n, flight, np.int64),
        frame_index=np.arange(n, dtype=np.int64), truth=np.array([(u.theta_rad, u.phi_rad, u.range_m) for u in tr]),
        det_valid=z(dt=bool), box=z(4), score=z(), crop=z(CROP_SIZE_PX, CROP_SIZE_PX, 3, dt=np.uint8),
        crop_valid=z(dt=bool), vsi=z(2), vsi_valid=z(dt=bool), esi=z(4), esi_valid=z(dt=bool))
    return table, tr


def test_offset_echo_comes_from_the_truth_propagated_by_the_offset():
    from ccisac_bringup.study.simulate import resimulate_echo

    table, tr = _truth_table(flight=3, n=40)  # a flight that moves ~0.12 deg per frame at the BS
    plain = resimulate_echo(table, 0.0, 3, 0)
    zero = resimulate_echo(table, 0.0, 3, 0, offset_s=np.zeros(len(table)))
    assert np.array_equal(plain.esi, zero.esi) and np.array_equal(plain.esi_valid, zero.esi_valid)
    dt = np.full(len(table), 0.3)  # nine frames: a shift of ~1 deg, far above MUSIC's per-dwell error
    shifted = resimulate_echo(table, 0.0, 3, 0, offset_s=dt)
    moved = np.array([frames.enu_to_bs_polar(np.asarray(u.position_enu_m) + d * np.asarray(u.velocity_enu_mps))[:2]
                      for u, d in zip(tr, dt)])
    ok = shifted.esi_valid & plain.esi_valid
    assert ok.sum() >= 30
    shift = moved[ok] - table.truth[ok, :2]
    size = np.linalg.norm(shift, axis=1)
    assert np.all(size > np.radians(0.5))
    # how far the ESI moved along the truth's shift, averaged over the rows: the shift itself
    along = np.sum((shifted.esi[ok, :2] - plain.esi[ok, :2]) * shift, axis=1) / size
    assert np.mean(along) == pytest.approx(np.mean(size), rel=0.2)
    with pytest.raises(ValueError, match="offset_s"):
        resimulate_echo(table, 0.0, 3, 0, offset_s=np.zeros(3))


def _win(n_rows: int) -> dict:
    rng = np.random.default_rng(0)
    rows = np.arange(n_rows)[:, None] + np.arange(7)[None]
    w = Window(vsi_hist=rng.normal(size=(n_rows, 6, 2)), vsi_valid=np.ones((n_rows, 6), bool),
               esi_hist=rng.normal(size=(n_rows, 6, 4)), esi_valid=np.ones((n_rows, 6), bool),
               vsi_now=rng.normal(size=(n_rows, 2)), now_valid=np.ones(n_rows, bool), now_score=np.ones(n_rows))
    return {"window": w, "target": rng.normal(size=(n_rows, 2)), "truth": rng.normal(size=(n_rows, 2)),
            "flight_id": np.zeros(n_rows, np.int64), "rows": rows}


def test_select_windows_picks_the_rows_in_order_and_names_a_missing_one():
    win = _win(10)
    sub = paper.select_windows(win, np.array([12, 7, 9]))  # current rows = index + 6
    assert np.array_equal(sub["rows"][:, -1], [12, 7, 9])
    for f in fields(Window):
        assert np.array_equal(getattr(sub["window"], f.name), getattr(win["window"], f.name)[[6, 1, 3]])
    assert np.array_equal(sub["target"], win["target"][[6, 1, 3]])
    with pytest.raises(ValueError, match="99"):
        paper.select_windows(win, np.array([7, 99]))


# --- generated text ---------------------------------------------------------------------------------------

def test_ordering_and_reduction_known_answers():
    assert paper.ordering_holds({"a": 1, "b": 2, "c": 3}, "abc") is True
    assert paper.ordering_holds({"a": 1, "b": 2, "c": 2}, "abc") is False
    assert paper.ordering_holds({"a": 1, "b": None, "c": 2}, "abc") is None
    assert paper.reduction_pct(0.9, 1.0) == pytest.approx(-10.0)
    assert paper.reduction_pct(1.0, 0.0) is None and paper.reduction_pct(None, 1.0) is None


def _metrics(mm, eo, kf):
    """A metrics dict with tracking overheads (per level) and RMSEs of the three ordered methods."""
    lv = {k: None for k in LEVEL_KEYS}
    return {"tracking_overhead": {"mmfe": {k: mm for k in lv}, "echo-only": {k: eo for k in lv},
                                  "kf": {k: kf for k in lv}},
            "rmse_deg": {"mmfe": {"az": mm, "el": mm}, "echo-only": {"az": eo, "el": eo}, "kf": {"az": kf, "el": kf}}}


def test_generated_text_follows_the_numbers():
    good, bad = _metrics(1.0, 1.1, 1.2), _metrics(1.2, 1.1, 1.0)
    t = paper.overhead_text({"snr0": good})
    assert "by 9.09 .. 9.09 %" in t and "by 16.67 .. 16.67 %" in t and "holds in 5 of 5" in t
    t = paper.overhead_text({"snr0": good, "snr-1": bad})
    assert "holds in 5 of 10" in t and "-9.09 .. 9.09 %" in t
    assert "azimuth: MMFE < Echo-only < KF holds" in paper.rmse_case_text("snr0", good, None)
    assert "azimuth: MMFE < Echo-only < KF does not hold" in paper.rmse_case_text("snr0", bad, None)
    txt = paper.rmse_case_text("snr-1", bad, good)
    assert "mmfe +0.2000 / +0.2000" in txt and "kf -0.2000 / -0.2000" in txt


# --- end to end -------------------------------------------------------------------------------------------

REQUIRED_KEYS = ("rmse_deg", "steering_overhead", "v2eda_paper_eq", "v2eda_authors_eq", "tracking_overhead",
                 "hit_rates", "frames", "source", "case", "windows", "esi_valid_fraction", "esi_rmse_deg")


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", "ccisac_bringup.study.paper", "--quick", "--out", str(out), "--quiet"],
                          capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc


@pytest.mark.slow
def test_quick_run_writes_every_case_and_the_report(quick_run):
    out, proc = quick_run
    assert "ccisac-paper:" in proc.stdout
    res = json.loads((out / "paper.json").read_text())
    assert list(res) == list(paper.ALL_CASES)
    for case, m in res.items():
        for k in REQUIRED_KEYS:
            assert k in m, (case, k)
        assert list(m["steering_overhead"]) == LEVEL_KEYS
        for name in ("vision-only", "echo-only", "kf", "mmfe", "mmfe-nofuse"):
            assert set(m["tracking_overhead"][name]) == set(LEVEL_KEYS)
            assert 0 < m["rmse_deg"][name]["n"] <= m["windows"]
        assert set(m["hit_rates"]["s4"]) == {"I1", "I2", "I3", "I4", "miss"}
        assert m["case"]["name"] == case
    # same windows in every case; the echo-loss cases lose history echoes, snr0 none
    assert len({m["windows"] for m in res.values()}) == 1
    assert res["snr0"]["imputed_echo_fraction"] == 0.0
    assert res["many_lost"]["imputed_echo_fraction"] > res["few_lost"]["imputed_echo_fraction"] > 0.0
    assert math.isclose(res["offset_delay"]["case"]["offset_max_s"], T_HALF_FRAME, rel_tol=1e-6)
    # the closed loop of every case, level and method (the first quick flight: 80 slots), beside the protocol
    for case, m in res.items():
        cl = m["closed_loop"]
        assert list(cl) == LEVEL_KEYS, case
        for key, by_method in cl.items():
            assert tuple(by_method) == paper.CLOSED_LOOP_METHODS, (case, key)
            for name, c in by_method.items():
                assert c["counts"]["slots"] == 80 and c["frame_period_s"] == pytest.approx(0.1), (case, key, name)
                assert 0.0 <= c["track_fraction"] <= 1.0 and c["t_comm_ms"] is not None
                assert (c["rmse_deg"]["n"] == 0) == (name == paper.HIERARCHICAL_ONLY)
    report = (out / "report.md").read_text()
    assert "## H. Closed loop beside the paper's protocol" in report and "| 4 | hierarchical-only | 80 |" in report
    for case in paper.ALL_CASES:
        assert f"`{case}`" in report
    for section in ("Table 2", "Fig. 10", "Table 3", "Table 1", "Fig. 4", "What matches"):
        assert section in report
    run = json.loads((out / "run.json").read_text())
    assert len(run["flights"]) == 3 and set(run["flights"]) <= set(run["held_out_flights"])
    assert run["closed_loop"]["flights"] == run["flights"][: paper.load_config()["quick_closed_loop_flights"]]
    assert run["closed_loop"]["runs"] == len(paper.ALL_CASES) * 5 * len(paper.CLOSED_LOOP_METHODS)
    assert run["camera_cache"]["hits"] == 0
    for f in ("complexity.json", "coherence_d100.png", "coherence_d200.png", "fig9_rmse_by_case.png",
              "figures/snr0/fig10_hit_rates.png", "figures/many_lost/fig8_tracking_errors.png"):
        assert (out / f).is_file(), f
    assert len(list((out / "cache").glob("camera_*.npz"))) == 3


@pytest.mark.slow
def test_a_rerun_from_the_camera_cache_gives_the_same_numbers(quick_run):
    out, _ = quick_run
    first = json.loads((out / "paper.json").read_text())
    res = paper.run_study(out, quick=True, cases=["snr0", "offset_delay"], workers=1, complexity_runs=30,
                          progress=False)
    assert res["run"]["camera_cache"]["hits"] == 3
    for case in ("snr0", "offset_delay"):  # the closed loop included: in this process, not the two workers
        assert json.dumps(res["paper"][case], sort_keys=True) == json.dumps(first[case], sort_keys=True)
    # without the closed loop, the paper's protocol alone: the same numbers, no closed_loop key
    bare = paper.run_study(out, quick=True, cases=["snr0"], workers=1, complexity_runs=30, progress=False,
                           closed_loop=False)["paper"]["snr0"]
    assert "closed_loop" not in bare
    assert bare == {k: v for k, v in first["snr0"].items() if k != "closed_loop"}


def test_why_text_says_which_tracker_is_more_robust_to_echo_loss():
    def case(mm, eo, imputed):
        m = _metrics(mm, eo, 1.0)
        m["imputed_echo_fraction"] = imputed
        m["esi_rmse_deg"] = {"az": 0.1, "el": 0.1}
        m["rmse_deg"]["vsi-recorded"] = {"az": 1.0, "el": 1.0}
        return m

    robust = {"snr0": case(0.5, 0.6, 0.0), "many_lost": case(0.5, 0.7, 0.15)}
    fragile = {"snr0": case(0.5, 0.6, 0.0), "many_lost": case(0.9, 0.62, 0.15)}
    assert "MMFE is the more robust, as in the paper" in paper.why_text(robust)
    assert "MMFE is the less robust, unlike the paper" in paper.why_text(fragile)
    assert "+0.4000 deg for MMFE" in paper.why_text(fragile)
    assert "10.0x more accurate" in paper.why_text(robust)
