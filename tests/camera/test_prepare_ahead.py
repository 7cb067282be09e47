"""FramePipeline builds the next flight's sky on a worker thread during the current flight (no first-frame stall)."""

from __future__ import annotations

import threading
from collections import Counter

import numpy as np

from ccisac_camera.frame_pipeline import CameraFaults, FramePipeline
from ccisac_msgs_py.types import Detection, UAVTruth


class Diag:
    def __init__(self):
        self.counters: Counter = Counter()

    def count(self, name, n=1):
        self.counters[name] += n

    def latency(self, stage, seconds):
        pass


class Detector:
    counts: dict = {}

    def reset(self):
        pass

    def detect(self, rgb, stamp_ns):
        return Detection.none(stamp_ns), None


class Renderer:
    """Records which flights were prepared, and on which thread; ``fail`` makes prepare raise."""

    def __init__(self, fail: bool = False):
        self.prepared: list[tuple[int, bool]] = []
        self.fail = fail
        self.done = threading.Event()

    def render(self, truth):
        return np.zeros((8, 8, 3), np.uint8)

    def prepare(self, flight_id):
        self.prepared.append((flight_id, threading.current_thread() is threading.main_thread()))
        self.done.set()
        if self.fail:
            raise RuntimeError("no sky")


class Clock:
    def now_ns(self):
        return 0


def truth(stamp_ns: int, flight_id: int) -> UAVTruth:
    return UAVTruth(stamp_ns, (50.0, -60.0, 40.0), (0.0, 0.0, 0.0), in_view=False, box_xywh=(0.0, 0.0, 0.0, 0.0),
                    visible_fraction=0.0, flight_id=flight_id)


def faults() -> CameraFaults:
    return CameraFaults({"seed": 0, "fault.t0_ns": 1, "fault.camera_blackout": "", "fault.occlusion": "",
                         "fault.camera_blackout_period_s": 0.0, "fault.camera_blackout_duration_s": 0.0,
                         "fault.detector_miss_rate": 0.0})


def test_the_next_flight_is_prepared_once_per_flight_off_the_camera_thread():
    r, warns = Renderer(), []
    p = FramePipeline(r, Detector(), faults(), 0.0, Clock(), Diag(), lambda key, text: warns.append(key))
    for k, f in enumerate([0, 0, 0, 1, 1, 2]):
        p.process(truth(1 + k, f))
    p.close()
    assert r.prepared == [(1, False), (2, False), (3, False)]  # once per flight, the one after it, on the worker
    assert warns == []


def test_a_failed_preparation_is_counted_and_the_camera_goes_on():
    r, warns, diag = Renderer(fail=True), [], Diag()
    p = FramePipeline(r, Detector(), faults(), 0.0, Clock(), diag, lambda key, text: warns.append(key))
    out = [p.process(truth(1 + k, f)) for k, f in enumerate([0, 1])]
    p.close()
    assert all(o is not None for o in out)
    assert diag.counters["prepare_errors"] == 2 and warns == ["prepare", "prepare"]


def test_a_source_without_prepare_needs_no_worker():
    class Plain:
        def render(self, truth):
            return np.zeros((8, 8, 3), np.uint8)

    p = FramePipeline(Plain(), Detector(), faults(), 0.0, Clock(), Diag(), lambda *_: None)
    assert p.process(truth(1, 0)) is not None
    p.close()


