"""The spatial core (ccisac_msgs_py.spatial) and the BS's slot markers, against the world model and eq. (6)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from visualization_msgs.msg import Marker

from ccisac_camera.world import default_camera
from ccisac_msgs_py import frames, spatial
from ccisac_msgs_py.convert import stamp_from_msg
from ccisac_msgs_py.types import ESI, MSI, VSI, BeamDecision, Method, Phase, ScanStage

STAMP = 2_000_000_123


def random_rotations(rng, n):
    """n random rotation matrices (QR of Gaussian matrices, det +1), plus the 180-degree turns (trace -1)."""
    out = [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    for _ in range(n):
        q, r = np.linalg.qr(rng.standard_normal((3, 3)))
        q = q @ np.diag(np.sign(np.diag(r)))
        if np.linalg.det(q) < 0:
            q[:, 0] = -q[:, 0]
        out.append(q)
    return out


def test_quaternion_round_trip():
    rng = np.random.default_rng(3)
    for r in random_rotations(rng, 200):
        q = spatial.quaternion_from_matrix(r)
        assert q[3] >= 0 and math.isclose(np.linalg.norm(q), 1.0, rel_tol=1e-12)
        np.testing.assert_allclose(spatial.matrix_from_quaternion(q), r, atol=1e-12)


def test_quaternion_rejects_non_rotations():
    with pytest.raises(ValueError, match="rotation"):
        spatial.quaternion_from_matrix(np.diag([1.0, 1.0, -1.0]))  # a reflection
    with pytest.raises(ValueError, match="quaternion"):
        spatial.matrix_from_quaternion((0.0, 0.0, 0.0, 0.0))


def test_camera_transform_is_the_world_models_pose():
    """Points of the optical frame taken to bs_enu by the transform are where the pinhole model puts them."""
    cam = default_camera()
    tf = spatial.camera_transform(STAMP, cam.position_enu_m, cam.rotation_cam_from_enu)
    assert (tf.header.frame_id, tf.child_frame_id) == (frames.BS_FRAME, frames.CAMERA_FRAME)
    assert stamp_from_msg(tf.header.stamp) == STAMP
    m = spatial.transform_matrix(tf)
    np.testing.assert_allclose(m[:3, 3], frames.CAMERA_POSITION_ENU_M, atol=1e-9)
    rng = np.random.default_rng(0)
    p_enu = rng.uniform(-200, 200, (50, 3)) + (0.0, 0.0, 250.0)
    p_cam = cam.to_camera(p_enu)
    np.testing.assert_allclose(p_cam @ m[:3, :3].T + m[:3, 3], p_enu, atol=1e-9)
    # the optical axis (z) of the transform is the model's ray through the principal point
    np.testing.assert_allclose(m[:3, 2], cam.ray_enu(np.array([cam.cx_px, cam.cy_px])), atol=1e-9)


def test_uav_transform():
    tf = spatial.uav_transform(STAMP, (10.0, -20.0, 30.0), (0.0, 0.0, math.sin(0.3), math.cos(0.3)))
    assert (tf.header.frame_id, tf.child_frame_id) == (frames.BS_FRAME, frames.UAV_FRAME)
    m = spatial.transform_matrix(tf)
    np.testing.assert_allclose(m[:3, 3], (10.0, -20.0, 30.0))
    np.testing.assert_allclose(m[:3, 0], (math.cos(0.6), math.sin(0.6), 0.0), atol=1e-12)  # yaw 0.6 rad
    with pytest.raises(ValueError, match="translation"):
        spatial.uav_transform(STAMP, (math.nan, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="quaternion"):
        spatial.uav_transform(STAMP, (1.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0))


def test_camera_info_projects_like_the_pinhole_model():
    cam = default_camera()
    info = spatial.camera_info(STAMP, cam.width_px, cam.height_px, cam.intrinsics)
    assert (info.width, info.height, info.header.frame_id) == (cam.width_px, cam.height_px, frames.CAMERA_FRAME)
    assert info.distortion_model == "plumb_bob" and list(info.d) == [0.0] * 5
    np.testing.assert_allclose(np.reshape(info.k, (3, 3)), cam.intrinsics)
    p = np.reshape(info.p, (3, 4))
    rng = np.random.default_rng(1)
    pts = cam.position_enu_m + 150.0 * cam.ray_enu(rng.uniform((0, 0), (cam.width_px, cam.height_px), (20, 2)))
    uv, _ = cam.project(pts)
    h = np.c_[cam.to_camera(pts), np.ones(len(pts))] @ p.T
    np.testing.assert_allclose(h[:, :2] / h[:, 2:], uv, atol=1e-6)
    half = spatial.camera_info(STAMP, cam.width_px, cam.height_px, cam.intrinsics,
                               image_size_px=(cam.width_px // 2, cam.height_px // 2))
    np.testing.assert_allclose(np.reshape(half.k, (3, 3))[:2], cam.intrinsics[:2] / 2)
    with pytest.raises(ValueError, match="intrinsics"):
        spatial.camera_info(STAMP, 960, 540, np.zeros((3, 3)))


def test_frustum_far_corners_are_the_image_corners():
    cam = default_camera()
    segs = spatial.frustum_points(cam.width_px, cam.height_px, cam.intrinsics, depth_m=80.0)
    assert segs.shape == (16, 3)
    far = segs[1::4]  # the end of each corner ray
    np.testing.assert_allclose(far[:, 2], 80.0)
    uv = far[:, :2] / far[:, 2:] * (cam.fx_px, cam.fy_px) + (cam.cx_px, cam.cy_px)
    np.testing.assert_allclose(uv, [(0, 0), (cam.width_px, 0), (cam.width_px, cam.height_px), (0, cam.height_px)],
                               atol=1e-9)
    ma = spatial.frustum_markers(STAMP, cam.width_px, cam.height_px, cam.intrinsics)
    assert ma.markers[0].header.frame_id == frames.CAMERA_FRAME and ma.markers[0].type == Marker.LINE_LIST


def test_detection_box_marker_is_the_eq9_box_in_pixels():
    from visualization_msgs.msg import ImageMarker

    m = spatial.detection_box_marker(STAMP, True, (0.5, 0.25, 0.1, 0.2), (960, 540))
    assert (m.type, m.action, m.header.frame_id) == (ImageMarker.POLYGON, ImageMarker.ADD, frames.CAMERA_FRAME)
    np.testing.assert_allclose([(p.x, p.y) for p in m.points], [(432, 81), (528, 81), (528, 189), (432, 189)])
    assert spatial.detection_box_marker(STAMP, False, (0, 0, 0, 0), (960, 540)).action == ImageMarker.REMOVE


def test_directions_from_psi_invert_eq6_on_the_southern_side():
    rng = np.random.default_rng(2)
    theta = rng.uniform(math.pi / 2, 3 * math.pi / 2, 500)
    phi = rng.uniform(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3, 500)
    d = spatial.directions_from_psi(*frames.spatial_frequencies(theta, phi))
    np.testing.assert_allclose(d, frames.bs_polar_to_enu(theta, phi, 1.0), atol=1e-9)
    # no real direction (u^2 + w^2 > 1): on the horizon, unit length, same east/up proportions
    d = spatial.directions_from_psi(math.pi, math.pi)
    np.testing.assert_allclose(d, (math.sqrt(0.5), 0.0, math.sqrt(0.5)), atol=1e-7)


def test_cell_segments_outline_the_cell_in_spatial_frequency():
    cell = spatial.cell_from_centre((1.1, 1.5), 0.2)
    np.testing.assert_allclose(cell, (1.0, 1.2, 1.4, 1.6))
    segs = spatial.cell_segments(cell, range_m=100.0, samples=3)
    assert segs.shape == (8 + 8 * 3, 3)
    np.testing.assert_allclose(segs[0:8:2], 0.0)  # the corner rays start at the BS
    ends = segs[1:]
    ends = ends[np.linalg.norm(ends, axis=1) > 0]
    np.testing.assert_allclose(np.linalg.norm(ends, axis=1), 100.0)
    u, w = ends[:, 0] / 100.0 * math.pi, ends[:, 2] / 100.0 * math.pi  # eq. (6): psi = pi * direction cosine
    on_edge = np.isclose(u, 1.0) | np.isclose(u, 1.2) | np.isclose(w, 1.4) | np.isclose(w, 1.6)
    inside = (u > 1.0 - 1e-9) & (u < 1.2 + 1e-9) & (w > 1.4 - 1e-9) & (w < 1.6 + 1e-9)
    assert on_edge.all() and inside.all()
    assert (ends[:, 1] < 0).all()  # the array faces south
    many = spatial.cell_segments([cell, cell], samples=3)
    assert many.shape == (2, 32, 3)
    with pytest.raises(ValueError, match="psi_h_lo"):
        spatial.cell_segments((1.2, 1.0, 0.0, 0.1))


def by_ns(ma):
    return {m.ns: m for m in ma.markers}


def test_slot_markers_rays_and_deletes():
    cell = spatial.cell_from_centre((1.1, 1.5), 0.2)
    ma = spatial.slot_markers(STAMP, [cell, cell], cell, True, vsi=(2.2, 0.7), esi=(2.3, 0.6, 90.0), msi=None,
                              label="track")
    m = by_ns(ma)
    assert set(m) == set(spatial.BS_NAMESPACES)
    assert all(x.header.frame_id == frames.BS_FRAME and stamp_from_msg(x.header.stamp) == STAMP for x in ma.markers)
    assert len(m[spatial.NS_SCANNED].points) == 2 * (8 + 8 * spatial.SCANNED_EDGE_SAMPLES)
    assert m[spatial.NS_CHOSEN].color.g > 0.5 > m[spatial.NS_CHOSEN].color.r  # a hit is green
    tip = spatial.marker_segments(m[spatial.NS_VSI])[1]
    np.testing.assert_allclose(tip, frames.bs_polar_to_enu(2.2, 0.7, spatial.RAY_LENGTH_M), atol=1e-9)
    p = m[spatial.NS_ESI_RANGE].pose.position
    np.testing.assert_allclose((p.x, p.y, p.z), frames.bs_polar_to_enu(2.3, 0.6, 90.0), atol=1e-9)
    assert m[spatial.NS_MSI].action == Marker.DELETE and m[spatial.NS_VSI].action == Marker.ADD
    miss = by_ns(spatial.slot_markers(STAMP, [], None, False))
    assert all(x.action == Marker.DELETE for x in miss.values())


def test_bs_slot_marker_array_draws_the_lit_beams_and_the_decision():
    from ccisac_bs.codebook import Beam
    from ccisac_bs.slot_markers import slot_marker_array
    from ccisac_bs.slot_physics import SlotRun
    from ccisac_bs.tracker import SlotOutcome, resources_of_slot

    lit = (Beam(2, 3, 2), Beam(3, 5, 4), Beam(4, 10, 8))
    theta, phi = Beam(4, 10, 8).center_angles()
    decision = BeamDecision(STAMP, 4, 10, 8, len(lit), Phase.SEARCH, True, ScanStage.I1)
    esi = ESI(STAMP, True, theta, phi, 1.0, 80.0, 15.0)
    msi = MSI(STAMP, True, Method.VISION_ONLY, theta, phi)
    out = SlotOutcome(decision, esi, msi, resources_of_slot(len(lit), STAMP), None, Phase.TRACK)
    run = SlotRun(out, False, False, 0.0, tuple((b, 0.0) for b in lit))
    m = by_ns(slot_marker_array(run, VSI(STAMP, False)))
    per_beam = 8 + 8 * spatial.SCANNED_EDGE_SAMPLES
    pts = spatial.marker_segments(m[spatial.NS_SCANNED]).reshape(len(lit), per_beam, 3)
    for beam, seg in zip(lit, pts):  # each pyramid holds its beam's centre direction between its corner rays
        u, w = seg[1::2, 0][:4] / spatial.BEAM_MARKER_RANGE_M, seg[1::2, 2][:4] / spatial.BEAM_MARKER_RANGE_M
        ch, cv = (c / math.pi for c in beam.center_psi)
        assert u.min() < ch < u.max() and w.min() < cv < w.max()
    chosen = spatial.marker_segments(m[spatial.NS_CHOSEN])
    np.testing.assert_allclose(chosen, spatial.cell_segments(spatial.cell_from_centre(
        Beam(4, 10, 8).center_psi, Beam(4, 10, 8).width_psi)), atol=1e-9)
    assert m[spatial.NS_VSI].action == Marker.DELETE  # the VSI was not valid
    assert m[spatial.NS_ESI].action == m[spatial.NS_MSI].action == Marker.ADD
    assert m[spatial.NS_LABEL].text == "search s=4 beams=3 hit, vision-only"


@pytest.mark.parametrize("frame_ids", [("bs_enu", "uav"), ("a", "bc"), ("abc", "camera_optical"), ("", "x" * 7)])
def test_tf_message_cdr_decodes_as_tf2_msgs_tfmessage(frame_ids):
    """The hand-written TFMessage CDR is what a standard reader (rosbags' Jazzy types) decodes, for frame ids
    of every length modulo 8 (the strings move the 8-byte alignment of the transform's doubles)."""
    from rosbags.typesys import Stores, get_typestore

    parent, child = frame_ids
    tfs = [spatial.transform_stamped(1_234_567_891, parent, child, (1.5, -2.25, 30.0), (0.0, 0.6, 0.0, 0.8)),
           spatial.transform_stamped(5, child, parent + "z", (-7.0, 0.125, 1e-3), (0.5, 0.5, 0.5, 0.5))]
    store = get_typestore(Stores.ROS2_JAZZY)
    msg = store.deserialize_cdr(spatial.tf_message_cdr(tfs), "tf2_msgs/msg/TFMessage")
    assert len(msg.transforms) == 2
    for got, want in zip(msg.transforms, tfs):
        assert (got.header.stamp.sec, got.header.stamp.nanosec) == (want.header.stamp.sec, want.header.stamp.nanosec)
        assert (got.header.frame_id, got.child_frame_id) == (want.header.frame_id, want.child_frame_id)
        np.testing.assert_array_equal(spatial.transform_matrix(got), spatial.transform_matrix(want))
    empty = store.deserialize_cdr(spatial.tf_message_cdr([]), "tf2_msgs/msg/TFMessage")
    assert len(empty.transforms) == 0


def test_tf_message_schema_falls_back_where_tf2_msgs_is_missing():
    from ccisac_msgs_py import schemas

    text = schemas.schema_text("tf2_msgs/msg/TFMessage")
    assert text.startswith(spatial.TF_MESSAGE_MSG)
    assert "MSG: geometry_msgs/TransformStamped" in text and "MSG: geometry_msgs/Quaternion" in text
