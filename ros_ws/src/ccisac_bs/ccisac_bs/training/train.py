"""``ccisac-train``: train V2EDA, MMFE, their ablations and the Echo-only baseline (paper Sec. VI).

Recipe (paper Sec. VI-A/B, defaults in ``config/models.yaml``): Adam, learning rate 1e-3, 100 epochs,
MSE on the normalised angles (``0.5 MSE(a) + 0.5 MSE(b)``, the authors' loss), seeded. The best
checkpoint is chosen on a validation split, never on the test split (the authors chose it on the
test set, docs/reference.md section 2). The split is by flight by default (``--split frame`` gives the
authors' by-frame protocol for comparison). Writes ``<out>/<name>.pt`` + ``<name>.json`` (see
:mod:`ccisac_bs.models.weights`) and ``<out>/<name>.metrics.json``: RMSE [deg] of azimuth and
elevation per split, the loss curves, the best epoch.

V2EDA trains with the impairments of Sec. V-B added to the crops (``augment``): illumination (gain
and offset), blur (3x3 box filter) and occlusion (a random rectangle of sky-grey), on top of whatever
the renderer put in the data.

The models that see imputed echoes at inference (MMFE, MMFE w/o Fuse, Echo-only) train with echo
losses too (``echo_loss_augment``, models.yaml): with that probability per training window and epoch,
one random history echo is dropped and imputed exactly as :class:`~ccisac_bs.models.robust.Predictor`
imputes it (MMFE: azimuth from the VSI, the rest from the last valid echo; Echo-only: the last valid
echo). Validation and test use the clean windows. Without it, an MMFE that has only seen complete
echo histories reads the imputed VSI azimuth as an echo and degrades more than Echo-only (the
opposite of the paper's Fig. 9).

``ccisac-train eval --data T.npz`` prints the tracking comparison of Sec. VI-B on the test flights:
MMFE, Echo-only, KF, MMFE w/o Fuse and Vision-only through :class:`~ccisac_bs.models.robust.Predictor`,
clean and with few / many echo losses (docs/reference.md section 2: per window, with probability 0.2 or
0.9, one history echo is dropped).
"""

from __future__ import annotations

import copy
import json
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import torch

from ccisac_msgs_py import cli, frames
from ccisac_msgs_py.types import Method

from ..models import MODEL_NAMES, V2EDA_NAMES, build_model
from ..models.robust import Predictor, Window, impute_echo
from ..models.v2eda import crops_to_tensor
from ..models.weights import SOURCE_WEIGHTS_DIR, load_weights, save_weights
from . import datasets

CONFIG_NODE = "ccisac_train"
#: The training recipe's file in ``config/`` of ccisac_bs (section ``ccisac_train``).
CONFIG_FILE = "models.yaml"
#: Impairments of the V2EDA training crops (documented choices): illumination gain/offset ranges,
#: probability of a 3x3 blur, probability and largest side fraction of an occluding rectangle.
AUG_GAIN = (0.6, 1.4)
AUG_OFFSET = (-0.1, 0.1)
AUG_BLUR_P = 0.3
AUG_OCCLUDE_P = 0.3
AUG_OCCLUDE_MAX_FRACTION = 0.4
AUG_OCCLUDER_GREY = 0.4
#: Appearance impairments that break the "which flight is this" shortcut of the crop branch (the sky
#: and the body colour of a flight identify it, and 100 training flights are few enough to memorise):
#: per-channel colour gain, P(grey-scale), P(horizontal mirror: the UAV's apparent yaw, not its
#: direction, changes), sensor-noise sigma range (documented choices, docs/models.md).
AUG_CHANNEL_GAIN = (0.75, 1.25)
AUG_GREY_P = 0.2
AUG_MIRROR_P = 0.5
AUG_NOISE_SIGMA = (0.0, 0.04)
#: Echo-loss probabilities per window of the robustness evaluation (docs/reference.md section 2).
ECHO_LOSS_FEW, ECHO_LOSS_MANY = 0.2, 0.9


def load_training_config(path: str | Path | None = None, node: str = CONFIG_NODE) -> dict:
    """``<node>: ros__parameters`` of ``path`` (default: ``config/models.yaml`` of ccisac_bs, installed share dir
    first, else the source tree; ``ccisac_msgs_py.paths.share_file``), read by ``ccisac_msgs_py.config``."""
    from ccisac_msgs_py.config import package_parameters, read_parameters

    if path:
        return read_parameters(path, node)
    return package_parameters("ccisac_bs", node, CONFIG_FILE)


# --- data ------------------------------------------------------------------------------------

def prepare(name: str, table: datasets.FrameTable, seed: int = 0) -> dict:
    """Model inputs (numpy, model units), targets and flight ids of ``name`` from a table.

    For the V2EDA models also ``row``: each sample's table row. For the tracking models also ``inputs_lost``: the
    same windows with one history echo each dropped and imputed as at inference (:func:`with_one_echo_imputed`),
    for ``echo_loss_augment``."""
    if name in V2EDA_NAMES:
        s = datasets.v2eda_samples(table)
        return {"inputs": (s["box"], s["crop"]), "target": s["target"], "flight_id": s["flight_id"],
                "all_flights": np.unique(table.flight_id), "row": s["row"]}
    w = datasets.mmfe_windows(table, complete=True)
    lost = with_one_echo_imputed(w["window"], modality_aware=name != "echo-only", seed=seed)
    return {"inputs": datasets.mmfe_model_inputs(name, w["window"]), "target": w["target"],
            "inputs_lost": datasets.mmfe_model_inputs(name, lost),
            "flight_id": w["flight_id"], "all_flights": np.unique(table.flight_id)}


def with_one_echo_imputed(w: Window, modality_aware: bool, seed: int) -> Window:
    """``w`` with one random history echo per window dropped and imputed by
    :func:`~ccisac_bs.models.robust.impute_echo` (what :class:`Predictor` feeds the models)."""
    esi = impute_echo(drop_echoes(w, 1.0, seed), modality_aware=modality_aware)
    return Window(w.vsi_hist, w.vsi_valid, esi, np.ones_like(w.esi_valid), w.vsi_now, w.now_valid, w.now_score)


def augment_crops(crop: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Sec. V-B impairments on float crops (B, 3, H, W) in [0, 1]: illumination, blur, occlusion; plus
    colour gain per channel, grey-scale, mirror and noise (the shortcut breakers above)."""
    b, _, h, w = crop.shape
    u = lambda lo, hi, *s: lo + (hi - lo) * torch.rand(*s, generator=gen)  # noqa: E731
    crop = crop * u(*AUG_GAIN, b, 1, 1, 1) + u(*AUG_OFFSET, b, 1, 1, 1)
    crop = crop * u(*AUG_CHANNEL_GAIN, b, 3, 1, 1)
    grey = torch.rand(b, generator=gen) < AUG_GREY_P
    if grey.any():
        crop[grey] = crop[grey].mean(dim=1, keepdim=True).expand(-1, 3, -1, -1)
    mirror = torch.rand(b, generator=gen) < AUG_MIRROR_P
    if mirror.any():
        crop[mirror] = torch.flip(crop[mirror], dims=(3,))
    crop = crop + u(*AUG_NOISE_SIGMA, b, 1, 1, 1) * torch.randn(crop.shape, generator=gen)
    blur = torch.rand(b, generator=gen) < AUG_BLUR_P
    if blur.any():
        crop[blur] = torch.nn.functional.avg_pool2d(crop[blur], 3, stride=1, padding=1, count_include_pad=False)
    occluded = torch.nonzero(torch.rand(b, generator=gen) < AUG_OCCLUDE_P).flatten().tolist()
    max_h, max_w = max(1, int(AUG_OCCLUDE_MAX_FRACTION * h)), max(1, int(AUG_OCCLUDE_MAX_FRACTION * w))
    for i in occluded:
        oh = int(torch.randint(1, max_h + 1, (1,), generator=gen))
        ow = int(torch.randint(1, max_w + 1, (1,), generator=gen))
        y0 = int(torch.randint(0, h - oh + 1, (1,), generator=gen))
        x0 = int(torch.randint(0, w - ow + 1, (1,), generator=gen))
        crop[i, :, y0 : y0 + oh, x0 : x0 + ow] = AUG_OCCLUDER_GREY
    return crop.clamp_(0.0, 1.0)


def _batch(name: str, inputs: tuple, idx: np.ndarray, train: bool, augment: bool, gen: torch.Generator,
           inputs_lost: tuple | None = None, echo_loss_p: float = 0.0):
    if name in V2EDA_NAMES:
        box = torch.from_numpy(inputs[0][idx])
        if name == "v2eda-nocrop":
            return (box,)
        crop = crops_to_tensor(inputs[1][idx])
        return box, (augment_crops(crop, gen) if train and augment else crop)
    if train and inputs_lost is not None and echo_loss_p > 0:
        lost = (torch.rand(len(idx), generator=gen) < echo_loss_p).numpy()
        return tuple(torch.from_numpy(np.ascontiguousarray(np.where(
            lost.reshape((-1,) + (1,) * (x.ndim - 1)), xl[idx], x[idx]), dtype=np.float32))
            for x, xl in zip(inputs, inputs_lost))
    return tuple(torch.from_numpy(np.ascontiguousarray(x[idx], dtype=np.float32)) for x in inputs)


def _predict(model, name: str, inputs: tuple, idx: np.ndarray, batch_size: int) -> np.ndarray:
    model.eval()
    out = []
    with torch.inference_mode():
        for s in range(0, len(idx), batch_size):
            out.append(model(*_batch(name, inputs, idx[s : s + batch_size], False, False, None)).numpy())
    return np.concatenate(out) if out else np.zeros((0, 2), np.float32)


def rmse_deg(pred_norm: np.ndarray, target_norm: np.ndarray, window: frames.AngleWindow = frames.FOV_WINDOW) -> dict:
    """RMSE [deg] of azimuth and elevation from normalised predictions and targets (N, 2)."""
    if len(pred_norm) == 0:
        return {"azimuth_rmse_deg": float("nan"), "elevation_rmse_deg": float("nan"), "n": 0}
    err = (pred_norm - target_norm) * np.array([window.theta_span_rad, window.phi_span_rad])
    r = np.degrees(np.sqrt(np.mean(err**2, axis=0)))
    return {"azimuth_rmse_deg": float(r[0]), "elevation_rmse_deg": float(r[1]), "n": int(len(pred_norm))}


# --- training --------------------------------------------------------------------------------

def train_model(name: str, data: dict, masks: tuple, *, epochs: int, lr: float, batch_size: int, seed: int,
                augment: bool = True, echo_loss_augment: float = 0.0,
                progress: bool = True) -> tuple[torch.nn.Module, dict]:
    """Train ``name`` on ``data`` (:func:`prepare`) with ``masks`` = (train, val, test).

    ``echo_loss_augment``: probability per training window and epoch of one imputed echo (tracking
    models; module docstring).

    Returns the model at the best validation loss and the metrics (RMSE per split, curves)."""
    if name not in MODEL_NAMES:
        raise ValueError(f"model: expected one of {MODEL_NAMES}, got {name!r}")
    train_idx, val_idx, test_idx = (np.flatnonzero(m) for m in masks)
    if len(train_idx) == 0:
        raise ValueError(f"{name}: the training split is empty")
    if not 0.0 <= echo_loss_augment <= 1.0:
        raise ValueError(f"echo_loss_augment: expected a probability in [0, 1], got {echo_loss_augment}")
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = build_model(name)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    target = torch.from_numpy(data["target"])
    best = (float("inf"), -1, None)
    curve = {"train_loss": [], "val_loss": []}
    from tqdm import tqdm

    bar = tqdm(range(epochs), desc=f"train {name}", unit="epoch", disable=not progress, file=sys.stderr)
    for epoch in bar:
        model.train()
        perm = rng.permutation(train_idx)
        total = 0.0
        for s in range(0, len(perm), batch_size):
            idx = perm[s : s + batch_size]
            if len(idx) < 2 and name in V2EDA_NAMES:  # BatchNorm needs two samples
                continue
            batch = _batch(name, data["inputs"], idx, True, augment, gen, data.get("inputs_lost"), echo_loss_augment)
            loss = torch.mean((model(*batch) - target[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        curve["train_loss"].append(total / len(train_idx))
        eval_idx = val_idx if len(val_idx) else train_idx
        val = float(np.mean((_predict(model, name, data["inputs"], eval_idx, 256) - data["target"][eval_idx]) ** 2))
        curve["val_loss"].append(val)
        if val < best[0]:
            best = (val, epoch, copy.deepcopy(model.state_dict()))
        bar.set_postfix(train=f"{curve['train_loss'][-1]:.2e}", val=f"{val:.2e}")
    model.load_state_dict(best[2])
    model.eval()
    metrics = {"best_epoch": best[1], "best_val_loss": best[0], **curve}
    for split, idx in (("train", train_idx), ("val", val_idx), ("test", test_idx)):
        metrics[split] = rmse_deg(_predict(model, name, data["inputs"], idx, 256), data["target"][idx])
    return model, metrics


def make_masks(data: dict, split: str, fractions, seed: int) -> tuple:
    if split == "flight":
        return datasets.split_by_flight(data["flight_id"], fractions, seed, data.get("all_flights"))
    if split == "frame":
        return datasets.split_by_frame(len(data["target"]), fractions, seed)
    raise ValueError(f"split: expected 'flight' or 'frame', got {split!r}")


# --- tracking evaluation (Sec. VI-B) ------------------------------------------------------------

def drop_echoes(w: Window, probability: float, seed: int) -> Window:
    """With ``probability`` per window, mark one random history echo as missing (docs/reference.md section 2)."""
    rng = np.random.default_rng(seed)
    valid = w.esi_valid.copy()
    hit = np.flatnonzero(rng.random(w.batch) < probability)
    valid[hit, rng.integers(0, valid.shape[1], size=len(hit))] = False
    return Window(w.vsi_hist, w.vsi_valid, w.esi_hist, valid, w.vsi_now, w.now_valid, w.now_score)


def evaluate_tracking(table: datasets.FrameTable, weights_dir=None, *, split: str = "flight", fractions=None,
                      seed: int = 0) -> dict:
    """RMSE [deg] of every tracking method on the test windows: clean, few and many echo losses."""
    fractions = fractions or datasets.SPLIT_FRACTIONS
    w = datasets.mmfe_windows(table, complete=True)
    _, _, test = make_masks({"flight_id": w["flight_id"], "target": w["target"],
                             "all_flights": np.unique(table.flight_id)}, split, fractions, seed)
    idx = np.flatnonzero(test)
    sub = Window(*(getattr(w["window"], f)[idx] for f in
                   ("vsi_hist", "vsi_valid", "esi_hist", "esi_valid", "vsi_now", "now_valid", "now_score")))
    target = w["target"][idx]
    cases = {"clean": sub, "few_lost": drop_echoes(sub, ECHO_LOSS_FEW, seed),
             "many_lost": drop_echoes(sub, ECHO_LOSS_MANY, seed + 1)}
    out: dict = {}
    for method in (Method.MMFE, Method.ECHO_ONLY, Method.KF, Method.MMFE_NOFUSE, Method.VISION_ONLY):
        pred = Predictor.from_weights(method, weights_dir)
        out[method.cli_name] = {}
        for case, win in cases.items():
            p = pred.predict(win)
            a, b = frames.normalise_angles(p.theta_rad, p.phi_rad)
            out[method.cli_name][case] = rmse_deg(np.stack([a, b], -1)[p.valid], target[p.valid])
    return out


# --- CLI -------------------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    cfg = load_training_config()
    ap = cli.ArgumentParser(prog="ccisac-train", description=__doc__.split("\n\n")[0])
    ap.add_argument("model", choices=(*MODEL_NAMES, "eval"), help="model to train, or 'eval' (tracking RMSE table)")
    ap.add_argument("--data", nargs="+", required=True, type=cli.input_file, help="FrameTable .npz files or .mcap logs")
    ap.add_argument("--out", default=None, help="output folder (default runs/train; --ship: the package weights)")
    ap.add_argument("--ship", action="store_true", help=f"write the weights into {SOURCE_WEIGHTS_DIR}")
    ap.add_argument("--weights", default=None, type=cli.input_dir,
                    help="eval: weights folder (default: the shipped weights)")
    ap.add_argument("--epochs", type=int, default=int(cfg["epochs"]))
    ap.add_argument("--lr", type=float, default=float(cfg["learning_rate"]))
    ap.add_argument("--batch-size", type=int, default=int(cfg["batch_size"]))
    ap.add_argument("--seed", type=int, default=int(cfg["seed"]), help="initialisation, batch order, augmentation")
    ap.add_argument("--split-seed", type=int, default=int(cfg["split_seed"]),
                    help="the train/val/test split (and the cross-fit folds); keep it to compare seeds of a model")
    ap.add_argument("--split", choices=("flight", "frame"), default=cfg["split"])
    ap.add_argument("--no-augment", dest="augment", action="store_false", default=bool(cfg["augment"]))
    ap.add_argument("--threads", type=cli.number(1, integer=True), default=int(cfg["threads"]))
    ap.add_argument("--echo-loss-augment", type=float, default=float(cfg.get("echo_loss_augment", 0.0)),
                    help="tracking models: P(one imputed history echo) per training window")
    ap.add_argument("--cross-fit-fold", metavar="K/N", default=None,
                    help="V2EDA cross-fitting: train without the training flights of fold K of N "
                         "(datasets.training_flight_folds); the VSI of those flights comes from this model")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    if args.epochs < 1 or args.batch_size < 1 or not args.lr > 0:
        ap.error("--epochs and --batch-size must be >= 1 and --lr > 0")
    torch.set_num_threads(args.threads)
    tables = []
    for path in args.data:
        try:
            tables.append(datasets.load_any(path))
        except (ValueError, KeyError, OSError, EOFError, zipfile.BadZipFile) as exc:  # not a table / log of frames
            ap.error(f"--data {path}: not a frame table (.npz) or log (.mcap): {exc}")
    table = datasets.FrameTable.concatenate(tables)
    fractions = tuple(cfg["split_fractions"])
    if args.model == "eval":
        res = evaluate_tracking(table, args.weights, split=args.split, fractions=fractions, seed=args.split_seed)
        print(json.dumps(res, indent=2))
        return 0
    if not 0.0 <= args.echo_loss_augment <= 1.0:
        ap.error(f"--echo-loss-augment: expected a probability in [0, 1], got {args.echo_loss_augment}")
    data = prepare(args.model, table, seed=args.seed)
    masks = make_masks(data, args.split, fractions, args.split_seed)
    fold = None
    if args.cross_fit_fold:
        try:
            k, n = (int(x) for x in args.cross_fit_fold.split("/"))
            if not (n >= 2 and 0 <= k < n):
                raise ValueError
        except ValueError:
            ap.error(f"--cross-fit-fold: expected K/N with N >= 2 and 0 <= K < N, got {args.cross_fit_fold!r}")
        if args.split != "flight":
            ap.error("--cross-fit-fold needs --split flight")
        folds = datasets.training_flight_folds(data["flight_id"], n, fractions, args.split_seed, data["all_flights"])
        held = np.isin(data["flight_id"], [f for f, i in folds.items() if i == k])
        masks = (masks[0] & ~held, masks[1], masks[2])
        fold = [k, n]
    t0 = time.perf_counter()
    model, metrics = train_model(args.model, data, masks, epochs=args.epochs, lr=args.lr, batch_size=args.batch_size,
                                 seed=args.seed, augment=args.augment, echo_loss_augment=args.echo_loss_augment,
                                 progress=not args.quiet)
    out = Path(args.out) if args.out else (SOURCE_WEIGHTS_DIR if args.ship else Path("runs/train"))
    info = {"data": [str(p) for p in args.data], "split": args.split, "split_fractions": list(fractions),
            "epochs": args.epochs, "learning_rate": args.lr, "batch_size": args.batch_size, "seed": args.seed,
            "split_seed": args.split_seed,
            "augment": args.augment, "echo_loss_augment": args.echo_loss_augment, "cross_fit_fold": fold,
            "train_seconds": round(time.perf_counter() - t0, 1),
            "n_flights": int(len(np.unique(data["flight_id"]))), "n_samples": int(len(data["target"]))}
    metrics = {**info, **metrics}
    save_weights(model, args.model, out, extra={"training": {k: v for k, v in metrics.items()
                                                                 if not k.endswith("_loss")}})
    (out / f"{args.model}.metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    load_weights(args.model, out)  # the round trip must work before we report success
    t = metrics["test"]
    print(f"{args.model}: best epoch {metrics['best_epoch']}, test RMSE az {t['azimuth_rmse_deg']:.4f} deg, "
          f"el {t['elevation_rmse_deg']:.4f} deg (n = {t['n']}, split by {args.split}) -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
