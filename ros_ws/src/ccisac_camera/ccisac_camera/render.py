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
milliseconds. Per frame, the sky with its cloud window is kept while the window does not move, the UAV and
the birds are painted on patches around them only, and the frame is composed in the JPEG coder's BGR order:
each pixel is the value the whole-frame composition gives (docs/camera.md, "Render and truth cost"). The
truth box needs the sprite's alpha only (``render_uav_sprite(..., with_color=False)``).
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
    owning rows ``bounds[i]:bounds[i + 1]``; normals (F, 3); shading colours (F, 3) float32; alphas (F,);
    ``groups``: per vertex count ``c``, (face indices (g,), their vertex rows (g, c)) for the vectorised
    mean depth of :func:`_painter_order`."""

    verts: np.ndarray
    bounds: tuple[int, ...]
    normals: np.ndarray
    rgb: np.ndarray
    alpha: tuple[float, ...]
    groups: tuple[tuple[np.ndarray, np.ndarray], ...]


@functools.lru_cache(maxsize=32)
def _stacked_faces(model: Quadrotor) -> _StackedFaces:
    faces = _model_faces(model)
    bounds = np.cumsum([0] + [len(f[0]) for f in faces])
    counts = np.diff(bounds)
    groups = tuple((np.flatnonzero(counts == c), np.array([np.arange(bounds[i], bounds[i + 1])
                                                          for i in np.flatnonzero(counts == c)]))
                   for c in np.unique(counts))
    return _StackedFaces(np.concatenate([f[0] for f in faces]), tuple(int(b) for b in bounds),
                         np.array([f[3] for f in faces], dtype=float),
                         np.array([np.asarray(f[1], dtype=np.float32) for f in faces]), tuple(f[2] for f in faces),
                         groups)


#: Relative gap [-] between the vectorised mean depths of two faces at or below which :func:`_painter_order`
#: compares their face-by-face means instead: the two means differ by a few ulp (< 1e-14 relative) at most, so
#: a larger gap orders two faces as the face-by-face means do.
PAINTER_TIE_RTOL = 1e-9


def _painter_order(z_all: np.ndarray, faces: _StackedFaces) -> list[int]:
    """Face indices far to near (painter's algorithm): by descending mean vertex depth ``z_all`` (V,) [m], ties
    in face order, i.e. the order of a stable sort on the face-by-face ``-z[b_i:b_i+1].mean()``.

    The vectorised means order the faces; each run of faces whose neighbouring vectorised means lie within
    :data:`PAINTER_TIE_RTOL` (exact ties: the four arms' inner end faces share their centroid) is re-sorted on
    the face-by-face means. Faces in different runs are further apart than the two means can differ, so the
    result is that stable sort."""
    depth = np.empty(len(faces.alpha))
    for idx, rows in faces.groups:
        depth[idx] = z_all[rows].mean(axis=1)
    order = np.argsort(-depth, kind="stable").tolist()
    ranked = depth[order]
    close = np.flatnonzero(ranked[:-1] - ranked[1:] <= PAINTER_TIE_RTOL * max(1.0, float(np.abs(ranked).max())))
    if len(close) == 0:
        return order
    b = faces.bounds
    j, n = 0, len(close)
    while j < n:  # maximal runs order[s:e + 1] of close neighbours
        s = e = int(close[j])
        while j < n and int(close[j]) == e:
            e += 1
            j += 1
        run = order[s:e + 1]
        exact = {i: float(z_all[b[i]:b[i + 1]].mean()) for i in run}
        order[s:e + 1] = sorted(run, key=lambda i: (-exact[i], i))
    return order


@dataclass(frozen=True, eq=False)
class Sprite:
    """A rendered UAV: top-left pixel ``(x0, y0)`` of the patch, premultiplied colour (h, w, 3) and alpha
    (h, w), both float32 in [0, 1]. The patch may extend beyond the image. ``color`` is None for a sprite
    drawn with ``with_color=False`` (the truth box needs the alpha only)."""

    x0: int
    y0: int
    color: np.ndarray | None
    alpha: np.ndarray

    @property
    def total_alpha(self) -> float:
        return float(self.alpha.sum())


def sprite_rotation(attitude_xyzw) -> np.ndarray:
    """The (3, 3) rotation matrix (body -> ``bs_enu``) :func:`render_uav_sprite` draws an attitude (x, y, z, w) with:
    all the sprite reads of the attitude (two quaternions of the same matrix give the same sprite)."""
    return Rotation.from_quat(attitude_xyzw).as_matrix()


def motion_blur_plan(camera: PinholeCamera, position_enu_m, velocity_enu_mps, exposure_s: float):
    """Everything of the motion blur that :func:`render_uav_sprite` uses: ``(margin, line)``, the sprite's margin
    [px] around the projected vertices and the blur kernel's line ``(k, start, end)`` (a k x k kernel, integer end
    points [px]), None when the blur is shorter than a pixel. The blur vector is the image velocity of the UAV
    centre (``velocity_enu_mps`` [m/s] projected over 10 ms) times ``exposure_s`` [s]. Two velocities with the
    same plan give the same sprite bit for bit (the sprite reads the velocity through this alone), which lets a
    renderer reuse the scene's sprite for a truth whose velocity came back from a message a rounding apart
    (``Scene.sprite_for``)."""
    p = np.asarray(position_enu_m, dtype=float)
    blur = np.zeros(2)
    if exposure_s > 0:
        step = 0.01
        uv0, _ = camera.project(p)
        uv1, _ = camera.project(p + step * np.asarray(velocity_enu_mps, dtype=float))
        if np.all(np.isfinite(uv1)):
            blur = (uv1 - uv0) / step * exposure_s
    margin = 2 + int(math.ceil(np.abs(blur).max()))
    length = float(np.hypot(*blur))
    if not length >= 1.0:
        return margin, None
    k = int(math.ceil(length)) | 1
    c = k // 2
    d = blur / length * (length / 2.0)
    return margin, (k, (int(round(c - d[0])), int(round(c - d[1]))), (int(round(c + d[0])), int(round(c + d[1]))))


def render_uav_sprite(camera: PinholeCamera, model: Quadrotor, position_enu_m, attitude_xyzw,
                      velocity_enu_mps=(0.0, 0.0, 0.0), exposure_s: float = 0.0,
                      sun_dir_enu=(0.0, 0.0, 1.0), ambient: float = 0.35, with_color: bool = True, *,
                      rotation: np.ndarray | None = None, blur_plan: tuple | None = None) -> Sprite | None:
    """Project and rasterise the quadrotor at a pose; None if it is behind the camera or too close.

    Shading: ``rgb * (ambient + (1 - ambient) max(0, n . sun))`` per face (Lambert).
    Motion blur: the sprite is convolved with a line of length ``|du/dt| * exposure_s`` [px] along the
    image velocity of the UAV centre (``velocity_enu_mps`` [m/s] projected over 10 ms).
    ``with_color=False``: the alpha alone (the same values as with the colour; ``Sprite.color`` is None).
    ``rotation`` / ``blur_plan``: :func:`sprite_rotation` / :func:`motion_blur_plan` of these inputs when the
    caller has them already (None: computed here).
    """
    p = np.asarray(position_enu_m, dtype=float)
    rot = sprite_rotation(attitude_xyzw) if rotation is None else rotation
    faces = _stacked_faces(model)
    depth_c = camera.to_camera(p)[2]
    if depth_c <= max(2.0, model.span_m):
        return None
    # every vertex in one projection (the same products per vertex as face by face)
    allv, z_all = camera.project(faces.verts @ rot.T + p)
    if not np.isfinite(allv).all():
        return None
    b = faces.bounds
    order = _painter_order(z_all, faces)
    if with_color:
        sun = np.asarray(sun_dir_enu, dtype=float)
        shaded = {i: faces.rgb[i] * (ambient + (1.0 - ambient) * max(0.0, float(rot @ faces.normals[i] @ sun)))
                  for i in order}
    margin, line = motion_blur_plan(camera, p, velocity_enu_mps, exposure_s) if blur_plan is None else blur_plan
    x0 = int(math.floor(allv[:, 0].min())) - margin
    y0 = int(math.floor(allv[:, 1].min())) - margin
    x1 = int(math.ceil(allv[:, 0].max())) + margin
    y1 = int(math.ceil(allv[:, 1].max())) + margin
    w_px, h_px = x1 - x0, y1 - y0
    if w_px > MAX_SPRITE_PX or h_px > MAX_SPRITE_PX:
        return None
    ss = SPRITE_SUPERSAMPLE
    color = np.zeros((h_px * ss, w_px * ss, 3), np.float32) if with_color else None
    alpha = np.zeros((h_px * ss, w_px * ss), np.float32)
    shift = 2  # 2 fractional bits for cv2.fillPoly on top of the supersampling
    # fixed-point vertices of every face at once (elementwise: the same values as face by face)
    pts_all = np.round((allv - (x0, y0)) * ss * (1 << shift)).astype(np.int32)
    for i in order:  # far faces first (painter's algorithm)
        a = faces.alpha[i]
        pts = pts_all[b[i]:b[i + 1]].reshape(-1, 1, 2)
        if a >= 1.0:
            if with_color:
                cv2.fillPoly(color, [pts], tuple(shaded[i].tolist()), lineType=cv2.LINE_8, shift=shift)
            cv2.fillPoly(alpha, [pts], 1.0, lineType=cv2.LINE_8, shift=shift)
            continue
        # translucent face (spinning rotor disk): blend over its bounding box only
        bx, by, bw, bh = cv2.boundingRect(pts >> shift)
        bx, by = max(bx, 0), max(by, 0)
        if bw <= 0 or bh <= 0:
            continue
        m = np.zeros((bh + 1, bw + 1), np.float32)
        cv2.fillPoly(m, [pts - np.array([bx, by]) * (1 << shift)], float(a), lineType=cv2.LINE_8, shift=shift)
        m = m[: alpha.shape[0] - by, : alpha.shape[1] - bx]
        sl = (slice(by, by + m.shape[0]), slice(bx, bx + m.shape[1]))
        if with_color:
            color[sl] = color[sl] * (1.0 - m[..., None]) + m[..., None] * shaded[i]
        alpha[sl] = alpha[sl] * (1.0 - m) + m
    alpha = cv2.resize(alpha, (w_px, h_px), interpolation=cv2.INTER_AREA)
    if with_color:
        color = cv2.resize(color, (w_px, h_px), interpolation=cv2.INTER_AREA)
    if line is not None:
        k, start, end = line
        kernel = np.zeros((k, k), np.float32)
        cv2.line(kernel, start, end, 1.0, 1, cv2.LINE_AA)
        kernel /= kernel.sum()
        if with_color:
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

    Internally the frame is composed in BGR channel order (the per-flight fields and the noise bank are stored
    so), the order the JPEG coder reads; the decoder writes RGB. Every pixel is the same value as when composed
    in RGB and converted around the coder (docs/camera.md, "Render and truth cost").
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
        # the bank's RGB draw, stored in BGR order like the frame (the same numbers per pixel and channel)
        self._noise = np.ascontiguousarray(nrng.standard_normal((h + m, w + m, 3)).astype(np.float32)[..., ::-1])
        self._flight_cache: dict[int, tuple] = {}
        self._sky_key, self._sky = None, None  # _sky_frame's last window
        #: The JPEG file (bytes as (n,) uint8) whose decoding the last :meth:`render` returned, None when that
        #: flight's ``jpeg_quality`` >= 100: what the simulated camera delivered, ready to publish as it is.
        self.last_jpeg: np.ndarray | None = None
        if callable(getattr(scene, "share_sprites", None)):
            scene.share_sprites()  # the scene's truth draws the sprite's colour too: render reuses it (sprite_for)

    # sky of one flight ----------------------------------------------------------------------------
    def _flight_fields(self, flight_id: int):
        cached = self._flight_cache.get(flight_id)  # one lookup: prepare() may fill the cache from another thread
        if cached is not None:
            return cached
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
        cloud_bgr = ((0.72 + 0.28 * detail)[..., None] * CLOUD_RGB[::-1] * 255.0).astype(np.float32)
        occ = setup.occluder_alpha
        occ_bgr = None
        if occ is not None:
            occ_bgr = np.zeros((h, w, 3), np.float32)
            for o in setup.occluders:
                occ_bgr[o.alpha > 0] = np.asarray(o.rgb, np.float32)[::-1] * 255.0
        base_bgr = np.ascontiguousarray((base * 255.0).astype(np.float32)[..., ::-1])
        # the occluder blend's weights: (1 - occ) + 1e-6 keeps the sum of the two above zero
        out = (base_bgr, cloud_alpha, (1.0 - cloud_alpha).astype(np.float32), cloud_bgr,
               (mx, my), occ, None if occ is None else (1.0 - occ).astype(np.float32) + 1e-6, occ_bgr)
        if len(self._flight_cache) >= 2:
            self._flight_cache.pop(next(iter(self._flight_cache)))
        self._flight_cache[flight_id] = out
        return out

    def prepare(self, flight_id: int) -> None:
        """Build the sky fields of a flight ahead of its first frame (they cost ~150 ms once per flight)."""
        self._flight_fields(int(flight_id))

    # one frame ------------------------------------------------------------------------------------
    def _sky_frame(self, flight_id: int, fields, ox: int, oy: int):
        """The flight's sky with the cloud window at ``(ox, oy)`` [px], before and after the occluders (BGR float32
        (H, W, 3), read-only; the same object twice without occluders). The last window is kept: the clouds drift
        less than a pixel per frame, so consecutive frames often share it."""
        key = (flight_id, ox, oy)
        if self._sky_key != key:
            base, c_alpha, c_beta, c_bgr, _, occ, occ_w, occ_bgr = fields
            h, w = self.camera.height_px, self.camera.width_px
            win = (slice(oy, oy + h), slice(ox, ox + w))
            # per-pixel alpha blend sky / clouds (cv2.blendLinear: (w1 s1 + w2 s2) / (w1 + w2)); the windows are
            # row-strided views, which OpenCV reads in place (no copy of the three fields per frame)
            clear = cv2.blendLinear(base, c_bgr[win], c_beta[win], c_alpha[win])
            behind = clear if occ is None else cv2.blendLinear(clear, occ_bgr, occ_w, occ)
            clear.flags.writeable = False
            behind.flags.writeable = False
            self._sky_key, self._sky = key, (clear, behind)
        return self._sky

    # one frame ------------------------------------------------------------------------------------
    def render(self, truth) -> np.ndarray:
        """The RGB frame (H, W, 3) uint8 for a ``UAVTruth`` of the scene.

        Composition (back to front): sky and clouds, the UAV, the occluders, the birds; then illumination gain,
        sensor noise, 8-bit cast and the JPEG round trip. The sky layers are the cached :meth:`_sky_frame`; the
        UAV and the birds are composed on copies of its patches around them only (:func:`_dirty_rects`), each
        patch through the same per-pixel operations as the whole frame, so every pixel is what composing the
        whole frame gives (docs/camera.md, "Render and truth cost").
        """
        setup = self.scene.flight_setup(truth.flight_id)
        k = truth.frame_index
        sky = setup.sky
        fields = self._flight_fields(truth.flight_id)
        mx, my = fields[4]
        occ, occ_w, occ_bgr = fields[5:8]
        h, w = self.camera.height_px, self.camera.width_px
        dx, dy = sky.cloud_drift_px
        ox = int(round(dx * k)) if dx >= 0 else mx - 4 + int(round(dx * k))
        oy = int(round(dy * k)) if dy >= 0 else my - 4 + int(round(dy * k))
        ox, oy = min(max(ox, 0), mx), min(max(oy, 0), my)
        clear, behind = self._sky_frame(truth.flight_id, fields, ox, oy)
        # the UAV (the sprite the scene drew for this truth if it has it: the same pose gives the same sprite)
        cached, sprite = self.scene.sprite_for(truth) if hasattr(self.scene, "sprite_for") else (False, None)
        if not cached:
            sprite = render_uav_sprite(self.camera, setup.model, truth.position_enu_m, truth.attitude_xyzw,
                                       truth.velocity_enu_mps, sky.exposure_s, sky.sun_dir_enu)
        # what paints over the sky: (rect (x0, y0, x1, y1) [px] it paints inside, None for the UAV (item 0) |
        # (polyline points (3, 1, 2) [1/4 px], thickness [px], grey level) for a bird)
        items = []
        if sprite is not None:
            sh, sw = sprite.alpha.shape
            items.append(((sprite.x0, sprite.y0, sprite.x0 + sw, sprite.y0 + sh), None))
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
            reach = thick + BIRD_REACH_MARGIN_PX  # the AA polyline paints within this of its vertices
            lo, hi = arr.reshape(-1, 2).min(axis=0) >> 2, (arr.reshape(-1, 2).max(axis=0) >> 2) + 1
            items.append(((int(lo[0]) - reach, int(lo[1]) - reach, int(hi[0]) + reach, int(hi[1]) + reach),
                          (arr, thick, 255.0 * bird.gray)))
        # illumination over the flight, sensor noise, quantisation, JPEG
        gain = 1.0 + sky.illumination_amplitude * math.sin(
            2 * math.pi * t / sky.illumination_period_s + sky.illumination_phase_rad)
        rng = np.random.default_rng((sky.seed, k))
        nx, ny = rng.integers(0, self.NOISE_MARGIN_PX, 2)
        noise = self._noise[ny:ny + h, nx:nx + w]
        out = cv2.addWeighted(behind, gain, noise, sky.noise_sigma, 0.0, dtype=cv2.CV_8U)  # saturating cast; BGR
        for (x0, y0, x1, y1), members in _dirty_rects([r for r, _ in items], w, h):
            sl = (slice(y0, y1), slice(x0, x1))
            if items[members[0]][1] is None:  # the UAV (item 0) is in this patch: UAV, then the occluders over it
                patch = clear[sl].copy()
                _composite(patch, sprite, x0, y0)
                if occ is not None:
                    patch = cv2.blendLinear(patch, occ_bgr[sl], occ_w[sl], occ[sl])
            else:
                patch = behind[sl].copy()
            for i in members:  # the birds, in front of everything, in their order
                if items[i][1] is not None:
                    arr, thick, gray = items[i][1]
                    cv2.polylines(patch, [arr - np.int32(4) * np.array([x0, y0], np.int32)], False, (gray,) * 3,
                                  thick, cv2.LINE_AA, shift=2)
            out[sl] = cv2.addWeighted(patch, gain, noise[sl], sky.noise_sigma, 0.0, dtype=cv2.CV_8U)
        if sky.jpeg_quality < 100:
            rgb, self.last_jpeg = _jpeg_roundtrip_bgr(out, sky.jpeg_quality)
            return rgb
        self.last_jpeg = None
        return cv2.cvtColor(out, cv2.COLOR_BGR2RGB)


#: Column alignment [px] of the patches :func:`_dirty_rects` hands out: every patch row is a whole number of
#: 64-pixel blocks (192 float32 values), so OpenCV's vectorised loops cover it without a scalar tail, as they
#: cover a whole frame row (960 px = 15 blocks); a pixel then takes the same arithmetic in a patch as in the frame.
PATCH_ALIGN_PX = 64
#: Pixels [px] beyond its vertices plus its thickness within which an anti-aliased polyline of cv2 paints (its
#: half width, the round joins of radius thickness / 2, one pixel of anti-aliasing; 4 leaves room).
BIRD_REACH_MARGIN_PX = 4


def _dirty_rects(rects, width_px: int, height_px: int) -> list[tuple[tuple[int, int, int, int], list[int]]]:
    """Disjoint patches covering ``rects`` (list of ``(x0, y0, x1, y1)`` [px], pixel edges): each rect clipped to
    the image, its columns widened to :data:`PATCH_ALIGN_PX` multiples, overlapping ones merged into their
    bounding rect; returns ``[(patch, indices of the rects inside it, ascending)]``. Empty rects are dropped."""
    a = PATCH_ALIGN_PX
    out = []
    for i, (x0, y0, x1, y1) in enumerate(rects):
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, width_px), min(y1, height_px)
        if x1 <= x0 or y1 <= y0:
            continue
        out.append(([x0 // a * a, y0, min(-(-x1 // a) * a, width_px), y1], [i]))
    merged = True
    while merged:
        merged = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                (p, mi), (q, mj) = out[i], out[j]
                if p[0] < q[2] and q[0] < p[2] and p[1] < q[3] and q[1] < p[3]:
                    out[i] = ([min(p[0], q[0]), min(p[1], q[1]), max(p[2], q[2]), max(p[3], q[3])], sorted(mi + mj))
                    del out[j]
                    merged = True
                    break
            if merged:
                break
    return [(tuple(r), m) for r, m in out]


def _composite(img: np.ndarray, sprite: Sprite, x_off: int = 0, y_off: int = 0) -> None:
    """Paint a coloured sprite over a BGR float32 patch (H, W, 3) [0, 255] whose top-left pixel is ``(x_off,
    y_off)`` of the frame, in place."""
    h, w = img.shape[:2]
    sh, sw = sprite.alpha.shape
    sx0, sy0 = sprite.x0 - x_off, sprite.y0 - y_off
    ix0, iy0 = max(sx0, 0), max(sy0, 0)
    ix1, iy1 = min(sx0 + sw, w), min(sy0 + sh, h)
    if ix1 <= ix0 or iy1 <= iy0:
        return
    sl = (slice(iy0 - sy0, iy1 - sy0), slice(ix0 - sx0, ix1 - sx0))
    a = sprite.alpha[sl][..., None]
    region = img[iy0:iy1, ix0:ix1]
    img[iy0:iy1, ix0:ix1] = region * (1.0 - a) + 255.0 * sprite.color[sl][..., ::-1]


def jpeg_roundtrip(rgb: np.ndarray, quality: int) -> np.ndarray:
    """Encode/decode an RGB uint8 frame as JPEG at ``quality`` [1, 100] (block and ringing artefacts)."""
    return _jpeg_roundtrip_bgr(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), quality)[0]


def _jpeg_roundtrip_bgr(bgr: np.ndarray, quality: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`jpeg_roundtrip` of a BGR uint8 frame (the coder's own order), decoded straight to RGB
    (``IMREAD_COLOR_RGB``: the decoder's colour conversion writes RGB, the same values as BGR then swapped).
    Returns (RGB uint8 (H, W, 3), the JPEG file bytes (n,) uint8)."""
    if not 1 <= int(quality) <= 100:
        raise ValueError(f"quality: expected an integer in [1, 100], got {quality}")
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("jpeg_roundtrip: OpenCV could not encode the frame")
    return cv2.imdecode(buf, cv2.IMREAD_COLOR_RGB), buf
