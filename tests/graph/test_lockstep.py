"""``ccisac-launch --clock lockstep`` (docs/graph.md, "Clocks"): two runs of one seed and configuration give
identical decisions, ESI and MSI, bit for bit, with every core of the host busy beside one of them, and no
frame is dropped; and the launcher's side of it (which parameters the clock sets, the run's bound, no
respawn of the clock's owner)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import pytest

from ccisac_bringup.launcher import cli, graph
from ccisac_bringup.launcher.supervisor import Launcher, Running
from ccisac_msgs_py import convert, mcap_io, topics
from ccisac_msgs_py.timing import lockstep_stamp_ns

DURATION_S, FPS, SEED = 4.0, 10.0, 7  # 40 frames; scenario 7 flies in and out of view (search, track, lost)
FRAMES = round(DURATION_S * FPS)
#: Topics compared bit for bit (the CDR bytes of each stamp): the BS's records, and what led to them.
COMPARED = (topics.BEAM, topics.ESI, topics.MSI, topics.RESOURCES, topics.VSI, topics.DETECTION, topics.CROP)
#: Longest life [s] of a busy-loop process (it is killed when its run ends, this only bounds a leak).
HOG_MAX_S = 120.0


def launch(out: Path) -> dict:
    args = ["--clock", "lockstep", "--duration", str(DURATION_S), "--fps", str(FPS), "--seed", str(SEED),
            "--out", str(out)]
    r = subprocess.run([sys.executable, "-m", "ccisac_bringup.launcher", *args], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    return json.loads((out / "summary.json").read_text())


def by_stamp(mcap: Path) -> dict[str, dict[int, bytes]]:
    """topic -> header stamp [ns] -> the CDR bytes recorded (one message per stamp and topic)."""
    out: dict[str, dict[int, bytes]] = defaultdict(dict)
    for rec in mcap_io.read_messages(mcap, [t.name for t in (topics.TRUTH, *COMPARED)]):
        stamp = convert.stamp_from_msg(rec.deserialize().header.stamp)
        assert stamp not in out[rec.topic], (rec.topic, stamp)  # a decision per frame, never two
        out[rec.topic][stamp] = rec.data
    return out


def last_counter(mcap: Path, node: str, key: str) -> int:
    value = 0
    for rec in mcap_io.read_messages(mcap, [topics.DIAGNOSTICS_TOPIC.name]):
        for st in rec.deserialize().status:
            if st.name.endswith(node):
                value = int(next((kv.value for kv in st.values if kv.key == key), value))
    return value


def hog() -> list[subprocess.Popen]:
    """A busy loop on every core of the host, each bounded in time."""
    loop = f"import time\nt = time.monotonic() + {HOG_MAX_S}\nwhile time.monotonic() < t:\n    pass\n"
    return [subprocess.Popen([sys.executable, "-c", loop]) for _ in range(os.cpu_count() or 2)]


def test_two_lockstep_runs_are_identical_bit_for_bit_with_a_cpu_hog_beside_one(tmp_path):
    t0 = time.monotonic()
    quiet = launch(tmp_path / "quiet")
    wall_quiet = time.monotonic() - t0
    hogs = hog()
    try:
        t0 = time.monotonic()
        loaded = launch(tmp_path / "loaded")
        wall_loaded = time.monotonic() - t0
        assert all(h.poll() is None for h in hogs)  # the cores were busy for the whole run
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    a, b = by_stamp(tmp_path / "quiet" / "graph.mcap"), by_stamp(tmp_path / "loaded" / "graph.mcap")
    stamps = [lockstep_stamp_ns(k, FPS) for k in range(FRAMES)]
    for run, summary in ((a, quiet), (b, loaded)):
        assert sorted(run[topics.TRUTH.name]) == stamps  # the lockstep stamps, every frame
        for t in (topics.BEAM, topics.ESI, topics.MSI, topics.RESOURCES, topics.VSI, topics.DETECTION):
            assert sorted(run[t.name]) == stamps, t.name  # no frame dropped: each has its records
        assert summary["dropped_frames"] == 0 and summary["frames"] == FRAMES
    for run_dir in (tmp_path / "quiet", tmp_path / "loaded"):
        mcap = run_dir / "graph.mcap"
        assert last_counter(mcap, "camera_node", "dropped_frames") == 0
        assert last_counter(mcap, "bs_node", "vsi_missing") == 0  # no VSI wait ran out
        assert last_counter(mcap, "v2eda_node", "crop_missing") == 0
        assert last_counter(mcap, "scene_node", "lockstep_timeouts") == 0
    for t in COMPARED:
        assert a[t.name].keys() == b[t.name].keys(), t.name
        differ = [s for s in a[t.name] if a[t.name][s] != b[t.name][s]]
        assert not differ, f"{t.name}: {len(differ)} of {len(a[t.name])} records differ"
    assert len(a[topics.CROP.name]) > FRAMES // 2  # the camera saw the UAV: V2EDA and the MMFE were exercised
    print(f"lockstep runs: {wall_quiet:.1f} s quiet, {wall_loaded:.1f} s beside {len(hogs)} busy loops")


# --- the launcher's side ------------------------------------------------------------------------------------------

def test_lockstep_sets_the_owners_clock_and_sim_time_on_every_other_node(tmp_path):
    params = graph.build_params(None, {}, tmp_path, clock="lockstep")
    assert params["scene_node"]["clock"] == "lockstep" and "use_sim_time" not in params["scene_node"]
    assert all(params[n]["use_sim_time"] is True for n in params if n != "scene_node")
    wall = graph.build_params(None, {}, tmp_path)
    assert all("use_sim_time" not in p and "clock" not in p for p in wall.values())  # wall: nothing changes
    sub = graph.build_params(None, {}, tmp_path, graph.select_graph("bs_node,scene_node"), clock="lockstep")
    assert set(sub) == {"bs_node", "scene_node"} and sub["bs_node"]["use_sim_time"] is True
    with pytest.raises(ValueError, match="needs bs_node in the graph"):
        graph.build_params(None, {}, tmp_path, graph.select_graph("scene_node,camera_node"), clock="lockstep")
    with pytest.raises(ValueError, match="expected one of"):
        graph.clock_params("sundial")


def test_the_clock_and_latency_flags(tmp_path):
    args = cli.parse_args([])
    assert args.clock == "wall" and args.latency_ms is None
    args = cli.parse_args(["--clock", "lockstep", "--latency-ms", "40", "--out", str(tmp_path)])
    _graph, params, _kills = cli.configure(args)
    assert params["bs_node"]["latency_ms"] == 40.0 and params["bs_node"]["use_sim_time"] is True
    assert graph.is_lockstep(params) and not graph.is_lockstep(cli.configure(cli.parse_args([]))[1])
    with pytest.raises(SystemExit):
        cli.parse_args(["--clock", "sundial"])


def test_a_lockstep_run_is_bounded_by_frames_times_the_watchdog(tmp_path):
    from ccisac_msgs_py.node_runtime import node_defaults

    params = graph.build_params(None, {"duration": 3.0, "fps": 10.0}, tmp_path, clock="lockstep")
    watchdog = node_defaults("ccisac_camera", "scene_node")[graph.WATCHDOG_PARAM]
    assert graph.lockstep_bound_s(params) == pytest.approx(30 * watchdog)
    params["scene_node"][graph.WATCHDOG_PARAM] = 0.5
    assert graph.lockstep_bound_s(params) == pytest.approx(15.0)
    assert graph.lockstep_bound_s(graph.build_params(None, {"duration": 3.0}, tmp_path)) is None  # wall


def test_use_sim_time_reaches_the_node_constructor_in_one_process():
    ours, ros = graph.sim_time_overrides({"use_sim_time": True, "seed": 3})
    assert ours == {"seed": 3} and [(p.name, p.value) for p in ros] == [("use_sim_time", True)]
    assert graph.sim_time_overrides({"seed": 3}) == ({"seed": 3}, [])


class DeadProc:
    pid, returncode = 4242, 1

    def poll(self):
        return 1


def test_the_lockstep_clocks_owner_is_not_respawned(tmp_path):
    spec = graph.NODES["scene_node"]
    launcher = Launcher(tmp_path, tmp_path / "params.yaml", (spec,), respawn=True, log=lambda _t: None,
                        no_respawn=graph.LOCKSTEP_NO_RESPAWN)
    launcher.running["scene_node"] = Running(spec, DeadProc(), tmp_path / "scene_node.log")
    assert launcher.poll() == "failed" and launcher.running["scene_node"].respawns == 0
