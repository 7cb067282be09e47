"""The full detection off the critical path (``TrackedDetector(background=True)``): the merge policy on a fake
detector (scripted boxes, no model, no timing)."""

import threading

import numpy as np
import pytest

from ccisac_camera.detector.infer import TrackedDetector, box_to_detection

H, W = 120, 200
PERIOD_NS = 33_333_333
THRESHOLD = 0.5


def box_at(cx, cy, half=6.0):
    return (cx - half, cy - half, cx + half, cy + half)


class FakeDetector:
    """A world of scripted objects per frame (the frame number is pixel [0, 0, 0]): ``uav[k]`` (centre or None)
    and ``bird[k]`` (a distractor: the tracked pass scores it as high as the UAV, the full pass never picks it).

    ``detect_raw`` (the full pass) gives the UAV of the frame; ``model.detect_at`` scores the object within
    20 px of the prior. ``gate``: the full pass waits for this event (set by the tracked pass of a later frame).
    """

    def __init__(self, uav, bird=None, full_misses=(), gate_frames=0):
        self.uav, self.bird = list(uav), list(bird or [None] * len(uav))
        self.full_misses = set(full_misses)
        self.score_threshold, self.flips, self.top_k = THRESHOLD, True, 6
        self.model = self
        self.full_frames, self.fail = [], False
        self.gate_frames = gate_frames
        self.gates: dict[int, threading.Event] = {}

    def frame(self, k):
        img = np.zeros((H, W, 3), np.uint8)
        img[0, 0, 0] = k
        return img

    def detect_raw(self, img):
        k = int(img[0, 0, 0])
        if self.gate_frames:
            self.gates.setdefault(k, threading.Event()).wait()
        self.full_frames.append(k)
        if self.fail:
            raise RuntimeError("boom")
        if self.uav[k] is None or k in self.full_misses:
            return 0.1, None
        return 0.9, box_at(*self.uav[k])

    def detect_at(self, img, cx, cy, refine_passes=1, flips=True):
        k = int(img[0, 0, 0])
        for obj in (self.uav[k], self.bird[k]):
            if obj is not None and np.hypot(obj[0] - cx, obj[1] - cy) < 20.0:
                return 0.9, box_at(*obj)
        return 0.1, box_at(cx, cy)

    def to_detection(self, score, box, rgb, stamp_ns):
        if self.gate_frames:  # the full pass of frame k - gate_frames may land once frame k is answered
            self.gates.setdefault(int(rgb[0, 0, 0]) - self.gate_frames, threading.Event()).set()
        return box_to_detection(score, box, rgb, stamp_ns, self.score_threshold)


def run(fake, frames, **kwargs):
    """(detected, x_c [px]) per frame and the tracker."""
    tracker = TrackedDetector(fake, **kwargs)
    out = []
    for k in range(frames):
        det, _ = tracker.detect(fake.frame(k), k * PERIOD_NS)
        out.append((det.detected, round(det.x_c * W, 3) if det.detected else None))
    tracker.close()
    return out, tracker


def moving(n, x0=50.0, y=60.0, vx=2.0):
    return [(x0 + vx * k, y) for k in range(n)]


def test_search_submits_every_nth_frame_and_the_track_starts_when_the_pass_is_merged():
    fake = FakeDetector([None] * 3 + moving(9))
    out, tracker = run(fake, 12, background=True, search_every=3, merge_after=2, full_every=100)
    # frames 0 and 3 searched in full; frame 3's pass (the UAV) is merged at frame 5, tracked from there
    assert fake.full_frames == [0, 3]
    assert [d for d, _ in out] == [False] * 5 + [True] * 7
    assert tracker.counts["full"] == 2 and tracker.counts["tracked"] == 7


def test_background_full_every_frame_count_and_merge_point():
    fake = FakeDetector(moving(25))
    out, tracker = run(fake, 25, background=True, full_every=10, merge_after=1)
    assert all(d for d, _ in out[1:]) and not out[0][0]  # frame 0 searched in the background
    # the track is acquired at frame 1; a full pass every 10th tracked frame beside it
    assert fake.full_frames == [0, 10, 20]
    assert tracker.counts["tracked"] == 24 and tracker.counts["fallbacks"] == 0


def test_a_track_on_a_distractor_is_replaced_by_the_full_detection_at_the_merge():
    n = 30
    uav = moving(n, x0=150.0, vx=-1.0)
    bird = moving(n, x0=40.0, vx=1.0)
    fake = FakeDetector(uav, bird)
    tracker = TrackedDetector(fake, background=True, full_every=5, merge_after=2)
    # the track starts on the bird (as if a full detection had picked it)
    tracker._last = (0, bird[0][0], bird[0][1])
    xs = []
    for k in range(1, n):
        det, _ = tracker.detect(fake.frame(k), k * PERIOD_NS)
        xs.append(det.x_c * W)
    tracker.close()
    # the first full pass runs at frame 5 (5 tracked frames), merged at frame 7: the UAV from then on
    assert all(abs(x - bird[k][0]) < 1e-6 for k, x in zip(range(1, 7), xs))
    assert all(abs(x - uav[k][0]) < 1e-6 for k, x in zip(range(7, n), xs[6:]))


def test_a_full_detection_of_nothing_drops_the_track_and_one_of_the_same_object_keeps_it():
    fake = FakeDetector(moving(20), full_misses={10})
    out, tracker = run(fake, 20, background=True, full_every=9, merge_after=2, search_every=1)
    # acquired at frame 2 (pass of frame 0); full pass at frame 10 (9 tracked frames) finds nothing:
    # dropped at its merge (frame 12), searched again (frame 12's pass merged at frame 14)
    assert [d for d, _ in out] == [False, False] + [True] * 10 + [False, False] + [True] * 6
    assert fake.full_frames == [0, 10, 12]  # one pass in flight at a time: none at frame 1
    assert tracker.counts["fallbacks"] == 0


def test_a_track_started_by_a_merge_catches_up_through_the_frames_since():
    """A UAV moving 12 px per frame is 24 px from where the pass of two frames ago saw it, beyond the tracked
    pass' reach (20 px here): the catch-up on the frame between gives the track its velocity."""
    fake = FakeDetector(moving(20, x0=20.0, vx=12.0))
    out, tracker = run(fake, 14, background=True, merge_after=2, full_every=100)
    assert [d for d, _ in out] == [False, False] + [True] * 12
    assert tracker.counts["catch_up"] == 1 and fake.full_frames == [0]
    assert out[13][1] == pytest.approx(20.0 + 12.0 * 13)


def test_a_weak_track_searches_at_once_and_answers_no_detection():
    uav = moving(12)
    uav[6] = (180.0, 20.0)  # the UAV jumps: the tracked pass sees nothing at the prediction
    uav[7:] = [(180.0 - k, 20.0) for k in range(5)]
    fake = FakeDetector(uav)
    out, tracker = run(fake, 12, background=True, full_every=100, merge_after=1, search_every=4)
    assert tracker.counts["fallbacks"] == 1 and 6 in fake.full_frames
    assert out[6] == (False, None) and out[7][0]  # frame 6's pass merged at frame 7


@pytest.mark.parametrize("merge_after", [2, 3])
def test_answers_do_not_depend_on_when_the_pass_lands(merge_after):
    """A pass that lands only after the next frame is answered gives the same answers as an instant one: the
    merge point is a frame count (a lockstep run stays reproducible)."""
    uav = [None] * 3 + moving(40) + [None] * 5 + moving(20, x0=120.0, vx=-2.0)
    kwargs = {"background": True, "full_every": 6, "merge_after": merge_after, "search_every": 2}
    fast, _ = run(FakeDetector(uav, full_misses={30}), len(uav), **kwargs)
    slow, _ = run(FakeDetector(uav, full_misses={30}, gate_frames=1), len(uav), **kwargs)
    assert slow == fast
    assert sum(d for d, _ in fast) > len(uav) // 2


def test_a_failed_full_pass_is_raised_at_its_merge_and_reset_drops_a_pass_in_flight():
    fake = FakeDetector(moving(10))
    tracker = TrackedDetector(fake, background=True, merge_after=2)
    fake.fail = True
    tracker.detect(fake.frame(0), 0)
    tracker.detect(fake.frame(1), PERIOD_NS)
    with pytest.raises(RuntimeError, match="boom"):
        tracker.detect(fake.frame(2), 2 * PERIOD_NS)
    fake.fail = False
    tracker.reset()
    tracker.detect(fake.frame(3), 3 * PERIOD_NS)  # submits
    tracker.reset()  # waits for it and drops it
    assert tracker._pending is None and tracker.predicted_centre(4 * PERIOD_NS) is None
    tracker.close()


def test_search_every_in_the_synchronous_policy():
    fake = FakeDetector([None] * 10)
    out, tracker = run(fake, 10, search_every=3)
    assert fake.full_frames == [0, 3, 6, 9] and not any(d for d, _ in out)
    out, tracker = run(FakeDetector([None] * 4), 4)  # the default: every frame, as before
    assert tracker.counts == {"tracked": 0, "full": 4, "fallbacks": 0}


@pytest.mark.parametrize("kwargs, name", [({"search_every": 0}, "search_every"), ({"merge_after": 0}, "merge_after")])
def test_bad_parameters_are_named(kwargs, name):
    with pytest.raises(ValueError, match=name):
        TrackedDetector(FakeDetector([None]), **kwargs)
