"""Spatial truth for viewers: transforms, the pinhole CameraInfo and the beam / ray / frustum markers.

A core (no rclpy): it builds ``geometry_msgs/TransformStamped``, ``sensor_msgs/CameraInfo`` and
``visualization_msgs/MarkerArray`` / ``ImageMarker`` messages from plain domain values, in the frames of
:mod:`ccisac_msgs_py.frames` (docs/graph.md, "Spatial topics"). The nodes publish them
(``topics.TF_CAMERA``, ``topics.TF_UAV``, ``topics.CAMERA_INFO``, ``topics.CAMERA_FRUSTUM``,
``topics.DETECTION_BOX``, ``topics.BS_MARKERS``); rviz, Foxglove and ``ccisac-scene3d`` read them back.

Transforms (REP 103 / REP 105 conventions)
    A transform ``parent -> child`` holds the child's origin in the parent frame (translation [m]) and the
    rotation that takes child-frame coordinates to parent-frame ones (``p_parent = R p_child + t``,
    quaternion ``(x, y, z, w)``). ``bs_enu -> camera_optical``: the camera position in ``bs_enu`` and
    ``R = R_cam_from_enu^T`` (the columns of ``R`` are the optical x right, y down, z forward axes in
    ENU). ``bs_enu -> uav``: the truth position and attitude.

Beam cells (paper eqs. (6)-(8), docs/physics.md "Codebook and index conventions")
    A codebook cell is a rectangle in spatial frequency, ``psi_h in [h_lo, h_hi)``, ``psi_v in [v_lo, v_hi)``
    [rad]. By eq. (6) ``psi_h / pi = E / d`` and ``psi_v / pi = U / d`` are the direction cosines along East
    and Up; the array faces south (``frames``: the southern branch), so a direction is
    ``(u, -sqrt(1 - u^2 - w^2), w)`` in ENU with ``u = psi_h / pi``, ``w = psi_v / pi``. Points of a cell with
    ``u^2 + w^2 > 1`` are no real direction (invisible space); they are drawn on the horizon
    (``(u, w)`` scaled to the unit circle). A cell is drawn as a thin pyramid from the BS: its four corner
    rays and its outline at :data:`BEAM_MARKER_RANGE_M`.

The VSI, ESI and MSI of a slot are rays from the BS along their ``(theta, phi)`` (``frames.bs_polar_to_enu``),
:data:`RAY_LENGTH_M` long, plus a sphere at the ESI range. A source that is not valid this slot deletes its
ray (``Marker.DELETE`` on the same namespace and id), so a viewer never shows a stale one.
"""

from __future__ import annotations

import functools
import math
import struct
from collections.abc import Sequence

import numpy as np
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Point, TransformStamped
from sensor_msgs.msg import CameraInfo
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import ImageMarker, Marker, MarkerArray

from . import frames
from .convert import _template, stamp_parts, stamp_to_msg

#: Length [m] at which beam cells are outlined: past the range of most flights of the default envelope
#: (config/scene_node.yaml: 20-90 m altitude, so 28-127 m at the FoV window's 45 deg elevation).
BEAM_MARKER_RANGE_M = 150.0
#: Length [m] of the VSI / ESI / MSI rays (the same as the beam cells, so a ray ends on its cell's outline).
RAY_LENGTH_M = BEAM_MARKER_RANGE_M
#: Depth [m] of the drawn camera frustum (the far rectangle, in the optical frame's z).
FRUSTUM_DEPTH_M = 150.0
#: Segments per cell edge in a beam outline (edges are curves in ENU: straight in spatial frequency); fewer for
#: the scanned beams (up to a few tens a slot: 24 points each, ~1 ms of CPU per slot for 30 beams).
CELL_EDGE_SAMPLES = 4
SCANNED_EDGE_SAMPLES = 2
#: Line widths [m] (Marker.scale.x of a LINE_LIST) and arrow sizes [m] (shaft, head diameter, head length).
SCANNED_LINE_M = 0.25
CHOSEN_LINE_M = 0.8
FRUSTUM_LINE_M = 0.4
RAY_ARROW_M = (0.8, 2.5, 5.0)
ESI_POINT_M = 4.0

#: Marker namespaces of the BS's MarkerArray (one marker each, id 0) and of the camera frustum.
NS_SCANNED, NS_CHOSEN, NS_VSI, NS_ESI, NS_MSI, NS_ESI_RANGE, NS_LABEL = (
    "scanned_beams", "chosen_beam", "vsi", "esi", "msi", "esi_range", "label")
NS_FRUSTUM = "camera_frustum"
NS_DETECTION_BOX = "detection"
#: Outline width [px] of the detection box on the image.
BOX_LINE_PX = 2.0
BS_NAMESPACES = (NS_SCANNED, NS_CHOSEN, NS_VSI, NS_ESI, NS_MSI, NS_ESI_RANGE, NS_LABEL)

#: Colours (r, g, b, a) of the markers (the layout docs/foxglove/ccisac.json names them in its legend).
COLOURS = {
    NS_SCANNED: (0.75, 0.75, 0.75, 0.6),
    "chosen_hit": (0.1, 0.9, 0.2, 1.0),
    "chosen_miss": (0.95, 0.2, 0.15, 1.0),
    NS_VSI: (0.2, 0.5, 1.0, 1.0),
    NS_ESI: (1.0, 0.6, 0.1, 1.0),
    NS_ESI_RANGE: (1.0, 0.6, 0.1, 1.0),
    NS_MSI: (0.8, 0.25, 0.9, 1.0),
    NS_LABEL: (1.0, 1.0, 1.0, 1.0),
    NS_FRUSTUM: (0.3, 0.9, 0.9, 0.8),
    NS_DETECTION_BOX: (0.1, 1.0, 0.2, 1.0),
}
#: Text height [m] of the slot label at the BS.
LABEL_HEIGHT_M = 6.0

#: A cell in spatial frequency: (psi_h_lo, psi_h_hi, psi_v_lo, psi_v_hi) [rad].
Cell = tuple[float, float, float, float]


# --- rotations -----------------------------------------------------------------------------------
def quaternion_from_matrix(rotation) -> tuple[float, float, float, float]:
    """3x3 rotation matrix -> unit quaternion ``(x, y, z, w)`` with ``w >= 0`` (Shepperd's method)."""
    r = np.asarray(rotation, dtype=float)
    if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise ValueError(f"rotation: expected a 3x3 rotation matrix, got {r.tolist()}")
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (r[j, i] + r[i, j]) / s
        v[k] = (r[k, i] + r[i, k]) / s
        q = (v[0], v[1], v[2], (r[k, j] - r[j, k]) / s)
    q = np.asarray(q) / np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return tuple(float(c) for c in q)


def matrix_from_quaternion(q_xyzw) -> np.ndarray:
    """Unit quaternion ``(x, y, z, w)`` -> 3x3 rotation matrix (normalised first; zero norm raises)."""
    q = np.asarray(q_xyzw, dtype=float).reshape(4)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n == 0.0:
        raise ValueError(f"quaternion: expected a non-zero finite (x, y, z, w), got {q.tolist()}")
    x, y, z, w = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


# --- transforms ----------------------------------------------------------------------------------
def transform_stamped(stamp_ns: int, parent: str, child: str, translation_m, rotation_xyzw) -> TransformStamped:
    """``parent -> child`` at ``stamp_ns`` [ns]: the child's origin [m] in ``parent`` and its rotation."""
    return _transform_msg(stamp_to_msg(int(stamp_ns)), parent, child, _transform_values(translation_m, rotation_xyzw))


def _transform_values(translation_m, rotation_xyzw) -> list[float]:
    """Translation [m] (3) and normalised rotation ``(x, y, z, w)`` (4) of a transform, checked."""
    t = np.asarray(translation_m, dtype=float).reshape(3)
    if not np.all(np.isfinite(t)):
        raise ValueError(f"translation_m: expected 3 finite values [m], got {t.tolist()}")
    q = np.asarray(rotation_xyzw, dtype=float).reshape(4)
    norm = float(np.linalg.norm(q))
    if not (math.isfinite(norm) and norm > 0.0):
        raise ValueError(f"rotation_xyzw: expected a non-zero finite quaternion (x, y, z, w), got {q.tolist()}")
    q = q / norm
    return [*(float(c) for c in t), *(float(c) for c in q)]


def _transform_msg(stamp, parent: str, child: str, v) -> TransformStamped:
    msg = TransformStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = parent
    msg.child_frame_id = child
    tr = msg.transform.translation
    tr.x, tr.y, tr.z = v[0:3]
    r = msg.transform.rotation
    r.x, r.y, r.z, r.w = v[3:7]
    return msg


def camera_transform(stamp_ns: int, position_enu_m, rotation_cam_from_enu) -> TransformStamped:
    """``bs_enu -> camera_optical`` of a pinhole camera: ``x_cam = R (p_enu - position)`` inverted (module doc)."""
    rot = np.asarray(rotation_cam_from_enu, dtype=float)
    return transform_stamped(stamp_ns, frames.BS_FRAME, frames.CAMERA_FRAME, position_enu_m,
                             quaternion_from_matrix(rot.T))


def uav_transform(stamp_ns: int, position_enu_m, attitude_xyzw) -> TransformStamped:
    """``bs_enu -> uav`` of the truth: position [m] in ``bs_enu`` and body attitude ``(x, y, z, w)``."""
    return transform_stamped(stamp_ns, frames.BS_FRAME, frames.UAV_FRAME, position_enu_m, attitude_xyzw)


def uav_transform_cdr(stamp_ns: int, position_enu_m, attitude_xyzw) -> bytes:
    """:func:`uav_transform`, serialised: the CDR bytes rclpy would publish, from a template
    (``convert.CdrTemplate``; docs/graph.md, "Per-message cost")."""
    t = _template("tf.uav", lambda stamp, v: _transform_msg(stamp, frames.BS_FRAME, frames.UAV_FRAME, v), 7)
    return t.cdr(int(stamp_ns), _transform_values(position_enu_m, attitude_xyzw))


def transform_matrix(msg: TransformStamped) -> np.ndarray:
    """4x4 homogeneous matrix (child -> parent) of a ``TransformStamped`` (or any object with its fields)."""
    tr, r = msg.transform.translation, msg.transform.rotation
    out = np.eye(4)
    out[:3, :3] = matrix_from_quaternion((r.x, r.y, r.z, r.w))
    out[:3, 3] = (tr.x, tr.y, tr.z)
    return out


def tf_message_class():
    """``tf2_msgs.msg.TFMessage`` where tf2_msgs is installed (any ROS 2 Jazzy install), else None.

    The PyPI wheels of this venv have no tf2_msgs, so the contract's transforms are ``TransformStamped``
    topics (:data:`ccisac_msgs_py.topics.TF_CAMERA`, ``TF_UAV``; Foxglove's 3-D panel reads them as transforms);
    where the class exists, the nodes also publish ``/tf`` and ``/tf_static`` for rviz and tf2 listeners.
    """
    from .topics import TF

    try:
        return TF.msg_class  # the type the contract names for /tf and /tf_static
    except (ImportError, AttributeError):
        return None


#: ``tf2_msgs/msg/TFMessage`` as its ``.msg`` text (the schema of ``/tf`` and ``/tf_static`` in a recording
#: where tf2_msgs is not installed: :mod:`ccisac_msgs_py.schemas` falls back to it).
TF_MESSAGE_MSG = "geometry_msgs/TransformStamped[] transforms\n"
#: CDR encapsulation header, little endian (plain CDR, options 0): what rclpy writes.
CDR_LE_HEADER = b"\x00\x01\x00\x00"


def tf_message_cdr(transforms: Sequence) -> bytes:
    """CDR bytes of a ``tf2_msgs/msg/TFMessage`` holding ``transforms`` (``TransformStamped`` or any object with
    its fields), the bytes rclpy would publish on ``/tf`` or ``/tf_static``.

    Hand-written because tf2_msgs has no PyPI wheel (no type support to serialise with here), and a recording's
    ``/tf`` must still be the type rviz, Foxglove and tf2 tools know. Layout (XCDR1, little endian; alignment
    relative to the first byte after the 4-byte encapsulation header): ``uint32`` count, then per transform
    ``int32 sec, uint32 nanosec, string frame_id, string child_frame_id`` (a string: ``uint32`` length
    including the NUL, the bytes, the NUL; 4-aligned), then 7 ``float64`` (translation x, y, z; rotation x, y,
    z, w; 8-aligned).
    """
    return _tf_records_cdr(
        (int(tf.header.stamp.sec), int(tf.header.stamp.nanosec), tf.header.frame_id, tf.child_frame_id,
         (tf.transform.translation.x, tf.transform.translation.y, tf.transform.translation.z,
          tf.transform.rotation.x, tf.transform.rotation.y, tf.transform.rotation.z, tf.transform.rotation.w))
        for tf in transforms)


def _tf_records_cdr(records) -> bytes:
    """``TFMessage`` CDR of ``(sec, nanosec, frame_id, child_frame_id, 7 float64)`` records (layout above)."""
    body = bytearray()

    def align(n: int) -> None:
        body.extend(b"\x00" * (-len(body) % n))

    def string(s: str) -> None:
        raw = s.encode("utf-8") + b"\x00"
        align(4)
        body.extend(struct.pack("<I", len(raw)))
        body.extend(raw)

    records = list(records)
    body.extend(struct.pack("<I", len(records)))
    for sec, nanosec, frame_id, child, values in records:
        align(4)
        body.extend(struct.pack("<iI", sec, nanosec))
        string(frame_id)
        string(child)
        align(8)
        body.extend(struct.pack("<7d", *values))
    return CDR_LE_HEADER + bytes(body)


def _cdr_string(data: bytes, at: int) -> tuple[str, int]:
    """A CDR string of ``data`` (relative to byte 4, after the encapsulation header) at body offset ``at``:
    (the text, the body offset after it); ValueError when it does not fit or is not NUL-terminated UTF-8."""
    at += -at % 4
    (n,) = struct.unpack_from("<I", data, 4 + at)
    end = 4 + at + 4 + n
    if n < 1 or end > len(data) or data[end - 1] != 0 or 0 in data[4 + at + 4:end - 1]:
        raise ValueError("string out of bounds or not NUL-terminated")
    return data[4 + at + 4:end - 1].decode("utf-8"), at + 4 + n


def tf_message_cdr_of_transform(data: bytes, msg_class=None) -> bytes:
    """``TFMessage`` CDR holding the one ``geometry_msgs/TransformStamped`` whose CDR bytes are ``data``: the bytes
    ``tf_message_cdr([deserialize_message(data, TransformStamped)])`` gives, read straight from the CDR (little
    endian, the exact layout) without building the Python message (the recorder's ``/tf``: docs/graph.md,
    "Per-message cost"); any other input goes the deserialising way, so it fails where that fails."""
    data = bytes(data)
    try:
        if data[:4] != CDR_LE_HEADER:
            raise ValueError("not little-endian plain CDR")
        sec, nanosec = struct.unpack_from("<iI", data, 4)
        frame_id, at = _cdr_string(data, 8)
        child, at = _cdr_string(data, at)
        at += -at % 8
        if 4 + at + 56 != len(data):
            raise ValueError("size")
        values = struct.unpack_from("<7d", data, 4 + at)
    except (ValueError, struct.error, UnicodeDecodeError):
        from rclpy.serialization import deserialize_message

        return tf_message_cdr([deserialize_message(data, msg_class or TransformStamped)])
    return _tf_records_cdr([(sec, nanosec, frame_id, child, values)])


# --- camera --------------------------------------------------------------------------------------
def camera_info(stamp_ns: int, width_px: int, height_px: int, intrinsics, frame_id: str = frames.CAMERA_FRAME,
                image_size_px: tuple[int, int] | None = None) -> CameraInfo:
    """``sensor_msgs/CameraInfo`` of an ideal pinhole camera (no distortion: ``plumb_bob``, D = 0, R = I).

    ``intrinsics``: K (3x3) [px] for a ``width_px`` x ``height_px`` image. ``image_size_px`` ``(W, H)``: the size
    of the image it is published with, when it differs (K is scaled by ``W / width_px``, ``H / height_px``).
    P = [K | 0] (monocular).
    """
    k = np.asarray(intrinsics, dtype=float)
    if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise ValueError(f"intrinsics: expected a 3x3 K with f_x, f_y > 0 [px], got {k.tolist()}")
    if width_px <= 0 or height_px <= 0:
        raise ValueError(f"image size: expected positive width and height [px], got {width_px}x{height_px}")
    w, h = (int(width_px), int(height_px)) if image_size_px is None else (int(image_size_px[0]), int(image_size_px[1]))
    if w <= 0 or h <= 0:
        raise ValueError(f"image_size_px: expected positive (W, H) [px], got {image_size_px}")
    k = np.diag([w / width_px, h / height_px, 1.0]) @ k
    msg = CameraInfo()
    msg.header.stamp = stamp_to_msg(int(stamp_ns))
    msg.header.frame_id = frame_id
    msg.width, msg.height = w, h
    msg.distortion_model = "plumb_bob"
    msg.d = [0.0] * 5
    msg.k = [float(v) for v in k.reshape(9)]
    msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    msg.p = [float(v) for v in np.hstack([k, np.zeros((3, 1))]).reshape(12)]
    return msg


def frustum_points(width_px: int, height_px: int, intrinsics, depth_m: float = FRUSTUM_DEPTH_M) -> np.ndarray:
    """The camera frustum as line segments in the optical frame [m], shape ``(16, 3)``: the four corner rays
    from the optical centre and the image rectangle at ``depth_m``."""
    k = np.asarray(intrinsics, dtype=float)
    corners_px = ((0.0, 0.0), (width_px, 0.0), (width_px, height_px), (0.0, height_px))
    far = [((u - k[0, 2]) / k[0, 0] * depth_m, (v - k[1, 2]) / k[1, 1] * depth_m, depth_m) for u, v in corners_px]
    segs = []
    for i, c in enumerate(far):
        segs += [(0.0, 0.0, 0.0), c, c, far[(i + 1) % 4]]
    return np.asarray(segs, dtype=float)


def frustum_markers(stamp_ns: int, width_px: int, height_px: int, intrinsics,
                    depth_m: float = FRUSTUM_DEPTH_M) -> MarkerArray:
    """The camera frustum as one LINE_LIST marker in ``camera_optical`` (placed by the camera transform)."""
    m = _marker(stamp_ns, frames.CAMERA_FRAME, NS_FRUSTUM, Marker.LINE_LIST, COLOURS[NS_FRUSTUM])
    m.scale.x = FRUSTUM_LINE_M
    m.points = _points(frustum_points(width_px, height_px, intrinsics, depth_m))
    return MarkerArray(markers=[m])


def detection_box_marker(stamp_ns: int, detected: bool, box_xywh, image_size_px: tuple[int, int],
                         frame_id: str = frames.CAMERA_FRAME) -> ImageMarker:
    """The detector's box (eq. (9): normalised ``[x_c, y_c, w, h]``) as a ``visualization_msgs/ImageMarker``
    POLYGON in pixels of a ``(W, H)`` image, for an image viewer's annotations; ``detected`` False removes it."""
    m = ImageMarker()
    m.header.stamp = stamp_to_msg(int(stamp_ns))
    m.header.frame_id = frame_id
    m.ns, m.id, m.type = NS_DETECTION_BOX, 0, ImageMarker.POLYGON
    if not detected:
        m.action = ImageMarker.REMOVE
        return m
    w_px, h_px = (float(v) for v in image_size_px)
    xc, yc, w, h = (float(v) for v in box_xywh)
    x0, x1, y0, y1 = (xc - w / 2) * w_px, (xc + w / 2) * w_px, (yc - h / 2) * h_px, (yc + h / 2) * h_px
    m.action = ImageMarker.ADD
    m.scale = BOX_LINE_PX
    r, g, b, a = COLOURS[NS_DETECTION_BOX]
    m.outline_color = ColorRGBA(r=r, g=g, b=b, a=a)
    m.points = [Point(x=x, y=y, z=0.0) for x, y in ((x0, y0), (x1, y0), (x1, y1), (x0, y1))]
    return m


# --- beams and rays ------------------------------------------------------------------------------
def directions_from_psi(psi_h_rad, psi_v_rad) -> np.ndarray:
    """Eq. (6) inverted on the array's southern side: ``(psi_h, psi_v)`` [rad] -> unit ENU directions ``(..., 3)``.

    Points with ``(psi_h/pi)^2 + (psi_v/pi)^2 > 1`` (no real direction) go to the horizon (module docstring).
    """
    u = np.asarray(psi_h_rad, dtype=float) / math.pi
    w = np.asarray(psi_v_rad, dtype=float) / math.pi
    u, w = np.broadcast_arrays(u, w)
    r = np.hypot(u, w)
    scale = np.where(r > 1.0, 1.0 / np.where(r > 0, r, 1.0), 1.0)
    u, w = u * scale, w * scale
    north = -np.sqrt(np.clip(1.0 - u * u - w * w, 0.0, 1.0))
    return np.stack([u, north, w], axis=-1)


def cell_from_centre(centre_psi: Sequence[float], width_psi: float) -> Cell:
    """The cell ``(h_lo, h_hi, v_lo, v_hi)`` [rad] of a beam with centre ``(psi_h, psi_v)`` and width [rad]."""
    ch, cv = (float(c) for c in centre_psi)
    half = 0.5 * float(width_psi)
    return ch - half, ch + half, cv - half, cv + half


def cell_segments(cells, range_m: float = BEAM_MARKER_RANGE_M, samples: int = CELL_EDGE_SAMPLES) -> np.ndarray:
    """Cells as thin pyramids from the BS, line segments in ``bs_enu`` [m].

    ``cells``: one cell ``(h_lo, h_hi, v_lo, v_hi)`` [rad] or ``(n, 4)`` of them. Per cell ``8 + 8 samples``
    points (segment ends, LINE_LIST order): the four corner rays from the BS, then the outline at ``range_m``
    (``samples`` segments per edge). Shape ``(8 + 8 samples, 3)`` for one cell, ``(n, 8 + 8 samples, 3)`` for n.
    """
    c = np.asarray(cells, dtype=float)
    one = c.ndim == 1
    c = c.reshape(-1, 4)
    if c.size and not (np.all(c[:, 0] < c[:, 1]) and np.all(c[:, 2] < c[:, 3])):
        raise ValueError(f"cells: expected psi_h_lo < psi_h_hi and psi_v_lo < psi_v_hi [rad], got {c.tolist()}")
    h_lo, h_hi, v_lo, v_hi = c.T[:, :, None]  # (n, 1) each
    # the outline walks lo/lo -> hi/lo -> hi/hi -> lo/hi -> lo/lo, samples + 1 points per edge
    t = np.linspace(0.0, 1.0, samples + 1)[None, :]
    ring_h = np.concatenate([h_lo + t * (h_hi - h_lo), h_hi + 0 * t, h_hi - t * (h_hi - h_lo), h_lo + 0 * t], axis=1)
    ring_v = np.concatenate([v_lo + 0 * t, v_lo + t * (v_hi - v_lo), v_hi + 0 * t, v_hi - t * (v_hi - v_lo)], axis=1)
    ring = range_m * directions_from_psi(ring_h, ring_v).reshape(len(c), 4, samples + 1, 3)
    tips = ring[:, :, 0, :]  # the four corners
    rays = np.stack([np.zeros_like(tips), tips], axis=2).reshape(len(c), 8, 3)
    edges = np.stack([ring[:, :, :-1, :], ring[:, :, 1:, :]], axis=3).reshape(len(c), 8 * samples, 3)
    out = np.concatenate([rays, edges], axis=1)
    return out[0] if one else out


def ray_points(theta_rad: float, phi_rad: float, length_m: float = RAY_LENGTH_M) -> np.ndarray:
    """A ray from the BS along ``(theta, phi)`` [rad] (``frames`` convention), ``(2, 3)`` [m] in ``bs_enu``."""
    tip = frames.bs_polar_to_enu(theta_rad, phi_rad, length_m)
    return np.stack([np.zeros(3), tip])


def slot_markers(stamp_ns: int, scanned: Sequence[Cell], chosen: Cell | None, hit: bool, *,
                 vsi: tuple[float, float] | None = None, esi: tuple[float, float, float] | None = None,
                 msi: tuple[float, float] | None = None, label: str = "",
                 range_m: float = BEAM_MARKER_RANGE_M) -> MarkerArray:
    """The BS's markers of one sensing slot, in ``bs_enu``, stamped ``stamp_ns`` (the frame's capture time).

    ``scanned``: the cells of the beams illuminated this slot (in scan order); ``chosen``: the decision's cell
    (green when ``hit``, red otherwise; None deletes it); ``vsi`` / ``msi``: ``(theta, phi)`` [rad],
    ``esi``: ``(theta, phi, range_m)`` [rad, rad, m], each None when not valid this slot (its ray is deleted).
    One marker per namespace of :data:`BS_NAMESPACES`, id 0, so each slot replaces the last one's.
    """
    out: list[Marker] = []
    for spec in _slot_marker_specs(scanned, chosen, hit, vsi, esi, msi, label, range_m):
        m = _marker(stamp_ns, frames.BS_FRAME, spec.ns, spec.kind, spec.rgba)
        m.action = spec.action
        m.scale.x, m.scale.y, m.scale.z = spec.scale
        m.pose.position.x, m.pose.position.y, m.pose.position.z = spec.position
        if spec.points is not None:
            m.points = _points(spec.points)
        m.text = spec.text
        out.append(m)
    return MarkerArray(markers=out)


def slot_markers_cdr(stamp_ns: int, scanned: Sequence[Cell], chosen: Cell | None, hit: bool, *,
                     vsi: tuple[float, float] | None = None, esi: tuple[float, float, float] | None = None,
                     msi: tuple[float, float] | None = None, label: str = "",
                     range_m: float = BEAM_MARKER_RANGE_M) -> bytes:
    """:func:`slot_markers`, serialised: the CDR bytes ``serialize_message`` gives for that MarkerArray, written
    from the same marker values without building the Python message (points straight from their float64
    array; docs/graph.md, "Per-message cost")."""
    sec, nanosec = stamp_parts(int(stamp_ns))
    specs = _slot_marker_specs(scanned, chosen, hit, vsi, esi, msi, label, range_m, cells_as_bytes=True)
    w = _CdrWriter()
    w.u32(len(specs))
    for spec in specs:
        _marker_cdr(w, sec, nanosec, frames.BS_FRAME, spec)
    return w.bytes()


class _MarkerSpec:
    """The values of one slot marker that vary (the rest are :func:`_marker`'s)."""

    __slots__ = ("ns", "kind", "rgba", "action", "scale", "position", "points", "text")

    def __init__(self, ns: str, kind: int, rgba):
        self.ns, self.kind, self.rgba = ns, kind, rgba
        self.action = Marker.ADD
        self.scale = (0.0, 0.0, 0.0)
        self.position = (0.0, 0.0, 0.0)
        self.points = None  # (n, 3) [m], or (n, float64 bytes) of cached cells
        self.text = ""


#: Cells whose segment bytes are kept (:func:`_cell_cdr_points`): a flight scans and tracks a few hundred beams.
CELL_CACHE_SIZE = 4096


@functools.lru_cache(maxsize=CELL_CACHE_SIZE)
def _cell_cdr_points(cell: Cell, range_m: float, samples: int) -> bytes:
    """The little-endian float64 bytes of ``cell_segments(cell, range_m, samples)`` (a pure function of the cell:
    the same beam scanned again costs a look-up)."""
    return np.ascontiguousarray(cell_segments(cell, range_m, samples), dtype="<f8").tobytes()


def _cells_cdr_points(cells, range_m: float, samples: int) -> tuple[int, bytes]:
    """(points, float64 bytes) of the segments of ``cells`` in order: ``cell_segments(cells).reshape(-1, 3)``."""
    parts = [_cell_cdr_points(tuple(float(c) for c in cell), float(range_m), samples) for cell in cells]
    return len(parts) * (8 + 8 * samples), b"".join(parts)


def _slot_marker_specs(scanned, chosen, hit, vsi, esi, msi, label, range_m,
                       cells_as_bytes: bool = False) -> list[_MarkerSpec]:
    """The markers of :func:`slot_markers` as values, in :data:`BS_NAMESPACES` order (the beam cells' points as
    ``(count, float64 bytes)`` with ``cells_as_bytes``, for :func:`slot_markers_cdr`)."""
    out: list[_MarkerSpec] = []
    m = _MarkerSpec(NS_SCANNED, Marker.LINE_LIST, COLOURS[NS_SCANNED])
    if scanned:
        m.scale = (SCANNED_LINE_M, 0.0, 0.0)
        m.points = (_cells_cdr_points(scanned, range_m, SCANNED_EDGE_SAMPLES) if cells_as_bytes else
                    cell_segments(scanned, range_m, SCANNED_EDGE_SAMPLES).reshape(-1, 3))
    else:
        m.action = Marker.DELETE
    out.append(m)
    m = _MarkerSpec(NS_CHOSEN, Marker.LINE_LIST, COLOURS["chosen_hit" if hit else "chosen_miss"])
    if chosen is not None:
        m.scale = (CHOSEN_LINE_M, 0.0, 0.0)
        m.points = (_cells_cdr_points([chosen], range_m, CELL_EDGE_SAMPLES) if cells_as_bytes else
                    cell_segments(chosen, range_m))
    else:
        m.action = Marker.DELETE
    out.append(m)
    for ns, angles in ((NS_VSI, vsi), (NS_ESI, esi), (NS_MSI, msi)):
        m = _MarkerSpec(ns, Marker.ARROW, COLOURS[ns])
        if angles is not None:
            m.scale = RAY_ARROW_M
            m.points = ray_points(angles[0], angles[1], RAY_LENGTH_M)
        else:
            m.action = Marker.DELETE
        out.append(m)
    m = _MarkerSpec(NS_ESI_RANGE, Marker.SPHERE, COLOURS[NS_ESI_RANGE])
    if esi is not None and esi[2] > 0:
        m.scale = (ESI_POINT_M, ESI_POINT_M, ESI_POINT_M)
        m.position = tuple(float(c) for c in frames.bs_polar_to_enu(esi[0], esi[1], esi[2]))
    else:
        m.action = Marker.DELETE
    out.append(m)
    m = _MarkerSpec(NS_LABEL, Marker.TEXT_VIEW_FACING, COLOURS[NS_LABEL])
    m.scale = (0.0, 0.0, LABEL_HEIGHT_M)
    m.position = (0.0, 0.0, -LABEL_HEIGHT_M)
    m.text = label
    if not label:
        m.action = Marker.DELETE
    out.append(m)
    return out


class _CdrWriter:
    """Plain little-endian CDR (XCDR1) into a bytearray; alignment relative to the byte after the 4-byte
    encapsulation header, as Fast-CDR aligns (module :func:`tf_message_cdr`)."""

    __slots__ = ("buf",)

    def __init__(self):
        self.buf = bytearray()

    def align(self, n: int) -> None:
        pad = -len(self.buf) % n
        if pad:
            self.buf.extend(b"\x00" * pad)

    def u32(self, v: int) -> None:
        self.align(4)
        self.buf.extend(_U32.pack(v))

    def string(self, s: str) -> None:
        raw = s.encode("utf-8")
        self.align(4)
        self.buf.extend(_U32.pack(len(raw) + 1))
        self.buf.extend(raw)
        self.buf.append(0)

    def bytes(self) -> bytes:
        return CDR_LE_HEADER + bytes(self.buf)


_U32 = struct.Struct("<I")
_I32X3 = struct.Struct("<3i")
_STAMP = struct.Struct("<iI")
_STAMP_WIRE = struct.Struct("<II")
_POSE_SCALE = struct.Struct("<10d")
_RGBA_LIFETIME_LOCKED = struct.Struct("<4fiI?")
#: ``colors`` (empty), ``texture_resource`` (""), ``texture`` (CompressedImage: stamp 0, frame_id "", format "",
#: data empty) and ``uv_coordinates`` (empty) of a Marker: 4-byte items, so their bytes do not depend on alignment.
_MARKER_MIDDLE = (_U32.pack(0) + _U32.pack(1) + b"\x00\x00\x00\x00" + _STAMP.pack(0, 0) + _U32.pack(1)
                  + b"\x00\x00\x00\x00" + _U32.pack(1) + b"\x00\x00\x00\x00" + _U32.pack(0) + _U32.pack(0))


def _marker_cdr(w: _CdrWriter, sec: int, nanosec: int, frame_id: str, spec: _MarkerSpec) -> None:
    """One ``visualization_msgs/Marker`` of :func:`_marker` + ``spec`` (field order of Marker.msg)."""
    w.align(4)
    w.buf.extend(_STAMP_WIRE.pack(sec, nanosec))  # convert.stamp_parts
    w.string(frame_id)
    w.string(spec.ns)
    w.align(4)
    w.buf.extend(_I32X3.pack(0, spec.kind, spec.action))
    w.align(8)
    w.buf.extend(_POSE_SCALE.pack(*spec.position, 0.0, 0.0, 0.0, 1.0, *spec.scale))
    r, g, b, a = (float(c) for c in spec.rgba)
    w.buf.extend(_RGBA_LIFETIME_LOCKED.pack(r, g, b, a, 0, 0, False))
    pts = spec.points
    if isinstance(pts, tuple):  # (count, float64 bytes) of cached cells
        n, raw = pts
    else:
        n = 0 if pts is None else len(pts)
        raw = b"" if pts is None else np.ascontiguousarray(pts, dtype="<f8").tobytes()
    w.u32(n)
    if n:
        w.align(8)
        w.buf.extend(raw)
    w.align(4)
    w.buf.extend(_MARKER_MIDDLE)
    w.string(spec.text)
    w.string("")  # mesh_resource
    w.string("")  # mesh_file.filename
    w.u32(0)  # mesh_file.data
    w.buf.append(0)  # mesh_use_embedded_materials


def marker_segments(marker) -> np.ndarray:
    """The points of a marker (``(n, 3)`` [m], its own frame), e.g. a recorded LINE_LIST's segment ends."""
    return np.asarray([(p.x, p.y, p.z) for p in marker.points], dtype=float).reshape(-1, 3)


# --- helpers -------------------------------------------------------------------------------------
def _marker(stamp_ns: int, frame_id: str, ns: str, kind: int, rgba) -> Marker:
    m = Marker()
    m.header.stamp = stamp_to_msg(int(stamp_ns))
    m.header.frame_id = frame_id
    m.ns, m.id, m.type, m.action = ns, 0, kind, Marker.ADD
    m.pose.orientation.w = 1.0
    m.color = ColorRGBA(r=float(rgba[0]), g=float(rgba[1]), b=float(rgba[2]), a=float(rgba[3]))
    m.lifetime = Duration(sec=0, nanosec=0)  # until replaced by the next slot's marker of this namespace
    m.frame_locked = False
    return m


def _points(arr) -> list[Point]:
    return [Point(x=x, y=y, z=z) for x, y, z in np.asarray(arr, dtype=float).tolist()]
