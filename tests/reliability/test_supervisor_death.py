"""Nodes stop with their supervisor: SIGKILL of ccisac-launch leaves no node running and a complete MCAP.

Mechanism (``node_runtime.watch_supervisor``): each node inherits the read end of a pipe whose only write end
is the launcher's; the launcher's exit closes it, the node reads end-of-file and stops as on SIGTERM (final
diagnostics, ``close()``: the recorder writes its index, then teardown bounded by ``TEARDOWN_TIMEOUT_S``).
On Linux ``PR_SET_PDEATHSIG`` sends SIGTERM as well. A node that dies while the graph starts has the tail of
its log on the launcher's stderr.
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
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader

from ccisac_bringup.launcher import graph, supervisor
from ccisac_msgs_py import mcap_recover, node_runtime
from ros_harness import wait_for

pytestmark = pytest.mark.reliability

LAUNCH = [sys.executable, "-m", "ccisac_bringup.launcher"]
LIB = Path(sys.prefix) / "lib"
#: The issue's bound [s] on how long a node may outlive its launcher; what the mechanism spends inside it:
#: the callback running when the pipe closes, the node's close(), teardown <= TEARDOWN_TIMEOUT_S.
OUTLIVE_BOUND_S = 5.0


def test_the_watcher_reports_the_supervisors_end_of_file():
    r, w = os.pipe()
    gone = threading.Event()
    reasons: list[str] = []
    env = {node_runtime.SUPERVISOR_FD_ENV: str(r)}
    thread = node_runtime.watch_supervisor(lambda why: (reasons.append(why), gone.set()), environ=env)
    assert thread is not None and env == {}  # the variables are not passed on
    assert not gone.is_set()  # the supervisor lives: nothing reported
    os.close(w)  # what the kernel does when the supervisor exits, however it dies
    assert gone.wait(10.0)
    thread.join(10.0)
    os.close(r)
    assert reasons == ["supervisor gone (its pipe closed)"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_supervisor_that_died_before_the_watch_is_caught_by_its_pid():
    reasons: list[str] = []
    not_my_parent = os.getppid() + 1_000_000  # no pid this large is our parent
    env = {node_runtime.SUPERVISOR_PID_ENV: str(not_my_parent)}
    assert node_runtime.watch_supervisor(reasons.append, environ=env) is None  # no pipe given: no thread
    assert reasons == [f"supervisor (pid {not_my_parent}) exited before this node was up"]
    node_runtime._set_parent_death_signal(0)  # this pytest process: no signal on its parent's death


def test_a_bad_descriptor_is_named_and_not_watched(capsys):
    r, w = os.pipe()
    os.close(r)
    os.close(w)
    assert node_runtime.watch_supervisor(lambda _why: None, environ={node_runtime.SUPERVISOR_FD_ENV: str(r)}) is None
    assert node_runtime.SUPERVISOR_FD_ENV in capsys.readouterr().err


def test_a_node_stops_cleanly_when_its_supervisors_pipe_closes(tmp_path):
    r, w = os.pipe()
    log = tmp_path / "echo.log"
    env = {**os.environ, node_runtime.SUPERVISOR_FD_ENV: str(r)}
    with open(log, "wb") as fh:
        proc = subprocess.Popen([str(LIB / "ccisac_msgs_py" / "topic_echo_node")], stdout=fh, stderr=subprocess.STDOUT,
                                env=env, pass_fds=(r,), start_new_session=True)
    os.close(r)
    try:
        assert wait_for(lambda: "no messages yet" in log.read_text() or proc.poll() is not None, 60.0), log.read_text()
        assert proc.poll() is None, log.read_text()
        os.close(w)
        assert proc.wait(timeout=60) == 0, log.read_text()  # a clean stop, as on SIGTERM
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "supervisor gone (its pipe closed); stopping as on SIGTERM" in log.read_text()


def _alive(pid: int) -> bool:
    """Whether ``pid`` still runs (a zombie no one reaps yet has exited: not alive)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _started_pids(out: str) -> dict[str, int]:
    pids = {}
    for line in out.splitlines():
        if "started " in line and "(pid " in line:
            name = line.split("started ", 1)[1].split(" ", 1)[0].split("/")[-1]
            pids[name] = int(line.split("(pid ")[1].rstrip(")"))
    return pids


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
def test_sigkill_of_the_launcher_stops_every_node_and_the_mcap_is_complete(tmp_path):
    out = tmp_path / "run"
    log = tmp_path / "launch.out"
    # lockstep: the graph runs the same whatever the load; the kill comes once frames are being recorded
    with open(log, "wb") as fh:
        launcher = subprocess.Popen([*LAUNCH, "--clock", "lockstep", "--fps", "10", "--duration", "60", "--out",
                                     str(out)], stdout=fh, stderr=subprocess.STDOUT, start_new_session=True)
    pids: dict[str, int] = {}
    try:
        assert wait_for(lambda: "graph up" in log.read_text() or launcher.poll() is not None, 120.0), log.read_text()
        pids = _started_pids(log.read_text())
        assert set(pids) == {"recorder_node", "bs_node", "v2eda_node", "camera_node", "scene_node"}, pids
        beams = out / "logs" / "scene_node.log"
        assert wait_for(lambda: "flight started" in beams.read_text(), 120.0), beams.read_text()
        launcher.send_signal(signal.SIGKILL)
        launcher.wait()
        t_kill = time.monotonic()
        # poll the process table: each node's last moment, bounded by the mechanism (no fixed sleep)
        last_seen = {}
        deadline = t_kill + 60.0  # a hang fails below with the stacks, it does not stall the suite
        while time.monotonic() < deadline and any(_alive(p) for p in pids.values()):
            now = time.monotonic()
            for name, pid in pids.items():
                if _alive(pid):
                    last_seen[name] = now - t_kill
            time.sleep(0.02)
        late = {n: round(t, 2) for n, t in last_seen.items() if t > OUTLIVE_BOUND_S}
        for pid in pids.values():
            if _alive(pid):
                os.kill(pid, node_runtime.STACK_DUMP_SIGNAL)
        time.sleep(0.5)
        logs = {n: (out / "logs" / f"{n}.log").read_text(errors="replace") for n in pids}
        assert not late, {n: logs[n][-3000:] for n in late}
    finally:
        for pid in pids.values():
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        if launcher.poll() is None:
            launcher.kill()
    for name in pids:  # the pipe's end-of-file or PR_SET_PDEATHSIG's SIGTERM, whichever came first, stopped it
        assert "stopping as on SIGTERM" in logs[name] or "SIGTERM received; stopping" in logs[name], (
            name, logs[name][-2000:])
    mcap = out / "graph.mcap"
    assert mcap_recover.is_complete(mcap)  # footer, summary: the recorder finished its file
    with open(mcap, "rb") as fh:
        summary = make_reader(fh).get_summary()
        assert summary is not None and summary.statistics.message_count > 0 and summary.chunk_indexes
        indexed = sum(1 for _ in make_reader(fh).iter_messages())
    with AnyReader([mcap]) as reader:  # rosbags opens it: it needs the index
        assert sum(1 for _ in reader.messages()) == indexed == summary.statistics.message_count
    assert "wrote" in logs["recorder_node"]


def test_a_node_that_dies_at_start_up_is_named_with_the_tail_of_its_log(tmp_path):
    out = tmp_path / "run"
    (out / "graph.mcap").mkdir(parents=True)  # valid parameters, but the recorder cannot open its file
    r = subprocess.run([*LAUNCH, "--nodes", "recorder_node,topic_echo_node", "--duration", "20", "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, r.stdout + r.stderr
    # "while the graph started" if discovery had not finished, else "during the run": the node may be seen either way
    head = next(ln for ln in r.stderr.splitlines() if ln.startswith("ccisac-launch: recorder_node died"))
    assert "exit code 1" in head and "the last" in head, r.stderr
    tail = [ln[4:] for ln in r.stderr.splitlines() if ln.startswith("  | ")]
    node_log = (out / "logs" / "recorder_node.log").read_text().splitlines()
    assert 1 <= len(tail) <= supervisor.LOG_TAIL_LINES and tail == node_log[-len(tail):]
    assert "IsADirectoryError" in tail[-1], r.stderr
    assert "topic_echo_node" not in "".join(tail)  # only the failed node's log


def test_the_launcher_recovers_the_recording_of_a_killed_recorder(tmp_path):
    out = tmp_path / "run"
    log = tmp_path / "launch.out"
    with open(log, "wb") as fh:
        launcher = subprocess.Popen([*LAUNCH, "--nodes", "recorder_node,topic_echo_node", "--duration", "60",
                                     "--out", str(out)], stdout=fh, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        assert wait_for(lambda: "graph up" in log.read_text() or launcher.poll() is not None, 120.0), log.read_text()
        mcap = out / "graph.mcap"
        # the recorder flushes its chunk every flush_period_s: wait for recorded diagnostics in the file
        assert wait_for(lambda: mcap.is_file() and mcap.stat().st_size > 2000, 60.0)
        rec = _started_pids(log.read_text())["recorder_node"]
        os.kill(rec, signal.SIGKILL)
        assert launcher.wait(timeout=120) == 1  # the recorder's death fails the run
    finally:
        if launcher.poll() is None:
            launcher.kill()
    text = (out / "launch.log").read_text()
    assert "was not finished by the recorder: recovered into" in text, text
    summary = json.loads((out / "summary.json").read_text())
    rec_out = Path(summary["recovery"]["output"])
    assert rec_out == out / "graph.recovered.mcap" and mcap_recover.is_complete(rec_out)
    assert not mcap_recover.is_complete(out / "graph.mcap")  # the input is left as it was
    with AnyReader([rec_out]) as reader:
        n = sum(1 for _ in reader.messages())
    assert n == summary["recovery"]["total_messages"] >= 1


def test_a_dead_recorder_is_never_respawned(tmp_path):
    """A respawned recorder would open graph.mcap anew and lose the run's recording: its death fails the run."""
    said: list[str] = []
    lau = supervisor.Launcher(tmp_path, tmp_path / "p.yaml", graph=(), respawn=True, log=said.append)
    dead = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
    dead.wait()
    lau.running["recorder_node"] = supervisor.Running(graph.NODES["recorder_node"], dead, tmp_path / "r.log")
    assert lau.poll() == "failed"
    assert lau.failure == ("recorder_node", 3) and lau.running["recorder_node"].respawns == 0
    assert any("not respawned (a new one would overwrite the recording)" in s for s in said), said
    lau.stop()
