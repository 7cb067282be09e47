"""Shipped weights: ``<name>.pt`` (the state dict) beside ``<name>.json`` (metadata), loaded offline.

The metadata JSON records the registry name, the model config (so the architecture is rebuilt
exactly), the parameter count, the SHA-256 of the ``.pt`` file and whatever the trainer adds
(data set, split, seed, metrics). Loading uses ``torch.load(weights_only=True)`` on a local file:
no torch hub, no network, no pickled code.

Where the weights live: ``share/ccisac_bs/weights`` of an installed package (setup.py installs
``weights/*`` there), else ``ros_ws/src/ccisac_bs/weights`` of the source tree
(``ccisac_msgs_py.paths.share_file``). ``--ship`` of ``ccisac-train`` writes into the source tree's.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch

from ccisac_msgs_py.paths import share_file

from . import MODELS, build_model

PACKAGE = "ccisac_bs"
#: Format version of the metadata JSON.
METADATA_VERSION = 1
#: Source-tree location of the shipped weights (this file is ccisac_bs/models/weights.py): where
#: ``ccisac-train --ship`` writes them. Reading goes through :func:`default_weights_dir`.
SOURCE_WEIGHTS_DIR = Path(__file__).resolve().parents[2] / "weights"


def default_weights_dir(name: str | None = None) -> Path:
    """The folder of the shipped weights ``name`` (its ``<name>.json``; the ``weights`` folder if None): the
    installed ``share/ccisac_bs/weights`` when it holds them, else the source tree's. ``FileNotFoundError``
    naming every place looked at when neither does."""
    if name is None:
        return share_file(PACKAGE, "weights")
    return share_file(PACKAGE, "weights", f"{name}.json").parent


def _weights_dir(name: str, directory: str | Path | None) -> Path:
    if directory:
        return Path(directory)
    try:
        return default_weights_dir(name)
    except FileNotFoundError as exc:
        raise FileNotFoundError(f"weights for {name!r}: {exc} (train with `ccisac-train {name}`)") from None


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def save_weights(model: torch.nn.Module, name: str, directory: str | Path, extra: dict | None = None) -> Path:
    """Write ``<directory>/<name>.pt`` and ``<name>.json``; returns the ``.pt`` path."""
    if name not in MODELS:
        raise ValueError(f"name: expected one of {tuple(MODELS)}, got {name!r}")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    pt = directory / f"{name}.pt"
    torch.save({k: v.detach().cpu() for k, v in model.state_dict().items()}, pt)
    meta = {
        "format_version": METADATA_VERSION,
        "name": name,
        "config": model.config.to_dict(),
        "params": sum(p.numel() for p in model.parameters()),
        "sha256": _sha256(pt),
        **(extra or {}),
    }
    (directory / f"{name}.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return pt


def read_metadata(name: str, directory: str | Path | None = None) -> dict:
    """The metadata JSON of the weights ``name``; ``FileNotFoundError`` naming the path if absent."""
    path = _weights_dir(name, directory) / f"{name}.json"
    if not path.is_file():
        raise FileNotFoundError(f"weights metadata for {name!r}: no file {path} (train with `ccisac-train {name}`)")
    return json.loads(path.read_text())


def load_weights(name: str, directory: str | Path | None = None) -> tuple[torch.nn.Module, dict]:
    """Rebuild model ``name`` from its metadata, load its state dict; returns ``(model.eval(), metadata)``.

    Raises ``FileNotFoundError`` for missing files and ``ValueError`` when the ``.pt`` does not
    match its recorded SHA-256 or the metadata names another model.
    """
    directory = _weights_dir(name, directory)
    meta = read_metadata(name, directory)
    if meta.get("name") != name:
        raise ValueError(f"weights {directory / (name + '.json')}: metadata names {meta.get('name')!r}, not {name!r}")
    pt = directory / f"{name}.pt"
    if not pt.is_file():
        raise FileNotFoundError(f"weights for {name!r}: no file {pt}")
    if _sha256(pt) != meta.get("sha256"):
        raise ValueError(f"weights {pt}: SHA-256 does not match its metadata (file changed or corrupt)")
    model = build_model(name, meta.get("config"))
    model.load_state_dict(torch.load(pt, map_location="cpu", weights_only=True))
    return model.eval(), meta


def load_kf_settings(directory: str | Path | None = None):
    """The tuned KF settings (``baselines.KFSettings``) of ``<directory>/kf.json``; a ``directory`` without that
    file (a folder of retrained models) falls back to the shipped ``kf.json``: the KF learns nothing from the
    models. ``FileNotFoundError`` when neither exists (tune with ``python -m ccisac_bs.training.kf_tuning``)."""
    from .baselines import KF_SETTINGS_NAME, KFSettings

    if directory and (Path(directory) / f"{KF_SETTINGS_NAME}.json").is_file():
        return KFSettings.load(Path(directory) / f"{KF_SETTINGS_NAME}.json")
    try:
        return KFSettings.load(default_weights_dir(KF_SETTINGS_NAME) / f"{KF_SETTINGS_NAME}.json")
    except FileNotFoundError as exc:
        raise FileNotFoundError(f"tuned KF settings: {exc} (tune with `python -m ccisac_bs.training.kf_tuning`)"
                                ) from None
