"""Rendering of the camera frame: procedural sky, a projected 3-D quadrotor, impairments, sensor effects.

What this module implements (the camera's image formation; no paper equation, the paper uses real
DeepSense 6G frames, docs/reference.md section 4)
    * :class:`Quadrotor` and :func:`render_uav_sprite`: a small 3-D quadrotor (body box, four arms,
      four rotor disks) in the body frame (x forward, y left, z up), projected with the pinhole camera
      of ``world``, painted back-to-front with Lambert shading, rasterised 4x supersampled and
      box-filtered (anti-aliasing), and motion-blurred along its image velocity over the exposure time.
      Its pixel size and outline therefore follow distance and attitude.
    * :class:`Renderer`: a 960x540 RGB sky per flight (gradient by sun position, sun glow and glare,
      haze towards the horizon), fractal clouds that drift, illumination that changes over the flight,
      the UAV, foreground occluders, birds (flapping "V" distractors), Gaussian sensor noise and a JPEG
      round trip (block artefacts).

Why hand-written: no library renders a sky camera with these impairments; OpenCV does the
rasterisation, filtering and JPEG coding, numpy the compositing. The costly fields (sky, cloud noise,
sensor noise) are computed once per flight / per renderer and shifted per frame, so a frame costs a few
milliseconds.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from .world import PinholeCamera

#: Supersampling factor of the UAV sprite rasteriser.
SPRITE_SUPERSAMPLE = 4
#: Alpha above which a sprite pixel counts as UAV for the truth box (a labeller's visible extent).
BOX_ALPHA_THRESHOLD = 0.25
#: Largest sprite side [px] (a UAV closer than ~2 m would be larger; such frames are clipped).
MAX_SPRITE_PX = 400


# --------------------------------------------------------------------------------------------------
# the quadrotor model


@dataclass(frozen=True)
class Quadrotor:
    """Geometry and colours of a quadrotor; ``span_m`` = motor-to-motor diagonal [m].

    Proportions (documented choice, DJI-like X frame): body box 0.36 x 0.24 x 0.12 of the span,
    arms 0.05 of the span wide, rotor disks of radius 0.23 span, 0.06 span above the arms.
    Colours are RGB in [0, 1].
    """

    span_m: float = 0.5
    body_rgb: tuple[float, float, float] = (0.85, 0.85, 0.85)
    arm_rgb: tuple[float, float, float] = (0.25, 0.25, 0.25)
    rotor_rgb: tuple[float, float, float] = (0.55, 0.55, 0.58)
    rotor_alpha: float = 0.55

    def polygons(self) -> list[tuple[np.ndarray, tuple[float, float, float], float, np.ndarray]]:
        """Faces in the body frame: list of (vertices (k, 3) [m], rgb, alpha, outward normal (3,))."""
        s = self.span_m
        faces = []
        faces += _box_faces(np.zeros(3), np.array([0.18, 0.12, 0.06]) * s, self.body_rgb)
        r = s / 2.0
        for k in range(4):
            ang = math.pi / 4 + k * math.pi / 2
            tip = np.array([r * math.cos(ang), r * math.sin(ang), 0.0])
            mid = tip / 2.0
            half = np.array([r / 2.0, 0.025 * s, 0.015 * s])
            rot = Rotation.from_euler("z", ang).as_matrix()
            for verts, rgb, alpha, n in _box_faces(np.zeros(3), half, self.arm_rgb):
                faces.append((verts @ rot.T + mid, rgb, alpha, rot @ n))
            circle = np.linspace(0, 2 * np.pi, 17)[:-1]
            disk = np.stack([tip[0] + 0.23 * s * np.cos(circle), tip[1] + 0.23 * s * np.sin(circle),
                             np.full_like(circle, 0.06 * s)], axis=1)
            faces.append((disk, self.rotor_rgb, self.rotor_alpha, np.array([0.0, 0.0, 1.0])))
        return faces


def _box_faces(centre, half, rgb):
    hx, hy, hz = half
    corners = np.array([[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    idx = {  # face -> corner indices in cyclic order, outward normal
        "+x": ([4, 5, 7, 6], (1, 0, 0)), "-x": ([0, 2, 3, 1], (-1, 0, 0)),
        "+y": ([2, 6, 7, 3], (0, 1, 0)), "-y": ([0, 1, 5, 4], (0, -1, 0)),
        "+z": ([1, 3, 7, 5], (0, 0, 1)), "-z": ([0, 4, 6, 2], (0, 0, -1)),
    }
    return [(corners[i] + centre, rgb, 1.0, np.array(n, dtype=float)) for i, n in idx.values()]


@functools.lru_cache(maxsize=32)
def _model_faces(model: Quadrotor):
    return model.polygons()


@dataclass(frozen=True, eq=False)
class _StackedFaces:
    """The faces of a model stacked for one projection per frame: vertices (V, 3) [m], face ``i``
    owning rows ``bounds[i]:bounds[i + 1]``; normals (F, 3); shading colours (F, 3) float32; alphas (F,)."""

    verts: np.ndarray
    bounds: tuple[int, ...]
    normals: np.ndarray
    rgb: np.ndarray
    alpha: tuple[float, ...]


@functools.lru_cache(maxsize=32)
def _stacked_faces(model: Quadrotor) -> _StackedFaces:
    faces = _model_faces(model)
    bounds = np.cumsum([0] + [len(f[0]) for f in faces])
    return _StackedFaces(np.concatenate([f[0] for f in faces]), tuple(int(b) for b in bounds),
                         np.array([f[3] for f in faces], dtype=float),
                         np.array([np.asarray(f[1], dtype=np.float32) for f in faces]), tuple(f[2] for f in faces))


@dataclass(frozen=True, eq=False)
class Sprite:
    """A rendered UAV: top-left pixel ``(x0, y0)`` of the patch, premultiplied colour (h, w, 3) and alpha
    (h, w), both float32 in [0, 1]. The patch may extend beyond the image."""

    x0: int
    y0: int
    color: np.ndarray
    alpha: np.ndarray

    @property
    def total_alpha(self) -> float:
        return float(self.alpha.sum())


def render_uav_sprite(camera: PinholeCamera, model: Quadrotor, position_enu_m, attitude_xyzw,
                      velocity_enu_mps=(0.0, 0.0, 0.0), exposure_s: float = 0.0,
                      sun_dir_enu=(0.0, 0.0, 1.0), ambient: float = 0.35) -> Sprite | None:
    """Project and rasterise the quadrotor at a pose; None if it is behind the camera or too close.

    Shading: ``rgb * (ambient + (1 - ambient) max(0, n . sun))`` per face (Lambert).
    Motion blur: the sprite is convolved with a line of length ``|du/dt| * exposure_s`` [px] along the
    image velocity of the UAV centre (``velocity_enu_mps`` [m/s] projected over 10 ms).
    """
    p = np.asarray(position_enu_m, dtype=float)
    rot = Rotation.from_quat(attitude_xyzw).as_matrix()
    faces = _stacked_faces(model)
    depth_c = camera.to_camera(p)[2]
    if depth_c <= max(2.0, model.span_m):
        return None
    sun = np.asarray(sun_dir_enu, dtype=float)
    # every vertex in one projection (the same products per vertex as face by face)
    allv, z_all = camera.project(faces.verts @ rot.T + p)
    if not np.isfinite(allv).all():
        return None
    b = faces.bounds
    projected = []
    for i, a in enumerate(faces.alpha):
        shade = ambient + (1.0 - ambient) * max(0.0, float(rot @ faces.normals[i] @ sun))
        projected.append((float(z_all[b[i]:b[i + 1]].mean()), i, faces.rgb[i] * shade, a))
    # motion blur vector [px] over the exposure
    blur = np.zeros(2)
    if exposure_s > 0:
        step = 0.01
        uv0, _ = camera.project(p)
        uv1, _ = camera.project(p + step * np.asarray(velocity_enu_mps, dtype=float))
        if np.all(np.isfinite(uv1)):
            blur = (uv1 - uv0) / step * exposure_s
    margin = 2 + int(math.ceil(np.abs(blur).max()))
    x0 = int(math.floor(allv[:, 0].min())) - margin
    y0 = int(math.floor(allv[:, 1].min())) - margin
    x1 = int(math.ceil(allv[:, 0].max())) + margin
    y1 = int(math.ceil(allv[:, 1].max())) + margin
    w_px, h_px = x1 - x0, y1 - y0
    if w_px > MAX_SPRITE_PX or h_px > MAX_SPRITE_PX:
        return None
    ss = SPRITE_SUPERSAMPLE
    color = np.zeros((h_px * ss, w_px * ss, 3), np.float32)
    alpha = np.zeros((h_px * ss, w_px * ss), np.float32)
    shift = 2  # 2 fractional bits for cv2.fillPoly on top of the supersampling
    # fixed-point vertices of every face at once (elementwise: the same values as face by face)
    pts_all = np.round((allv - (x0, y0)) * ss * (1 << shift)).astype(np.int32)
    for _, i, rgb, a in sorted(projected, key=lambda q: -q[0]):  # far faces first (painter's algorithm)
        pts = pts_all[b[i]:b[i + 1]].reshape(-1, 1, 2)
        if a >= 1.0:
            cv2.fillPoly(color, [pts], tuple(float(c) for c in rgb), lineType=cv2.LINE_8, shift=shift)
            cv2.fillPoly(alpha, [pts], 1.0, lineType=cv2.LINE_8, shift=shift)
            continue
        # translucent face (spinning rotor disk): blend over its bounding box only
        bx, by, bw, bh = cv2.boundingRect(pts >> shift)
        bx, by = max(bx, 0), max(by, 0)
        if bw <= 0 or bh <= 0:
            continue
        m = np.zeros((bh + 1, bw + 1), np.float32)
        cv2.fillPoly(m, [pts - np.array([bx, by]) * (1 << shift)], float(a), lineType=cv2.LINE_8, shift=shift)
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
    return Sprite(x0, y0, color, np.clip(alpha, 0.0, 1.0))


def sprite_visibility(sprite: Sprite | None, occluder_alpha: np.ndarray | None, width_px: int, height_px: int):
    """Visible alpha of a sprite inside the image and outside occluders.

    Returns (visible_fraction in [0, 1], box ``(x0, y0, x1, y1)`` [px, pixel edges] of the visible pixels
    with alpha > :data:`BOX_ALPHA_THRESHOLD`, or None when nothing is visible).
    """
    if sprite is None or sprite.total_alpha <= 0:
        return 0.0, None
    h, w = sprite.alpha.shape
    ix0, iy0 = max(sprite.x0, 0), max(sprite.y0, 0)
    ix1, iy1 = min(sprite.x0 + w, width_px), min(sprite.y0 + h, height_px)
    if ix1 <= ix0 or iy1 <= iy0:
        return 0.0, None
    a = sprite.alpha[iy0 - sprite.y0:iy1 - sprite.y0, ix0 - sprite.x0:ix1 - sprite.x0]
    if occluder_alpha is not None:
        a = a * (1.0 - occluder_alpha[iy0:iy1, ix0:ix1])
    frac = float(min(1.0, a.sum() / sprite.total_alpha))
    ys, xs = np.nonzero(a > BOX_ALPHA_THRESHOLD)
    if len(xs) == 0:
        return frac, None
    return frac, (ix0 + int(xs.min()), iy0 + int(ys.min()), ix0 + int(xs.max()) + 1, iy0 + int(ys.max()) + 1)


# --------------------------------------------------------------------------------------------------
# per-flight appearance (sampled by the scene) and the renderer


@dataclass(frozen=True)
class SkyParams:
    """Appearance of one flight's sky and sensor. Angles [rad], colours RGB in [0, 1]."""

    sun_azimuth_rad: float = 2.5
    sun_elevation_rad: float = 0.7
    cloud_cover: float = 0.3  # fraction of the sky covered, [0, 1]
    cloud_drift_px: tuple[float, float] = (0.5, 0.1)  # per frame
    cloud_scale_px: float = 180.0  # size of the largest cloud structures
    haze: float = 0.2  # [0, 1]
    illumination_amplitude: float = 0.08  # relative brightness swing over the flight
    illumination_period_s: float = 6.0
    illumination_phase_rad: float = 0.0
    noise_sigma: float = 2.0  # sensor noise std [8-bit levels]
    jpeg_quality: int = 85  # [1, 100]; 100 and above disables the JPEG round trip
    exposure_s: float = 1.0 / 250.0
    seed: int = 0

    @property
    def sun_dir_enu(self) -> np.ndarray:
        ce = math.cos(self.sun_elevation_rad)
        return np.array([ce * math.sin(self.sun_azimuth_rad), ce * math.cos(self.sun_azimuth_rad),
                         math.sin(self.sun_elevation_rad)])


@dataclass(frozen=True)
class Bird:
    """A bird distractor: image track ``start + velocity * (k - first_frame)`` [px], wing span [px],
    flap frequency [Hz]; visible from ``first_frame`` on (frame indices within the flight)."""

    start_px: tuple[float, float]
    velocity_px: tuple[float, float]
    span_px: float
    flap_hz: float
    first_frame: int
    gray: float = 0.15

    def position(self, k: int) -> np.ndarray:
        return np.asarray(self.start_px) + np.asarray(self.velocity_px) * (k - self.first_frame)


@dataclass(frozen=True, eq=False)
class Occluder:
    """A static foreground object (branch with leaves, pole, wire): alpha (H, W) float32 and RGB colour."""

    alpha: np.ndarray
    rgb: tuple[float, float, float]
    kind: str = "foliage"


def fractal_noise(rng: np.random.Generator, height: int, width: int, scale_px: float, octaves: int = 5):
    """Fractal value noise in [0, 1], (height, width) float32: octaves of bicubically upsampled white noise,
    amplitude halving per octave, the coarsest cell ``scale_px`` wide."""
    out = np.zeros((height, width), np.float32)
    amp, total = 1.0, 0.0
    cell = scale_px
    for _ in range(octaves):
        gh, gw = max(2, int(height / cell) + 3), max(2, int(width / cell) + 3)
        grid = rng.random((gh, gw)).astype(np.float32)
        up = cv2.resize(grid, (int(gw * cell), int(gh * cell)), interpolation=cv2.INTER_CUBIC)
        out += amp * up[:height, :width]
        total += amp
        amp *= 0.5
        cell = max(2.0, cell / 2.0)
    out /= total
    lo, hi = np.percentile(out, (1, 99))
    return np.clip((out - lo) / max(hi - lo, 1e-6), 0.0, 1.0)


#: Colours of the clear sky model (RGB in [0, 1]; documented choice after photographs of a blue sky).
ZENITH_RGB = np.array([0.22, 0.42, 0.78], np.float32)
HORIZON_RGB = np.array([0.70, 0.80, 0.92], np.float32)
HAZE_RGB = np.array([0.86, 0.87, 0.88], np.float32)
SUN_RGB = np.array([1.0, 0.97, 0.90], np.float32)
CLOUD_RGB = np.array([0.97, 0.97, 0.98], np.float32)


class Renderer:
    """Renders camera frames of a flight. ``render(truth)`` uses the scene's per-flight setup.

    ``scene`` is a :class:`ccisac_camera.scene.Scene` (anything with ``camera``, ``fps`` and
    ``flight_setup(flight_id)``). Deterministic: the same truth gives the same frame.
    """

    #: Side margin [px] of the sensor-noise bank (frames take random windows from it).
    NOISE_MARGIN_PX = 64

    def __init__(self, scene, noise_seed: int = 0):
        self.scene = scene
        self.camera: PinholeCamera = scene.camera
        h, w = self.camera.height_px, self.camera.width_px
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        self._rays = self.camera.ray_enu(np.stack([u, v], axis=-1)).astype(np.float32)
        nrng = np.random.default_rng(noise_seed)
        m = self.NOISE_MARGIN_PX
        self._noise = nrng.standard_normal((h + m, w + m, 3)).astype(np.float32)
        self._flight_cache: dict[int, tuple] = {}

    # sky of one flight ----------------------------------------------------------------------------
    def _flight_fields(self, flight_id: int):
        if flight_id in self._flight_cache:
            return self._flight_cache[flight_id]
        setup = self.scene.flight_setup(flight_id)
        sky = setup.sky
        h, w = self.camera.height_px, self.camera.width_px
        up = np.clip(self._rays[..., 2], 0.0, 1.0)
        base = HORIZON_RGB + (ZENITH_RGB - HORIZON_RGB) * np.sqrt(up)[..., None]
        cos_sun = np.clip(self._rays @ sky.sun_dir_enu.astype(np.float32), -1.0, 1.0)
        ang = np.arccos(cos_sun)
        glow = 0.35 * np.exp(-ang / 0.35) + 1.2 * np.exp(-((ang / 0.05) ** 2))  # halo + glare core
        base = base + glow[..., None] * (SUN_RGB - base * 0.5)
        haze = sky.haze * (1.0 - up) ** 2
        base = base + haze[..., None] * (HAZE_RGB - base)
        n = setup.n_frames
        dx, dy = sky.cloud_drift_px
        mx, my = int(abs(dx) * n) + 4, int(abs(dy) * n) + 4
        crng = np.random.default_rng(sky.seed)
        field = fractal_noise(crng, h + my, w + mx, sky.cloud_scale_px)
        detail = fractal_noise(crng, h + my, w + mx, sky.cloud_scale_px / 4)
        thr = 1.0 - sky.cloud_cover
        cloud_alpha = (np.clip((field - thr) / 0.18, 0.0, 1.0) * (0.6 + 0.4 * detail)).astype(np.float32)
        cloud_rgb = ((0.72 + 0.28 * detail)[..., None] * CLOUD_RGB * 255.0).astype(np.float32)
        occ = setup.occluder_alpha
        occ_rgb = None
        if occ is not None:
            occ_rgb = np.zeros((h, w, 3), np.float32)
            for o in setup.occluders:
                occ_rgb[o.alpha > 0] = np.asarray(o.rgb, np.float32) * 255.0
        out = ((base * 255.0).astype(np.float32), cloud_alpha, (1.0 - cloud_alpha).astype(np.float32), cloud_rgb,
               (mx, my), occ, None if occ is None else (1.0 - occ).astype(np.float32), occ_rgb)
        if len(self._flight_cache) >= 2:
            self._flight_cache.pop(next(iter(self._flight_cache)))
        self._flight_cache[flight_id] = out
        return out

    def prepare(self, flight_id: int) -> None:
        """Build the sky fields of a flight ahead of its first frame (they cost ~150 ms once per flight)."""
        self._flight_fields(int(flight_id))

    # one frame ------------------------------------------------------------------------------------
    def render(self, truth) -> np.ndarray:
        """The RGB frame (H, W, 3) uint8 for a ``UAVTruth`` of the scene."""
        setup = self.scene.flight_setup(truth.flight_id)
        k = truth.frame_index
        sky = setup.sky
        base, c_alpha, c_beta, c_rgb, (mx, my), occ, occ_beta, occ_rgb = self._flight_fields(truth.flight_id)
        h, w = self.camera.height_px, self.camera.width_px
        dx, dy = sky.cloud_drift_px
        ox = int(round(dx * k)) if dx >= 0 else mx - 4 + int(round(dx * k))
        oy = int(round(dy * k)) if dy >= 0 else my - 4 + int(round(dy * k))
        ox, oy = min(max(ox, 0), mx), min(max(oy, 0), my)
        win = (slice(oy, oy + h), slice(ox, ox + w))
        # per-pixel alpha blend sky / clouds (cv2.blendLinear: (w1 s1 + w2 s2) / (w1 + w2)); the windows are
        # row-strided views, which OpenCV reads in place (no copy of the three fields per frame)
        img = cv2.blendLinear(base, c_rgb[win], c_beta[win], c_alpha[win])
        # the UAV (the sprite the scene drew for this truth if it has it: the same pose gives the same sprite)
        cached, sprite = self.scene.sprite_for(truth) if hasattr(self.scene, "sprite_for") else (False, None)
        if not cached:
            sprite = render_uav_sprite(self.camera, setup.model, truth.position_enu_m, truth.attitude_xyzw,
                                       truth.velocity_enu_mps, sky.exposure_s, sky.sun_dir_enu)
        if sprite is not None:
            _composite(img, sprite)
        # foreground occluders
        if occ is not None:
            img = cv2.blendLinear(img, occ_rgb, occ_beta + 1e-6, occ)
        # birds
        t = k / self.scene.fps
        for bird in setup.birds:
            if k < bird.first_frame:
                continue
            c = bird.position(k)
            if not (-bird.span_px < c[0] < w + bird.span_px and -bird.span_px < c[1] < h + bird.span_px):
                continue
            flap = math.sin(2 * math.pi * bird.flap_hz * t)
            half = bird.span_px / 2
            head = np.arctan2(bird.velocity_px[1], bird.velocity_px[0])
            px, py = -math.sin(head), math.cos(head)  # across the flight direction
            tip_dy = half * (0.15 + 0.45 * flap)
            pts = [(c[0] - px * half - math.cos(head) * tip_dy, c[1] - py * half - math.sin(head) * tip_dy),
                   (c[0], c[1]),
                   (c[0] + px * half - math.cos(head) * tip_dy, c[1] + py * half - math.sin(head) * tip_dy)]
            arr = np.round(np.array(pts) * 4).astype(np.int32).reshape(-1, 1, 2)
            thick = max(1, int(round(bird.span_px / 10)))
            cv2.polylines(img, [arr], False, (255.0 * bird.gray,) * 3, thick, cv2.LINE_AA, shift=2)
        # illumination over the flight, sensor noise, quantisation, JPEG
        gain = 1.0 + sky.illumination_amplitude * math.sin(
            2 * math.pi * t / sky.illumination_period_s + sky.illumination_phase_rad)
        rng = np.random.default_rng((sky.seed, k))
        nx, ny = rng.integers(0, self.NOISE_MARGIN_PX, 2)
        noise = self._noise[ny:ny + h, nx:nx + w]
        out = cv2.addWeighted(img, gain, noise, sky.noise_sigma, 0.0, dtype=cv2.CV_8U)  # saturating cast
        if sky.jpeg_quality < 100:
            out = jpeg_roundtrip(out, sky.jpeg_quality)
        return out


def _composite(img: np.ndarray, sprite: Sprite) -> None:
    h, w = img.shape[:2]
    sh, sw = sprite.alpha.shape
    ix0, iy0 = max(sprite.x0, 0), max(sprite.y0, 0)
    ix1, iy1 = min(sprite.x0 + sw, w), min(sprite.y0 + sh, h)
    if ix1 <= ix0 or iy1 <= iy0:
        return
    sl = (slice(iy0 - sprite.y0, iy1 - sprite.y0), slice(ix0 - sprite.x0, ix1 - sprite.x0))
    a = sprite.alpha[sl][..., None]
    region = img[iy0:iy1, ix0:ix1]
    img[iy0:iy1, ix0:ix1] = region * (1.0 - a) + 255.0 * sprite.color[sl]


def jpeg_roundtrip(rgb: np.ndarray, quality: int) -> np.ndarray:
    """Encode/decode an RGB uint8 frame as JPEG at ``quality`` [1, 100] (block and ringing artefacts)."""
    if not 1 <= int(quality) <= 100:
        raise ValueError(f"quality: expected an integer in [1, 100], got {quality}")
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("jpeg_roundtrip: OpenCV could not encode the frame")
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
