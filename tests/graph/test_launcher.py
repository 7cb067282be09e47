"""ccisac-launch process supervision on a part of the graph (recorder + echo watcher).

The launcher's pure functions (flags, fault flags, executables, the verdict): test_launcher_units.py.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from ccisac_bringup.launcher import graph, supervisor
from ros_harness import wait_for

LAUNCH = [sys.executable, "-m", "ccisac_bringup.launcher"]


def run_launch(*args: str, timeout: float = 90.0) -> subprocess.CompletedProcess:
    return subprocess.run([*LAUNCH, *args], capture_output=True, text=True, timeout=timeout)


def test_subset_run_writes_mcap_summary_and_log(tmp_path):
    out = tmp_path / "run"
    r = run_launch("--nodes", "recorder_node,topic_echo_node", "--duration", "2", "--out", str(out))
    assert r.returncode == 0, r.stdout + r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["node_exit_codes"] == {"recorder_node": 0, "topic_echo_node": 0}
    assert summary["topics"].get("/diagnostics", 0) >= 2  # both nodes' diagnostics were recorded
    for key in (
        "frames",
        "duration_s",
        "topics",
        "detections",
        "vsi",
        "esi_valid",
        "mean_beams_per_slot",
        "phase_fraction",
        "latency_ms",
        "dropped_frames",
    ):
        assert key in summary
    log = (out / "launch.log").read_text()
    assert "graph up" in log and "started ccisac_msgs_py/recorder_node" in log
    assert (out / "logs" / "topic_echo_node.log").is_file()


@pytest.mark.reliability
def test_a_failing_node_fails_the_run_and_is_reported(tmp_path):
    # a weights folder without the weights: valid as a parameter (the launcher checks it before the run), fatal
    # when bs_node loads its predictor at start-up
    (tmp_path / "no_weights").mkdir()
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(f"bs_node:\n  ros__parameters:\n    weights_dir: {tmp_path / 'no_weights'}\n")
    out = tmp_path / "run"
    r = run_launch("--nodes", "recorder_node,bs_node", "--duration", "20", "--config", str(cfg), "--out", str(out))
    assert r.returncode == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["node_exit_codes"]["bs_node"] == 2
    assert summary["node_exit_codes"]["recorder_node"] == 0  # the recorder still finished its file
    assert "weights_dir" in (out / "logs" / "bs_node.log").read_text()


@pytest.mark.reliability
def test_sigkilled_node_is_respawned(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [*LAUNCH, "--nodes", "recorder_node,topic_echo_node", "--duration", "8", "--respawn", "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True).start()
    assert wait_for(lambda: any("graph up" in ln for ln in lines), 40.0), lines
    pid = int(next(ln for ln in lines if "started ccisac_msgs_py/topic_echo_node" in ln).split("pid ")[1].rstrip(")\n"))
    os.kill(pid, signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == 0, "".join(lines)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["respawns"] == {"topic_echo_node": 1}
    assert "respawned topic_echo_node" in (out / "launch.log").read_text()


def test_config_errors_are_named(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("no_such_node:\n  ros__parameters: {}\n")
    r = run_launch("--nodes", "topic_echo_node", "--config", str(cfg), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "no_such_node" in r.stderr
    r = run_launch("--nodes", "topic_echo_node,nope", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "nope" in r.stderr


def test_stop_escalates_to_sigkill_for_a_node_that_ignores_sigint(tmp_path, monkeypatch):
    monkeypatch.setattr(supervisor, "SIGINT_GRACE_S", 0.3)
    monkeypatch.setattr(supervisor, "SIGTERM_GRACE_S", 0.3)
    stubborn = subprocess.Popen(["bash", "-c", "trap '' INT TERM USR1; sleep 60"], start_new_session=True)
    time.sleep(0.2)
    lau = supervisor.Launcher(tmp_path, tmp_path / "p.yaml", graph=(), log=lambda s: None)
    lau.running["stubborn"] = supervisor.Running(graph.NodeSpec("stubborn", "x", "x"), stubborn, Path("/dev/null"))
    codes = lau.stop()
    assert codes["stubborn"] == -signal.SIGKILL


@pytest.mark.slow
def test_single_process_runs_the_whole_graph_on_one_executor(tmp_path):
    out = tmp_path / "sp"
    # lockstep: every frame is decided before the next one is captured, so the count below does not depend on
    # how fast this host runs five nodes on one executor (in wall mode a loaded host leaves late slots unrecorded)
    r = run_launch("--single-process", "--clock", "lockstep", "--duration", "2", "--fps", "10", "--out", str(out),
                   timeout=120)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 20  # the flight ended the run, not the clock
    assert summary["topics"]["/ccisac/bs/beam"] == 20
    assert "flight over" in (out / "launch.log").read_text()
