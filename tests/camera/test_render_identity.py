"""The render's and the truth's cost cuts keep every output bit-identical (docs/camera.md, "Render and truth cost").

The reference below is the straightforward composition the render had before them, kept slow on purpose: the
frame composed in RGB over the whole image (sky, clouds, UAV, occluders, birds, gain and noise), converted to
BGR for the JPEG coder and back; the UAV sprite drawn face by face with its colour, the painter's order from
the face-by-face mean depths. The module under test composes in BGR, caches the sky window, paints the UAV and
the birds on patches only, orders the faces from vectorised means and draws the truth's sprite alpha only.
"""

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ccisac_camera import render
from ccisac_camera.scene import Scene, SceneConfig


# ---------------------------------------------------------------------------------------------- the reference
def _ref_sprite(camera, model, p, q, v, exposure_s, sun_dir, ambient=0.35):
    p = np.asarray(p, dtype=float)
    rot = Rotation.from_quat(q).as_matrix()
    faces = render._model_faces(model)
    if camera.to_camera(p)[2] <= max(2.0, model.span_m):
        return None
    sun = np.asarray(sun_dir, dtype=float)
    projected = []
    for verts, rgb, a, n in faces:
        uv, z = camera.project(verts @ rot.T + p)
        if not np.isfinite(uv).all():
            return None
        shade = ambient + (1.0 - ambient) * max(0.0, float(rot @ n @ sun))
        projected.append((float(z.mean()), uv, np.asarray(rgb, np.float32) * shade, a))
    allv = np.concatenate([q_[1] for q_ in projected])
    blur = np.zeros(2)
    if exposure_s > 0:
        uv0, _ = camera.project(p)
        uv1, _ = camera.project(p + 0.01 * np.asarray(v, dtype=float))
        if np.all(np.isfinite(uv1)):
            blur = (uv1 - uv0) / 0.01 * exposure_s
    margin = 2 + int(math.ceil(np.abs(blur).max()))
    x0, y0 = int(math.floor(allv[:, 0].min())) - margin, int(math.floor(allv[:, 1].min())) - margin
    w_px = int(math.ceil(allv[:, 0].max())) + margin - x0
    h_px = int(math.ceil(allv[:, 1].max())) + margin - y0
    if w_px > render.MAX_SPRITE_PX or h_px > render.MAX_SPRITE_PX:
        return None
    ss = render.SPRITE_SUPERSAMPLE
    color = np.zeros((h_px * ss, w_px * ss, 3), np.float32)
    alpha = np.zeros((h_px * ss, w_px * ss), np.float32)
    for _, uv, rgb, a in sorted(projected, key=lambda q_: -q_[0]):
        pts = np.round((uv - (x0, y0)) * ss * 4).astype(np.int32).reshape(-1, 1, 2)
        if a >= 1.0:
            cv2.fillPoly(color, [pts], tuple(float(c) for c in rgb), lineType=cv2.LINE_8, shift=2)
            cv2.fillPoly(alpha, [pts], 1.0, lineType=cv2.LINE_8, shift=2)
            continue
        bx, by, bw, bh = cv2.boundingRect(pts >> 2)
        bx, by = max(bx, 0), max(by, 0)
        if bw <= 0 or bh <= 0:
            continue
        m = np.zeros((bh + 1, bw + 1), np.float32)
        cv2.fillPoly(m, [pts - np.array([bx, by]) * 4], float(a), lineType=cv2.LINE_8, shift=2)
        m = m[: color.shape[0] - by, : color.shape[1] - bx]
        sl = (slice(by, by + m.shape[0]), slice(bx, bx + m.shape[1]))
        color[sl] = color[sl] * (1.0 - m[..., None]) + m[..., None] * rgb
        alpha[sl] = alpha[sl] * (1.0 - m) + m
    color = cv2.resize(color, (w_px, h_px), interpolation=cv2.INTER_AREA)
    alpha = cv2.resize(alpha, (w_px, h_px), interpolation=cv2.INTER_AREA)
    length = float(np.hypot(*blur))
    if length >= 1.0:
        k = int(math.ceil(length)) | 1
        kernel = np.zeros((k, k), np.float32)
        c = k // 2
        d = blur / length * (length / 2.0)
        cv2.line(kernel, (int(round(c - d[0])), int(round(c - d[1]))), (int(round(c + d[0])), int(round(c + d[1]))),
                 1.0, 1, cv2.LINE_AA)
        kernel /= kernel.sum()
        color = cv2.filter2D(color, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        alpha = cv2.filter2D(alpha, -1, kernel, borderType=cv2.BORDER_CONSTANT)
    return render.Sprite(x0, y0, color, np.clip(alpha, 0.0, 1.0))


def _ref_fields(renderer, setup):
    sky, cam = setup.sky, renderer.camera
    h, w = cam.height_px, cam.width_px
    uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = cam.ray_enu(np.stack([uu, vv], axis=-1)).astype(np.float32)
    up = np.clip(rays[..., 2], 0.0, 1.0)
    base = render.HORIZON_RGB + (render.ZENITH_RGB - render.HORIZON_RGB) * np.sqrt(up)[..., None]
    ang = np.arccos(np.clip(rays @ sky.sun_dir_enu.astype(np.float32), -1.0, 1.0))
    glow = 0.35 * np.exp(-ang / 0.35) + 1.2 * np.exp(-((ang / 0.05) ** 2))
    base = base + glow[..., None] * (render.SUN_RGB - base * 0.5)
    base = base + (sky.haze * (1.0 - up) ** 2)[..., None] * (render.HAZE_RGB - base)
    n = setup.n_frames
    dx, dy = sky.cloud_drift_px
    mx, my = int(abs(dx) * n) + 4, int(abs(dy) * n) + 4
    crng = np.random.default_rng(sky.seed)
    field = render.fractal_noise(crng, h + my, w + mx, sky.cloud_scale_px)
    detail = render.fractal_noise(crng, h + my, w + mx, sky.cloud_scale_px / 4)
    c_alpha = (np.clip((field - (1.0 - sky.cloud_cover)) / 0.18, 0.0, 1.0) * (0.6 + 0.4 * detail)).astype(np.float32)
    c_rgb = ((0.72 + 0.28 * detail)[..., None] * render.CLOUD_RGB * 255.0).astype(np.float32)
    occ_rgb = None
    if setup.occluder_alpha is not None:
        occ_rgb = np.zeros((h, w, 3), np.float32)
        for o in setup.occluders:
            occ_rgb[o.alpha > 0] = np.asarray(o.rgb, np.float32) * 255.0
    return (base * 255.0).astype(np.float32), c_alpha, (1.0 - c_alpha).astype(np.float32), c_rgb, (mx, my), occ_rgb


def _ref_render(renderer, truth, fields_cache, noise_rgb):
    scene = renderer.scene
    setup = scene.flight_setup(truth.flight_id)
    sky, k = setup.sky, truth.frame_index
    if truth.flight_id not in fields_cache:
        fields_cache[truth.flight_id] = _ref_fields(renderer, setup)
    base, c_alpha, c_beta, c_rgb, (mx, my), occ_rgb = fields_cache[truth.flight_id]
    h, w = renderer.camera.height_px, renderer.camera.width_px
    dx, dy = sky.cloud_drift_px
    ox = int(round(dx * k)) if dx >= 0 else mx - 4 + int(round(dx * k))
    oy = int(round(dy * k)) if dy >= 0 else my - 4 + int(round(dy * k))
    ox, oy = min(max(ox, 0), mx), min(max(oy, 0), my)
    win = (slice(oy, oy + h), slice(ox, ox + w))
    img = cv2.blendLinear(base, c_rgb[win], c_beta[win], c_alpha[win])
    sprite = _ref_sprite(renderer.camera, setup.model, truth.position_enu_m, truth.attitude_xyzw,
                         truth.velocity_enu_mps, sky.exposure_s, sky.sun_dir_enu)
    if sprite is not None:
        sh, sw = sprite.alpha.shape
        ix0, iy0, ix1, iy1 = max(sprite.x0, 0), max(sprite.y0, 0), min(sprite.x0 + sw, w), min(sprite.y0 + sh, h)
        if ix1 > ix0 and iy1 > iy0:
            sl = (slice(iy0 - sprite.y0, iy1 - sprite.y0), slice(ix0 - sprite.x0, ix1 - sprite.x0))
            a = sprite.alpha[sl][..., None]
            img[iy0:iy1, ix0:ix1] = img[iy0:iy1, ix0:ix1] * (1.0 - a) + 255.0 * sprite.color[sl]
    occ = setup.occluder_alpha
    if occ is not None:
        img = cv2.blendLinear(img, occ_rgb, (1.0 - occ).astype(np.float32) + 1e-6, occ)
    t = k / scene.fps
    for bird in setup.birds:
        if k < bird.first_frame:
            continue
        c = bird.position(k)
        if not (-bird.span_px < c[0] < w + bird.span_px and -bird.span_px < c[1] < h + bird.span_px):
            continue
        flap = math.sin(2 * math.pi * bird.flap_hz * t)
        half = bird.span_px / 2
        head = np.arctan2(bird.velocity_px[1], bird.velocity_px[0])
        px, py = -math.sin(head), math.cos(head)
        tip = half * (0.15 + 0.45 * flap)
        pts = [(c[0] - px * half - math.cos(head) * tip, c[1] - py * half - math.sin(head) * tip), (c[0], c[1]),
               (c[0] + px * half - math.cos(head) * tip, c[1] + py * half - math.sin(head) * tip)]
        arr = np.round(np.array(pts) * 4).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [arr], False, (255.0 * bird.gray,) * 3, max(1, int(round(bird.span_px / 10))),
                      cv2.LINE_AA, shift=2)
    gain = 1.0 + sky.illumination_amplitude * math.sin(
        2 * math.pi * t / sky.illumination_period_s + sky.illumination_phase_rad)
    nx, ny = np.random.default_rng((sky.seed, k)).integers(0, renderer.NOISE_MARGIN_PX, 2)
    out = cv2.addWeighted(img, gain, noise_rgb[ny:ny + h, nx:nx + w], sky.noise_sigma, 0.0, dtype=cv2.CV_8U)
    if sky.jpeg_quality < 100:
        bgr = cv2.cvtColor(out, cv2.COLOR_RGB2BGR)
        _, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, sky.jpeg_quality])
        out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return out


def _ref_noise(renderer, noise_seed=0):
    h, w, m = renderer.camera.height_px, renderer.camera.width_px, renderer.NOISE_MARGIN_PX
    return np.random.default_rng(noise_seed).standard_normal((h + m, w + m, 3)).astype(np.float32)


# ---------------------------------------------------------------------------------------------- the tests
class _LosslessScene(Scene):
    """Every flight's camera without the JPEG round trip (``jpeg_quality`` 100): the render's other exit."""

    def _make_setup(self, flight_id):
        s = super()._make_setup(flight_id)
        return replace(s, sky=replace(s.sky, jpeg_quality=100))


@pytest.fixture(autouse=True)
def _one_cv2_thread():
    before = cv2.getNumThreads()
    cv2.setNumThreads(1)  # as the nodes run; the patches are also checked with threads below
    yield
    cv2.setNumThreads(before)


@pytest.mark.parametrize("make_scene, frames", [
    # occluders and birds in every flight, 60-frame flights (flight changes, sky windows drifting)
    (lambda: Scene(SceneConfig(seed=5, frames_per_flight=60, occlusion_rate=1.0, bird_rate=3.0)), range(0, 120)),
    (lambda: Scene(SceneConfig.from_yaml(seed=9000)), range(200, 260)),  # in view, across a flight change
    (lambda: _LosslessScene(SceneConfig(seed=11, frames_per_flight=40, occlusion_rate=1.0, bird_rate=3.0)),
     range(0, 80, 2)),
])
def test_frames_are_bit_identical_to_the_reference(make_scene, frames):
    scene, ref_scene = make_scene(), make_scene()
    renderer = render.Renderer(scene)  # shares the scene's sprites (the truth draws them with their colour)
    ref_renderer = render.Renderer(ref_scene)
    cache, noise = {}, _ref_noise(ref_renderer)
    n_birds = n_occluded = n_uav = 0
    for k in frames:
        truth = scene.truth(k)
        assert truth == ref_scene.truth(k)
        got = renderer.render(truth)
        want = _ref_render(ref_renderer, truth, cache, noise)
        assert got.dtype == np.uint8 and np.array_equal(got, want), f"frame {k} differs"
        setup = scene.flight_setup(truth.flight_id)
        n_uav += truth.in_view
        n_occluded += truth.in_view and setup.occluder_alpha is not None
        n_birds += any(truth.frame_index >= b.first_frame for b in setup.birds)
    assert n_uav > 0
    if isinstance(scene, _LosslessScene) or scene.config.occlusion_rate == 1.0:
        assert n_occluded > 0 and n_birds > 0  # the case ran what it is for


def test_patches_are_bit_identical_with_opencv_threads():
    scene = Scene(SceneConfig(seed=5, frames_per_flight=60, occlusion_rate=1.0, bird_rate=3.0))
    ref = render.Renderer(Scene(scene.config))
    cache, noise = {}, _ref_noise(ref)
    cv2.setNumThreads(2)
    renderer = render.Renderer(scene)
    for k in range(60, 90):
        t = scene.truth(k)
        assert np.array_equal(renderer.render(t), _ref_render(ref, t, cache, noise)), f"frame {k} differs"


def test_truth_equals_the_reference_sprite_box():
    scene = Scene(SceneConfig(seed=9001, frames_per_flight=80, occlusion_rate=1.0))  # no renderer: alpha only
    W, H = scene.camera.width_px, scene.camera.height_px
    n_in = 0
    for k in range(0, 320, 2):
        t = scene.truth(k)
        setup = scene.flight_setup(t.flight_id)
        sp = _ref_sprite(scene.camera, setup.model, t.position_enu_m, t.attitude_xyzw, t.velocity_enu_mps,
                         setup.sky.exposure_s, setup.sky.sun_dir_enu)
        frac, box = render.sprite_visibility(sp, setup.occluder_alpha, W, H)
        if box is None or frac <= 0:
            assert not t.in_view
            continue
        n_in += 1
        x0, y0, x1, y1 = box
        assert t.in_view and t.visible_fraction == frac
        assert t.box_xywh == ((x0 + x1) / 2 / W, (y0 + y1) / 2 / H, (x1 - x0) / W, (y1 - y0) / H)
    assert n_in > 20


def test_the_scene_shares_coloured_sprites_only_once_a_renderer_asks():
    scene = Scene(SceneConfig(seed=5, frames_per_flight=60))
    k = next(k for k in range(600) if scene.truth(k).in_view)
    t = scene.truth(k)
    assert scene.sprite_for(t) == (False, None)  # drawn alpha-only: of no use to a renderer
    setup = scene.flight_setup(t.flight_id)
    args = (scene.camera, setup.model, t.position_enu_m, t.attitude_xyzw, t.velocity_enu_mps, setup.sky.exposure_s,
            setup.sky.sun_dir_enu)
    full, bare = render.render_uav_sprite(*args), render.render_uav_sprite(*args, with_color=False)
    assert bare.color is None and np.array_equal(bare.alpha, full.alpha) and (bare.x0, bare.y0) == (full.x0, full.y0)
    renderer = render.Renderer(scene)
    other = Scene(scene.config)
    t2 = scene.truth(k + 1)  # drawn after the renderer attached: with colour
    hit, sprite = scene.sprite_for(t2)
    assert hit and sprite.color is not None
    assert np.array_equal(renderer.render(t2), render.Renderer(other).render(other.truth(k + 1)))
    assert renderer.last_jpeg is not None and renderer.last_jpeg.dtype == np.uint8
    assert np.array_equal(cv2.imdecode(renderer.last_jpeg, cv2.IMREAD_COLOR_RGB), renderer.render(t2))


def test_painter_order_is_the_face_by_face_stable_sort():
    scene = Scene()
    faces = render._stacked_faces(render.Quadrotor(span_m=0.9))
    rng = np.random.default_rng(3)
    b = faces.bounds
    p0 = scene.camera.back_project(np.array([480.0, 270.0]), 50.0)
    quats = [(0.0, 0.0, 0.0, 1.0), (0.0, 0.0, math.sin(math.pi / 8), math.cos(math.pi / 8))]  # symmetric: ties
    quats += [tuple(q) for q in Rotation.random(200, random_state=4).as_quat()]
    ties = 0
    for q in quats:
        p = p0 + rng.normal(0.0, 5.0, 3)
        _, z = scene.camera.project(faces.verts @ Rotation.from_quat(q).as_matrix().T + p)
        means = [float(z[b[i]:b[i + 1]].mean()) for i in range(len(b) - 1)]
        want = sorted(range(len(means)), key=lambda i: -means[i])
        ties += len(set(means)) < len(means)
        assert render._painter_order(z, faces) == want
    assert ties > 0  # the exact ties (the arms' inner ends share a centroid) were exercised


def test_dirty_rects_are_disjoint_aligned_and_cover_their_members():
    rng = np.random.default_rng(0)
    W, H = 960, 540
    for _ in range(300):
        rects = []
        for _ in range(int(rng.integers(0, 6))):
            x0, y0 = (int(v) for v in rng.integers(-100, 1000, 2))
            rects.append((x0, y0, x0 + int(rng.integers(0, 200)), y0 + int(rng.integers(0, 200))))
        out = render._dirty_rects(rects, W, H)
        seen = []
        for (x0, y0, x1, y1), members in out:
            assert 0 <= x0 < x1 <= W and 0 <= y0 < y1 <= H
            assert x0 % render.PATCH_ALIGN_PX == 0 and x1 % render.PATCH_ALIGN_PX == 0
            for i in members:
                r = rects[i]
                assert x0 <= max(r[0], 0) and min(r[2], W) <= x1 and y0 <= max(r[1], 0) and min(r[3], H) <= y1
            assert members == sorted(members)
            seen += members
        for i, (a, _), in enumerate(out):
            for b_, _ in out[i + 1:]:
                assert not (a[0] < b_[2] and b_[0] < a[2] and a[1] < b_[3] and b_[1] < a[3])
        inside = [i for i, r in enumerate(rects) if min(r[2], W) > max(r[0], 0) and min(r[3], H) > max(r[1], 0)]
        assert sorted(seen) == inside
