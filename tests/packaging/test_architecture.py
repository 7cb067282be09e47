"""The package architecture (docs/architecture.md): dependency direction, cores without rclpy, the picture is true.

* Direction, from the static import graph (``tools/import_graph.py``, nothing imported) and from each package.xml:
  ccisac_msgs_py imports none of the others; ccisac_camera and ccisac_bs only ccisac_msgs_py; ccisac_bringup may
  import all. A BS-only host (msgs_py + bs) has no matplotlib and no cv2; the contract has no torch.
* Cores import no rclpy: every module except the ROS-facing ones (:func:`ros_facing`) is imported in one fresh
  interpreter, and rclpy must not be in ``sys.modules`` after any of them.
* Each host (msgs_py + bs, msgs_py + camera) imports without the other packages and without the libraries it must
  not need.
* The generated block of docs/architecture.md matches the code (``tools/import_graph.py --check``).
"""

from __future__ import annotations

import functools
import json
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SRC = REPO / "ros_ws" / "src"
TOOL = REPO / "tools" / "import_graph.py"
sys.path.insert(0, str(REPO / "tools"))
import import_graph  # noqa: E402

MSGS, CAMERA, BS, BRINGUP = "ccisac_msgs_py", "ccisac_camera", "ccisac_bs", "ccisac_bringup"
#: Package -> the packages of ours it may import (and declare in package.xml). Dependencies follow the data.
ALLOWED = {
    MSGS: set(),  # the contract: every host installs it, so it knows no one
    CAMERA: {MSGS},  # the camera host
    BS: {MSGS},  # the BS host: never ccisac_camera
    BRINGUP: {MSGS, CAMERA, BS},  # the system
}
#: Package -> libraries it must not import, itself or through the packages of ours it imports (a BS-only host has
#: neither a plotting nor a vision stack; the contract, which every host installs, stays free of torch).
FORBIDDEN = {
    BS: {"matplotlib", "cv2"},
    MSGS: {"torch"},
}
#: Import name -> rosdep key in package.xml. Names of ROS 2 packages (rclpy, sensor_msgs, ...) are their own key.
#: Not listed: pip-only libraries without a rosdep key (mcap, onnx: pinned in requirements.lock).
ROSDEP_KEYS = {
    "numpy": "python3-numpy",
    "yaml": "python3-yaml",
    "scipy": "python3-scipy",
    "cv2": "python3-opencv",
    "matplotlib": "python3-matplotlib",
    "torch": "python3-torch",
    "tqdm": "python3-tqdm",
}

#: Modules that may import rclpy at import time because their job is ROS (the *ROS-facing* modules), beyond the
#: rules in :func:`ros_facing` (``*_node.py``: the nodes; ``__main__.py``: entry points). Each with its reason.
#: Every other module is a core: importing it must not import rclpy (it may still import rclpy inside a function
#: that only ROS code calls, as topics.QosSpec.to_rclpy and mcap_io's (de)serialisation do).
ROS_FACING_EXPLICIT = {
    # The node plumbing: declares ROS parameters on an rclpy node, DeadlineTimer / RosClock wrap the node's timer
    # and clock, Diagnostics publishes /diagnostics, run_node / node_main init and spin rclpy.
    "ccisac_msgs_py.node_runtime": "node plumbing (parameters, timers, /diagnostics publisher, rclpy init/spin)",
    # The `replay` executable: a node that republishes an MCAP onto the graph (its helpers check_file / play are
    # pure, but the module is the executable).
    "ccisac_msgs_py.replay": "the replay executable (a node publishing a recording)",
}
#: Rule for the launcher: a module of this subpackage that uses rclpy at all (statically, even inside functions)
#: talks to DDS (discovery wait, following /ccisac/truth for kill faults, the progress view on /ccisac/bs/beam,
#: --single-process spinning every node), so it is ROS-facing. The graph spec, the fault flags etc. stay cores.
ROS_FACING_SUBPACKAGES = ("ccisac_bringup.launcher",)


@functools.cache
def _scan() -> dict[str, list[import_graph.Import]]:
    """The static import graph, parsed once per test session."""
    return import_graph.scan(REPO)


def _package_imports() -> dict[str, set[str]]:
    return import_graph.package_imports(REPO, imports=_scan())


def _external_imports() -> dict[str, set[str]]:
    return import_graph.external_imports(REPO, imports=_scan())


def _uses_rclpy(module: str, imports: dict[str, list[import_graph.Import]]) -> bool:
    return any(i.top == "rclpy" for i in imports[module])


def ros_facing() -> dict[str, str]:
    """Module -> why it is ROS-facing (exempt from 'cores import no rclpy')."""
    mods = import_graph.modules(REPO)
    imports = _scan()
    out: dict[str, str] = {}
    for name, path in mods.items():
        if path.name.endswith("_node.py"):
            out[name] = "a node (*_node.py)"
        elif path.name == "__main__.py":
            out[name] = "an entry point (__main__.py: importing it runs the program)"
        elif name in ROS_FACING_EXPLICIT:
            out[name] = ROS_FACING_EXPLICIT[name]
        elif name.startswith(tuple(s + "." for s in ROS_FACING_SUBPACKAGES)) and _uses_rclpy(name, imports):
            out[name] = "launcher module that talks to DDS"
    return out


def cores() -> list[str]:
    facing = ros_facing()
    return [m for m in import_graph.modules(REPO) if m not in facing]


def _offending_imports(pkg: str, bad, include_lazy: bool = True) -> list[str]:
    """'module:line -> target' for every import of ``pkg``'s modules whose target satisfies ``bad``."""
    return [
        f"{i.source}:{i.lineno} -> {i.target}{' (inside a function)' if i.lazy else ''}"
        for m, lst in _scan().items()
        if import_graph.package_of(m) == pkg
        for i in lst
        if bad(i) and (include_lazy or not i.lazy)
    ]


def _depends(pkg: str) -> dict[str, set[str]]:
    """Tag -> the names in package.xml's <depend>, <exec_depend>, ... elements."""
    root = ET.parse(SRC / pkg / "package.xml").getroot()
    out: dict[str, set[str]] = {}
    for el in root:
        if el.tag.endswith("depend") and el.text:
            out.setdefault(el.tag, set()).add(el.text.strip())
    return out


def _run_depends(pkg: str) -> set[str]:
    d = _depends(pkg)
    return d.get("exec_depend", set()) | d.get("depend", set())


# --------------------------------------------------------------------------------------------- direction


def test_every_package_has_a_rule():
    assert set(import_graph.packages(REPO)) == set(ALLOWED), "a new package needs its row in ALLOWED"


@pytest.mark.parametrize("pkg", sorted(ALLOWED))
def test_import_direction(pkg):
    imported = _package_imports()[pkg]
    bad = imported - ALLOWED[pkg]
    allowed = f"only {sorted(ALLOWED[pkg])}" if ALLOWED[pkg] else "none of ours"
    assert not bad, f"{pkg} imports {sorted(bad)}; it may import {allowed}:\n" + "\n".join(
        _offending_imports(pkg, lambda i: i.top in bad)
    )


def _closure(pkg: str) -> set[str]:
    graph = _package_imports()
    seen, todo = set(), [pkg]
    while todo:
        p = todo.pop()
        if p not in seen:
            seen.add(p)
            todo += sorted(graph.get(p, ()))
    return seen


@pytest.mark.parametrize("pkg", sorted(FORBIDDEN))
def test_forbidden_libraries(pkg):
    external = _external_imports()
    for p in sorted(_closure(pkg)):
        bad = external[p] & FORBIDDEN[pkg]
        assert not bad, f"{pkg} (through {p}) must not import {sorted(bad)}:\n" + "\n".join(
            _offending_imports(p, lambda i, bad=bad: i.top in bad)
        )


def test_bs_package_xml_names_no_camera_and_no_matplotlib():
    named = set().union(*_depends(BS).values())
    assert not named & {CAMERA, BRINGUP, "python3-matplotlib", "python3-opencv"}, named


@pytest.mark.parametrize("pkg", sorted(ALLOWED))
def test_package_xml_direction(pkg):
    ours = set(ALLOWED)
    declared = {n for names in _depends(pkg).values() for n in names if n in ours}
    assert declared <= ALLOWED[pkg], f"{pkg}/package.xml names {sorted(declared - ALLOWED[pkg])}"
    imported = _package_imports()[pkg]
    missing = imported - _run_depends(pkg)
    assert not missing, f"{pkg} imports {sorted(missing)} but its package.xml has no <exec_depend> on it"


@pytest.mark.parametrize("pkg", sorted(ALLOWED))
def test_package_xml_declares_imported_libraries(pkg):
    keys = {top: ROSDEP_KEYS.get(top, top) for top in _external_imports()[pkg]}
    keys = {top: k for top, k in keys.items() if top in ROSDEP_KEYS or import_graph.is_ros(top)}
    missing = {top: k for top, k in keys.items() if k not in _run_depends(pkg)}
    assert not missing, f"{pkg}/package.xml lacks <exec_depend> for: " + ", ".join(
        f"{k} (import {top})" for top, k in sorted(missing.items())
    )


# --------------------------------------------------------------------------------------------- cores: no rclpy

#: Runs in a fresh interpreter: imports the modules of argv[1] (JSON list) one after another and reports, per module,
#: whether rclpy is loaded afterwards, the import error if any and, for the first that loads rclpy, the chain of our
#: source lines that led to it. It stops at the first module that loads rclpy (later results would mean nothing).
_PROBE = r"""
import importlib, json, sys, traceback
mods, watch = json.loads(sys.argv[1]), json.loads(sys.argv[2])
first = {}
class Spy:
    def find_spec(self, name, path=None, target=None):
        if name in watch and name not in first:
            first[name] = [f"{f.filename}:{f.lineno}: {f.line}" for f in traceback.extract_stack()[:-1]
                           if not f.filename.startswith(("<frozen", "<string>"))]
        return None
sys.meta_path.insert(0, Spy())
out = []
for m in mods:
    try:
        importlib.import_module(m)
        err = None
    except BaseException as exc:
        err = f"{type(exc).__name__}: {exc}"
    loaded = sorted(w for w in watch if w in sys.modules)
    out.append({"module": m, "loaded": loaded, "error": err, "chains": {w: first.get(w) for w in loaded}})
    if loaded and sys.argv[3] == "stop":
        break
print("PROBE" + json.dumps(out))
"""


def _probe(mods: list[str], watch: list[str], stop: bool, cwd: Path) -> list[dict]:
    r = subprocess.run(
        [sys.executable, "-c", _PROBE, json.dumps(mods), json.dumps(watch), "stop" if stop else "all"],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=cwd,
    )
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("PROBE")]
    assert r.returncode == 0 and lines, f"probe failed (rc {r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return json.loads(lines[-1][len("PROBE") :])


@pytest.fixture(scope="module")
def core_probe(tmp_path_factory) -> list[dict]:
    """Every core imported in a fresh interpreter (one per offender: after a hit the rest run in a new one)."""
    # The ROS message packages our cores import come first: they are not rclpy, and must not load it either.
    ros_msgs = sorted(
        f"{top}.msg" for top in set().union(*_external_imports().values()) if top.endswith(("_msgs", "_interfaces"))
    )
    todo, results = ros_msgs + cores(), []
    cwd = tmp_path_factory.mktemp("core_probe")
    while todo:
        res = _probe(todo, ["rclpy"], stop=True, cwd=cwd)
        results += res
        todo = todo[len(res) :]
    return results


def test_ros_facing_list_is_current():
    mods = import_graph.modules(REPO)
    imports = _scan()
    for name in ROS_FACING_EXPLICIT:
        assert name in mods, f"{name} is in ROS_FACING_EXPLICIT but no longer exists: remove it"
        assert _uses_rclpy(name, imports), f"{name} no longer uses rclpy: remove it from ROS_FACING_EXPLICIT"


def test_cores_import_no_rclpy(core_probe):
    facing = ros_facing()
    offenders = [
        f"{r['module']} loads rclpy; first import of rclpy from:\n    " + "\n    ".join(r["chains"]["rclpy"] or ["?"])
        for r in core_probe
        if r["loaded"]
    ]
    assert not offenders, (
        "cores must not import rclpy (docs/architecture.md); move the rclpy use into a node or a function, or add"
        " the module with its reason to ROS_FACING_EXPLICIT in this file.\nROS-facing today: "
        + ", ".join(sorted(facing))
        + "\n"
        + "\n".join(offenders)
    )


def test_every_core_imports(core_probe):
    errors = [f"{r['module']}: {r['error']}" for r in core_probe if r["error"]]
    assert not errors, "\n".join(errors)
    assert {r["module"] for r in core_probe} >= set(cores())


# --------------------------------------------------------------------------------------------- hosts


def _forbidden_for(pkg: str) -> set[str]:
    """The libraries ``pkg`` must not load: FORBIDDEN of every package whose closure contains ``pkg``."""
    return set().union(*(libs for q, libs in FORBIDDEN.items() if pkg in _closure(q)))


#: Host -> its top package: the host installs that package and what it imports (the contract host only msgs_py).
HOSTS = {"contract": MSGS, "bs": BS, "camera": CAMERA}


@pytest.mark.parametrize("host", sorted(HOSTS))
def test_host_imports_without_the_rest(host, tmp_path):
    """Every module of the host's packages (nodes included) imports; none loads another package or a forbidden
    library (one interpreter per host; the modules of the packages the top one imports are checked against the
    libraries of the top one: the contract host run checks msgs_py alone)."""
    top = HOSTS[host]
    pkgs = _closure(top)
    mods = [m for m, p in import_graph.modules(REPO).items() if p.name != "__main__.py" and m.split(".")[0] in pkgs]
    watch = sorted((set(ALLOWED) - pkgs) | _forbidden_for(top))
    results = _probe(mods, watch, stop=False, cwd=tmp_path)
    errors = [f"{r['module']}: {r['error']}" for r in results if r["error"]]
    assert not errors, "\n".join(errors)
    loaded = results[-1]["loaded"]
    first = next((r for r in results if r["loaded"]), None)
    assert not loaded, (
        f"the {host} host ({', '.join(sorted(pkgs))}) loads {loaded}, first after {first and first['module']}:\n"
        + json.dumps(first and first["chains"], indent=1)
    )


# --------------------------------------------------------------------------------------------- the picture


def test_architecture_doc_is_current():
    r = subprocess.run(
        [sys.executable, str(TOOL), "--check", str(REPO / "docs" / "architecture.md")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stdout + r.stderr


def test_graph_is_deterministic():
    assert import_graph.render(REPO) == import_graph.render(REPO)
