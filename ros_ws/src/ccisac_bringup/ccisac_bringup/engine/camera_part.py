"""The camera part of a closed-loop run, frame by frame as the lockstep graph computes it, and its cache.

Per frame k of the run (scene_node -> camera_node, docs/graph.md):

1. the truth: ``ccisac_camera.scene.Scene.truth(k)`` of scene_node's scenario, stamped with the lockstep
   capture time (``ccisac_msgs_py.timing.lockstep_stamp_ns``), through the contract's messages
   (``convert.truth_to_msgs`` -> ``truth_from_msgs``: the twist goes to the body frame and back, so the
   values are the ones camera_node and bs_node decode, not the scene's);
2. the camera: ``ccisac_camera.frame_pipeline.FramePipeline.process`` with camera_node's renderer (its own
   ``Scene`` of ``SceneConfig.from_yaml(seed=camera seed)``, as the node builds it), detector
   (``build_detector``: detect-then-track, its state carried over the frames, reset at a new flight), faults
   (``CameraFaults``: windows from the first frame, the miss generator of the camera seed), and a frame-age
   clock that stands at the frame's stamp (the lockstep clock waits for the slowest node: no frame is old).

None of it depends on the BS, so it is cached (:class:`CameraCache`): one ``.npz`` per run segment, keyed by
:func:`camera_cache_key` (the scene and camera parameters, the detector weights, the source of the camera
package and of the contract's types and conversion, the library versions, the frames). A hit gives the same
frames bitwise (tested).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import tempfile
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ccisac_msgs_py import convert
from ccisac_msgs_py.timing import FakeClock, lockstep_stamp_ns
from ccisac_msgs_py.types import CROP_SIZE_PX, Crop, Detection, UAVTruth

#: OpenCV threads of the engine: camera_node's (CV2_THREADS = 1 there).
CV2_THREADS = 1
#: scene_node / camera_node parameters that do not change the frames (left out of the cache key).
SCENE_KEYS_NOT_IN_FRAMES = ("duration_s", "wait_for_subscribers", "wait_timeout_s", "clock", "lockstep.watchdog_s")
CAMERA_KEYS_NOT_IN_FRAMES = ("publish_image", "image_every_n", "jpeg_quality")


@dataclass(frozen=True)
class CameraFrame:
    """One frame of the camera part: the truth as the nodes decode it (both truth topics), camera_node's
    detection and crop (None: none published)."""

    truth: UAVTruth
    detection: Detection
    crop: Crop | None

    @functools.cached_property
    def bs_truth(self) -> UAVTruth:
        """The truth as bs_node decodes it: ``/ccisac/truth`` alone (``convert.truth_from_odometry``); built once
        per frame (the runs over the same frames share it: it is immutable)."""
        t = self.truth
        return UAVTruth(t.stamp_ns, t.position_enu_m, t.velocity_enu_mps, t.attitude_xyzw)


class _Counts:
    """The diagnostics a camera core writes into (counts and latencies, kept for the summary)."""

    def __init__(self) -> None:
        self.counters: Counter = Counter()

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] += n

    def latency(self, _stage: str, _seconds: float) -> None:
        pass


def scene_config(scene_params: Mapping):
    """scene_node's ``SceneConfig`` from its parameter values (the fields it has; lists as tuples)."""
    from ccisac_camera.scene import SceneConfig

    names = [f.name for f in dataclasses.fields(SceneConfig) if f.name in scene_params]
    return SceneConfig(**{k: (tuple(scene_params[k]) if isinstance(scene_params[k], list) else scene_params[k])
                          for k in names})


def run_frames(scene_params: Mapping, n_frames: int) -> tuple[int, ...]:
    """Global frame indices of a run: ``start_frame`` .. ``start_frame + n_frames - 1``."""
    start = int(scene_params["start_frame"])
    return tuple(range(start, start + int(n_frames)))


def compute_camera_frames(scene_params: Mapping, camera_params: Mapping, n_frames: int,
                          counters: Counter | None = None) -> list[CameraFrame]:
    """The camera part of ``n_frames`` frames from scene_node's ``start_frame`` (module docstring)."""
    from ccisac_camera import frame_pipeline as fp
    from ccisac_camera.render import Renderer
    from ccisac_camera.scene import Scene, SceneConfig

    fp.cv2.setNumThreads(CV2_THREADS)  # the camera package's OpenCV (a dependency of ccisac_camera, not of bringup)
    scene = Scene(scene_config(scene_params))
    camera_faults = fp.CameraFaults(camera_params)
    detector = fp.build_detector(camera_params)
    renderer = Renderer(Scene(SceneConfig.from_yaml(seed=int(camera_params["seed"]))))
    renderer.prepare(0)
    clock = FakeClock()
    diag = _Counts()
    pipeline = fp.FramePipeline(renderer, detector, camera_faults, float(camera_params["max_frame_age_s"]), clock,
                                diag, lambda _key, _text: None)
    out = []
    for k in run_frames(scene_params, n_frames):
        stamp = lockstep_stamp_ns(k, scene.fps)
        odom, cam = convert.truth_to_msgs(dataclasses.replace(scene.truth(k), stamp_ns=stamp))
        truth = convert.truth_from_msgs(odom, cam)
        clock.set(stamp)
        frame = pipeline.process(truth)
        if frame is None:  # older than max_frame_age_s: not under a clock that stands at the stamp
            raise RuntimeError(f"frame {k}: dropped as too old on a clock at its stamp")
        out.append(CameraFrame(truth, frame.detection, frame.crop))
    if counters is not None:
        counters.update(diag.counters)
    return out


# ---- the cache --------------------------------------------------------------------------------
def _file_digest(h, path: Path) -> None:
    h.update(str(path.name).encode())
    h.update(path.read_bytes())


def camera_cache_key(scene_params: Mapping, camera_params: Mapping, n_frames: int) -> str:
    """Hash (16 hex digits) of what the camera part of a run depends on (module docstring)."""
    import torch

    import ccisac_camera
    from ccisac_camera import frame_pipeline as fp
    from ccisac_camera.detector.infer import default_weights_path
    from ccisac_msgs_py import types

    h = hashlib.sha256()
    scene = {k: v for k, v in scene_params.items() if k not in SCENE_KEYS_NOT_IN_FRAMES}
    camera = {k: v for k, v in camera_params.items() if k not in CAMERA_KEYS_NOT_IN_FRAMES}
    h.update(json.dumps({"scene": scene, "camera": camera, "frames": run_frames(scene_params, n_frames)},
                        sort_keys=True, default=repr).encode())
    if camera_params.get("backend", "torch") == "onnx":
        _file_digest(h, Path(camera_params["onnx.model"]))
    else:
        _file_digest(h, Path(camera_params["weights"] or default_weights_path()))
    for src in sorted(Path(ccisac_camera.__file__).parent.rglob("*.py")):
        _file_digest(h, src)
    for src in (Path(convert.__file__), Path(types.__file__), Path(__file__)):
        _file_digest(h, src)
    h.update(f"numpy {np.__version__} cv2 {fp.cv2.__version__} torch {torch.__version__}".encode())
    h.update(str(lockstep_stamp_ns(1, 1.0)).encode())  # the stamps' origin
    return h.hexdigest()[:16]


def frames_to_arrays(frames: list[CameraFrame]) -> dict[str, np.ndarray]:
    n = len(frames)
    crop = np.zeros((n, CROP_SIZE_PX, CROP_SIZE_PX, 3), np.uint8)
    crop_valid = np.zeros(n, bool)
    for i, f in enumerate(frames):
        if f.crop is not None:
            crop[i], crop_valid[i] = f.crop.image, True
    t = [f.truth for f in frames]
    d = [f.detection for f in frames]
    return {
        "stamp_ns": np.array([u.stamp_ns for u in t], np.int64),
        "position_enu_m": np.array([u.position_enu_m for u in t], float).reshape(n, 3),
        "velocity_enu_mps": np.array([u.velocity_enu_mps for u in t], float).reshape(n, 3),
        "attitude_xyzw": np.array([u.attitude_xyzw for u in t], float).reshape(n, 4),
        "in_view": np.array([u.in_view for u in t], bool),
        "box_xywh": np.array([u.box_xywh for u in t], float).reshape(n, 4),
        "visible_fraction": np.array([u.visible_fraction for u in t], float),
        "flight_id": np.array([u.flight_id for u in t], np.int64),
        "frame_index": np.array([u.frame_index for u in t], np.int64),
        "detected": np.array([x.detected for x in d], bool),
        "det_box": np.array([x.box_xywh for x in d], float).reshape(n, 4),
        "det_score": np.array([x.score for x in d], float),
        "crop": crop,
        "crop_valid": crop_valid,
    }


def frames_from_arrays(z: Mapping[str, np.ndarray]) -> list[CameraFrame]:
    out = []
    for i in range(len(z["stamp_ns"])):
        stamp = int(z["stamp_ns"][i])
        truth = UAVTruth(stamp, tuple(z["position_enu_m"][i].tolist()), tuple(z["velocity_enu_mps"][i].tolist()),
                         tuple(z["attitude_xyzw"][i].tolist()), bool(z["in_view"][i]),
                         tuple(z["box_xywh"][i].tolist()), float(z["visible_fraction"][i]), int(z["flight_id"][i]),
                         int(z["frame_index"][i]))
        det = Detection(stamp, bool(z["detected"][i]), *z["det_box"][i].tolist(), float(z["det_score"][i]))
        crop = Crop(stamp, np.array(z["crop"][i])) if z["crop_valid"][i] else None
        out.append(CameraFrame(truth, det, crop))
    return out


class CameraCache:
    """``DIR/camera_<key>.npz`` per run segment (:func:`camera_cache_key`); ``hits`` / ``misses`` counted."""

    def __init__(self, directory: str | Path):
        self.dir = Path(directory)
        self.hits = self.misses = 0

    def path(self, key: str) -> Path:
        return self.dir / f"camera_{key}.npz"

    def frames(self, scene_params: Mapping, camera_params: Mapping, n_frames: int,
               counters: Counter | None = None) -> list[CameraFrame]:
        """The run's camera frames: from the cache, else computed and stored (atomically)."""
        path = self.path(camera_cache_key(scene_params, camera_params, n_frames))
        if path.is_file():
            self.hits += 1
            with np.load(path) as z:
                return frames_from_arrays({k: z[k] for k in z.files})
        self.misses += 1
        frames = compute_camera_frames(scene_params, camera_params, n_frames, counters)
        self.dir.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.dir, suffix=".npz.tmp")
        os.close(fd)
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **frames_to_arrays(frames))
        os.replace(tmp, path)
        return frames
