"""CPU cost of the camera render and of the scene's per-frame truth, this tree against a committed revision.

What it measures (docs/camera.md, "Render and truth cost")
    * ``render``: ``Renderer.render`` per frame [ms of process CPU time], as camera_node runs it (its own
      scene, the UAV rasterised by the render);
    * ``scene_truth``: ``Scene._truth_of`` per frame [ms of process CPU time], as scene_node runs it (a scene
      with no renderer: the truth box and visible fraction of the sprite);
    each over the first ``--frames`` frames of seed ``--seed`` with the UAV in view, one OpenCV and one BLAS
    thread (as the nodes run), the revision ``--base`` (its ``render.py``, ``scene.py`` and ``world.py``
    loaded from git) and this working tree side by side in one process, ``--rounds`` alternating rounds, the
    median round reported. It also counts the frames and truths that differ between the two (``np.array_equal``
    on the uint8 frames, ``==`` on the truths).

Usage: ``.venv/bin/python bench/render_bench.py [--base REV] [--seed 9000] [--frames 240] [--rounds 3]``.

``--camera-host``: instead, the camera host's per-frame work of this tree (scene_node's truth, its messages,
camera_node's decoding of them and its render) with two scenes (one per node: the per-node layout, and the
host layout before ``scene.shared_scene``) against one shared scene (camera_node and scene_node in one process:
the host layout), over frames ``0 .. --frames - 1``, the two arms taking turns frame by frame: process CPU ms per
frame, the UAV rasterisations per frame (``render_uav_sprite`` calls counted), and the frames and truth messages
that differ between the two (uint8 frames ``np.array_equal``, truth CDR bytes ``==``). The flights' setups and
skies are built before the timing in both (two scenes draw each flight's setup twice: not counted here).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from at_revision import module_at  # noqa: E402

PKG_DIR = "ros_ws/src/ccisac_camera/ccisac_camera"
#: The revision the render and truth changes of docs/camera.md "Render and truth cost" were measured against.
DEFAULT_BASE = "e01ada0"
#: Frames searched for in-view ones (seed 9000 has the UAV in view in about half of them).
FRAMES_SEARCHED = 4000


def load_revision(rev: str) -> types.SimpleNamespace:
    """``render``, ``scene`` and ``world`` of ``ccisac_camera`` at git revision ``rev``, as modules of a package of
    their own (``_ccisac_camera_at_rev``; their other imports resolve to the installed packages)."""
    pkg_name = "_ccisac_camera_at_rev"
    pkg = types.ModuleType(pkg_name)
    pkg.__path__ = []
    sys.modules[pkg_name] = pkg
    import ccisac_camera.trajectories as trajectories

    sys.modules[f"{pkg_name}.trajectories"] = trajectories
    pkg.trajectories = trajectories
    out = {}
    for name in ("world", "render", "scene"):
        out[name] = module_at(rev, f"{PKG_DIR}/{name}.py", f"{pkg_name}.{name}", pkg_name)
        setattr(pkg, name, out[name])
    return types.SimpleNamespace(**out)


def cpu_ms_per_call(fn, items) -> float:
    """Process CPU time [ms] per ``fn(item)``, averaged over ``items``."""
    t0 = time.process_time()
    for it in items:
        fn(it)
    return (time.process_time() - t0) / len(items) * 1e3


def camera_host(seed: int, frames: int, rounds: int) -> int:
    """``--camera-host`` (module docstring): two scenes against one shared scene, this tree only."""
    from rclpy.serialization import deserialize_message

    from ccisac_camera import render, scene
    from ccisac_msgs_py import convert, topics

    cfg = scene.SceneConfig.from_yaml(seed=seed)
    ks = list(range(frames))  # consecutive frames, as the nodes see them
    calls = [0]
    draw = render.render_uav_sprite

    def counted(*a, **kw):
        calls[0] += 1
        return draw(*a, **kw)

    render.render_uav_sprite = counted  # the renderer's calls
    scene.render_uav_sprite = counted  # the truth's calls

    def arm(shared: bool):
        node_scene = scene.Scene(cfg)
        renderer = render.Renderer(node_scene if shared else scene.Scene(cfg))
        for f in sorted({k // cfg.frames_per_flight for k in ks}):  # the flights' setups and skies, untimed
            renderer.prepare(f)
            node_scene.flight_setup(f)
        return node_scene, renderer

    def frame(node_scene, renderer, k):
        odom, cam = convert.truth_to_cdr(node_scene.truth(k))  # scene_node
        truth = convert.truth_from_msgs(deserialize_message(odom, topics.TRUTH.msg_class),
                                        deserialize_message(cam, topics.TRUTH_CAMERA.msg_class))  # camera_node
        return odom + cam, renderer.render(truth)

    # the two arms frame by frame in turn (a load that changes during the run moves both alike)
    times = {"two scenes": [], "one scene": []}
    draws = {}
    outputs = {}
    for _ in range(rounds):
        arms = {tag: arm(tag == "one scene") for tag in times}
        cpu = dict.fromkeys(times, 0.0)
        n_draws = dict.fromkeys(times, 0)
        out = {tag: [] for tag in times}
        for k in ks:
            for tag, (node_scene, renderer) in arms.items():
                calls[0] = 0
                t0 = time.process_time()
                out[tag].append(frame(node_scene, renderer, k))
                cpu[tag] += time.process_time() - t0
                n_draws[tag] += calls[0]
        for tag in times:
            times[tag].append(cpu[tag] / len(ks) * 1e3)
            draws[tag], outputs[tag] = n_draws[tag] / len(ks), out[tag]
    a, b = outputs["two scenes"], outputs["one scene"]
    print(f"render_bench --camera-host: seed {seed}, frames 0..{frames - 1}, process CPU ms per frame (truth + its "
          f"messages + decode + render), median of {rounds} rounds, cv2 threads {cv2.getNumThreads()}")
    for tag in times:
        print(f"  {tag:10s} {float(np.median(times[tag])):7.3f} ms   UAV rasterisations per frame {draws[tag]:.3f}")
    print(f"  frames that differ: {sum(not np.array_equal(x[1], y[1]) for x, y in zip(a, b))} of {len(ks)}; "
          f"truth messages that differ: {sum(x[0] != y[0] for x, y in zip(a, b))} of {len(ks)}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default=DEFAULT_BASE, help="git revision to compare against (default %(default)s)")
    ap.add_argument("--seed", type=int, default=9000)
    ap.add_argument("--frames", type=int, default=240, help="in-view frames timed (>= 1)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds (>= 1); the median is reported")
    ap.add_argument("--camera-host", action="store_true",
                    help="the camera host's truth + render with two scenes against one shared scene (this tree)")
    args = ap.parse_args(argv)
    if args.frames < 1 or args.rounds < 1:
        print("render_bench: --frames and --rounds: expected >= 1", file=sys.stderr)
        return 2
    cv2.setNumThreads(1)
    if args.camera_host:
        return camera_host(args.seed, args.frames, args.rounds)
    from ccisac_camera import render as new_render
    from ccisac_camera import scene as new_scene

    old = load_revision(args.base)
    impls = {"before": (old.render, old.scene), "after": (new_render, new_scene)}
    cfg_kw = new_scene.SceneConfig.from_yaml(seed=args.seed).__dict__
    probe = new_scene.Scene(new_scene.SceneConfig(**cfg_kw))
    ks = [k for k in range(FRAMES_SEARCHED) if probe.truth(k).in_view][:args.frames]
    if len(ks) < args.frames:
        print(f"render_bench: seed {args.seed}: only {len(ks)} in-view frames in {FRAMES_SEARCHED}", file=sys.stderr)
        return 2
    # per implementation: a camera-side scene + renderer (the UAV rasterised by the render, as in camera_node)
    # and a scene_node-side scene (no renderer); the truths the camera renders come from its own scene
    state = {}
    for tag, (r_mod, s_mod) in impls.items():
        cam_scene = s_mod.Scene(s_mod.SceneConfig(**cfg_kw))
        truths = [cam_scene.truth(k) for k in ks]
        renderer = r_mod.Renderer(s_mod.Scene(s_mod.SceneConfig(**cfg_kw)))
        for f in sorted({t.flight_id for t in truths}):
            renderer.prepare(f)
        node_scene = s_mod.Scene(s_mod.SceneConfig(**cfg_kw))
        pairs = [(node_scene.flight_setup(k // node_scene.frames_per_flight), k % node_scene.frames_per_flight)
                 for k in ks]
        state[tag] = (renderer, truths, node_scene, pairs)
    times = {tag: {"render": [], "scene_truth": []} for tag in impls}
    for _ in range(args.rounds):
        for tag, (renderer, truths, node_scene, pairs) in state.items():
            times[tag]["render"].append(cpu_ms_per_call(renderer.render, truths))
            times[tag]["scene_truth"].append(cpu_ms_per_call(lambda sp, s=node_scene: s._truth_of(*sp), pairs))
    # identity: the frames and the truths of both implementations
    (r0, t0, s0, p0), (r1, t1, s1, p1) = state["before"], state["after"]
    frames_differ = sum(not np.array_equal(r0.render(a), r1.render(b)) for a, b in zip(t0, t1))
    truths_differ = sum(s0._truth_of(*a) != s1._truth_of(*b) for a, b in zip(p0, p1))
    flights = sorted({t.flight_id for t in t1})
    print(f"render_bench: seed {args.seed}, {len(ks)} in-view frames (flights {flights}), base {args.base}, "
          f"process CPU ms per frame, median of {args.rounds} rounds, OPENBLAS_NUM_THREADS="
          f"{os.environ.get('OPENBLAS_NUM_THREADS')}, cv2 threads {cv2.getNumThreads()}")
    for stage in ("render", "scene_truth"):
        b, a = float(np.median(times["before"][stage])), float(np.median(times["after"][stage]))
        print(f"  {stage:12s} before {b:6.3f} ms   after {a:6.3f} ms   ({a / b:5.1%} of before)")
    print(f"  frames that differ: {frames_differ} of {len(ks)}; truths that differ: {truths_differ} of {len(ks)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
