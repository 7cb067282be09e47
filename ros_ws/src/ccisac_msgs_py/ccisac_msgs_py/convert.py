"""Domain objects <-> common_interfaces messages, with validation in both directions.

Message choices (common_interfaces has no detection, bearing or radar types, and an
ament_python package cannot generate custom interfaces):

* ``UAVTruth`` -> ``nav_msgs/Odometry`` (frame ``bs_enu``, child ``uav``; REP 105: the
  twist is in the child frame, so the ENU velocity is rotated into the body frame)
  plus a camera-side record on ``/ccisac/truth/camera``.
* ``Crop`` and full frames -> ``sensor_msgs/Image`` (``rgb8``).
* Scalar records (detection, camera truth, VSI, ESI, MSI, beam decision, resources)
  -> ``sensor_msgs/JointState`` used as a *stamped named record*: ``name`` lists the
  fields, each with its unit (``theta_rad``), and ``position`` holds the values.
  It is the one stamped common_interfaces type that carries labelled float64 values,
  so ``ros2 topic echo`` shows each value beside its name, Foxglove plots
  ``/ccisac/vsi.position[1]`` and shows the names, and no JSON hides in a string.
  ``velocity`` and ``effort`` hold NaN ("not applicable"), one per field: JointState
  allows them empty, but Fast-CDR pads an empty float64 sequence and the ``rosbags``
  reader then rejects the message as mis-sized (the quirk behind ros2/rosbag2#1025 and
  PlotJuggler#927); filled arrays decode everywhere. Decoding checks the names exactly, so a
  message with the wrong content on the right topic is rejected, not misread.
  Booleans and enums travel as 0/1 and their integer codes (``types.Phase`` etc.).

Every header stamp is the capture time of the camera frame the object belongs to.
Every ``*_from_msg`` raises :class:`~ccisac_msgs_py.types.ContractError` naming the
field and what was expected.
"""

from __future__ import annotations

import math
import struct

import numpy as np
from builtin_interfaces.msg import Time
from nav_msgs.msg import Odometry
from sensor_msgs.msg import Image, JointState

from . import frames
from .types import (
    ESI,
    MSI,
    VSI,
    BeamDecision,
    ContractError,
    Crop,
    Detection,
    SlotResources,
    UAVTruth,
)

NS_PER_S = 1_000_000_000

# ---------------------------------------------------------------------------------------
# stamps


def stamp_to_msg(stamp_ns: int) -> Time:
    """Nanoseconds -> ``builtin_interfaces/Time``."""
    if stamp_ns < 0:
        raise ContractError(f"stamp_ns: expected >= 0, got {stamp_ns}")
    return Time(sec=int(stamp_ns // NS_PER_S), nanosec=int(stamp_ns % NS_PER_S))


def stamp_parts(stamp_ns: int) -> tuple[int, int]:
    """Nanoseconds -> the ``(sec, nanosec)`` words of a ``builtin_interfaces/Time`` on the wire, as
    ``serialize_message(stamp_to_msg(stamp_ns))`` writes them: checked as :func:`stamp_to_msg` is, and ``sec``
    taken modulo 2**32 as rclpy's conversion to the int32 field does (pack both as ``<II``)."""
    if stamp_ns < 0:
        raise ContractError(f"stamp_ns: expected >= 0, got {stamp_ns}")
    sec, nsec = divmod(int(stamp_ns), NS_PER_S)
    return sec & 0xFFFF_FFFF, nsec


def stamp_from_msg(stamp: Time) -> int:
    """``builtin_interfaces/Time`` -> nanoseconds (rejects negative times)."""
    if stamp.sec < 0:
        raise ContractError(f"header.stamp.sec: expected >= 0, got {stamp.sec}")
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


# ---------------------------------------------------------------------------------------
# CDR templates: the serialised message of a fixed layout, patched in place (docs/graph.md, "Per-message cost")

#: Sentinel ``(sec, nanosec)`` and float64 values a template is built with, then searched for in its bytes.
_SENTINEL_STAMP = (0x5EC0DE01, 0x0ACE1234)


def _sentinel(i: int) -> float:
    """The i-th sentinel float64 (about 1.35, an unlikely bit pattern: found once in a template's bytes)."""
    return struct.unpack("<d", struct.pack("<Q", 0x3FF5_A5C3_0000_0001 + (i << 20)))[0]


class CdrTemplate:
    """The CDR bytes of a message whose layout is fixed (constant strings and sequence lengths), with the offsets
    of its header stamp and of its variable float64 fields, so that one message of that layout is serialised by
    copying the bytes and packing the values in place: the message ``rclpy.serialization.serialize_message``
    gives, field for field (the template *is* its output, with the sentinels replaced and its padding bytes, which
    Fast-CDR leaves uninitialised, zeroed: :func:`_zero_padded`), at a fraction of the CPU of building the Python
    message and converting it (bench/message_bench.py).

    ``build(stamp_msg, values)``: the message, the usual way, of a ``builtin_interfaces/Time`` and ``n_values``
    float64 values; it is called once, with sentinels, and every sentinel must appear exactly once in the bytes.
    """

    def __init__(self, build, n_values: int):
        from rclpy.serialization import serialize_message

        values = [_sentinel(i) for i in range(n_values)]
        msg = build(Time(sec=_SENTINEL_STAMP[0], nanosec=_SENTINEL_STAMP[1]), values)
        base = _zero_padded(msg, serialize_message(msg))
        self.stamp_offset = self._find(base, struct.pack("<iI", *_SENTINEL_STAMP), "header stamp")
        offsets = [self._find(base, struct.pack("<d", v), f"value {i}") for i, v in enumerate(values)]
        # contiguous runs of values: one struct.pack_into each
        self.runs: list[tuple[int, int, int, struct.Struct]] = []  # (offset, first value, count, packer)
        i = 0
        while i < n_values:
            j = i + 1
            while j < n_values and offsets[j] == offsets[j - 1] + 8:
                j += 1
            self.runs.append((offsets[i], i, j - i, struct.Struct(f"<{j - i}d")))
            i = j
        self.base = bytes(base)
        self._stamp = struct.Struct("<II")  # stamp_parts
        self.n_values = n_values

    @staticmethod
    def _find(base: bytes, pattern: bytes, what: str) -> int:
        at = base.find(pattern)
        if at < 0 or base.find(pattern, at + 1) >= 0:
            raise RuntimeError(f"CdrTemplate: the {what} sentinel is not found exactly once in the message")
        return at

    def cdr(self, stamp_ns: int, values) -> bytes:
        """The CDR bytes of the message stamped ``stamp_ns`` [ns] holding ``values`` (``n_values`` float64)."""
        buf = bytearray(self.base)
        self._stamp.pack_into(buf, self.stamp_offset, *stamp_parts(stamp_ns))
        vals = [float(v) for v in values]
        if len(vals) != self.n_values:
            raise ValueError(f"CdrTemplate: expected {self.n_values} values, got {len(vals)}")
        for off, first, n, packer in self.runs:
            packer.pack_into(buf, off, *vals[first:first + n])
        return bytes(buf)


#: CDR primitive -> (struct code, size = alignment [bytes]) (``get_fields_and_field_types`` names).
_CDR_PRIMITIVES = {
    "double": ("d", 8), "float": ("f", 4), "int64": ("q", 8), "uint64": ("Q", 8), "int32": ("i", 4),
    "uint32": ("I", 4), "int16": ("h", 2), "uint16": ("H", 2), "int8": ("b", 1), "uint8": ("B", 1),
    "octet": ("B", 1), "char": ("B", 1), "boolean": ("?", 1),
}


def _cdr_plain(msg) -> bytes:
    """Little-endian plain CDR of a ROS message written field by field with zero padding (strings, primitives,
    fixed arrays, sequences and nested messages: what the templates' messages hold)."""
    buf = bytearray()

    def align(n: int) -> None:
        buf.extend(b"\x00" * (-len(buf) % n))

    def prim(code: str, size: int, vals) -> None:
        align(size)
        buf.extend(struct.pack(f"<{len(vals)}{code}", *vals))

    def value(typ: str, v) -> None:
        if typ in _CDR_PRIMITIVES:
            prim(*_CDR_PRIMITIVES[typ], [v])
        elif typ == "string":
            raw = v.encode("utf-8") + b"\x00"
            prim("I", 4, [len(raw)])
            buf.extend(raw)
        elif typ.startswith("sequence<"):
            inner = typ[len("sequence<"):-1]
            prim("I", 4, [len(v)])
            many(inner, v)
        elif typ.endswith("]"):
            many(typ[:typ.index("[")], v)
        else:
            message(v)

    def many(inner: str, vs) -> None:
        if inner in _CDR_PRIMITIVES:
            prim(*_CDR_PRIMITIVES[inner], list(vs))
        else:
            for x in vs:
                value(inner, x)

    def message(m) -> None:
        for name, typ in m.get_fields_and_field_types().items():
            value(typ, getattr(m, name))

    message(msg)
    return b"\x00\x01\x00\x00" + bytes(buf)


def _zero_padded(msg, ref: bytes) -> bytes:
    """``ref`` (rclpy's CDR of ``msg``) with its padding bytes zeroed: :func:`_cdr_plain`, used where it is ``ref``
    but for bytes that are zero in it (then every difference is padding: the two decode alike), else ``ref``.
    Fast-CDR leaves padding uninitialised, so without this two runs' templates would differ there."""
    own = _cdr_plain(msg)
    if len(own) == len(ref) and all(o == r or o == 0 for o, r in zip(own, ref)):
        from rclpy.serialization import deserialize_message

        if repr(deserialize_message(own, type(msg))) == repr(deserialize_message(ref, type(msg))):
            return own
    return ref


_TEMPLATES: dict[str, CdrTemplate] = {}


def _template(key: str, build, n_values: int) -> CdrTemplate:
    """The template of ``key``, built on first use (rclpy's serialiser is needed only then)."""
    t = _TEMPLATES.get(key)
    if t is None:
        t = _TEMPLATES[key] = CdrTemplate(build, n_values)
    return t


# ---------------------------------------------------------------------------------------
# stamped named records (JointState)

#: Field names of each record, in order (units in the names; flags are 0/1).
RECORD_FIELDS: dict[str, tuple[str, ...]] = {
    "truth_camera": ("in_view", "x_c", "y_c", "w", "h", "visible_fraction", "flight_id", "frame_index"),
    "detection": ("detected", "x_c", "y_c", "w", "h", "score"),
    "vsi": ("valid", "theta_rad", "phi_rad", "score"),
    "esi": ("valid", "theta_rad", "phi_rad", "radial_velocity_mps", "range_m", "snr_db"),
    "msi": ("valid", "method", "theta_rad", "phi_rad", "fallback"),
    "beam": ("level", "m_h", "m_v", "beams_scanned", "phase", "hit", "stage"),
    "resources": (
        "beams",
        "t_sens_paper_ms",
        "t_comm_paper_ms",
        "t_sens_fr2_ms",
        "t_comm_fr2_ms",
        "half_frames_fr2",
    ),
}

#: Header frame id of each record.
RECORD_FRAMES: dict[str, str] = {
    "truth_camera": frames.CAMERA_FRAME,
    "detection": frames.CAMERA_FRAME,
    "vsi": frames.BS_FRAME,
    "esi": frames.BS_FRAME,
    "msi": frames.BS_FRAME,
    "beam": frames.BS_FRAME,
    "resources": frames.BS_FRAME,
}


_NOT_APPLICABLE = {n: [math.nan] * n for n in {len(f) for f in RECORD_FIELDS.values()}}


def _record_to_msg(kind: str, stamp_ns: int, values: dict) -> JointState:
    names = RECORD_FIELDS[kind]
    return _record_msg(kind, stamp_to_msg(stamp_ns), [float(values[n]) for n in names])


def _record_msg(kind: str, stamp: Time, position: list) -> JointState:
    names = RECORD_FIELDS[kind]
    msg = JointState()
    msg.header.stamp = stamp
    msg.header.frame_id = RECORD_FRAMES[kind]
    msg.name = list(names)
    msg.position = position
    msg.velocity = _NOT_APPLICABLE[len(names)]
    msg.effort = _NOT_APPLICABLE[len(names)]
    return msg


def record_cdr(kind: str, stamp_ns: int, values: dict) -> bytes:
    """The CDR bytes of the record ``kind`` (:data:`RECORD_FIELDS`): the message
    ``serialize_message(_record_to_msg(kind, stamp_ns, values))`` holds, from its template (what the nodes
    publish; :class:`CdrTemplate`)."""
    names = RECORD_FIELDS[kind]
    t = _template(f"record.{kind}", lambda stamp, pos: _record_msg(kind, stamp, pos), len(names))
    return t.cdr(stamp_ns, [values[n] for n in names])


def _record_from_msg(kind: str, msg) -> tuple[int, dict]:
    if not isinstance(msg, JointState):
        raise ContractError(f"{kind}: expected a sensor_msgs/JointState record, got {type(msg).__name__}")
    names = RECORD_FIELDS[kind]
    if tuple(msg.name) != names:
        raise ContractError(f"{kind}: expected fields {list(names)}, got {list(msg.name)}")
    if len(msg.position) != len(names):
        raise ContractError(f"{kind}: expected {len(names)} values in position, got {len(msg.position)}")
    for extra in ("velocity", "effort"):
        if len(getattr(msg, extra)) not in (0, len(names)):
            raise ContractError(
                f"{kind}: expected {extra} empty or of length {len(names)}, got {len(getattr(msg, extra))}"
            )
    if msg.header.frame_id != RECORD_FRAMES[kind]:
        raise ContractError(f"{kind}: expected header.frame_id {RECORD_FRAMES[kind]!r}, got {msg.header.frame_id!r}")
    values = {}
    for n, v in zip(names, msg.position):
        if not math.isfinite(v):
            raise ContractError(f"{kind}.{n}: expected a finite number, got {v}")
        values[n] = v
    return stamp_from_msg(msg.header.stamp), values


def _flag(kind: str, name: str, v: float) -> bool:
    if v not in (0.0, 1.0):
        raise ContractError(f"{kind}.{name}: expected 0 or 1, got {v}")
    return v == 1.0


def detection_to_msg(det: Detection) -> JointState:
    return _record_to_msg("detection", det.stamp_ns, {**det.__dict__, "detected": det.detected})


def detection_from_msg(msg: JointState) -> Detection:
    stamp, v = _record_from_msg("detection", msg)
    return Detection(
        stamp_ns=stamp,
        detected=_flag("detection", "detected", v["detected"]),
        x_c=v["x_c"],
        y_c=v["y_c"],
        w=v["w"],
        h=v["h"],
        score=v["score"],
    )


def vsi_to_msg(vsi: VSI) -> JointState:
    return _record_to_msg("vsi", vsi.stamp_ns, vsi.__dict__)


def vsi_to_cdr(vsi: VSI) -> bytes:
    """:func:`vsi_to_msg`, serialised (the bytes rclpy would publish; :func:`record_cdr`)."""
    return record_cdr("vsi", vsi.stamp_ns, vsi.__dict__)


def vsi_from_msg(msg: JointState) -> VSI:
    stamp, v = _record_from_msg("vsi", msg)
    return VSI(
        stamp_ns=stamp,
        valid=_flag("vsi", "valid", v["valid"]),
        theta_rad=v["theta_rad"],
        phi_rad=v["phi_rad"],
        score=v["score"],
    )


def esi_to_msg(esi: ESI) -> JointState:
    return _record_to_msg("esi", esi.stamp_ns, esi.__dict__)


def esi_to_cdr(esi: ESI) -> bytes:
    """:func:`esi_to_msg`, serialised (:func:`record_cdr`)."""
    return record_cdr("esi", esi.stamp_ns, esi.__dict__)


def esi_from_msg(msg: JointState) -> ESI:
    stamp, v = _record_from_msg("esi", msg)
    return ESI(
        stamp_ns=stamp,
        valid=_flag("esi", "valid", v["valid"]),
        theta_rad=v["theta_rad"],
        phi_rad=v["phi_rad"],
        radial_velocity_mps=v["radial_velocity_mps"],
        range_m=v["range_m"],
        snr_db=v["snr_db"],
    )


def msi_to_msg(msi: MSI) -> JointState:
    return _record_to_msg("msi", msi.stamp_ns, {**msi.__dict__, "method": int(msi.method)})


def msi_to_cdr(msi: MSI) -> bytes:
    """:func:`msi_to_msg`, serialised (:func:`record_cdr`)."""
    return record_cdr("msi", msi.stamp_ns, {**msi.__dict__, "method": int(msi.method)})


def msi_from_msg(msg: JointState) -> MSI:
    stamp, v = _record_from_msg("msi", msg)
    return MSI(
        stamp_ns=stamp,
        valid=_flag("msi", "valid", v["valid"]),
        method=v["method"],
        theta_rad=v["theta_rad"],
        phi_rad=v["phi_rad"],
        fallback=_flag("msi", "fallback", v["fallback"]),
    )


def beam_to_msg(beam: BeamDecision) -> JointState:
    return _record_to_msg("beam", beam.stamp_ns, {**beam.__dict__, "phase": int(beam.phase), "stage": int(beam.stage)})


def beam_to_cdr(beam: BeamDecision) -> bytes:
    """:func:`beam_to_msg`, serialised (:func:`record_cdr`)."""
    return record_cdr("beam", beam.stamp_ns, {**beam.__dict__, "phase": int(beam.phase), "stage": int(beam.stage)})


def beam_from_msg(msg: JointState) -> BeamDecision:
    stamp, v = _record_from_msg("beam", msg)
    return BeamDecision(
        stamp_ns=stamp,
        level=v["level"],
        m_h=v["m_h"],
        m_v=v["m_v"],
        beams_scanned=v["beams_scanned"],
        phase=v["phase"],
        hit=_flag("beam", "hit", v["hit"]),
        stage=v["stage"],
    )


def resources_to_msg(res: SlotResources) -> JointState:
    return _record_to_msg("resources", res.stamp_ns, res.__dict__)


def resources_to_cdr(res: SlotResources) -> bytes:
    """:func:`resources_to_msg`, serialised (:func:`record_cdr`)."""
    return record_cdr("resources", res.stamp_ns, res.__dict__)


def resources_from_msg(msg: JointState) -> SlotResources:
    stamp, v = _record_from_msg("resources", msg)
    return SlotResources(stamp_ns=stamp, **{k: v[k] for k in RECORD_FIELDS["resources"]})


# ---------------------------------------------------------------------------------------
# ground truth: Odometry + camera record


def _rotate(q_xyzw, vec, inverse: bool = False) -> tuple[float, float, float]:
    """Rotate ``vec`` by unit quaternion ``q`` (body -> world), or by its inverse: ``v + w t + u x t`` with
    ``t = 2 u x v``. Scalar float64 arithmetic in the order ``numpy.cross`` evaluates it (the same bits as the
    array form, a tenth of its CPU: docs/graph.md, "Per-message cost")."""
    x, y, z, w = (float(c) for c in q_xyzw)
    if inverse:
        x, y, z = -x, -y, -z
    v0, v1, v2 = (float(c) for c in vec)
    c0, c1, c2 = y * v2 - z * v1, z * v0 - x * v2, x * v1 - y * v0
    t0, t1, t2 = 2.0 * c0, 2.0 * c1, 2.0 * c2
    return (v0 + w * t0 + (y * t2 - z * t1), v1 + w * t1 + (z * t0 - x * t2), v2 + w * t2 + (x * t1 - y * t0))


def truth_to_msgs(truth: UAVTruth) -> tuple[Odometry, JointState]:
    """UAVTruth -> (``/ccisac/truth`` Odometry, ``/ccisac/truth/camera`` record)."""
    odom = _odometry_msg(stamp_to_msg(truth.stamp_ns), _odometry_values(truth))
    cam = _record_msg("truth_camera", stamp_to_msg(truth.stamp_ns), _truth_camera_values(truth))
    return odom, cam


def _odometry_values(truth: UAVTruth) -> list:
    """The variable float64 fields of the truth's Odometry: position (3), attitude (4), body-frame velocity (3)."""
    vb = _rotate(truth.attitude_xyzw, truth.velocity_enu_mps, inverse=True)
    return [*truth.position_enu_m, *truth.attitude_xyzw, *(float(c) for c in vb)]


def _odometry_msg(stamp: Time, v: list) -> Odometry:
    odom = Odometry()
    odom.header.stamp = stamp
    odom.header.frame_id = frames.BS_FRAME
    odom.child_frame_id = frames.UAV_FRAME
    p = odom.pose.pose.position
    p.x, p.y, p.z = v[0:3]
    o = odom.pose.pose.orientation
    o.x, o.y, o.z, o.w = v[3:7]
    lin = odom.twist.twist.linear
    lin.x, lin.y, lin.z = v[7:10]
    return odom


def _truth_camera_values(truth: UAVTruth) -> list:
    xc, yc, w, h = truth.box_xywh
    return [float(c) for c in (truth.in_view, xc, yc, w, h, truth.visible_fraction, truth.flight_id,
                               truth.frame_index)]


def truth_to_cdr(truth: UAVTruth) -> tuple[bytes, bytes]:
    """:func:`truth_to_msgs`, serialised: the CDR bytes of (Odometry, camera record), from their templates."""
    odom = _template("truth.odometry", _odometry_msg, 10)
    cam = _template("record.truth_camera", lambda stamp, pos: _record_msg("truth_camera", stamp, pos),
                    len(RECORD_FIELDS["truth_camera"]))
    return odom.cdr(truth.stamp_ns, _odometry_values(truth)), cam.cdr(truth.stamp_ns, _truth_camera_values(truth))


def truth_from_odometry(odom: Odometry) -> UAVTruth:
    """The physical part of the truth (position, velocity, attitude) from Odometry alone."""
    return truth_from_msgs(odom, None)


def truth_from_msgs(odom: Odometry, camera: JointState | None) -> UAVTruth:
    """(Odometry, camera record or None) -> UAVTruth; the two stamps must match."""
    if not isinstance(odom, Odometry):
        raise ContractError(f"truth: expected nav_msgs/Odometry, got {type(odom).__name__}")
    if odom.header.frame_id != frames.BS_FRAME or odom.child_frame_id != frames.UAV_FRAME:
        raise ContractError(
            f"truth: expected frame_id {frames.BS_FRAME!r} and child_frame_id {frames.UAV_FRAME!r}, got "
            f"{odom.header.frame_id!r} / {odom.child_frame_id!r}"
        )
    stamp = stamp_from_msg(odom.header.stamp)
    p = odom.pose.pose.position
    o = odom.pose.pose.orientation
    q = (o.x, o.y, o.z, o.w)
    if not all(math.isfinite(c) for c in q):
        raise ContractError(f"UAVTruth.attitude_xyzw: expected finite numbers, got {q}")
    lin = odom.twist.twist.linear
    vb = (lin.x, lin.y, lin.z)
    if not all(math.isfinite(c) for c in vb):
        raise ContractError(f"UAVTruth.velocity_enu_mps: expected finite numbers, got {vb}")
    n = math.sqrt(sum(c * c for c in q))
    if abs(n - 1.0) > 1e-3:
        raise ContractError(f"UAVTruth.attitude_xyzw: expected a unit quaternion, got norm {n}")
    v_enu = tuple(float(c) for c in _rotate(tuple(c / n for c in q), vb))
    kw: dict = {}
    if camera is not None:
        cam_stamp, c = _record_from_msg("truth_camera", camera)
        if cam_stamp != stamp:
            raise ContractError(f"truth_camera: stamp {cam_stamp} does not match the Odometry stamp {stamp}")
        kw = dict(
            in_view=_flag("truth_camera", "in_view", c["in_view"]),
            box_xywh=(c["x_c"], c["y_c"], c["w"], c["h"]),
            visible_fraction=c["visible_fraction"],
            flight_id=c["flight_id"],
            frame_index=c["frame_index"],
        )
    return UAVTruth(stamp_ns=stamp, position_enu_m=(p.x, p.y, p.z), velocity_enu_mps=v_enu, attitude_xyzw=q, **kw)


# ---------------------------------------------------------------------------------------
# images

#: Largest full frame accepted from the wire [pixels per side]: 4K, well above 960x540.
MAX_IMAGE_SIDE_PX = 4096


def rgb_to_image_msg(stamp_ns: int, rgb: np.ndarray, frame_id: str = frames.CAMERA_FRAME) -> Image:
    """uint8 RGB array ``(H, W, 3)`` -> ``sensor_msgs/Image`` rgb8 (one copy into the message)."""
    arr = np.ascontiguousarray(rgb)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise ContractError(f"image: expected uint8 array of shape (H, W, 3), got {arr.dtype} {arr.shape}")
    msg = Image()
    msg.header.stamp = stamp_to_msg(stamp_ns)
    msg.header.frame_id = frame_id
    msg.height, msg.width = int(arr.shape[0]), int(arr.shape[1])
    msg.encoding = "rgb8"
    msg.is_bigendian = 0
    msg.step = 3 * msg.width
    msg.data = arr.tobytes()
    return msg


def rgb_from_image_msg(msg: Image, *, expect_hw: tuple[int, int] | None = None) -> tuple[int, np.ndarray]:
    """``sensor_msgs/Image`` (rgb8 or bgr8) -> (stamp_ns, uint8 RGB ``(H, W, 3)``), size-checked."""
    if not isinstance(msg, Image):
        raise ContractError(f"image: expected sensor_msgs/Image, got {type(msg).__name__}")
    if msg.encoding not in ("rgb8", "bgr8"):
        raise ContractError(f"image.encoding: expected 'rgb8' or 'bgr8', got {msg.encoding!r}")
    h, w = int(msg.height), int(msg.width)
    if not (0 < h <= MAX_IMAGE_SIDE_PX and 0 < w <= MAX_IMAGE_SIDE_PX):
        raise ContractError(f"image: expected 1..{MAX_IMAGE_SIDE_PX} pixels per side, got {w}x{h}")
    if expect_hw is not None and (h, w) != tuple(expect_hw):
        raise ContractError(f"image: expected {expect_hw[1]}x{expect_hw[0]} pixels, got {w}x{h}")
    if msg.step < 3 * w:
        raise ContractError(f"image.step: expected >= {3 * w} bytes for width {w}, got {msg.step}")
    if len(msg.data) != msg.step * h:
        raise ContractError(f"image.data: expected step*height = {msg.step * h} bytes, got {len(msg.data)}")
    buf = np.frombuffer(
        bytes(msg.data) if not isinstance(msg.data, (bytes, bytearray, memoryview)) else msg.data, dtype=np.uint8
    )
    arr = buf.reshape(h, msg.step)[:, : 3 * w].reshape(h, w, 3)
    if msg.encoding == "bgr8":
        arr = arr[..., ::-1]
    return stamp_from_msg(msg.header.stamp), np.ascontiguousarray(arr)


def crop_to_msg(crop: Crop) -> Image:
    return rgb_to_image_msg(crop.stamp_ns, crop.image)


def crop_from_msg(msg: Image) -> Crop:
    from .types import CROP_SIZE_PX

    stamp, rgb = rgb_from_image_msg(msg, expect_hw=(CROP_SIZE_PX, CROP_SIZE_PX))
    return Crop(stamp_ns=stamp, image=rgb)


# ---------------------------------------------------------------------------------------
# one decoder per contract topic


def truth_camera_from_msg(msg: JointState) -> tuple[int, dict]:
    """The camera-side truth record alone: (stamp_ns, validated field values)."""
    stamp, v = _record_from_msg("truth_camera", msg)
    _flag("truth_camera", "in_view", v["in_view"])
    return stamp, v


def _image_stamp(msg) -> int:
    return rgb_from_image_msg(msg)[0]


def _compressed_stamp(msg) -> int:
    from sensor_msgs.msg import CompressedImage

    if not isinstance(msg, CompressedImage):
        raise ContractError(f"image/compressed: expected sensor_msgs/CompressedImage, got {type(msg).__name__}")
    if msg.format.split(";")[0].strip().lower() not in ("jpeg", "jpg", "png", "rgb8; jpeg compressed rgb8"):
        raise ContractError(f"image/compressed.format: expected 'jpeg' or 'png', got {msg.format!r}")
    if not msg.data:
        raise ContractError("image/compressed.data: empty")
    return stamp_from_msg(msg.header.stamp)


#: topic name -> function decoding (and validating) one message of it.
DECODERS = {
    "/ccisac/truth": truth_from_odometry,
    "/ccisac/truth/camera": truth_camera_from_msg,
    "/ccisac/camera/image": _image_stamp,
    "/ccisac/camera/image/compressed": _compressed_stamp,
    "/ccisac/camera/detection": detection_from_msg,
    "/ccisac/camera/crop": crop_from_msg,
    "/ccisac/vsi": vsi_from_msg,
    "/ccisac/bs/esi": esi_from_msg,
    "/ccisac/bs/msi": msi_from_msg,
    "/ccisac/bs/beam": beam_from_msg,
    "/ccisac/bs/resources": resources_from_msg,
}
