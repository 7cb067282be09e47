"""The synthetic airspace: a deterministic sequence of flights and their per-frame ground truth.

What this module implements
    * :class:`SceneConfig`: the scenario (seed, frame rate, flights' length, family mix, altitude envelope,
      kinematic limits, impairment rates, UAV bodies), read from ``config/scene_node.yaml``
      (``scene_node: ros__parameters:``), the same file the ROS node uses.
    * :class:`Scene`: frame ``k`` of a seed -> :class:`ccisac_msgs_py.types.UAVTruth` (position, velocity,
      attitude in ``bs_enu``; in_view, normalised pixel box of the visible UAV and visible fraction in the
      camera; flight id and frame index). BS polar values (theta, phi, d, radial v) are properties of
      UAVTruth. Flight ``f`` covers frames ``f * frames_per_flight ... (f + 1) * frames_per_flight - 1`` and
      is drawn from ``numpy.random.default_rng((seed, f))``, so any frame is reproducible on its own.
    * :class:`FlightSetup`: everything random about a flight (trajectory, UAV body, sky, occluders,
      birds), shared by the truth and the renderer so that both see the same world.

Impairments and their rates (paper Sec. I/III: occlusion, distractors, out-of-view)
    ``occlusion_rate``: probability that a flight has a foreground object (foliage, pole) across the
    UAV's image path; ``bird_rate``: mean number of birds per flight (Poisson), half of them crossing the
    UAV's image path; ``exit_rate``: probability that a non-straight flight dashes out of the view
    (straight passes leave it by themselves).
"""

from __future__ import annotations

import functools
import math
import threading
import weakref
from collections import OrderedDict
from dataclasses import dataclass, field, fields
from pathlib import Path

import cv2
import numpy as np

from ccisac_msgs_py.types import UAVTruth

from . import trajectories as tr
from .render import (
    Bird,
    Occluder,
    Quadrotor,
    SkyParams,
    Sprite,
    motion_blur_plan,
    render_uav_sprite,
    sprite_rotation,
    sprite_visibility,
)
from .world import PinholeCamera, design_camera

NS_PER_S = 1_000_000_000

#: UAV span [m] (motor-to-motor diagonal) of the default scenario: one Matrice-300-class airframe (0.9 m),
#: as DeepSense 6G scenario 23 flies one drone. A fleet of sizes (MIXED_SPANS_M: Phantom-class 0.5 m,
#: Inspire-class 0.7 m, M300-class 0.9 m, a heavy-lift 1.2 m frame) is an option: drawn with the same
#: proportions, the sizes make the monocular range, hence the BS elevation, ambiguous (docs/models.md).
DEFAULT_SPANS_M = (0.9,)
MIXED_SPANS_M = (0.5, 0.7, 0.9, 1.2)
#: Sprites of the most recent truth frames the scene keeps for a renderer of the same scene: a process that
#: draws frame k's truth and then renders frame k (the offline tools; camera_node beside scene_node in one
#: process, :func:`shared_scene`) rasterises the UAV once, not twice. 8: camera_node renders a frame at most
#: ``max_frame_age_s`` (0.1 s, camera_node.yaml) after its truth, 6 frames at 60 fps, and 2 more to spare.
SPRITE_CACHE_FRAMES = 8
#: Body colours: white, grey, black and red shells.
BODY_COLOURS = ((0.9, 0.9, 0.9), (0.45, 0.46, 0.48), (0.12, 0.12, 0.13), (0.75, 0.15, 0.12))


@dataclass(frozen=True)
class SceneConfig:
    """Scenario parameters (defaults = ``config/scene_node.yaml``, pinned equal to it by
    ``tests/contract/test_config_defaults.py``; :meth:`from_yaml` reads the file itself)."""

    seed: int = 0
    fps: float = 30.0
    frames_per_flight: int = 240
    family_names: tuple[str, ...] = tr.FAMILIES
    family_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    min_altitude_m: float = 20.0
    max_altitude_m: float = 90.0
    max_speed_mps: float = 27.0
    max_accel_mps2: float = 8.0
    max_jerk_mps3: float = 25.0
    exit_rate: float = 0.25
    occlusion_rate: float = 0.25
    bird_rate: float = 0.6
    uav_spans_m: tuple[float, ...] = DEFAULT_SPANS_M
    reference_altitude_m: float = 60.0

    def __post_init__(self) -> None:
        if len(self.family_names) != len(self.family_weights):
            raise ValueError("SceneConfig: family_names and family_weights must have the same length")
        for name in self.family_names:
            if name not in tr.FAMILIES:
                raise ValueError(f"SceneConfig.family_names: unknown family {name!r}; expected {tr.FAMILIES}")
        if any(w < 0 for w in self.family_weights) or sum(self.family_weights) <= 0:
            raise ValueError(f"SceneConfig.family_weights: expected non-negative weights, got {self.family_weights}")
        for name in ("exit_rate", "occlusion_rate"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"SceneConfig.{name}: expected a probability in [0, 1], got {getattr(self, name)}")
        if self.bird_rate < 0:
            raise ValueError(f"SceneConfig.bird_rate: expected >= 0 birds per flight, got {self.bird_rate}")
        if not self.fps > 0 or self.frames_per_flight < 2:
            raise ValueError(f"SceneConfig: need fps > 0 and frames_per_flight >= 2, got {self.fps}, "
                             f"{self.frames_per_flight}")
        if self.seed < 0:
            raise ValueError(f"SceneConfig.seed: expected >= 0, got {self.seed}")

    @property
    def envelope(self) -> tr.Envelope:
        return tr.Envelope(self.min_altitude_m, self.max_altitude_m)

    @property
    def limits(self) -> tr.FlightLimits:
        return tr.FlightLimits(self.max_speed_mps, self.max_accel_mps2, self.max_jerk_mps3)

    @classmethod
    def from_yaml(cls, path: str | Path | None = None, node: str = "scene_node", **overrides) -> SceneConfig:
        """Read ``<node>: ros__parameters:`` from ``path`` (default: the package's scene_node.yaml)."""
        params = read_node_params(path or default_config_path("scene_node.yaml"), node)
        known = {f.name for f in fields(cls)}
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in params.items() if k in known}
        kw.update(overrides)
        return cls(**kw)


def default_config_path(name: str) -> Path:
    """``config/<name>`` of ccisac_camera: the installed share dir if present, else the source tree
    (``ccisac_msgs_py.paths.share_file``)."""
    from ccisac_msgs_py.paths import share_file

    return share_file("ccisac_camera", "config", name)


def read_node_params(path: str | Path, node: str) -> dict:
    """The ``ros__parameters`` mapping of ``node`` in a ROS 2 parameter YAML file
    (``ccisac_msgs_py.config.read_parameters``: dotted keys; ``FileNotFoundError``, or a ``ValueError``
    naming the file when the mapping is missing)."""
    from ccisac_msgs_py.config import read_parameters

    return read_parameters(path, node)


@dataclass(frozen=True, eq=False)
class FlightSetup:
    """One flight: trajectory, body, sky, occluders, birds, and its per-frame truth (computed once)."""

    flight_id: int
    flight: tr.Flight
    model: Quadrotor
    sky: SkyParams
    occluders: tuple[Occluder, ...]
    birds: tuple[Bird, ...]
    occluder_alpha: np.ndarray | None = None
    truth_cache: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.flight.t_s)


class Scene:
    """Deterministic airspace of a seed: ``truth(k)`` is the UAVTruth of global frame ``k``."""

    def __init__(self, config: SceneConfig | None = None, camera: PinholeCamera | None = None):
        self.config = config or SceneConfig()
        self.camera = camera or design_camera(reference_altitude_m=self.config.reference_altitude_m)
        self.fps = self.config.fps
        self._setup = functools.lru_cache(maxsize=4)(self._make_setup)
        self._sprites: OrderedDict = OrderedDict()  # (flight_id, i) -> (p, q, v, sprite), newest last
        self._sprite_colour = False  # share_sprites(): the truth draws the sprite's colour for a renderer too

    @property
    def frames_per_flight(self) -> int:
        return self.config.frames_per_flight

    def stamp_ns(self, k: int) -> int:
        """Capture time [ns] of global frame ``k`` (frame 0 at t = 0)."""
        return int(round(k * NS_PER_S / self.fps))

    def flight_setup(self, flight_id: int) -> FlightSetup:
        if flight_id < 0:
            raise ValueError(f"flight_id: expected >= 0, got {flight_id}")
        return self._setup(int(flight_id))

    def truth(self, k: int) -> UAVTruth:
        """Ground truth of global frame ``k`` (>= 0)."""
        if k < 0:
            raise ValueError(f"frame index: expected >= 0, got {k}")
        f, i = divmod(int(k), self.frames_per_flight)
        setup = self.flight_setup(f)
        if i not in setup.truth_cache:
            setup.truth_cache[i] = self._truth_of(setup, i)
        return setup.truth_cache[i]

    def share_sprites(self) -> None:
        """From now on :meth:`truth` draws the UAV sprite with its colour, for a renderer of this scene to reuse
        (:meth:`sprite_for`; ``render.Renderer`` calls this). Without it the truth rasterises the sprite's alpha
        only: the box and the visible fraction need no more, and the alpha is the same either way."""
        self._sprite_colour = True

    @property
    def shares_sprites(self) -> bool:
        """Whether :meth:`share_sprites` was called (a renderer of this scene reuses the truth's sprites)."""
        return self._sprite_colour

    def sprite_for(self, truth) -> tuple[bool, Sprite | None]:
        """``(True, sprite)`` if the UAV sprite of ``truth`` was drawn with its colour by :meth:`truth` moments
        ago for this pose: flight, frame and position bit for bit, an attitude of the same rotation matrix
        (``render.sprite_rotation``) and a velocity of the same motion blur (``render.motion_blur_plan``), what
        the sprite reads of them; so the truth camera_node decodes from its messages (the attitude normalised
        again, the velocity taken to the body frame and back: a rounding apart) finds it too. Else
        ``(False, None)``. Either way the sprite is the one ``render_uav_sprite`` draws for ``truth``. It may be
        None (UAV behind the camera); its arrays are shared, read them only."""
        key = (int(truth.flight_id), int(truth.frame_index))
        hit = self._sprites.get(key)
        if hit is None:
            return False, None
        p, q, v, rot, blur, sprite = hit
        if tuple(truth.position_enu_m) != p or (sprite is not None and sprite.color is None):
            return False, None
        if tuple(truth.attitude_xyzw) != q and (rot is None or not np.array_equal(sprite_rotation(truth.attitude_xyzw),
                                                                                  rot)):
            return False, None
        if tuple(truth.velocity_enu_mps) != v:
            exposure_s = self.flight_setup(key[0]).sky.exposure_s
            if motion_blur_plan(self.camera, p, truth.velocity_enu_mps, exposure_s) != blur:
                return False, None
        return True, sprite

    def __iter__(self):
        k = 0
        while True:
            yield self.truth(k)
            k += 1

    # --------------------------------------------------------------------------------------------
    def _make_setup(self, flight_id: int) -> FlightSetup:
        cfg = self.config
        rng = np.random.default_rng((cfg.seed, flight_id))
        w = np.asarray(cfg.family_weights, dtype=float)
        family = cfg.family_names[int(rng.choice(len(w), p=w / w.sum()))]
        n = cfg.frames_per_flight
        flight = tr.generate_flight(rng, family, n, cfg.fps, self.camera, cfg.envelope, cfg.limits, cfg.exit_rate)
        model = Quadrotor(
            span_m=float(rng.choice(cfg.uav_spans_m)),
            body_rgb=BODY_COLOURS[int(rng.integers(len(BODY_COLOURS)))],
            arm_rgb=(0.2, 0.2, 0.2) if rng.random() < 0.7 else (0.8, 0.8, 0.8),
        )
        sky = SkyParams(
            sun_azimuth_rad=rng.uniform(0, 2 * math.pi),
            sun_elevation_rad=math.radians(rng.uniform(15.0, 75.0)),
            cloud_cover=rng.uniform(0.0, 0.7),
            cloud_drift_px=(rng.uniform(-1.0, 1.0), rng.uniform(-0.4, 0.4)),
            cloud_scale_px=rng.uniform(120.0, 320.0),
            haze=rng.uniform(0.0, 0.5),
            illumination_amplitude=rng.uniform(0.0, 0.15),
            illumination_period_s=rng.uniform(3.0, 12.0),
            illumination_phase_rad=rng.uniform(0, 2 * math.pi),
            noise_sigma=rng.uniform(1.0, 5.0),
            jpeg_quality=int(rng.integers(55, 96)),
            exposure_s=1.0 / rng.uniform(60.0, 500.0),
            seed=int(rng.integers(2**31)),
        )
        # image path of the UAV centre, used to put impairments where they matter
        uv, depth = self.camera.project(flight.position_enu_m)
        on_image = self.camera.in_image(uv) & (depth > 0)
        W, H = self.camera.width_px, self.camera.height_px
        occluders: list[Occluder] = []
        if rng.random() < cfg.occlusion_rate and on_image.any():
            idx = np.flatnonzero(on_image)
            k0 = int(rng.choice(idx))
            size_px = max(8.0, self.camera.fx_px * model.span_m / max(depth[k0], 1.0))
            occluders.append(_make_occluder(rng, uv[k0], size_px, W, H))
        birds = []
        for _ in range(int(rng.poisson(cfg.bird_rate))):
            birds.append(_make_bird(rng, uv, on_image, n, W, H))
        occ = None
        if occluders:
            occ = np.zeros_like(occluders[0].alpha)
            for o in occluders:
                occ = occ + o.alpha * (1.0 - occ)
        return FlightSetup(flight_id, flight, model, sky, tuple(occluders), tuple(birds), occ)

    def _truth_of(self, setup: FlightSetup, i: int) -> UAVTruth:
        fl = setup.flight
        p, v, q = fl.position_enu_m[i], fl.velocity_enu_mps[i], fl.attitude_xyzw[i]
        # what the sprite depends on, for sprite_for: the pose, and (for a renderer) the rotation and the blur,
        # computed once for the sprite and its cache entry
        share = self._sprite_colour
        rot = sprite_rotation(q) if share else None
        plan = motion_blur_plan(self.camera, p, v, setup.sky.exposure_s) if share else None
        sprite = render_uav_sprite(self.camera, setup.model, p, q, v, setup.sky.exposure_s, setup.sky.sun_dir_enu,
                                   with_color=share, rotation=rot, blur_plan=plan)
        self._sprites[(setup.flight_id, i)] = (
            tuple(float(c) for c in p), tuple(float(c) for c in q), tuple(float(c) for c in v), rot, plan, sprite)
        while len(self._sprites) > SPRITE_CACHE_FRAMES:
            self._sprites.popitem(last=False)
        frac, box = sprite_visibility(sprite, setup.occluder_alpha, self.camera.width_px, self.camera.height_px)
        k = setup.flight_id * self.frames_per_flight + i
        kw = {}
        if box is not None and frac > 0:
            x0, y0, x1, y1 = box
            W, H = self.camera.width_px, self.camera.height_px
            kw = dict(in_view=True, box_xywh=((x0 + x1) / 2 / W, (y0 + y1) / 2 / H, (x1 - x0) / W, (y1 - y0) / H),
                      visible_fraction=frac)
        return UAVTruth(stamp_ns=self.stamp_ns(k), position_enu_m=p, velocity_enu_mps=v, attitude_xyzw=q,
                        flight_id=setup.flight_id, frame_index=i, **kw)


#: The scenes of this process by configuration (:func:`shared_scene`); an entry lives while a user holds its scene.
_SHARED_SCENES: weakref.WeakValueDictionary = weakref.WeakValueDictionary()
_SHARED_LOCK = threading.Lock()


def shared_scene(config: SceneConfig) -> Scene:
    """The process's :class:`Scene` of ``config`` (default camera): one object for every caller asking for an equal
    configuration while one of them holds it, else a new one. camera_node and scene_node call this, so where
    ``ccisac-launch --layout hosts`` puts them in one process (the camera host) they share one scene: the flight
    setups are drawn once, and the UAV sprite scene_node's truth draws is the one camera_node's renderer composes
    (``Scene.share_sprites``, ``Scene.sprite_for``) instead of a second rasterisation of the same pose (docs/perf.md
    section 8). Every value is the same as with two scenes: a scene is a function of its configuration, and the
    sprite is reused only where it is the one the renderer would draw. In a process of its own each node gets a
    scene of its own, as before."""
    with _SHARED_LOCK:
        scene = _SHARED_SCENES.get(config)
        if scene is None:
            scene = Scene(config)
            _SHARED_SCENES[config] = scene
        return scene


#: Colours of foreground occluders (RGB in [0, 1]): dark foliage, bark, a grey pole.
OCCLUDER_COLOURS = {"foliage": (0.10, 0.22, 0.08), "branch": (0.22, 0.16, 0.10), "pole": (0.35, 0.35, 0.36)}


def _make_occluder(rng: np.random.Generator, centre_uv, uav_px: float, W: int, H: int) -> Occluder:
    """A static foreground object over ``centre_uv`` [px], 1..3 UAV sizes wide, with a branch/pole to an edge."""
    alpha = np.zeros((H, W), np.float32)
    kind = "pole" if rng.random() < 0.3 else "foliage"
    c = np.asarray(centre_uv) + rng.normal(0.0, 0.4 * uav_px, 2)
    if kind == "pole":
        width = max(3, int(rng.uniform(0.5, 1.5) * uav_px))
        ang = rng.uniform(-0.4, 0.4)
        top = (int(c[0] + math.tan(ang) * (c[1] + 50)), -50)
        bottom = (int(c[0] - math.tan(ang) * (H + 50 - c[1])), H + 50)
        cv2.line(alpha, top, bottom, 1.0, width, cv2.LINE_AA)
    else:
        edge = np.array([rng.choice([-20.0, W + 20.0]), c[1] + rng.uniform(-150, 150)])
        cv2.line(alpha, tuple(int(x) for x in edge), tuple(int(x) for x in c), 1.0,
                 max(2, int(uav_px / 4)), cv2.LINE_AA)
        for _ in range(int(rng.integers(5, 12))):
            off = rng.normal(0.0, 0.7 * uav_px, 2)
            axes = (max(2, int(rng.uniform(0.25, 0.8) * uav_px)), max(2, int(rng.uniform(0.15, 0.5) * uav_px)))
            cv2.ellipse(alpha, tuple(int(x) for x in c + off), axes, rng.uniform(0, 180), 0, 360, 1.0, -1,
                        cv2.LINE_AA)
    return Occluder(np.clip(alpha, 0, 1), OCCLUDER_COLOURS[kind], kind)


def _make_bird(rng: np.random.Generator, path_uv, on_image, n: int, W: int, H: int) -> Bird:
    """A bird that crosses the image; half of them aimed at the UAV's image path."""
    speed = rng.uniform(2.0, 9.0)  # px per frame
    span = rng.uniform(5.0, 18.0)
    first = int(rng.integers(0, max(1, n // 2)))
    if rng.random() < 0.5 and on_image.any():
        k = int(rng.choice(np.flatnonzero(on_image)))
        target = path_uv[k]
    else:
        target = np.array([rng.uniform(0, W), rng.uniform(0, H)])
        k = first + int(rng.integers(0, n // 2 + 1))
    head = rng.uniform(0, 2 * math.pi)
    vel = speed * np.array([math.cos(head), math.sin(head)])
    start = target - vel * (k - first)
    return Bird(tuple(start), tuple(vel), span, rng.uniform(3.0, 8.0), first, rng.uniform(0.05, 0.3))
