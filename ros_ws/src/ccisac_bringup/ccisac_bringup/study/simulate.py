"""Training data from the simulator, through the code path of the live graph.

Per sample frame of a flight of the default scenario (``scene_node.yaml``):

1. truth: ``ccisac_camera.scene.Scene.truth(k)`` (what scene_node publishes);
2. camera: ``ccisac_camera.render.Renderer.render`` (sky, clouds, occluders, birds, motion blur,
   illumination drift, sensor noise, JPEG) -> ``ccisac_camera.detector.infer.Detector.detect`` ->
   the eq. (9) Detection and the eq. (10) 64x64 crop (what camera_node publishes);
3. echo: ``ccisac_bs.radar.EchoSimulator.dwell`` with the beam of level ``codebook.level`` that
   contains the true direction (the beam the tracking phase illuminates when it is on target):
   eq. (1) synthesis at ``echo.snr_db``, range-Doppler processing, CFAR, 2-D MUSIC -> the ESI
   (``valid = False`` when CFAR finds nothing);
4. VSI: :func:`add_vsi` runs V2EDA on the detections (what the V2EDA node publishes) once V2EDA
   is trained: the pipeline is ``simulate`` -> train the V2EDA models -> ``add_vsi`` -> train MMFE,
   MMFE w/o Fuse, Echo-only.

Every ``frame_stride``-th camera frame is a sample, so the history windows of MMFE span
``P x stride`` frames (10 Hz at the default stride 3 and 30 fps; DeepSense scenario 23 has an
effective ~6.5-8 Hz, docs/reference.md section 4). ``frame_index`` in the table counts samples.

CLI: ``python -m ccisac_bringup.study.simulate --out sim.npz`` (camera + echo), then
``python -m ccisac_bringup.study.simulate --add-vsi sim.npz [--weights DIR]``; the SNR sweep:
``python -m ccisac_bringup.study.simulate --resim-echo sim.npz --snr-db -2 --out sim_m2.npz``.
"""

from __future__ import annotations

import sys
import zipfile
from pathlib import Path

import numpy as np
import torch

from ccisac_bs.models.v2eda import V2EDA
from ccisac_bs.training.datasets import FrameTable, load_table, save_table
from ccisac_bs.training.train import load_training_config
from ccisac_msgs_py import cli
from ccisac_msgs_py.config import package_parameters
from ccisac_msgs_py.types import CROP_SIZE_PX

CONFIG_NODE = "ccisac_simulate"


def simulate_table(flights: int, frame_stride: int, seed: int, snr_db: float, *, first_flight: int = 0,
                   progress: bool = True) -> FrameTable:
    """Camera + echo part of the table for ``flights`` flights (VSI left invalid; see :func:`add_vsi`)."""
    from tqdm import tqdm

    from ccisac_bs.codebook import Beam
    from ccisac_bs.physics_config import load_physics_config
    from ccisac_bs.radar import EchoSimulator
    from ccisac_camera.detector.infer import Detector
    from ccisac_camera.render import Renderer
    from ccisac_camera.scene import Scene, SceneConfig

    if flights < 1 or frame_stride < 1:
        raise ValueError(f"flights and frame_stride must be >= 1, got {flights}, {frame_stride}")
    scene = Scene(SceneConfig.from_yaml(seed=seed))
    renderer = Renderer(scene)
    detector = Detector()
    phys = load_physics_config(echo__snr_db=float(snr_db))
    echo = EchoSimulator(phys, noise_shortcut=False)  # the paper protocol: every dwell synthesised (docs/physics.md 5)
    level = phys.codebook.level
    per_flight = range(0, scene.frames_per_flight, frame_stride)
    n = flights * len(per_flight)
    cols = {
        "stamp_ns": np.zeros(n, np.int64), "flight_id": np.zeros(n, np.int64), "frame_index": np.zeros(n, np.int64),
        "truth": np.zeros((n, 3)), "det_valid": np.zeros(n, bool), "box": np.zeros((n, 4)), "score": np.zeros(n),
        "crop": np.zeros((n, CROP_SIZE_PX, CROP_SIZE_PX, 3), np.uint8), "crop_valid": np.zeros(n, bool),
        "vsi": np.zeros((n, 2)), "vsi_valid": np.zeros(n, bool), "esi": np.zeros((n, 4)),
        "esi_valid": np.zeros(n, bool),
    }
    bar = tqdm(total=n, desc="simulate", unit="frame", disable=not progress, file=sys.stderr)
    row = 0
    for f in range(first_flight, first_flight + flights):
        rng = np.random.default_rng((seed, f, 1))  # echo noise of this flight
        for j, i in enumerate(per_flight):
            truth = scene.truth(f * scene.frames_per_flight + i)
            cols["stamp_ns"][row], cols["flight_id"][row], cols["frame_index"][row] = truth.stamp_ns, f, j
            cols["truth"][row] = (truth.theta_rad, truth.phi_rad, truth.range_m)
            det, crop = detector.detect(renderer.render(truth), truth.stamp_ns)
            if det.detected:
                cols["det_valid"][row], cols["box"][row], cols["score"][row] = True, det.box_xywh, det.score
            if crop is not None:
                cols["crop_valid"][row], cols["crop"][row] = True, crop.image
            esi = echo.dwell(truth, Beam.from_angles(truth.theta_rad, truth.phi_rad, level), rng, truth.stamp_ns).esi
            if esi.valid:
                cols["esi_valid"][row] = True
                cols["esi"][row] = (esi.theta_rad, esi.phi_rad, esi.radial_velocity_mps, esi.range_m)
            row += 1
            bar.update()
    bar.close()
    return FrameTable(**cols)


def resimulate_echo(table: FrameTable, snr_db: float, frame_stride: int, seed: int,
                    offset_s: np.ndarray | None = None) -> FrameTable:
    """A copy of ``table`` whose ESI is synthesised again at ``snr_db`` (same flights, same camera
    part): the SNR sweep of Sec. VI-B without re-rendering. ``frame_stride`` and ``seed`` must be
    those the table was simulated with.

    ``offset_s`` (N,) [s], optional: echo instant minus frame instant per row (the VSI/ESI offsets of
    Sec. VI-B, ``tracker.sync_offset_s``): the echo comes from the truth propagated by that much at
    constant velocity (bs_node's model), through the beam that contains the frame's true direction.
    The echo noise does not depend on the offset (same stream as without it)."""
    from ccisac_bs.codebook import Beam
    from ccisac_bs.echo import EchoTarget
    from ccisac_bs.physics_config import load_physics_config
    from ccisac_bs.radar import EchoSimulator
    from ccisac_camera.scene import Scene, SceneConfig

    if offset_s is not None:
        offset_s = np.asarray(offset_s, dtype=float)
        if offset_s.shape != (len(table),):
            raise ValueError(f"offset_s: expected shape ({len(table)},), got {offset_s.shape}")

    scene = Scene(SceneConfig.from_yaml(seed=seed))
    phys = load_physics_config(echo__snr_db=float(snr_db))
    echo = EchoSimulator(phys, noise_shortcut=False)  # the paper protocol: every dwell synthesised (docs/physics.md 5)
    out = table.select(np.ones(len(table), bool))
    out.esi[:] = 0.0
    out.esi_valid[:] = False
    rngs: dict[int, np.random.Generator] = {}
    for row in range(len(out)):
        f = int(out.flight_id[row])
        rng = rngs.setdefault(f, np.random.default_rng((seed, f, 2, int(round((snr_db + 100.0) * 100)))))
        truth = scene.truth(f * scene.frames_per_flight + int(out.frame_index[row]) * frame_stride)
        if truth.stamp_ns != out.stamp_ns[row]:
            raise ValueError(f"table row {row}: stamp does not match the scene (wrong seed or frame_stride?)")
        target = truth
        if offset_s is not None:
            target = EchoTarget.from_enu(np.asarray(truth.position_enu_m) + offset_s[row] *
                                         np.asarray(truth.velocity_enu_mps), truth.velocity_enu_mps)
        esi = echo.dwell(target, Beam.from_angles(truth.theta_rad, truth.phi_rad, phys.codebook.level), rng,
                         truth.stamp_ns).esi
        if esi.valid:
            out.esi_valid[row] = True
            out.esi[row] = (esi.theta_rad, esi.phi_rad, esi.radial_velocity_mps, esi.range_m)
    return out


@torch.inference_mode()
def add_vsi(table: FrameTable, model: V2EDA, batch_size: int = 256) -> FrameTable:
    """Fill ``vsi`` / ``vsi_valid`` with V2EDA on every frame that has a detection and a crop."""
    rows = np.flatnonzero(table.det_valid & table.crop_valid)
    table.vsi[:] = 0.0
    table.vsi_valid[:] = False
    model.eval()
    for s in range(0, len(rows), batch_size):
        r = rows[s : s + batch_size]
        theta, phi = model.predict_angles(table.box[r], table.crop[r] if model.config.variant != "nocrop" else None)
        table.vsi[r] = np.stack([theta, phi], -1)
        table.vsi_valid[r] = True
    return table


def add_vsi_cross_fitted(table: FrameTable, model: V2EDA, fold_models: list[V2EDA], *, fractions, seed: int,
                         batch_size: int = 256) -> FrameTable:
    """:func:`add_vsi` with cross-fitting: the VSI of a training flight in fold k (of
    ``len(fold_models)``, :func:`~.datasets.training_flight_folds`) comes from ``fold_models[k]``,
    trained without that fold; validation and test flights get ``model`` (trained on all training
    flights), as a new flight would. MMFE then trains on a VSI as good as the one it meets."""
    from ccisac_bs.training.datasets import training_flight_folds

    folds = training_flight_folds(table.flight_id, len(fold_models), fractions, seed, np.unique(table.flight_id))
    fold_of_row = np.array([folds.get(int(f), -1) for f in table.flight_id])
    for k, m in [(-1, model), *enumerate(fold_models)]:  # -1: validation and test flights
        mask = fold_of_row == k
        if mask.any():
            sub = add_vsi(table.select(mask), m, batch_size)
            table.vsi[mask], table.vsi_valid[mask] = sub.vsi, sub.vsi_valid
    return table


def main(argv: list[str] | None = None) -> int:
    cfg = package_parameters("ccisac_bringup", CONFIG_NODE, "study.yaml")
    ap = cli.ArgumentParser(prog="ccisac-simulate-data", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=cli.output_file, help="write the camera + echo table here (.npz)")
    ap.add_argument("--add-vsi", type=cli.input_file, metavar="TABLE",
                    help="fill the VSI of TABLE (.npz, in place) with V2EDA")
    ap.add_argument("--resim-echo", type=cli.input_file, metavar="TABLE",
                    help="write TABLE with its ESI synthesised again at --snr-db "
                    "to --out (the SNR sweep)")
    ap.add_argument("--weights", type=cli.input_dir, default=None,
                    help="--add-vsi: weights folder (default: the shipped weights)")
    ap.add_argument("--cross-fit", type=cli.input_dir, nargs="+", metavar="DIR", default=None,
                    help="--add-vsi: folders of the fold models (ccisac-train v2eda --cross-fit-fold K/N, "
                         "in fold order): training flights get the VSI of the model that did not see them")
    ap.add_argument("--flights", type=cli.number(1, integer=True), default=int(cfg["flights"]))
    ap.add_argument("--first-flight", type=cli.number(0, integer=True), default=0)
    ap.add_argument("--frame-stride", type=cli.number(1, integer=True), default=int(cfg["frame_stride"]))
    ap.add_argument("--seed", type=cli.number(0, integer=True), default=int(cfg["seed"]))
    ap.add_argument("--snr-db", type=cli.number(), default=float(cfg["snr_db"]))
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)

    def read_table(path):
        """The frame table at ``path``, or the one-line error (exit 2) naming it."""
        try:
            return load_table(path)
        except (ValueError, KeyError, OSError, EOFError, zipfile.BadZipFile) as exc:
            ap.error(f"{path}: not a frame table (.npz from ccisac-simulate-data --out): {exc}")

    def read_v2eda(folder):
        """The V2EDA model of ``folder`` (None: the shipped one), or the one-line error (exit 2)."""
        from ccisac_bs.models.weights import load_weights

        try:
            return load_weights("v2eda", folder)[0]
        except (ValueError, OSError) as exc:
            ap.error(f"{folder or 'the shipped weights'}: no V2EDA weights there: {exc}")

    torch.set_num_threads(1)
    if args.resim_echo:
        if not args.out:
            ap.error("--resim-echo needs --out")
        table = resimulate_echo(read_table(args.resim_echo), args.snr_db, args.frame_stride, args.seed)
        save_table(table, args.out)
        print(f"{args.out}: ESI at SNR {args.snr_db} dB, echoes {table.esi_valid.mean():.1%}")
        return 0
    if bool(args.out) == bool(args.add_vsi):
        ap.error("give exactly one of --out or --add-vsi")
    if args.out:
        table = simulate_table(args.flights, args.frame_stride, args.seed, args.snr_db,
                               first_flight=args.first_flight, progress=not args.quiet)
        save_table(table, args.out)
        print(f"{args.out}: {len(table)} frames, {args.flights} flights, detections {table.det_valid.mean():.1%}, "
              f"echoes {table.esi_valid.mean():.1%}")
        return 0
    model = read_v2eda(args.weights)
    if args.cross_fit:
        if len(args.cross_fit) < 2:
            ap.error("--cross-fit: expected the folders of N >= 2 fold models")
        folds = [read_v2eda(d) for d in args.cross_fit]
        train_cfg = load_training_config()
        split_seed = int(train_cfg["split_seed"])
        table = add_vsi_cross_fitted(read_table(args.add_vsi), model, folds,
                                     fractions=tuple(train_cfg["split_fractions"]), seed=split_seed)
    else:
        table = add_vsi(read_table(args.add_vsi), model)
    save_table(table, Path(args.add_vsi))
    print(f"{args.add_vsi}: VSI on {table.vsi_valid.sum()} of {len(table)} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
