"""rosbag2 MCAP schema text (``ros2msg``) and type hashes for the message types of the graph.

rosbag2's MCAP storage stores, per message type, the type's ``.msg`` text followed by
the text of every type it depends on, each after a separator line of 80 ``=`` and a
line ``MSG: pkg/Type`` (docs/reference.md section 6). The ``.msg`` files come from the ament
prefix (``<prefix>/share/<pkg>/msg/<Type>.msg``), so the schema always matches the
installed interfaces. The RIHS01 type hash (``topic_type_hash`` channel metadata) is
read from the ``.json`` type description that rosidl installs beside each ``.msg``.

Hand-written because no maintained PyPI package builds this text from an installed
prefix (``mcap_ros2`` needs the definitions handed to it).
"""

from __future__ import annotations

import functools
import json
import re
from pathlib import Path

from .paths import share_file

SEPARATOR = "=" * 80
_BUILTINS = frozenset(
    "bool byte char float32 float64 int8 uint8 int16 uint16 int32 uint32 int64 uint64 string wstring".split()
)
_ARRAY_SUFFIX = re.compile(r"\[[^\]]*\]$")
_BOUND = re.compile(r"<=\d+$")


def _split_type(type_name: str) -> tuple[str, str]:
    """``pkg/msg/Type`` or ``pkg/Type`` -> (pkg, Type)."""
    parts = type_name.split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return parts[0], parts[2]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise ValueError(f"type_name: expected 'pkg/msg/Type' or 'pkg/Type', got {type_name!r}")


def _share_file(pkg: str, name: str, suffix: str) -> Path:
    try:
        return share_file(pkg, "msg", f"{name}{suffix}")
    except FileNotFoundError as exc:
        raise FileNotFoundError(f"no {suffix} for {pkg}/msg/{name}: {exc}") from None


#: ``.msg`` texts of types the graph records but this venv may lack (``pkg/Type`` -> text): tf2_msgs has no
#: PyPI wheel, and the recorder writes ``/tf`` / ``/tf_static`` (``spatial.tf_message_cdr``). An installed
#: ``.msg`` always wins.
FALLBACK_MSG_TEXT = {"tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms\n"}


@functools.cache
def msg_text(type_name: str) -> str:
    """The ``.msg`` text of one type, as installed (else :data:`FALLBACK_MSG_TEXT`)."""
    pkg, name = _split_type(type_name)
    try:
        return _share_file(pkg, name, ".msg").read_text()
    except FileNotFoundError:
        fallback = FALLBACK_MSG_TEXT.get(f"{pkg}/{name}")
        if fallback is None:
            raise
        return fallback


def dependencies(type_name: str) -> list[str]:
    """Direct non-builtin field types of ``type_name`` as ``pkg/Type``, in order of appearance."""
    pkg, _ = _split_type(type_name)
    out: list[str] = []
    for raw in msg_text(type_name).splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        field_type = line.split()[0]  # constants ("uint8 FOO=1") are builtins: skipped below
        base = _BOUND.sub("", _ARRAY_SUFFIX.sub("", field_type))
        if base in _BUILTINS:
            continue
        if base == "Header":
            dep = "std_msgs/Header"
        elif "/" in base:
            dep_pkg, dep_name = _split_type(base)
            dep = f"{dep_pkg}/{dep_name}"
        else:
            dep = f"{pkg}/{base}"
        if dep not in out:
            out.append(dep)
    return out


@functools.cache
def schema_text(type_name: str) -> str:
    """The rosbag2 ``ros2msg`` schema of ``type_name``: its text, then every dependency's."""
    pkg, name = _split_type(type_name)
    seen: list[str] = []

    def visit(t: str) -> None:
        for dep in dependencies(t):
            if dep not in seen:
                seen.append(dep)
                visit(dep)

    visit(f"{pkg}/{name}")
    parts = [msg_text(type_name).rstrip("\n")]
    for dep in seen:
        parts.append(f"{SEPARATOR}\nMSG: {dep}\n{msg_text(dep).rstrip(chr(10))}")
    return "\n".join(parts) + "\n"


@functools.cache
def type_hash(type_name: str) -> str:
    """RIHS01 hash of ``type_name`` from its installed type description (``RIHS01_<hex>``)."""
    pkg, name = _split_type(type_name)
    desc = json.loads(_share_file(pkg, name, ".json").read_text())
    full = f"{pkg}/msg/{name}"
    for entry in desc.get("type_hashes", []):
        if entry.get("type_name") == full:
            return entry["hash_string"]
    raise KeyError(f"{full}: no type hash in its type description")


def ros_type_name(type_name: str) -> str:
    """Canonical ``pkg/msg/Type`` spelling (what rosbag2 uses for schema names)."""
    pkg, name = _split_type(type_name)
    return f"{pkg}/msg/{name}"
