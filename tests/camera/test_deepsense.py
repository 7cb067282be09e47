"""DeepSense 6G scenario 23 import on a generated fixture: geometry, units, topics, and bad rows."""

import math

import cv2
import numpy as np
import pytest

from ccisac_camera import deepsense
from ccisac_msgs_py import convert, topics
from ccisac_msgs_py.mcap_io import read_messages

CAM_LAT, CAM_LON = 33.4205, -111.9290  # near the DeepSense site (ASU, Tempe)


def _write(p, text):
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)


def _make_fixture(root, n_good=4):
    """A scenario directory in the scenario23.csv layout; rows n_good.. are bad in known ways."""
    header = ["index", "unit1_rgb", "unit1_pwr_60ghz", "unit1_beam_index", "unit1_loc", "unit2_loc",
              "unit2_altitude", "unit2_distance", "unit2_height", "unit2_speed", "unit2_x-speed", "unit2_y-speed",
              "unit2_z-speed", "unit2_pitch", "unit2_roll", "seq_index", "time_stamp[UTC]"]
    lines = [",".join(header)]
    img = np.full((540, 960, 3), 200, np.uint8)
    img[260:280, 470:490] = 20  # the "drone"
    rows = []
    for i in range(n_good + 3):
        n = i + 1
        ss = 10 + i
        rgb = f"./unit1/camera_data/image_BS1_{n}_16_58_{ss}.jpg"
        if i != n_good:  # bad row 1: image missing
            (root / rgb).parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / rgb), img)
        _write(root / f"unit1/GPS_data/gps_location_{n}.txt", f"{CAM_LAT}\n{CAM_LON}\n")
        uav = f"{CAM_LAT}\n{CAM_LON}\n" if i != n_good + 1 else f"{CAM_LAT}\nnot-a-longitude\n"  # bad row 2
        _write(root / f"unit2/GPS_data/gps_location_{n}.txt", uav)
        height_ft = 100.0 / 0.3048 if i != n_good + 2 else float("nan")  # bad row 3: NaN height
        for name, val in (("height", height_ft), ("x-speed", 10.0), ("y-speed", 0.0), ("z-speed", 0.0),
                          ("pitch", -5.0), ("roll", 1.0), ("altitude", 400.0), ("distance", 10.0), ("speed", 10.0)):
            _write(root / f"unit2/{name}/{name}_{n}.txt", f"{val}\n")
        _write(root / f"labels/image_BS1_{n}_16_58_{ss}.txt", "0 0.5 0.5 0.02083 0.03704\n")
        cells = [str(n), rgb, f"./unit1/mmWave_data/mmWave_power_{n}.txt", "12",
                 f"./unit1/GPS_data/gps_location_{n}.txt",
                 f"./unit2/GPS_data/gps_location_{n}.txt", f"./unit2/altitude/altitude_{n}.txt",
                 f"./unit2/distance/distance_{n}.txt", f"./unit2/height/height_{n}.txt", f"./unit2/speed/speed_{n}.txt",
                 f"./unit2/x-speed/x-speed_{n}.txt", f"./unit2/y-speed/y-speed_{n}.txt",
                 f"./unit2/z-speed/z-speed_{n}.txt", f"./unit2/pitch/pitch_{n}.txt", f"./unit2/roll/roll_{n}.txt",
                 "1", f"\"['16-58-{ss}-142']\""]
        lines.append(",".join(cells))
        rows.append(n)
    _write(root / "scenario23.csv", "\n".join(lines) + "\n")
    return rows


def test_geodesy_round_trip():
    lat, lon = deepsense.enu_to_geodetic_offset(CAM_LAT, CAM_LON, -70.0, 70.0)
    r = deepsense.enu_rotation(CAM_LAT, CAM_LON)
    enu = r @ (deepsense.geodetic_to_ecef(lat, lon, 0.0) - deepsense.geodetic_to_ecef(CAM_LAT, CAM_LON, 0.0))
    assert enu[:2] == pytest.approx([-70.0, 70.0], abs=1e-3)


def test_import_fixture(tmp_path, capsys):
    _make_fixture(tmp_path / "scenario23")
    out = tmp_path / "ds.mcap"
    rc = deepsense.main([str(tmp_path / "scenario23"), "--out", str(out)])
    cap = capsys.readouterr()
    assert rc == 0
    assert "4 of 7 rows written, 3 rows skipped" in cap.out
    err = cap.err
    assert "line 6" in err and "unit1_rgb" in err and "not found" in err  # missing image
    assert "line 7" in err and "longitude" in err  # malformed GPS
    assert "line 8" in err and "unit2_height" in err and "finite" in err  # NaN
    msgs = list(read_messages(out))
    by = {}
    for m in msgs:
        by.setdefault(m.topic, []).append(m)
    for t in (topics.TRUTH, topics.TRUTH_CAMERA, topics.DETECTION, topics.CROP, topics.IMAGE_COMPRESSED):
        assert len(by[t.name]) == 4, t.name
    truth = convert.truth_from_msgs(by[topics.TRUTH.name][0].deserialize(),
                                    by[topics.TRUTH_CAMERA.name][0].deserialize())
    # UAV 100 m above the camera; the BS 100 m from the camera: theta 135 deg, phi 45 deg
    assert math.degrees(truth.theta_rad) == pytest.approx(135.0, abs=0.05)
    assert math.degrees(truth.phi_rad) == pytest.approx(45.0, abs=0.05)
    assert truth.range_m == pytest.approx(100.0 * math.sqrt(2), rel=1e-4)
    # 10 mph towards north
    assert truth.velocity_enu_mps == pytest.approx((0.0, 4.4704, 0.0), abs=1e-6)
    assert truth.in_view and truth.box_xywh[0] == pytest.approx(0.5)
    assert by[topics.TRUTH.name][0].log_time_ns == ((16 * 60 + 58) * 60 + 10) * 10**9 + 142 * 10**6
    det = convert.detection_from_msg(by[topics.DETECTION.name][0].deserialize())
    assert det.detected and det.score == 1.0
    crop = convert.crop_from_msg(by[topics.CROP.name][0].deserialize())
    assert crop.image.shape == (64, 64, 3) and crop.image.mean() < 100  # the dark "drone" fills the crop


def test_strict_stops_at_the_first_bad_row(tmp_path):
    _make_fixture(tmp_path / "s")
    with pytest.raises(deepsense.RowError, match="line 6"):
        deepsense.import_scenario(tmp_path / "s", tmp_path / "x.mcap", strict=True)


def test_missing_csv_and_columns(tmp_path, capsys):
    assert deepsense.main([str(tmp_path), "--out", str(tmp_path / "x.mcap")]) == 2
    assert "scenario23.csv" in capsys.readouterr().err
    (tmp_path / "scenario23.csv").write_text("index,unit1_rgb\n1,a.jpg\n")
    assert deepsense.main([str(tmp_path), "--out", str(tmp_path / "x.mcap")]) == 2
    assert "missing columns" in capsys.readouterr().err


def test_time_stamp_parsing():
    assert deepsense.parse_time_stamp("['16-58-42-142']") == ((16 * 60 + 58) * 60 + 42) * 10**9 + 142 * 10**6
    with pytest.raises(deepsense.RowError, match="time_stamp"):
        deepsense.parse_time_stamp("yesterday")
