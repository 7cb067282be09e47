"""Spatial truth in a recording: a short lockstep graph (deterministic), its graph.mcap read with rosbags.

The transforms form one tree rooted at bs_enu; the camera's transform is the world model's pose, the UAV's is
the truth of every frame; a CameraInfo of the pinhole model goes with every image (same stamp and frame_id);
the BS's markers of every slot draw the beams it scanned and the beam it chose (docs/graph.md, "Spatial topics").
"""

from __future__ import annotations

import math
import subprocess
import sys
from collections import defaultdict

import cv2
import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from ccisac_camera.scene import Scene, SceneConfig
from ccisac_msgs_py import frames, spatial, topics
from ccisac_msgs_py.convert import RECORD_FIELDS

pytestmark = pytest.mark.slow  # one graph run (~25 s), shared by the module

DURATION_S, FPS, SEED = 2.0, 10.0, 7  # 20 frames; scenario 7 starts with a search, then tracks
FRAMES = round(DURATION_S * FPS)


def stamp(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("spatial") / "run"
    args = ["--clock", "lockstep", "--duration", str(DURATION_S), "--fps", str(FPS), "--seed", str(SEED),
            "--out", str(out)]
    # the module's own ROS domain (conftest): the test counts latched messages (once each), which a latched
    # publisher an earlier module left behind would add to
    r = subprocess.run([sys.executable, "-m", "ccisac_bringup.launcher", *args], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    return out


@pytest.fixture(scope="module")
def rec(run_dir) -> dict[str, list]:
    msgs: dict[str, list] = defaultdict(list)
    with AnyReader([run_dir / "graph.mcap"]) as reader:
        for conn, _ts, raw in reader.messages():
            msgs[conn.topic].append(reader.deserialize(raw, conn.msgtype))
    return msgs


def record(msg, kind: str) -> dict[str, float]:
    return dict(zip(RECORD_FIELDS[kind], msg.position))


def test_every_spatial_topic_is_recorded(rec):
    for t in topics.SPATIAL_TOPICS:
        assert rec[t.name], t.name
    assert len(rec[topics.TF_CAMERA.name]) == len(rec[topics.CAMERA_FRUSTUM.name]) == 1  # once, transient local
    assert len(rec[topics.TF_UAV.name]) == len(rec[topics.TRUTH.name]) == FRAMES


def test_the_recording_has_tf_and_tf_static_as_tf2_messages(rec):
    """/tf and /tf_static (tf2_msgs/msg/TFMessage, written by the recorder) hold the contract transforms."""
    for contract, ros in topics.TF_RECORDED_AS.items():
        assert len(rec[ros.name]) == len(rec[contract]) > 0, ros.name
        for tf_msg, tf in zip(rec[ros.name], rec[contract]):
            assert len(tf_msg.transforms) == 1
            got = tf_msg.transforms[0]
            assert (got.header.frame_id, got.child_frame_id) == (tf.header.frame_id, tf.child_frame_id)
            assert stamp(got.header) == stamp(tf.header)
            np.testing.assert_array_equal(spatial.transform_matrix(got), spatial.transform_matrix(tf))


def test_the_transforms_form_one_tree_rooted_at_bs_enu(rec):
    parents: dict[str, set[str]] = defaultdict(set)
    for t in (topics.TF_CAMERA, topics.TF_UAV):
        for m in rec[t.name]:
            parents[m.child_frame_id].add(m.header.frame_id)
    assert parents == {frames.CAMERA_FRAME: {frames.BS_FRAME}, frames.UAV_FRAME: {frames.BS_FRAME}}
    known = {frames.BS_FRAME, *parents}
    for t in (topics.CAMERA_FRUSTUM, topics.BS_MARKERS):
        assert {mk.header.frame_id for m in rec[t.name] for mk in m.markers} <= known, t.name
    assert {m.header.frame_id for m in rec[topics.CAMERA_INFO.name]} == {frames.CAMERA_FRAME}


def test_camera_transform_is_the_world_model(rec):
    cam = Scene(SceneConfig.from_yaml(seed=SEED)).camera
    m = spatial.transform_matrix(rec[topics.TF_CAMERA.name][0])
    np.testing.assert_allclose(m[:3, 3], cam.position_enu_m, atol=1e-9)
    np.testing.assert_allclose(m[:3, :3], cam.rotation_cam_from_enu.T, atol=1e-9)
    # a point of the optical frame lands where the pinhole model's back-projection puts it
    p = cam.back_project(np.array([100.0, 400.0]), 60.0)
    np.testing.assert_allclose(m[:3, :3] @ cam.to_camera(p) + m[:3, 3], p, atol=1e-6)


def test_uav_transform_is_the_truth_of_each_frame(rec):
    truth = {stamp(o.header): o for o in rec[topics.TRUTH.name]}
    for tf in rec[topics.TF_UAV.name]:
        o = truth[stamp(tf.header)]
        t, q = tf.transform.translation, tf.transform.rotation
        p = o.pose.pose.position
        np.testing.assert_allclose((t.x, t.y, t.z), (p.x, p.y, p.z), atol=1e-9)
        a = o.pose.pose.orientation
        np.testing.assert_allclose(abs(np.dot((q.x, q.y, q.z, q.w), (a.x, a.y, a.z, a.w))), 1.0, atol=1e-9)
        # the BS direction and range of the transform are those of the truth (frames.enu_to_bs_polar)
        th_tf, ph_tf, d_tf = frames.enu_to_bs_polar(np.array([t.x, t.y, t.z]))
        th, ph, d = frames.enu_to_bs_polar(np.array([p.x, p.y, p.z]))
        assert math.isclose(th_tf, th, abs_tol=1e-9) and math.isclose(ph_tf, ph, abs_tol=1e-9)
        assert math.isclose(d_tf, d, rel_tol=1e-12)


def test_camera_info_goes_with_every_image_and_is_the_pinhole_model(rec):
    cam = Scene(SceneConfig.from_yaml(seed=SEED)).camera
    images = {stamp(m.header): m for m in rec[topics.IMAGE_COMPRESSED.name]}
    infos = {stamp(m.header): m for m in rec[topics.CAMERA_INFO.name]}
    assert images and set(infos) == set(images)
    for s, info in infos.items():
        img = images[s]
        assert info.header.frame_id == img.header.frame_id == frames.CAMERA_FRAME
        h, w = cv2.imdecode(np.frombuffer(bytes(img.data), np.uint8), cv2.IMREAD_UNCHANGED).shape[:2]
        assert (info.width, info.height) == (w, h) == (cam.width_px, cam.height_px)
        np.testing.assert_allclose(np.reshape(info.k, (3, 3)), cam.intrinsics, rtol=1e-12)
        np.testing.assert_allclose(np.reshape(info.p, (3, 4))[:, :3], cam.intrinsics, rtol=1e-12)
        assert info.distortion_model == "plumb_bob" and not np.any(info.d)


def test_the_detection_box_goes_with_every_image(rec):
    images = {stamp(m.header) for m in rec[topics.IMAGE_COMPRESSED.name]}
    boxes = {stamp(m.header): m for m in rec[topics.DETECTION_BOX.name]}
    dets = {stamp(m.header): record(m, "detection") for m in rec[topics.DETECTION.name]}
    assert set(boxes) == images
    drawn = 0
    for s, box in boxes.items():
        d = dets[s]
        if not d["detected"]:
            assert box.action == 1  # REMOVE
            continue
        drawn += 1
        xs, ys = [p.x for p in box.points], [p.y for p in box.points]
        np.testing.assert_allclose((min(xs), max(xs)), ((d["x_c"] - d["w"] / 2) * 960, (d["x_c"] + d["w"] / 2) * 960))
        np.testing.assert_allclose((min(ys), max(ys)), ((d["y_c"] - d["h"] / 2) * 540, (d["y_c"] + d["h"] / 2) * 540))
    assert drawn >= FRAMES // 2


def test_markers_of_every_slot_draw_its_scanned_beams_and_decision(rec):
    from ccisac_bs.codebook import Beam

    beams = {stamp(m.header): record(m, "beam") for m in rec[topics.BEAM.name]}
    msis = {stamp(m.header): record(m, "msi") for m in rec[topics.MSI.name]}
    markers = {stamp(m.markers[0].header): {mk.ns: mk for mk in m.markers} for m in rec[topics.BS_MARKERS.name]}
    assert set(markers) == set(beams) and len(beams) >= FRAMES - 1
    per_beam = 8 + 8 * spatial.SCANNED_EDGE_SAMPLES
    scanned_slots = 0
    for s, b in beams.items():
        m = markers[s]
        n = int(b["beams_scanned"])
        scanned = m[spatial.NS_SCANNED]
        if n:
            scanned_slots += 1
            assert scanned.action == 0 and len(scanned.points) == n * per_beam, (s, n, len(scanned.points))
        else:
            assert scanned.action == 2  # DELETE: nothing lit this slot
        beam = Beam(int(b["level"]), int(b["m_h"]), int(b["m_v"]))
        want = spatial.cell_segments(spatial.cell_from_centre(beam.center_psi, beam.width_psi))
        got = np.array([(p.x, p.y, p.z) for p in m[spatial.NS_CHOSEN].points])
        np.testing.assert_allclose(got, want, atol=1e-9)
        assert (m[spatial.NS_CHOSEN].color.g > 0.5) == bool(b["hit"])
        msi = msis[s]
        if msi["valid"]:
            tip = m[spatial.NS_MSI].points[1]
            np.testing.assert_allclose((tip.x, tip.y, tip.z),
                                       frames.bs_polar_to_enu(msi["theta_rad"], msi["phi_rad"], spatial.RAY_LENGTH_M),
                                       atol=1e-9)
        else:
            assert m[spatial.NS_MSI].action == 2
    assert scanned_slots >= FRAMES // 2  # the flight is seen: most slots light beams


def test_scene3d_renders_the_recording(run_dir, tmp_path, capsys):
    from ccisac_bringup.figures import scene3d

    out = tmp_path / "fig" / "scene3d.png"
    assert scene3d.main([str(run_dir / "graph.mcap"), "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000
    lines = capsys.readouterr().out.splitlines()
    slots = [ln for ln in lines if ln.startswith("slot ")]
    assert slots and all("MSI" in ln and "deg from it" in ln for ln in slots)  # the MSI ray vs the truth
    rec = scene3d.load(run_dir / "graph.mcap")
    for s in scene3d.default_stamps(rec):  # the MSI of a tracked slot is within a few beamwidths of the truth
        assert scene3d.msi_error_deg(rec, s) < 10.0


def test_scene3d_bad_input_is_one_line(run_dir, tmp_path, capsys):
    from ccisac_bringup.figures import scene3d

    with pytest.raises(SystemExit) as exc:
        scene3d.main([str(tmp_path / "none.mcap"), "--out", str(tmp_path / "x.png")])
    assert exc.value.code == 2 and "no such file" in capsys.readouterr().err
    assert scene3d.main([str(run_dir / "graph.mcap"), "--out", str(tmp_path / "x.png"), "--stamp", "5"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--stamp 5" in err and "\n" not in err
    from ccisac_msgs_py import mcap_io

    bare = tmp_path / "bare.mcap"  # a recording without the spatial topics
    with mcap_io.McapWriter(bare) as w:
        for m in mcap_io.read_messages(run_dir / "graph.mcap", [topics.VSI.name]):
            w.write(topics.VSI, m.deserialize(), 1)
    assert scene3d.main([str(bare), "--out", str(tmp_path / "x.png")]) == 2
    assert topics.TF_CAMERA.name in capsys.readouterr().err


def test_every_image_is_the_simulated_cameras_own_jpeg(run_dir, rec):
    # camera_node's image_camera_jpeg (the default): the published bytes are the renderer's JPEG of that frame,
    # whose decoding is what the detector saw (no second encode); the render is redone here from the recorded truth
    from ccisac_camera.render import Renderer
    from ccisac_msgs_py import convert
    from ccisac_msgs_py.mcap_io import read_messages

    parts: dict[int, dict] = defaultdict(dict)
    for m in read_messages(run_dir / "graph.mcap", [topics.TRUTH.name, topics.TRUTH_CAMERA.name]):
        msg = m.deserialize()
        parts[stamp(msg.header)][m.topic] = msg
    renderer = Renderer(Scene(SceneConfig.from_yaml(seed=SEED)))
    images = {stamp(m.header): bytes(m.data) for m in rec[topics.IMAGE_COMPRESSED.name]}
    assert len(images) == FRAMES
    for s, data in sorted(images.items()):
        truth = convert.truth_from_msgs(parts[s][topics.TRUTH.name], parts[s][topics.TRUTH_CAMERA.name])
        rgb = renderer.render(truth)
        assert renderer.last_jpeg is not None and renderer.last_jpeg.tobytes() == data, s
        assert np.array_equal(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB), rgb)
