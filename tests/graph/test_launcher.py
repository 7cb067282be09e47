"""ccisac-launch process supervision on a part of the graph (recorder + echo watcher)."""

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
from ccisac_bringup.launcher import cli as launch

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
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("topic_echo_node:\n  ros__parameters:\n    max_messages: -3\n")
    out = tmp_path / "run"
    r = run_launch("--nodes", "recorder_node,topic_echo_node", "--duration", "20", "--config", str(cfg),
                   "--out", str(out))
    assert r.returncode == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["node_exit_codes"]["topic_echo_node"] == 2
    assert summary["node_exit_codes"]["recorder_node"] == 0  # the recorder still finished its file
    assert "max_messages" in (out / "logs" / "topic_echo_node.log").read_text()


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


def test_flags_map_to_node_parameters(tmp_path):
    params = launch.build_params(None, {"seed": 7, "snr_db": -2.0, "level": 5, "method": "kf", "fps": None}, tmp_path)
    assert params["scene_node"]["seed"] == 7 and params["camera_node"]["seed"] == 7
    assert params["bs_node"]["echo.snr_db"] == -2.0 and params["bs_node"]["codebook.level"] == 5
    assert params["bs_node"]["method"] == "kf" and "fps" not in params["scene_node"]
    assert params["recorder_node"]["output"] == str(tmp_path / "graph.mcap")
    with pytest.raises(ValueError, match="unknown"):
        launch.select_graph("bs_node,ghost_node")


def test_stop_escalates_to_sigkill_for_a_node_that_ignores_sigint(tmp_path, monkeypatch):
    monkeypatch.setattr(launch, "SIGINT_GRACE_S", 0.3)
    monkeypatch.setattr(launch, "SIGTERM_GRACE_S", 0.3)
    stubborn = subprocess.Popen(["bash", "-c", "trap '' INT TERM USR1; sleep 60"], start_new_session=True)
    time.sleep(0.2)
    lau = launch.Launcher(tmp_path, tmp_path / "p.yaml", graph=(), log=lambda s: None)
    lau.running["stubborn"] = launch.Running(launch.NodeSpec("stubborn", "x", "x"), stubborn, Path("/dev/null"))
    codes = lau.stop()
    assert codes["stubborn"] == -signal.SIGKILL


@pytest.mark.slow
def test_single_process_runs_the_whole_graph_on_one_executor(tmp_path):
    out = tmp_path / "sp"
    r = run_launch("--single-process", "--duration", "2", "--fps", "10", "--out", str(out), timeout=120)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 20  # the flight ended the run, not the clock
    assert summary["topics"]["/ccisac/bs/beam"] == 20
    assert "flight over" in (out / "launch.log").read_text()


def test_the_verdict_fails_a_run_only_for_deaths_during_it_or_an_unfinished_recording():
    ok = {"recorder_node": 0, "bs_node": 0, "v2eda_node": 0}
    assert launch.run_verdict(ok, {}, {}) == ({}, {})
    # v2eda_node hung in its teardown after a complete run: reported, the run stands
    bad, unclean = launch.run_verdict({**ok, "v2eda_node": -9}, {}, {"v2eda_node": "SIGKILL"})
    assert bad == {} and unclean == {"v2eda_node": {"exit_code": -9, "escalated_to": "SIGKILL"}}
    bad, unclean = launch.run_verdict({**ok, "bs_node": 1}, {}, {})
    assert bad == {} and unclean == {"bs_node": {"exit_code": 1, "escalated_to": None}}
    # a node that had died before the stop: the run failed
    assert launch.run_verdict({**ok, "bs_node": 1}, {"bs_node": 1}, {}) == ({"bs_node": 1}, {})
    # the recorder must finish its file: any other exit, or a SIGTERM it obeyed, fails the run
    assert launch.run_verdict({**ok, "recorder_node": -9}, {}, {"recorder_node": "SIGKILL"})[0] == {"recorder_node": -9}
    assert launch.run_verdict(ok, {}, {"recorder_node": "SIGTERM"})[0] == {"recorder_node": 0}
