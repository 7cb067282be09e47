"""``ccisac-eval`` on a constructed recording (written with McapWriter and the contract converters).

The recording is one flight of 40 frames inside the camera's FoV window with a *perfect* VSI and
ESI (equal to the truth), a detection equal to the truth box and beam decisions with known
latency: steering then costs one beam with an I1 hit at every level. Its closed loop (beam, MSI,
resources: :func:`slot_of`) has one loss with a known reacquisition.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ccisac_bringup.study import recording as evaluate
from ccisac_bs.codebook import Beam
from ccisac_bs.resources import slot_resources
from ccisac_msgs_py import convert, frames, topics
from ccisac_msgs_py.mcap_io import McapWriter
from ccisac_msgs_py.types import ESI, MSI, VSI, BeamDecision, Crop, Detection, Method, Phase, ScanStage, UAVTruth

N_FRAMES = 40
T0_NS = 1_700_000_000 * 1_000_000_000  # wall-clock stamps: "synthetic"
DT_NS = 100_000_000
LATENCY_NS = 20_000_000
FIGURES = ("fig7_v2eda.png", "fig8_tracking_errors.png", "fig10_hit_rates.png", "fig11_comm_time.png",
           "latency.png")
LEVEL_KEYS = [f"s{s}" for s in range(2, 7)]


#: The recorded closed loop: a search that finds the UAV in the first frame, then MMFE tracking (MSI 0.2 deg off in
#: azimuth) with one loss at LOSS_FRAME (26 beams), re-found by the Echo-only re-scan of the next (LOST) slot.
LOSS_FRAME = 20
MSI_AZ_ERR_DEG = 0.2


def slot_of(i: int, stamp: int, th: float, ph: float):
    """(phase, hit, beams, stage, MSI) of frame ``i``'s slot."""
    if i == 0:
        return Phase.SEARCH, True, 1, ScanStage.I1, MSI(stamp, True, Method.VISION_ONLY, th, ph)
    if i == LOSS_FRAME + 1:
        return Phase.LOST, True, 2, ScanStage.I2, MSI(stamp, True, Method.ECHO_ONLY, th, ph, fallback=True)
    msi = MSI(stamp, True, Method.MMFE, th + math.radians(MSI_AZ_ERR_DEG), ph)
    if i == LOSS_FRAME:
        return Phase.TRACK, False, 26, ScanStage.NONE, msi
    return Phase.TRACK, True, 1, ScanStage.I1, msi


def diagnostics_of_bs_node(stamp_ns: int, scan_mode: str):
    """bs_node's ``/diagnostics`` status with its ``config.scan_mode`` (``Diagnostics.info``) and a counter."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    arr = DiagnosticArray(status=[DiagnosticStatus(name="/bs_node", message="ok", values=[
        KeyValue(key=topics.CONFIG_SCAN_MODE_KEY, value=scan_mode), KeyValue(key="slots", value="10")])])
    arr.header.stamp.sec, arr.header.stamp.nanosec = divmod(stamp_ns, 10**9)
    return arr


def write_recording(path, n=N_FRAMES, chunk_size=16 * 1024, t0_ns=T0_NS, scan_mode: str | None = None):
    """The recording of the module docstring; ``scan_mode``: bs_node's diagnostics say it, once a second (none
    recorded when None)."""
    rng = np.random.default_rng(3)
    theta = math.radians(125.0) + np.cumsum(rng.normal(0, 0.003, n))
    phi = math.radians(40.0) + np.cumsum(rng.normal(0, 0.003, n))
    with McapWriter(path, chunk_size=chunk_size) as w:
        for i in range(n):
            stamp = t0_ns + i * DT_NS
            pos = tuple(float(c) for c in frames.bs_polar_to_enu(theta[i], phi[i], 150.0))
            box = (0.5, 0.5, 0.05, 0.08)
            truth = UAVTruth(stamp_ns=stamp, position_enu_m=pos, velocity_enu_mps=(1.0, 0.0, 0.0), in_view=True,
                             box_xywh=box, visible_fraction=1.0, flight_id=0, frame_index=i)
            odom, cam = convert.truth_to_msgs(truth)
            w.write(topics.TRUTH, odom, stamp)
            w.write(topics.TRUTH_CAMERA, cam, stamp)
            w.write(topics.DETECTION, convert.detection_to_msg(Detection(stamp, True, *box, score=0.9)), stamp)
            crop = Crop(stamp_ns=stamp, image=rng.integers(0, 255, (64, 64, 3), dtype=np.uint8))
            w.write(topics.CROP, convert.crop_to_msg(crop), stamp)
            th, ph = truth.theta_rad, truth.phi_rad
            w.write(topics.VSI, convert.vsi_to_msg(VSI(stamp, True, th, ph, 0.9)), stamp)
            w.write(topics.ESI, convert.esi_to_msg(ESI(stamp, True, th, ph, 0.0, truth.range_m, 20.0)), stamp)
            b = Beam.from_angles(th, ph, 4)
            phase, hit, n_beams, stage, msi = slot_of(i, stamp, th, ph)
            beam = BeamDecision(stamp_ns=stamp, level=4, m_h=b.m_h, m_v=b.m_v, beams_scanned=n_beams, phase=phase,
                                hit=hit, stage=stage)
            w.write(topics.BEAM, convert.beam_to_msg(beam), stamp + LATENCY_NS)
            w.write(topics.MSI, convert.msi_to_msg(msi), stamp + LATENCY_NS)
            w.write(topics.RESOURCES, convert.resources_to_msg(slot_resources(n_beams, stamp)), stamp + LATENCY_NS)
            if scan_mode is not None and i % 10 == 9:
                w.write(topics.DIAGNOSTICS_TOPIC, diagnostics_of_bs_node(stamp, scan_mode), stamp + LATENCY_NS)
            w.flush()
    return path


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return write_recording(tmp_path_factory.mktemp("rec") / "perfect.mcap")


@pytest.fixture(scope="module")
def evaluated(recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "out"
    assert evaluate.main([str(recording), "--out", str(out)]) == 0
    return out, json.loads((out / "metrics.json").read_text(), parse_constant=lambda c: pytest.fail(f"JSON {c}"))


def test_writes_every_key_the_report_and_the_figures(evaluated):
    out, m = evaluated
    assert m["frames"] == N_FRAMES and m["source"] == "synthetic" and m["partial"] is False
    for method in evaluate.METHODS + evaluate.V2EDA_MODELS:
        assert set(m["rmse_deg"][method]) >= {"az", "el"}
    for key in ("steering_overhead",):
        assert list(m[key]) == LEVEL_KEYS
        # the paper's keys, plus the posterior-ordered scans and the VSI validity rule (docs/models.md)
        assert all(set(v) == {"hierarchical", "v2eda", "v2eda_posterior", "v2eda_rule", "v2eda_posterior_sigma"}
                   for v in m[key].values())
    assert list(m["steering_posterior_sigma"]) == LEVEL_KEYS
    assert list(m["tracking_overhead_posterior"]["mmfe"]) == LEVEL_KEYS
    for method in evaluate.TRACKERS:  # the contract's methods and the KF with the authors' settings
        assert set(m["rmse_deg"][method]) >= {"az", "el"}
    t = m["vsi_tail"]
    assert t["n"] == m["rmse_deg"]["vsi-recorded"]["n"] and list(k for k in t if k.startswith("s")) == LEVEL_KEYS
    assert all(set(t[k]) >= {"beyond_1_cell", "beyond_2_cells", "beyond_4_cells"} for k in LEVEL_KEYS)
    assert set(m["vsi_calibration"]) >= {"cover_1sigma", "cover_2sigma"}
    assert list(m["v2eda_paper_eq"]) == LEVEL_KEYS and list(m["v2eda_authors_eq"]) == LEVEL_KEYS
    for method in evaluate.METHODS:
        assert list(m["tracking_overhead"][method]) == LEVEL_KEYS
        assert all(v is not None and v >= 1.0 for v in m["tracking_overhead"][method].values())
    assert all(set(v) == {"I1", "I2", "I3", "I4", "miss"} for v in m["hit_rates"].values())
    assert m["latency_ms"]["p50"] == pytest.approx(LATENCY_NS / 1e6)
    assert m["detection"]["recall_iou50"] == 1.0 and m["detection"]["median_iou"] == pytest.approx(1.0)
    report = (out / "report.md").read_text()
    assert "Table 2" in report and "1.2908" in report and "PARTIAL" not in report
    for name in FIGURES:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_perfect_vsi_steers_with_one_beam_and_hits_i1_at_every_level(evaluated):
    _, m = evaluated
    for s, key in zip(range(2, 7), LEVEL_KEYS):
        so = m["steering_overhead"][key]
        assert so["hierarchical"] == 2.5 * s and so["v2eda"] == 1.0
        assert m["vsi_tail"][key]["beyond_1_cell"] == 0.0  # a perfect VSI has no tail
        assert 1.0 <= so["v2eda_posterior"] <= 2.0  # the most probable cell, or (a biased posterior) the next
        assert 1.0 <= so["v2eda_posterior_sigma"] <= so["hierarchical"]
        assert m["v2eda_paper_eq"][key] == 1.0 and m["v2eda_authors_eq"][key] == 1.0
        assert m["hit_rates"][key] == {"I1": 1.0, "I2": 0.0, "I3": 0.0, "I4": 0.0, "miss": 0.0}
    assert m["rmse_deg"]["vision-only"]["az"] == pytest.approx(0.0, abs=1e-4)  # float32 model units
    assert m["rmse_deg"]["vsi-recorded"]["el"] == pytest.approx(0.0, abs=1e-9)


def test_the_recorded_closed_loop_is_under_its_level_and_method(evaluated):
    out, m = evaluated
    assert list(m["closed_loop"]) == ["s4"] and list(m["closed_loop"]["s4"]) == ["mmfe"]
    c = m["closed_loop"]["s4"]["mmfe"]
    n_track = N_FRAMES - 2  # the first slot searched, the one after the loss re-scanned (LOST)
    assert c["counts"]["slots"] == N_FRAMES and c["counts"]["track_slots"] == n_track
    assert c["counts"]["losses"] == 1 and c["counts"]["fallback_slots"] == 0
    assert c["search_beams"] == 1.0 and c["lost_beams"] == 2.0
    assert c["track_beams"] == pytest.approx((n_track - 1 + 26) / n_track)
    assert c["track_fraction"] == pytest.approx(n_track / N_FRAMES)
    assert c["frame_period_s"] == pytest.approx(DT_NS / 1e9)
    assert c["losses_per_min"] == pytest.approx(1 / (N_FRAMES * DT_NS / 1e9 / 60))
    # entry into view at frame 0 found at once (one period), the loss re-found by the next slot (two)
    assert c["reacquire_ms_p50"] == pytest.approx(1.5 * DT_NS / 1e6) and c["counts"]["reacquisitions"] == 2
    assert c["rmse_deg"]["n"] == n_track and c["rmse_deg"]["az"] == pytest.approx(MSI_AZ_ERR_DEG, abs=1e-6)
    assert c["rmse_deg"]["el"] == pytest.approx(0.0, abs=1e-6)
    beams = [1] + [1] * (LOSS_FRAME - 1) + [26, 2] + [1] * (N_FRAMES - LOSS_FRAME - 2)
    assert c["t_comm_ms"] == pytest.approx(np.mean([max(0, 70 - 4 * b) / 15 for b in beams]))
    report = (out / "report.md").read_text()
    assert "## Closed loop of the recorded run beside the paper's protocol" in report
    assert "| 4 | mmfe | 40 |" in report and "Echo-only fallback" in report


@pytest.mark.parametrize(("scan_mode", "method"), [(None, "mmfe"), ("diffusive", "mmfe"),
                                                   ("posterior", "mmfe-posterior")])
def test_the_closed_loop_is_named_after_bs_nodes_recorded_scan_mode(tmp_path, scan_mode, method):
    path = write_recording(tmp_path / "r.mcap", n=20, scan_mode=scan_mode)
    run = evaluate.read_recording(path, allow_partial=False)["run"]
    assert run["method"] == method
    assert list(evaluate.closed_loop_of_runs([run])["s4"]) == [method]


def test_a_posterior_scan_of_a_method_without_a_variant_is_named_apart():
    from ccisac_bringup.study.report import closed_loop_method_name

    assert closed_loop_method_name("mmfe", "posterior") == "mmfe-posterior"
    assert closed_loop_method_name("kf", "posterior") == "kf+posterior"
    assert closed_loop_method_name("kf", None) == closed_loop_method_name("kf", "diffusive") == "kf"


def test_levels_option_selects_the_keys(recording, tmp_path):
    assert evaluate.main([str(recording), "--out", str(tmp_path / "o"), "--levels", "3,5"]) == 0
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert list(m["steering_overhead"]) == ["s3", "s5"] and list(m["tracking_overhead"]["mmfe"]) == ["s3", "s5"]


def test_two_recordings_make_separate_flights_and_day_stamps_mean_deepsense(recording, tmp_path):
    day = write_recording(tmp_path / "day.mcap", n=10, t0_ns=12 * 3600 * 10**9)  # time-of-day stamps
    assert evaluate.main([str(day), "--out", str(tmp_path / "d"), "--levels", "4"]) == 0
    assert json.loads((tmp_path / "d" / "metrics.json").read_text())["source"] == "deepsense"
    data = evaluate.read_all([recording, recording], allow_partial=False)
    assert len(data["table"]) == 2 * N_FRAMES
    assert set(data["table"].flight_id.tolist()) == {0, evaluate.FLIGHT_ID_STRIDE}


@pytest.fixture(scope="module")
def truncated(recording, tmp_path_factory):
    data = recording.read_bytes()
    path = tmp_path_factory.mktemp("cut") / "cut.mcap"
    path.write_bytes(data[: int(len(data) * 0.6)])
    return path


def test_a_truncated_file_exits_2_naming_file_and_offset_and_writes_nothing(truncated, tmp_path, capsys):
    out = tmp_path / "out"
    assert evaluate.main([str(truncated), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(truncated) in err and "byte offset" in err
    assert not out.exists()


def test_allow_partial_evaluates_the_readable_part_and_says_so(truncated, tmp_path):
    out = tmp_path / "out"
    assert evaluate.main([str(truncated), "--out", str(out), "--allow-partial"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["partial"] is True and 0 < m["frames"] < N_FRAMES and m["read_errors"]
    assert "PARTIAL" in (out / "report.md").read_text()
    assert m["steering_overhead"]["s4"]["v2eda"] == 1.0


def test_a_missing_file_exits_2(tmp_path, capsys):
    assert evaluate.main([str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "o")]) == 2
    assert "nope.mcap" in capsys.readouterr().err and not (tmp_path / "o").exists()
