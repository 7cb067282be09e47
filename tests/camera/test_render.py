"""Scene truth and rendering: determinism for a seed, truth box on the drawn UAV, impairments present."""

import numpy as np
import pytest

from ccisac_camera import render
from ccisac_camera.scene import Scene, SceneConfig
from ccisac_msgs_py.types import UAVTruth


@pytest.fixture(scope="module")
def scene():
    return Scene(SceneConfig(seed=5, frames_per_flight=60, occlusion_rate=1.0, bird_rate=2.0))


def _first_in_view(scene, start=0, min_visible=0.8):
    for k in range(start, start + 600):
        t = scene.truth(k)
        if t.in_view and t.visible_fraction > min_visible:
            return t
    raise AssertionError("no frame with the UAV in view")


def test_truth_is_deterministic_and_complete(scene):
    other = Scene(SceneConfig(seed=5, frames_per_flight=60, occlusion_rate=1.0, bird_rate=2.0))
    for k in (0, 17, 61, 130):
        a, b = scene.truth(k), other.truth(k)
        assert isinstance(a, UAVTruth) and a == b
        assert a.frame_index == k % 60 and a.flight_id == k // 60
        assert a.stamp_ns == round(k * 1e9 / 30.0)
        assert 0.0 <= a.visible_fraction <= 1.0
    assert scene.truth(3) != Scene(SceneConfig(seed=6, frames_per_flight=60)).truth(3)


def test_render_is_deterministic_for_a_seed(scene):
    t = _first_in_view(scene)
    a = render.Renderer(scene).render(t)
    b = render.Renderer(Scene(scene.config)).render(t)
    assert a.shape == (540, 960, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    c = render.Renderer(scene).render(scene.truth(t.flight_id * 60 + (t.frame_index + 1) % 60))
    assert not np.array_equal(a, c)


def test_uav_is_drawn_inside_its_truth_box(scene):
    t = _first_in_view(scene, min_visible=0.999)  # unoccluded, inside the image: the box is the whole sprite
    setup = scene.flight_setup(t.flight_id)
    cam = scene.camera
    sprite = render.render_uav_sprite(cam, setup.model, t.position_enu_m, t.attitude_xyzw)
    assert sprite is not None and sprite.total_alpha > 0
    xc, yc, w, h = t.box_xywh
    box_px = ((xc - w / 2) * 960, (yc - h / 2) * 540, (xc + w / 2) * 960, (yc + h / 2) * 540)
    ys, xs = np.nonzero(sprite.alpha > 0.5)
    # the sharp silhouette lies inside the (possibly motion-blurred) truth box, within a pixel
    assert xs.min() + sprite.x0 >= box_px[0] - 1 and xs.max() + sprite.x0 < box_px[2] + 1
    assert ys.min() + sprite.y0 >= box_px[1] - 1 and ys.max() + sprite.y0 < box_px[3] + 1


def test_size_follows_distance():
    cam = Scene().camera
    model = render.Quadrotor(span_m=0.9)
    p = cam.back_project(np.array([480.0, 270.0]), 30.0)
    far = cam.position_enu_m + 2.0 * (p - cam.position_enu_m)
    near_s = render.render_uav_sprite(cam, model, p, (0, 0, 0, 1))
    far_s = render.render_uav_sprite(cam, model, far, (0, 0, 0, 1))
    ratio = near_s.total_alpha / far_s.total_alpha
    assert ratio == pytest.approx(4.0, rel=0.25)  # area ~ 1 / distance^2


def test_occluders_hide_part_of_the_uav(scene):
    fractions = [scene.truth(k).visible_fraction for k in range(0, 600) if scene.truth(k).in_view]
    assert min(fractions) < 0.9  # occlusion_rate 1: some frames are partly hidden
    setups = [scene.flight_setup(f) for f in range(10)]
    assert all(s.occluders for s in setups if s.occluder_alpha is not None)
    assert sum(len(s.birds) for s in setups) > 5


def test_jpeg_roundtrip_rejects_bad_quality():
    with pytest.raises(ValueError, match="quality"):
        render.jpeg_roundtrip(np.zeros((8, 8, 3), np.uint8), 0)


def test_yaml_defaults_match_the_dataclass():
    assert SceneConfig.from_yaml() == SceneConfig()
    with pytest.raises(ValueError, match="family_names"):
        SceneConfig(family_names=("loop",), family_weights=(1.0,))
    with pytest.raises(ValueError, match="occlusion_rate"):
        SceneConfig(occlusion_rate=1.5)
