"""Real frames for camera_node (pure Python, no rclpy): a folder of images, a video file or camera device,
the image topic of an MCAP; and the player that paces them on a clock (docs/camera.md, "Frame sources").

Readers (:func:`open_source`), each an iterator of :class:`SourceFrame` in capture order:

* :class:`FolderSource`: the image files of a folder (``IMAGE_SUFFIXES``), sorted by name, frame i at
  ``i / fps`` [s] (``source.fps``);
* :class:`VideoSource`: a video file through OpenCV's ``VideoCapture``, frame i at ``i / fps`` [s] with the
  file's frame rate (``source.fps`` when the file gives none). A camera device (``/dev/videoN``, or its
  number ``N``) is the same code: ``VideoCapture`` opens it, each read blocks until the device has the
  next frame, and the frame's capture time is the instant it was read (:attr:`SourceFrame.offset_s` None);
* :class:`McapSource`: one image topic of a ros2 MCAP (``sensor_msgs/CompressedImage`` or ``Image``, e.g. a
  ``ccisac-import-deepsense`` output), frame i at its log time minus the first one's [s]; the message's
  header stamp is the file's own capture time (:attr:`SourceFrame.capture_ns`).

What cannot be read (a corrupt or vanished image file, a frame OpenCV cannot decode, an MCAP message that
does not decode, the damaged tail of an MCAP) is a frame with ``rgb`` None and ``error`` naming it: the
node counts it and logs it, and goes on with the next frame. A source that cannot be opened at all (no
such folder, file or device, no image in the folder, no such topic) raises :class:`SourceError` naming
``source.path`` (a configuration error: the node does not start, exit 2).

:class:`SourcePlayer` paces a source on a clock (``ccisac_msgs_py.timing.Clock``: camera_node's ROS clock,
simulated time under ``use_sim_time``): frame i is due at ``t0 + offset_i``, ``t0`` the clock's time when
the first frame is asked for (under simulated time: once the clock is set). Its stamp is that due time (the
frame's capture time on the node's clock), or with ``stamps="file"`` the file's own capture time where it
has one.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ccisac_msgs_py.timing import NS_PER_S, Clock

#: ``source`` values of camera_node: the synthetic camera, and the readers of this module.
SOURCES = ("render", "folder", "video", "mcap")
#: Stamps of a played frame: its due time on the node's clock, or the file's own capture time.
STAMPS = ("clock", "file")
#: File suffixes of a folder source (case-insensitive); other files in the folder are not frames.
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
#: A camera device: ``/dev/videoN`` or the number N.
DEVICE_PATTERN = re.compile(r"^(/dev/video)?(\d+)$")
#: Consecutive failed reads after which a video file counts as ended (a damaged frame is skipped; the end
#: of a file also reads as a failure).
MAX_FAILED_READS = 3


class SourceError(ValueError):
    """A frame source that cannot be opened (the message names the parameter and the path)."""


@dataclass(frozen=True)
class SourceFrame:
    """One frame of a source: its position ``index`` (0-based), its capture time ``offset_s`` [s] after the
    source's first frame (None: a live device, captured when read), the (H, W, 3) uint8 RGB ``rgb`` (None:
    unreadable, ``error`` says why), a ``name`` for the log, and the file's own capture time ``capture_ns``
    [ns] where it has one (MCAP header stamps)."""

    index: int
    offset_s: float | None
    rgb: np.ndarray | None
    name: str
    error: str = ""
    capture_ns: int | None = None


def decode_image_bytes(data: bytes) -> np.ndarray | None:
    """The (H, W, 3) uint8 RGB image of encoded bytes (JPEG, PNG, ...), or None if OpenCV cannot decode it."""
    if not data:
        return None
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _check_fps(fps: float, what: str) -> float:
    fps = float(fps)
    if not (math.isfinite(fps) and fps > 0):
        raise SourceError(f"parameter 'source.fps': expected a frame rate > 0 [1/s] for {what}, got {fps!r}")
    return fps


class FolderSource:
    """The images of ``folder`` sorted by name, ``fps`` [1/s] apart (module docstring)."""

    def __init__(self, folder: str | Path, fps: float):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise SourceError(f"parameter 'source.path': {self.folder} is not a folder")
        self.fps = _check_fps(fps, f"the folder {self.folder}")
        self.files = sorted((p for p in self.folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES),
                            key=lambda p: p.name)
        if not self.files:
            raise SourceError(f"parameter 'source.path': no image file ({', '.join(IMAGE_SUFFIXES)}) in {self.folder}")
        self.description = f"folder {self.folder} ({len(self.files)} images at {self.fps:g} fps)"

    def __iter__(self) -> Iterator[SourceFrame]:
        for i, path in enumerate(self.files):
            try:
                rgb = decode_image_bytes(path.read_bytes())
                error = "" if rgb is not None else "not a readable image"
            except OSError as exc:
                rgb, error = None, f"cannot read: {exc.strerror or exc}"
            yield SourceFrame(i, i / self.fps, rgb, path.name, error)

    def close(self) -> None:
        pass


class VideoSource:
    """The frames of a video file, or of a camera device, through OpenCV's ``VideoCapture`` (module docstring).
    ``fps`` [1/s]: the rate of a file that gives none."""

    def __init__(self, path: str | Path, fps: float):
        text = str(path)
        device = DEVICE_PATTERN.match(text)
        self.live = device is not None
        if not self.live and not Path(text).is_file():
            raise SourceError(f"parameter 'source.path': no video file {text}")
        self.cap = cv2.VideoCapture(int(device.group(2)) if self.live and not device.group(1) else text)
        if not self.cap.isOpened():
            self.cap.release()
            raise SourceError(f"parameter 'source.path': OpenCV cannot open {text} as a video "
                              f"{'device' if self.live else 'file'}")
        file_fps = float(self.cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = file_fps if math.isfinite(file_fps) and file_fps > 0 else _check_fps(fps, text)
        self.frame_count = int(self.cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0) if not self.live else 0
        self.path = text
        kind = "camera device" if self.live else "video"
        frames = f", {self.frame_count} frames" if self.frame_count else ""
        self.description = f"{kind} {text} ({self.fps:g} fps{frames})"

    def __iter__(self) -> Iterator[SourceFrame]:
        i, failed = 0, 0
        while True:
            ok, bgr = self.cap.read()
            if ok and bgr is not None and bgr.ndim == 3 and bgr.shape[2] == 3:
                failed = 0
                yield SourceFrame(i, None if self.live else i / self.fps, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
                                  f"frame {i}")
                i += 1
                continue
            if not self.live and self.frame_count and i >= self.frame_count:
                return  # the end of the file
            failed += 1
            if failed >= MAX_FAILED_READS:
                return  # the end (or a device that stopped delivering)
            if ok:  # read, but not a colour frame
                yield SourceFrame(i, None if self.live else i / self.fps, None, f"frame {i}",
                                  f"not a colour frame ({getattr(bgr, 'shape', None)})")
                i += 1
            elif not self.live and self.frame_count:  # a frame OpenCV cannot decode: skip it
                yield SourceFrame(i, i / self.fps, None, f"frame {i}", "OpenCV cannot decode it")
                i += 1
                self.cap.set(cv2.CAP_PROP_POS_FRAMES, i)

    def close(self) -> None:
        self.cap.release()


class McapSource:
    """The images of ``topic`` in a ros2 MCAP file, paced by their log times (module docstring)."""

    def __init__(self, path: str | Path, topic: str):
        from ccisac_msgs_py import mcap_io, topics

        self.path = Path(path)
        if not self.path.is_file():
            raise SourceError(f"parameter 'source.path': no MCAP file {self.path}")
        try:
            self.topic = topics.by_name(topic)
        except KeyError:
            raise SourceError(f"parameter 'source.topic': {topic!r} is not a contract topic") from None
        if self.topic.name not in (topics.IMAGE.name, topics.IMAGE_COMPRESSED.name):
            raise SourceError(f"parameter 'source.topic': expected {topics.IMAGE.name} or "
                              f"{topics.IMAGE_COMPRESSED.name}, got {topic!r}")
        self._mcap_io = mcap_io
        self.description = f"MCAP {self.path} topic {self.topic.name}"

    def __iter__(self) -> Iterator[SourceFrame]:
        from ccisac_msgs_py import convert
        from ccisac_msgs_py.types import ContractError

        report = self._mcap_io.ReadReport()
        first_ns = None
        i = -1
        try:
            for i, rec in enumerate(self._mcap_io.read_messages(self.path, [self.topic.name], allow_partial=True,
                                                                report=report)):
                first_ns = rec.log_time_ns if first_ns is None else first_ns
                offset = (rec.log_time_ns - first_ns) / NS_PER_S
                name = f"message {i} (log time {rec.log_time_ns} ns)"
                try:
                    msg = rec.deserialize()
                    stamp = convert.stamp_from_msg(msg.header.stamp)
                    if self.topic.name.endswith("compressed"):
                        rgb = decode_image_bytes(bytes(msg.data))
                        error = "" if rgb is not None else f"{msg.format!r} data OpenCV cannot decode"
                    else:
                        rgb, error = convert.rgb_from_image_msg(msg)[1], ""
                except (ContractError, ValueError, TypeError) as exc:
                    stamp, rgb, error = None, None, f"does not decode: {exc}"
                yield SourceFrame(i, offset, rgb, name, error, stamp)
        except self._mcap_io.McapReadError as exc:  # a file that is no MCAP at all
            yield SourceFrame(i + 1, None, None, str(self.path), str(exc))
            return
        if report.partial:  # the damaged tail: everything before it was played
            yield SourceFrame(i + 1, None, None, str(self.path), f"damaged after {report.messages} messages: "
                              f"{report.error}")

    def close(self) -> None:
        pass


def open_source(kind: str, path: str, fps: float, topic: str):
    """The reader of camera_node's ``source`` (not ``render``) with ``source.path`` / ``.fps`` / ``.topic``;
    :class:`SourceError` naming the parameter when it cannot be opened."""
    if kind not in SOURCES or kind == "render":
        raise SourceError(f"parameter 'source': expected one of {[s for s in SOURCES if s != 'render']}, "
                          f"got {kind!r}")
    if not path:
        raise SourceError(f"parameter 'source.path': expected the {kind} to read (source: {kind}), got ''")
    if kind == "folder":
        return FolderSource(path, fps)
    if kind == "video":
        return VideoSource(path, fps)
    return McapSource(path, topic)


@dataclass(frozen=True)
class PlayedFrame:
    """A frame whose time has come: the source's frame, its stamp [ns] and its due time [ns] (node clock)."""

    frame: SourceFrame
    stamp_ns: int
    due_ns: int


class SourcePlayer:
    """Paces ``source`` on ``clock`` (module docstring): :meth:`poll` returns the next frame once it is due,
    :meth:`next_deadline` says when that is (for the node's deadline timer). ``stamps``: :data:`STAMPS`."""

    def __init__(self, source, clock: Clock, stamps: str = "clock"):
        if stamps not in STAMPS:
            raise SourceError(f"parameter 'source.stamp': expected one of {list(STAMPS)}, got {stamps!r}")
        self.source = source
        self.clock = clock
        self.stamps = stamps
        self._frames = iter(source)
        self._held: SourceFrame | None = None
        self.t0_ns: int | None = None
        self.ended = False
        self.last_stamp_ns: int | None = None

    def _peek(self) -> SourceFrame | None:
        if self._held is None and not self.ended:
            try:
                self._held = next(self._frames)
            except StopIteration:
                self.ended = True
                self.source.close()
        return self._held

    def _due_ns(self, frame: SourceFrame, now_ns: int) -> int:
        if frame.offset_s is None:
            return now_ns  # live, or an unreadable record without a time: now
        return self.t0_ns + int(round(frame.offset_s * NS_PER_S))

    def next_deadline(self) -> int | None:
        """Instant [ns] on the clock at which the next frame is due; None at the end (or before the clock is
        set: a simulated clock at 0; ask again later)."""
        now = self.clock.now_ns()
        if self.t0_ns is None:
            return None if self.ended or now <= 0 else now
        frame = self._peek()
        return None if frame is None else self._due_ns(frame, now)

    def poll(self) -> PlayedFrame | None:
        """The next frame if it is due now (taken from the source), else None."""
        now = self.clock.now_ns()
        if self.t0_ns is None:
            if now <= 0:  # a simulated clock not yet set
                return None
            self.t0_ns = now
        frame = self._peek()
        if frame is None:
            return None
        due = self._due_ns(frame, now)
        if due > now:
            return None
        self._held = None
        stamp = frame.capture_ns if self.stamps == "file" and frame.capture_ns is not None else due
        if self.last_stamp_ns is not None and stamp <= self.last_stamp_ns:
            stamp = self.last_stamp_ns + 1  # stamps strictly increase (two frames of one read instant)
        self.last_stamp_ns = stamp
        return PlayedFrame(frame, stamp, due)

    def close(self) -> None:
        self.ended = True
        self.source.close()
