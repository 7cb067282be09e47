"""camera_node and scene_node in one process (the camera host of ``ccisac-launch --layout hosts``) share one Scene
(``scene.shared_scene``): the UAV is rasterised once per frame, and every published value is what the two nodes
publish from processes of their own (docs/perf.md section 8)."""

from __future__ import annotations

import dataclasses
import gc
import weakref

import numpy as np
from rclpy.serialization import deserialize_message

from ccisac_camera import render, scene
from ccisac_msgs_py import topics
from ccisac_msgs_py.timing import lockstep_stamp_ns

#: Consecutive frames driven through the nodes, from the first one with the UAV in view (seed 0's scenario).
FRAMES = 4


def test_shared_scene_is_one_object_per_configuration_while_held():
    cfg = scene.SceneConfig.from_yaml(seed=3)
    a = scene.shared_scene(cfg)
    assert scene.shared_scene(scene.SceneConfig.from_yaml(seed=3)) is a
    assert scene.shared_scene(scene.SceneConfig.from_yaml(seed=4)) is not a
    ref = weakref.ref(a)
    del a
    gc.collect()  # a scene's setup cache refers back to it: freed by the collector
    assert ref() is None  # nobody holds it: gone, the next caller gets a new one


def test_the_decoded_truth_finds_the_scene_sprite_and_it_is_the_one_the_renderer_draws():
    from ccisac_msgs_py import convert

    sc = scene.Scene(scene.SceneConfig.from_yaml(seed=0))
    sc.share_sprites()
    hits = 0
    for k in range(0, 240, 3):
        t = sc.truth(k)
        odom, cam = convert.truth_to_cdr(t)
        got = convert.truth_from_msgs(deserialize_message(odom, topics.TRUTH.msg_class),
                                      deserialize_message(cam, topics.TRUTH_CAMERA.msg_class))
        hit, sprite = sc.sprite_for(got)
        setup = sc.flight_setup(got.flight_id)
        own = render.render_uav_sprite(sc.camera, setup.model, got.position_enu_m, got.attitude_xyzw,
                                       got.velocity_enu_mps, setup.sky.exposure_s, setup.sky.sun_dir_enu)
        if not hit:
            continue
        hits += 1
        assert (sprite is None) == (own is None)
        if own is not None:
            assert (sprite.x0, sprite.y0) == (own.x0, own.y0)
            assert np.array_equal(sprite.alpha, own.alpha) and np.array_equal(sprite.color, own.color)
    assert hits >= 60  # of 80: a velocity or attitude a rounding apart is found too (the decoded truth's)
    moved = dict(position_enu_m=tuple(c + 1e-3 for c in got.position_enu_m))
    assert sc.sprite_for(dataclasses.replace(got, **moved)) == (False, None)


def _counting(monkeypatch) -> list[int]:
    """Count the UAV rasterisations (the renderer's and the truth's)."""
    calls = [0]
    draw = render.render_uav_sprite

    def counted(*a, **kw):
        calls[0] += 1
        return draw(*a, **kw)

    monkeypatch.setattr(render, "render_uav_sprite", counted)
    monkeypatch.setattr(scene, "render_uav_sprite", counted)
    return calls


def _value(msg):
    """A published message as a comparable value: CDR bytes as they are (scene_node's templates zero the padding);
    a message object by its fields (NaN written as 'nan'; serialised bytes would differ in CDR padding, which is
    not part of a message's value), the JPEG of a frame as its bytes."""
    if isinstance(msg, bytes):
        return msg
    if hasattr(msg, "format") and hasattr(msg, "data"):
        return repr(msg.header), msg.format, bytes(msg.data)
    return repr(msg)


def _capture(pub, into: list) -> None:
    pub.publish = lambda msg: into.append(_value(msg))


def _run(ctx, monkeypatch, one_process: bool):
    """camera_node then scene_node as ``ccisac_bringup.container`` builds the camera host (their module's
    NODE_CLASS, the YAML defaults; the frame age check off so that fixed stamps are never dropped), in one process
    or, with a registry of scenes of its own for scene_node, as from two; FRAMES frames of scene_node's truth
    handed to camera_node. Returns (what each published, UAV rasterisations per frame)."""
    from ccisac_camera.camera_node import NODE_CLASS as Camera
    from ccisac_camera.scene_node import NODE_CLASS as SceneN

    calls = _counting(monkeypatch)
    monkeypatch.setattr(scene, "_SHARED_SCENES", weakref.WeakValueDictionary())  # a new process
    cam = Camera({"max_frame_age_s": 0.0}, context=ctx)
    if not one_process:
        monkeypatch.setattr(scene, "_SHARED_SCENES", weakref.WeakValueDictionary())  # another process
    scn = SceneN(context=ctx)
    try:
        assert (cam.scene is scn.scene) == one_process and scn.scene.shares_sprites == one_process
        out = {name: [] for name in ("odom", "cam", "tf", "det", "crop", "img")}
        for name, pub in (("odom", scn.pub_odom), ("cam", scn.pub_cam), ("tf", scn.pub_tf_uav),
                          ("det", cam.pub_det), ("crop", cam.pub_crop), ("img", cam.pub_img)):
            _capture(pub, out[name])
        probe = scene.Scene(scn.scene.config)
        scn.k = next(k for k in range(2000) if probe.truth(k).in_view)
        calls[0] = 0
        for i in range(FRAMES):
            scn._publish_truth(lockstep_stamp_ns(i, scn.fps))
            cam._on_odom(deserialize_message(out["odom"][-1], topics.TRUTH.msg_class))
            cam._on_cam(deserialize_message(out["cam"][-1], topics.TRUTH_CAMERA.msg_class))
        cam._images.wait()  # the last compressed frame, published on the worker thread
        return out, calls[0] / FRAMES
    finally:
        cam.destroy_node()
        scn.destroy_node()


def test_the_camera_host_draws_the_uav_once_per_frame_and_publishes_what_two_processes_do(ros_context, monkeypatch):
    shared, draws_shared = _run(ros_context, monkeypatch, one_process=True)
    apart, draws_apart = _run(ros_context, monkeypatch, one_process=False)
    assert draws_shared == 1.0 and draws_apart == 2.0
    assert len(shared["det"]) == FRAMES and len(shared["img"]) == FRAMES and shared["crop"]
    for name in shared:
        assert shared[name] == apart[name], name  # field for field, floats bit for bit (repr), frames byte for byte
