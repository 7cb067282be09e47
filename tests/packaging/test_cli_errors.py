"""Every command line of the four packages turns bad arguments and unusable files into one line on stderr and
exit code 2: no traceback, no usage block (``ccisac_msgs_py.cli``).

Each console script of the four ``setup.py`` files is run with a bad argument (in this process, its entry
point called with the argument list; the few real processes at the end check what a user sees from the
installed scripts). The table must cover every entry point: a new CLI without a case fails here.
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SRC = REPO / "ros_ws" / "src"
sys.path.insert(0, str(REPO / "tools"))
from ament_develop import read_setup  # noqa: E402

sys.path.pop(0)

MISSING = "/nonexistent/ccisac"
#: Entry points that print a note before their error (the old names of a renamed executable).
NOTE_FIRST = {"ccisac_msgs_py.topic_echo_node:main_old_name"}


def entry_points() -> dict[str, list[str]]:
    """entry point (module:function) -> the console scripts that run it, over the four packages."""
    out: dict[str, list[str]] = {}
    for pkg in sorted(p for p in SRC.iterdir() if (p / "setup.py").is_file()):
        for spec in read_setup(pkg).get("entry_points", {}).get("console_scripts", []):
            name, target = (x.strip() for x in spec.split("=", 1))
            out.setdefault(target, []).append(name)
    return out


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, str]:
    """Paths the cases use: files with the wrong content, a place to write."""
    root = tmp_path_factory.mktemp("cli")
    garbage = root / "garbage.bin"
    garbage.write_bytes(b"not what you think \x00\x01")
    for name in ("garbage.npz", "garbage.pt", "garbage.mcap"):
        (root / name).write_bytes(garbage.read_bytes())
    (root / "list.yaml").write_text("- just\n- a list\n")
    (root / "broken.yaml").write_text("bs_node: {ros__parameters: [\n")
    return {"root": str(root), "npz": str(root / "garbage.npz"), "pt": str(root / "garbage.pt"),
            "mcap": str(root / "garbage.mcap"), "list_yaml": str(root / "list.yaml"),
            "broken_yaml": str(root / "broken.yaml"), "out": str(root / "out"), "png": str(root / "sheet.png")}


#: entry point -> [(argv for main() with {placeholders} from ``files``, a substring the error line must hold)].
#: Node and ROS-tool mains take the whole argv (argv[0] first), as from sys.argv.
CASES: dict[str, list[tuple[list[str], str]]] = {
    "ccisac_bringup.launcher.cli:main": [
        (["--duration", "-1", "--out", "{out}/l1"], "--duration"),
        (["--fps", "0", "--out", "{out}/l2"], "scene_node"),
        (["--fault", "bogus=1", "--out", "{out}/l3"], "--fault bogus=1"),
        (["--config", "{broken_yaml}", "--out", "{out}/l4"], "not YAML"),
        (["--level", "42", "--out", "{out}/l5"], "--level"),
    ],
    "ccisac_bringup.demo:main": [(["--out", "{out}/demo", "--duration", "-1"], "--duration")],
    "ccisac_bringup.study.paper:main": [(["--out", "{out}/p", "--workers", "0"], "--workers")],
    "ccisac_bringup.study.recording:main": [([f"{MISSING}.mcap", "--out", "{out}/e"], "no such file"),
                                            (["{mcap}", "--out", "{out}/e"], "garbage.mcap")],
    "ccisac_bringup.study.simulate:main": [(["--add-vsi", f"{MISSING}.npz"], "no such file"),
                                           (["--add-vsi", "{npz}"], "not a frame table"),
                                           (["--out", "{out}/t.npz", "--flights", "0"], "--flights")],
    "ccisac_bringup.figures.echo_plots:main": [(["--level", "42", "--out", "{out}/ep"], "--level"),
                                               (["--config", "{list_yaml}", "--out", "{out}/ep"], "--config")],
    "ccisac_bringup.figures.coherence:main": [(["--out", "{out}/co", "--ranges", "-1"], "--ranges")],
    "ccisac_bringup.engine.closed_loop:main": [(["--set", "nope"], "--set"), (["--fps", "0"], "--fps")],
    "ccisac_bringup.foxglove_bridge_node:main": [(["foxglove_bridge_node", "--bogus"], "--bogus")],
    "ccisac_bringup.figures.scene3d:main": [([f"{MISSING}.mcap", "--out", "{out}/s3"], "no such file")],
    "ccisac_bringup.sweep.runner:main": [([f"{MISSING}.yaml"], "--out")],
    "ccisac_bs.v2eda_node:main": [(["v2eda_node", "--bogus"], "--bogus")],
    "ccisac_bs.bs_node:main": [(["bs_node", "--bogus"], "--bogus")],
    "ccisac_bs.echo_check:main": [(["--trials", "-5"], "--trials"), (["--config", f"{MISSING}.yaml"], "no such file"),
                                  (["--config", "{list_yaml}"], "--config")],
    "ccisac_bs.training.train:main": [(["v2eda", "--data", f"{MISSING}.npz"], "no such file"),
                                      (["v2eda", "--data", "{npz}"], "garbage.npz"),
                                      (["bogus", "--data", "{npz}"], "invalid choice")],
    "ccisac_bs.models.complexity:main": [(["--runs", "0"], "--runs")],
    "ccisac_camera.scene_node:main": [(["scene_node", "--bogus"], "--bogus")],
    "ccisac_camera.camera_node:main": [(["camera_node", "--bogus"], "--bogus")],
    "ccisac_camera.detector.train:main": [(["--steps", "0"], "--steps"), (["--seeds", "5:1"], "--seeds"),
                                          (["--finetune", "--refine"], "--finetune and --refine")],
    "ccisac_camera.detector.evaluate:main": [(["--weights", f"{MISSING}.pt"], "no such file"),
                                             (["--weights", "{pt}", "--frames", "1"], "not detector weights")],
    "ccisac_camera.deepsense:main": [([MISSING, "--out", "{out}/d.mcap"], "no such directory"),
                                     (["{root}", "--out", "{out}/d.mcap"], "scenario23.csv")],
    "ccisac_camera.contact_sheet:main": [(["--weights", f"{MISSING}.pt", "--out", "{png}"], "no such file"),
                                         (["--weights", "{pt}", "--out", "{png}", "--frames", "1"], "--weights"),
                                         (["--out", "{pt}/sheet.png"], "is a file, not a directory")],
    "ccisac_msgs_py.topic_echo_node:main": [(["ccisac-topic-echo", "--bogus"], "--bogus")],
    "ccisac_msgs_py.topic_echo_node:main_old_name": [(["ccisac-echo", "--bogus"], "--bogus")],
    "ccisac_msgs_py.recorder_node:main": [(["ccisac-recorder", "--bogus"], "--bogus")],
    "ccisac_msgs_py.replay:main": [(["ccisac-replay", f"{MISSING}.mcap"], "no such file")],
    "ccisac_msgs_py.topics:main": [(["--bogus"], "--bogus")],
    "ccisac_msgs_py.mcap_recover:main": [([f"{MISSING}.mcap"], "no such file")],
}
FLAT = [(entry, argv, want) for entry, cases in CASES.items() for argv, want in cases]


def test_every_console_script_has_a_bad_argument_case():
    eps = entry_points()
    assert set(eps) == set(CASES), {"without a case": sorted(set(eps) - set(CASES)),
                                    "not a console script": sorted(set(CASES) - set(eps))}


def error_lines(err: str, entry: str) -> list[str]:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if entry in NOTE_FIRST and lines and lines[0].startswith("note:"):
        lines = lines[1:]
    return lines


@pytest.mark.parametrize("entry, argv, want", FLAT, ids=[f"{e.split(':')[0].split('.')[-1]}:{' '.join(a)[:40]}"
                                                          for e, a, _ in FLAT])
def test_a_bad_argument_is_one_line_and_exit_2(entry, argv, want, files, capfd):
    module, func = entry.split(":")
    main = getattr(importlib.import_module(module), func)
    argv = [a.format(**files) for a in argv]
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    err = capfd.readouterr().err
    lines = error_lines(err, entry)
    assert rc == 2, (rc, err)
    assert "Traceback" not in err
    assert len(lines) == 1, err
    assert want in lines[0], lines[0]


def test_the_launcher_writes_nothing_before_its_arguments_are_valid(files, capfd):
    from ccisac_bringup.launcher import cli

    for i, argv in enumerate((["--fps", "0"], ["--fault", "bogus=1"], ["--method", "kf", "--snr-db", "nan"])):
        out = Path(files["out"]) / f"nothing{i}"
        assert cli.main([*argv, "--out", str(out)]) == 2
        assert not out.exists()
    capfd.readouterr()


@pytest.mark.slow
@pytest.mark.parametrize("argv, want", [
    (["ccisac-echo-plots", "--level", "42", "--out", "{out}/x"], "--level"),
    (["ccisac-train", "v2eda", "--data", f"{MISSING}.npz"], f"{MISSING}.npz"),
    (["ccisac-contact-sheet", "--weights", f"{MISSING}.pt", "--out", "{png}"], f"{MISSING}.pt"),
    (["ccisac-echo-check", "--trials", "-5"], "--trials"),
    (["ccisac-launch", "--duration", "-1", "--out", "{out}/x"], "--duration"),
    (["bs_node", "--ros-args", "-p", "method:=bogus"], "parameter 'method'"),
])
def test_the_installed_scripts_say_it_in_one_line(argv, want, files):
    exe = Path(sys.prefix) / "bin" / argv[0]
    env = {**os.environ, "AMENT_PREFIX_PATH": os.environ.get("AMENT_PREFIX_PATH", sys.prefix)}
    r = subprocess.run([str(exe), *(a.format(**files) for a in argv[1:])], capture_output=True, text=True,
                       timeout=120, env=env)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(lines) == 1, r.stderr
    assert want in lines[0]
