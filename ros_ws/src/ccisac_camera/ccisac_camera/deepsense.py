"""``ccisac-import-deepsense SCENARIO_DIR --out FILE.mcap``: DeepSense 6G scenario 23 -> a ccisac MCAP.

What it implements (docs/reference.md section 4; the authors' virtual-BS geometry)
    * Reads ``scenario23.csv``; per row the RGB image (``unit1_rgb``, 960x540 JPEG), the camera GPS
      (``unit1_loc``) and UAV GPS (``unit2_loc``) txt files (line 1 latitude, line 2 longitude, decimal
      degrees), and the one-number txt files ``unit2_height`` [ft], ``unit2_x-speed``, ``unit2_y-speed``,
      ``unit2_z-speed`` [mph], ``unit2_pitch``, ``unit2_roll`` [deg]; ``time_stamp[UTC]`` like
      ``['16-58-42-142']`` (HH-MM-SS-mmm).
    * Units: feet -> m (x 0.3048), mph -> m/s (x 0.44704).
    * Geometry: the virtual BS lies 100 m from the camera at bearing 315 deg (seen from the camera), both
      at altitude 0; the UAV is at (lat, lon, height). WGS-84 geodetic -> ECEF -> ENU at the BS
      (hand-written: a few lines of standard geodesy, no pinned library does it); theta = atan2(E, N),
      phi = asin(U / r) follow from ``ccisac_msgs_py.frames``.
    * Velocity: the x/y/z speeds are read as DJI's NED body-independent velocity (x north, y east,
      z down) and rotated to ENU (an assumption: the data set does not document the frame).
    * Attitude: roll and pitch from the data, yaw = heading of the horizontal velocity (not recorded).
    * Optional YOLO labels ``cls xc yc w h`` (class 0 = drone, normalised) per image, found as
      ``<labels_dir>/<image stem>.txt``: they give the camera truth (in_view, box; visible fraction 1)
      and, as in the authors' pipeline, the detection (score 1) unless ``--run-detector`` runs ours.
    * Writes the topics of the live graph: TRUTH, TRUTH_CAMERA (scene_node), DETECTION, CROP and
      IMAGE_COMPRESSED (the original JPEG bytes, camera_node), stamped with the row's capture time
      (nanoseconds since 00:00 UTC of the recording day).

Bad rows (missing image, malformed GPS, NaN or missing numbers, bad time stamp) are reported one by one
with the row number, the row's ``index`` and the reason, counted, and skipped; nothing is dropped silently.
``--strict`` makes the first bad row fatal (exit 2). The MCAP is written under a hidden temporary name and
renamed to ``--out`` once complete, so a stopped import leaves no file that looks finished. The CSV may
start with a UTF-8 byte-order mark.
"""

from __future__ import annotations

import csv
import math
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ccisac_msgs_py import cli, frames
from ccisac_msgs_py.types import Detection, UAVTruth

#: Unit conversions (exact by definition).
FOOT_M = 0.3048
MPH_MPS = 0.44704
#: WGS-84 ellipsoid: semi-major axis [m] and first eccentricity squared.
WGS84_A_M = 6378137.0
WGS84_E2 = 6.69437999014e-3
#: Virtual BS placement (docs/reference.md section 4): distance [m] and bearing [rad] from the camera.
BS_DISTANCE_FROM_CAMERA_M = frames.CAMERA_DISTANCE_M
BS_BEARING_FROM_CAMERA_RAD = math.radians(315.0)
#: Speed [m/s] above which the velocity heading defines the yaw.
YAW_FROM_VELOCITY_MIN_MPS = 1.0
#: Image size of scenario 23 [px].
IMAGE_HW = (540, 960)

CSV_NAME = "scenario23.csv"
#: Encoding of the CSV: UTF-8, with or without a byte-order mark (a BOM would otherwise stick to the first
#: column's name, ``index``, and every message would lose the row index).
CSV_ENCODING = "utf-8-sig"
REQUIRED_COLUMNS = ("unit1_rgb", "unit1_loc", "unit2_loc", "unit2_height", "unit2_x-speed", "unit2_y-speed",
                    "unit2_z-speed", "time_stamp[UTC]")


class RowError(ValueError):
    """A bad row: the message names the column and what was expected."""


# --------------------------------------------------------------------------------------------------
# geodesy


def geodetic_to_ecef(lat_deg, lon_deg, h_m) -> np.ndarray:
    """WGS-84 latitude/longitude [deg] and ellipsoidal height [m] -> ECEF [m] (..., 3)."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    return np.stack([(n + h_m) * np.cos(lat) * np.cos(lon), (n + h_m) * np.cos(lat) * np.sin(lon),
                     (n * (1.0 - WGS84_E2) + h_m) * np.sin(lat)], axis=-1)


def enu_rotation(lat_deg, lon_deg) -> np.ndarray:
    """Rotation (3, 3) from ECEF to the local ENU frame at (lat, lon) [deg] (rows: E, N, U)."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    return np.array([
        [-math.sin(lon), math.cos(lon), 0.0],
        [-math.sin(lat) * math.cos(lon), -math.sin(lat) * math.sin(lon), math.cos(lat)],
        [math.cos(lat) * math.cos(lon), math.cos(lat) * math.sin(lon), math.sin(lat)],
    ])


def enu_to_geodetic_offset(lat_deg, lon_deg, east_m, north_m):
    """Lat/lon [deg] of a small ENU offset [m] at (lat, lon): the inverse of the ENU rotation, iterated."""
    origin = geodetic_to_ecef(lat_deg, lon_deg, 0.0)
    target = origin + enu_rotation(lat_deg, lon_deg).T @ np.array([east_m, north_m, 0.0])
    lat, lon = lat_deg, lon_deg
    for _ in range(5):  # Newton-like refinement on the ellipsoid (converges in 2-3 steps at 100 m)
        cur = geodetic_to_ecef(lat, lon, 0.0)
        d = enu_rotation(lat, lon) @ (target - cur)
        n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * math.sin(math.radians(lat)) ** 2)
        lat += math.degrees(d[1] / n)
        lon += math.degrees(d[0] / (n * math.cos(math.radians(lat))))
    return lat, lon


@dataclass(frozen=True)
class VirtualBS:
    """The virtual BS: geodetic position and its ECEF -> ENU transform."""

    lat_deg: float
    lon_deg: float

    @classmethod
    def from_camera(cls, cam_lat_deg: float, cam_lon_deg: float) -> VirtualBS:
        e = BS_DISTANCE_FROM_CAMERA_M * math.sin(BS_BEARING_FROM_CAMERA_RAD)
        n = BS_DISTANCE_FROM_CAMERA_M * math.cos(BS_BEARING_FROM_CAMERA_RAD)
        return cls(*enu_to_geodetic_offset(cam_lat_deg, cam_lon_deg, e, n))

    def to_enu(self, lat_deg, lon_deg, h_m) -> np.ndarray:
        """Geodetic point -> ENU [m] (3,) at the BS."""
        r = enu_rotation(self.lat_deg, self.lon_deg)
        return r @ (geodetic_to_ecef(lat_deg, lon_deg, h_m) - geodetic_to_ecef(self.lat_deg, self.lon_deg, 0.0))


# --------------------------------------------------------------------------------------------------
# row parsing


def _path(root: Path, row: dict, col: str) -> Path:
    val = (row.get(col) or "").strip()
    if not val:
        raise RowError(f"{col}: empty")
    p = (root / val).resolve() if not Path(val).is_absolute() else Path(val)
    if not p.is_file():
        raise RowError(f"{col}: file {val} not found under {root}")
    return p


def _number(text: str, what: str) -> float:
    try:
        v = float(text.strip())
    except ValueError:
        raise RowError(f"{what}: expected a number, got {text.strip()!r}") from None
    if not math.isfinite(v):
        raise RowError(f"{what}: expected a finite number, got {v}")
    return v


def read_number_file(root: Path, row: dict, col: str) -> float:
    """The one number of a per-sample txt file (or the cell itself if it is a number)."""
    cell = (row.get(col) or "").strip()
    try:
        return _number(cell, col)
    except RowError:
        pass
    p = _path(root, row, col)
    lines = [ln for ln in p.read_text(errors="replace").splitlines() if ln.strip()]
    if len(lines) != 1:
        raise RowError(f"{col}: {p.name}: expected one number, got {len(lines)} lines")
    return _number(lines[0], f"{col} ({p.name})")


def read_gps_file(root: Path, row: dict, col: str) -> tuple[float, float]:
    """(latitude, longitude) [deg] from a GPS txt file: line 1 latitude, line 2 longitude."""
    p = _path(root, row, col)
    lines = [ln for ln in p.read_text(errors="replace").splitlines() if ln.strip()]
    if len(lines) < 2:
        raise RowError(f"{col}: {p.name}: expected 2 lines (latitude, longitude), got {len(lines)}")
    lat = _number(lines[0], f"{col} ({p.name}) line 1 latitude")
    lon = _number(lines[1], f"{col} ({p.name}) line 2 longitude")
    if not -90.0 <= lat <= 90.0:
        raise RowError(f"{col}: {p.name}: latitude {lat} outside [-90, 90] deg")
    if not -180.0 <= lon <= 180.0:
        raise RowError(f"{col}: {p.name}: longitude {lon} outside [-180, 180] deg")
    return lat, lon


_STAMP_RE = re.compile(r"(\d{1,2})-(\d{1,2})-(\d{1,2})-(\d{1,3})")


def parse_time_stamp(text: str) -> int:
    """``['16-58-42-142']`` -> nanoseconds since 00:00 UTC."""
    m = _STAMP_RE.search(text or "")
    if not m:
        raise RowError(f"time_stamp[UTC]: expected ['HH-MM-SS-mmm'], got {text!r}")
    hh, mm, ss, ms = (int(g) for g in m.groups())
    if hh > 23 or mm > 59 or ss > 59:
        raise RowError(f"time_stamp[UTC]: {text!r} is not a time of day")
    return ((hh * 60 + mm) * 60 + ss) * 1_000_000_000 + ms * 1_000_000


def read_yolo_label(path: Path) -> tuple[float, float, float, float] | None:
    """The drone box (class 0) of a YOLO label file, or None if it lists no drone."""
    best = None
    for i, ln in enumerate(path.read_text(errors="replace").splitlines(), 1):
        parts = ln.split()
        if not parts:
            continue
        if len(parts) != 5:
            raise RowError(f"label {path.name} line {i}: expected 'cls xc yc w h', got {ln!r}")
        cls, *vals = parts
        box = tuple(_number(v, f"label {path.name} line {i}") for v in vals)
        if not all(0.0 <= v <= 1.0 for v in box) or box[2] <= 0 or box[3] <= 0:
            raise RowError(f"label {path.name} line {i}: expected normalised values in [0, 1], got {box}")
        if int(float(cls)) == 0 and (best is None or box[2] * box[3] > best[2] * best[3]):
            best = box
    return best


@dataclass(frozen=True)
class Sample:
    stamp_ns: int
    image_path: Path
    truth: UAVTruth
    label_box: tuple[float, float, float, float] | None


def parse_row(root: Path, row: dict, bs: VirtualBS | None, labels_dir: Path | None, frame_index: int):
    """One CSV row -> (Sample, camera lat/lon); raises RowError naming the column."""
    image = _path(root, row, "unit1_rgb")
    cam = read_gps_file(root, row, "unit1_loc")
    lat, lon = read_gps_file(root, row, "unit2_loc")
    height_m = read_number_file(root, row, "unit2_height") * FOOT_M
    vn, ve, vd = (read_number_file(root, row, c) * MPH_MPS for c in ("unit2_x-speed", "unit2_y-speed", "unit2_z-speed"))
    pitch = math.radians(read_number_file(root, row, "unit2_pitch")) if row.get("unit2_pitch") else 0.0
    roll = math.radians(read_number_file(root, row, "unit2_roll")) if row.get("unit2_roll") else 0.0
    stamp = parse_time_stamp(row.get("time_stamp[UTC]", ""))
    bs = bs or VirtualBS.from_camera(*cam)
    p = bs.to_enu(lat, lon, height_m)
    v = np.array([ve, vn, -vd])
    yaw_compass = math.atan2(ve, vn) if math.hypot(ve, vn) > YAW_FROM_VELOCITY_MIN_MPS else 0.0
    # body x forward, y left, z up: yaw about up (ENU angle from east = pi/2 - compass bearing), pitch about
    # body y (DJI reports nose-down as negative pitch; the data set does not say, we follow DJI), roll about x
    q = Rotation.from_euler("ZYX", [math.pi / 2 - yaw_compass, -pitch, roll]).as_quat()
    label = None
    if labels_dir is not None:
        lp = labels_dir / (image.stem + ".txt")
        if lp.is_file():
            label = read_yolo_label(lp)
    seq = row.get("index") or ""
    try:
        flight_id = max(0, int(float(row.get("seq_index") or 0)))
    except ValueError:
        raise RowError(f"seq_index: expected an integer, got {row.get('seq_index')!r}") from None
    kw = dict(in_view=True, box_xywh=label, visible_fraction=1.0) if label else {}
    try:
        truth = UAVTruth(stamp_ns=stamp, position_enu_m=tuple(p), velocity_enu_mps=tuple(v), attitude_xyzw=tuple(q),
                         flight_id=flight_id, frame_index=frame_index, **kw)
    except ValueError as exc:
        raise RowError(f"truth (index {seq}): {exc}") from None
    return Sample(stamp, image, truth, label), cam


def partial_path(out: Path) -> Path:
    """Where the import writes before it is complete: a hidden name beside ``out`` (same directory, so the
    final rename is atomic); renamed to ``out`` on success, deleted on failure."""
    return out.with_name(f".{out.name}.partial")


def import_scenario(root: Path, out: Path, labels_dir: Path | None = None, run_detector: bool = False,
                    strict: bool = False, log=None) -> dict:
    """Convert a scenario directory; returns {'rows', 'written', 'errors': [(row, message)]}. ``out`` appears
    only once the import is complete (written to :func:`partial_path` first): a ``strict`` stop, or any other
    failure, leaves no file there, nor replaces one that was."""
    import cv2
    from sensor_msgs.msg import CompressedImage

    from ccisac_msgs_py import convert, topics
    from ccisac_msgs_py.mcap_io import McapWriter

    from .crops import make_crop

    log = log or sys.stderr
    csv_path = root / CSV_NAME
    if not csv_path.is_file():
        raise FileNotFoundError(f"{csv_path}: no {CSV_NAME} in the scenario directory {root}")
    with open(csv_path, newline="", encoding=CSV_ENCODING) as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in REQUIRED_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{csv_path}: missing columns {missing}; found {reader.fieldnames}")
        rows = list(reader)
    if labels_dir is None and (root / "labels").is_dir():
        labels_dir = root / "labels"
    detector = None
    if run_detector:
        from .detector.infer import Detector

        detector = Detector()
    errors: list[tuple[int, str]] = []
    bs: VirtualBS | None = None
    written = 0
    last_stamp = -1
    partial = partial_path(out)
    try:
        partial.parent.mkdir(parents=True, exist_ok=True)
        writer = McapWriter(partial)
    except OSError as exc:
        raise OSError(f"--out {out}: cannot write there ({exc.strerror or exc})") from None
    try:
        with writer:
            for n, row in enumerate(rows, start=2):  # line 1 is the header
                try:
                    sample, cam = parse_row(root, row, bs, labels_dir, frame_index=written)
                    if sample.stamp_ns <= last_stamp:
                        raise RowError(f"time_stamp[UTC]: {row.get('time_stamp[UTC]')!r} is not after the "
                                       "previous row")
                    data = sample.image_path.read_bytes()
                    rgb = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                    if rgb is None:
                        raise RowError(f"unit1_rgb: {sample.image_path.name} is not a readable image")
                    rgb = cv2.cvtColor(rgb, cv2.COLOR_BGR2RGB)
                except (RowError, OSError) as exc:
                    where = f"{csv_path.name} line {n} (index {row.get('index', '?')})"
                    if strict:
                        raise RowError(f"{where}: {exc}") from None
                    errors.append((n, str(exc)))
                    print(f"{where}: skipped: {exc}", file=log)
                    continue
                if bs is None:
                    bs = VirtualBS.from_camera(*cam)
                stamp = sample.stamp_ns
                last_stamp = stamp
                odom, cam_rec = convert.truth_to_msgs(sample.truth)
                writer.write(topics.TRUTH, odom, stamp)
                writer.write(topics.TRUTH_CAMERA, cam_rec, stamp)
                if detector is not None:
                    det, crop = detector.detect(rgb, stamp)
                elif sample.label_box is not None:
                    xc, yc, w, h = sample.label_box
                    det = Detection(stamp_ns=stamp, detected=True, x_c=xc, y_c=yc, w=w, h=h, score=1.0)
                    crop = make_crop(rgb, det)
                else:
                    det, crop = Detection.none(stamp), None
                writer.write(topics.DETECTION, convert.detection_to_msg(det), stamp)
                if crop is not None:
                    writer.write(topics.CROP, convert.crop_to_msg(crop), stamp)
                img = CompressedImage()
                img.header.stamp = convert.stamp_to_msg(stamp)
                img.header.frame_id = frames.CAMERA_FRAME
                img.format = "jpeg"
                img.data = data
                writer.write(topics.IMAGE_COMPRESSED, img, stamp)
                written += 1
    except BaseException:  # a --strict stop, an interrupt, a crash: no file that looks like a finished import
        partial.unlink(missing_ok=True)
        raise
    os.replace(partial, out)
    return {"rows": len(rows), "written": written, "errors": errors}


def main(argv: list[str] | None = None) -> int:
    ap = cli.ArgumentParser(prog="ccisac-import-deepsense", description=__doc__.split("\n")[0])
    ap.add_argument("scenario_dir", type=cli.input_dir, help="directory holding scenario23.csv and unit1/, unit2/")
    ap.add_argument("--out", type=cli.output_file, required=True, help="MCAP file to write")
    ap.add_argument("--labels", type=cli.input_dir, default=None,
                    help="directory of YOLO label txt files named like the images (default: SCENARIO_DIR/labels)")
    ap.add_argument("--run-detector", action="store_true", help="detect with our shipped detector, not the labels")
    ap.add_argument("--strict", action="store_true", help="stop at the first bad row")
    args = ap.parse_args(argv)
    try:
        res = import_scenario(args.scenario_dir, args.out, args.labels, args.run_detector, args.strict)
    except (OSError, ValueError) as exc:  # no CSV, missing columns, --strict's first bad row, --out unwritable
        return cli.fail("ccisac-import-deepsense", exc)
    print(f"{args.out}: {res['written']} of {res['rows']} rows written, {len(res['errors'])} rows skipped"
          + (" (listed above)" if res["errors"] else ""))
    return 0 if res["written"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
