"""``SlotRecord`` lists to and from JSON, exactly (floats as Python writes them: they read back bitwise).

The file: ``{"meta": {...}, "records": [{"stamp_ns", "frame_index", "truth", "vsi", "esi", "msi", "beam",
"resources"}, ...]}``, each part the dataclass's fields (enums as their integer value, ``vsi`` null when the
slot had none). NaN and infinities are written as Python's json writes them (``NaN``, ``Infinity``).
"""

from __future__ import annotations

import dataclasses
import enum
import json
from pathlib import Path

from ccisac_msgs_py.types import ESI, MSI, VSI, BeamDecision, Method, Phase, ScanStage, SlotResources, UAVTruth

from .records import SlotRecord

#: The record's parts and their types; enum fields are rebuilt from their integer value.
PARTS = {"truth": UAVTruth, "vsi": VSI, "esi": ESI, "msi": MSI, "beam": BeamDecision, "resources": SlotResources}
ENUM_FIELDS = {(MSI, "method"): Method, (BeamDecision, "phase"): Phase, (BeamDecision, "stage"): ScanStage}


def _plain(value):
    if isinstance(value, enum.Enum):
        return int(value.value)
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


def _part_to_dict(obj) -> dict | None:
    if obj is None:
        return None
    return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}


def _part_from_dict(cls, d: dict | None):
    if d is None:
        return None
    kw = {}
    for f in dataclasses.fields(cls):
        v = d[f.name]
        if (cls, f.name) in ENUM_FIELDS:
            v = ENUM_FIELDS[(cls, f.name)](v)
        elif isinstance(v, list):
            v = tuple(v)
        kw[f.name] = v
    return cls(**kw)


def record_to_dict(r: SlotRecord) -> dict:
    return {"stamp_ns": int(r.stamp_ns), "frame_index": int(r.frame_index),
            **{name: _part_to_dict(getattr(r, name)) for name in PARTS}}


def record_from_dict(d: dict) -> SlotRecord:
    return SlotRecord(int(d["stamp_ns"]), int(d["frame_index"]),
                      **{name: _part_from_dict(cls, d[name]) for name, cls in PARTS.items()})


def write_records(path: str | Path, records: list[SlotRecord], meta: dict | None = None) -> None:
    """``records`` (and ``meta``) as JSON at ``path``."""
    Path(path).write_text(json.dumps({"meta": meta or {}, "records": [record_to_dict(r) for r in records]}))


def read_records(path: str | Path) -> tuple[list[SlotRecord], dict]:
    """``(records, meta)`` of a file :func:`write_records` wrote."""
    doc = json.loads(Path(path).read_text())
    return [record_from_dict(d) for d in doc["records"]], doc.get("meta", {})
