"""camera_node's frame sources without DDS (``ccisac_camera.sources``): a folder with a corrupt file, a short
MJPG video, an MCAP image topic with a bad message and a cut tail, the errors that name ``source.path``, and
the player's pacing on a fake clock."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from ccisac_camera import sources
from ccisac_camera.sources import FolderSource, McapSource, SourceError, SourcePlayer, VideoSource, open_source
from ccisac_msgs_py.timing import FakeClock

H, W = 48, 64


def _frame(i: int) -> np.ndarray:
    """A (H, W, 3) RGB frame whose colour says its index (survives JPEG)."""
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0] = 40 * i
    rgb[..., 1] = 200 - 30 * i
    rgb[..., 2] = 90
    return rgb


def _close(a: np.ndarray, b: np.ndarray, tol: float = 12.0) -> bool:
    return a.shape == b.shape and float(np.abs(a.astype(float) - b.astype(float)).mean()) < tol


@pytest.fixture
def folder(tmp_path):
    d = tmp_path / "frames"
    d.mkdir()
    for i, name in enumerate(["a_000.png", "a_001.png", "a_003.png"]):
        cv2.imwrite(str(d / name), cv2.cvtColor(_frame(i), cv2.COLOR_RGB2BGR))
    (d / "a_002.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")  # corrupt, sorted third
    (d / "labels.txt").write_text("not a frame\n")
    return d


def test_a_folder_plays_its_images_by_name_and_names_the_corrupt_one(folder):
    got = list(FolderSource(folder, fps=20.0))
    assert [f.name for f in got] == ["a_000.png", "a_001.png", "a_002.png", "a_003.png"]
    assert [f.offset_s for f in got] == [i / 20.0 for i in range(4)]
    assert got[2].rgb is None and "not a readable image" in got[2].error
    for f, i in zip([got[0], got[1], got[3]], [0, 1, 2], strict=True):
        assert f.rgb.dtype == np.uint8 and np.array_equal(f.rgb, _frame(i))  # PNG: exact, RGB order


def test_a_file_that_vanishes_is_an_unreadable_frame(folder):
    src = FolderSource(folder, fps=10.0)
    (folder / "a_001.png").unlink()
    got = list(src)
    assert got[1].rgb is None and "cannot read" in got[1].error and got[2].error  # a_002 corrupt
    assert got[3].rgb is not None


@pytest.mark.parametrize("kind, make, match", [
    ("folder", lambda p: p / "none", "is not a folder"),
    ("folder", lambda p: p, "no image file"),
    ("video", lambda p: p / "none.avi", "no video file"),
    ("video", lambda p: (p / "x.avi").write_text("text") and p / "x.avi", "OpenCV cannot open"),
    ("mcap", lambda p: p / "none.mcap", "no MCAP file"),
])
def test_a_source_that_cannot_be_opened_names_source_path(tmp_path, kind, make, match):
    with pytest.raises(SourceError, match=f"parameter 'source.path': .*{match}"):
        open_source(kind, str(make(tmp_path)), 30.0, "/ccisac/camera/image/compressed")


def test_bad_source_parameters_are_named(tmp_path):
    with pytest.raises(SourceError, match="parameter 'source.path': expected the folder"):
        open_source("folder", "", 30.0, "")
    with pytest.raises(SourceError, match="parameter 'source'"):
        open_source("render", "x", 30.0, "")
    with pytest.raises(SourceError, match="parameter 'source.fps'"):
        FolderSource(tmp_path, fps=0.0)
    (tmp_path / "x.mcap").write_bytes(b"")
    with pytest.raises(SourceError, match="parameter 'source.topic'"):
        McapSource(tmp_path / "x.mcap", "/ccisac/truth")
    with pytest.raises(SourceError, match="parameter 'source.stamp'"):
        SourcePlayer(FolderSource.__new__(FolderSource), FakeClock(1), "bogus")


def write_video(path, n: int, fps: float) -> None:
    """``n`` frames of :func:`_frame` as MJPG in an AVI (no extra codec needed)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (W, H))
    assert writer.isOpened()
    for i in range(n):
        writer.write(cv2.cvtColor(_frame(i), cv2.COLOR_RGB2BGR))
    writer.release()


def test_a_video_plays_every_frame_at_the_files_rate(tmp_path):
    path = tmp_path / "clip.avi"
    write_video(path, 6, fps=12.0)
    src = VideoSource(path, fps=30.0)  # the file's 12 fps wins over the fallback
    assert src.fps == 12.0 and not src.live and "6 frames" in src.description
    got = list(src)
    src.close()
    assert [f.index for f in got] == list(range(6)) and all(f.error == "" for f in got)
    assert [round(f.offset_s, 6) for f in got] == [round(i / 12.0, 6) for i in range(6)]
    assert all(_close(f.rgb, _frame(i)) for i, f in enumerate(got))


def test_a_camera_device_is_the_video_path():
    assert sources.DEVICE_PATTERN.match("/dev/video0") and sources.DEVICE_PATTERN.match("2")
    assert not sources.DEVICE_PATTERN.match("/dev/video0.avi")
    with pytest.raises(SourceError, match="OpenCV cannot open /dev/video97 as a video device"):
        VideoSource("/dev/video97", 30.0)


def write_mcap(path, n: int, bad: int | None = None) -> list[int]:
    """``n`` JPEG CompressedImage messages 50 ms apart in log time, header stamps 1 s + 40 ms apart."""
    from sensor_msgs.msg import CompressedImage

    from ccisac_msgs_py import convert, topics
    from ccisac_msgs_py.mcap_io import McapWriter

    stamps = [1_000_000_000 + 40_000_000 * i for i in range(n)]
    with McapWriter(path) as w:
        for i, stamp in enumerate(stamps):
            msg = CompressedImage(format="jpeg")
            msg.header.stamp = convert.stamp_to_msg(stamp)
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(_frame(i), cv2.COLOR_RGB2BGR))
            msg.data = b"garbage" if i == bad else buf.tobytes()
            w.write(topics.IMAGE_COMPRESSED, msg, 5_000_000_000 + 50_000_000 * i)
    return stamps


def test_an_mcap_image_topic_plays_at_its_log_times_with_its_capture_stamps(tmp_path):
    path = tmp_path / "run.mcap"
    stamps = write_mcap(path, 4, bad=2)
    got = list(McapSource(path, "/ccisac/camera/image/compressed"))
    assert [round(f.offset_s, 6) for f in got] == [0.0, 0.05, 0.1, 0.15]
    assert [f.capture_ns for f in got] == stamps
    assert got[2].rgb is None and "cannot decode" in got[2].error
    assert all(_close(got[i].rgb, _frame(i)) for i in (0, 1, 3))


def test_a_cut_mcap_plays_up_to_the_damage_and_names_it(tmp_path):
    path = tmp_path / "run.mcap"
    write_mcap(path, 6)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    got = list(McapSource(cut, "/ccisac/camera/image/compressed"))
    assert got and got[-1].rgb is None and "cut.mcap" in got[-1].name and got[-1].error
    assert all(f.rgb is not None for f in got[:-1])


class _Frames:
    def __init__(self, offsets, captures=None):
        self.frames = [sources.SourceFrame(i, o, np.zeros((2, 2, 3), np.uint8), f"f{i}", "",
                                           None if captures is None else captures[i]) for i, o in enumerate(offsets)]
        self.closed = False

    def __iter__(self):
        return iter(self.frames)

    def close(self):
        self.closed = True


def test_the_player_releases_each_frame_at_its_due_time_on_the_clock():
    clock = FakeClock(0, simulated=True)
    src = _Frames([0.0, 0.1, 0.25])
    player = SourcePlayer(src, clock)
    assert player.poll() is None and player.next_deadline() is None  # a simulated clock not set yet
    clock.set(2_000_000_000)
    first = player.poll()
    assert first.frame.index == 0 and first.stamp_ns == first.due_ns == 2_000_000_000
    assert player.poll() is None and player.next_deadline() == 2_100_000_000
    clock.set(2_300_000_000)  # late: both remaining frames are due, one per poll, stamps of their due times
    assert [player.poll().stamp_ns for _ in range(2)] == [2_100_000_000, 2_250_000_000]
    assert player.poll() is None and player.ended and src.closed and player.next_deadline() is None


def test_file_stamps_are_the_files_capture_times_and_live_frames_are_stamped_when_read():
    clock = FakeClock(9_000_000_000)
    player = SourcePlayer(_Frames([0.0, 0.0], captures=[5, 5]), clock, stamps="file")
    assert [player.poll().stamp_ns for _ in range(2)] == [5, 6]  # strictly increasing
    live = SourcePlayer(_Frames([None, None]), clock)
    a = live.poll()
    clock.advance(0.033)
    b = live.poll()
    assert (a.stamp_ns, b.stamp_ns) == (9_000_000_000, 9_033_000_000)
