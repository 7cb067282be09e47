"""Two hosts over DDS: a camera host and a BS host in two network namespaces joined by a veth pair.

As root with ``ip netns``: namespace ``cam`` runs camera_node, namespace ``bs`` runs scene_node,
v2eda_node, bs_node and the recorder (each side its own ``ccisac-launch --nodes``), in this run's
ROS_DOMAIN_ID, discovery range SUBNET plus ROS_STATIC_PEERS (the other side's address), Fast DDS
over UDPv4 only (shared memory would bypass the link: both namespaces share /dev/shm). Mid-flight
the link goes down for LINK_DOWN_S, then up. Asserted from the recording: beams decided before,
the BS keeps deciding through the outage (no VSI arrives: Echo-only / search), and after the link
is back the VSI returns and the scan finds the UAV within the documented bound.

Why scene_node (the synthetic world) runs on the BS host: the BS synthesises its echoes from the
true state of the UAV, i.e. it observes the world directly as a real radar would. On the camera
host, a link-down would also cut the BS off from the world and no slot could run at all; here the
camera host loses the world instead, which from the BS's side is the same as losing its frames.
docs/reliability.md gives the same split on two real machines.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from ccisac_bringup.study import recovery
from ros_harness import wait_for

pytestmark = pytest.mark.reliability

FPS = 10.0
DURATION_S = 16.0
#: Flight time [s] at which the link goes down, and for how long.
LINK_DOWN_AT_S = 5.0
LINK_DOWN_S = 2.5
#: Bound (docs/reliability.md): slots after the link is back before the scan finds the UAV again.
MAX_REACQUIRE_SLOTS = 10
#: The BS keeps deciding during the outage: at least this fraction of its frames get a decision.
MIN_DECIDED_FRACTION = 0.8
#: VSI that may still arrive inside the outage (already on the wire when the link went down) [frames].
MAX_VSI_IN_OUTAGE = 3
#: Transmit SNR [dB] and VSI wait [s] as in test_fault_recovery.py (the faults, not the physics or the
#: load of the machine, decide what is lost).
SNR_DB = 20.0
VSI_WAIT_S = 0.4
LAUNCH = [sys.executable, "-m", "ccisac_bringup.launcher"]


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=20)


@pytest.fixture
def netns_pair():
    """Two namespaces joined by a veth pair; names and addresses are unique per test process."""
    if os.geteuid() != 0:
        pytest.skip("two-host test: needs root (ip netns, veth)")
    if shutil.which("ip") is None:
        pytest.skip("two-host test: the 'ip' command (iproute2) is not installed")
    tag = os.getpid() % 100_000
    cam, bs = f"ccisac_cam_{tag}", f"ccisac_bs_{tag}"
    veth_cam, veth_bs = f"ccv{tag}c", f"ccv{tag}b"
    net = f"10.231.{tag % 250}"
    made = []
    try:
        for ns in (cam, bs):
            r = _ip("netns", "add", ns, check=False)
            if r.returncode != 0:
                pytest.skip(f"two-host test: 'ip netns add' does not work here: {r.stderr.strip()}")
            made.append(ns)
        _ip("link", "add", veth_cam, "netns", cam, "type", "veth", "peer", "name", veth_bs, "netns", bs)
        for ns, dev, addr in ((cam, veth_cam, f"{net}.1"), (bs, veth_bs, f"{net}.2")):
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "route", "add", "224.0.0.0/4", "dev", dev)  # DDS multicast discovery over the veth
        yield {"cam": (cam, veth_cam, f"{net}.1"), "bs": (bs, veth_bs, f"{net}.2")}
    finally:
        for ns in made:  # deleting a namespace deletes its end of the veth pair (and so the pair)
            _ip("netns", "del", ns, check=False)


def _start(ns: str, peer: str, domain_id: int, args: list[str], log) -> subprocess.Popen:
    env = {
        **os.environ,
        "ROS_DOMAIN_ID": str(domain_id),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET",
        "ROS_STATIC_PEERS": peer,
        "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4",
        "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
    }
    return subprocess.Popen(["ip", "netns", "exec", ns, *LAUNCH, *args], env=env, stdout=log,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)


def test_graph_across_two_hosts_survives_a_link_down(netns_pair, domain_id, tmp_path):
    cam_ns, _, cam_ip = netns_pair["cam"]
    bs_ns, bs_dev, bs_ip = netns_pair["bs"]
    cfg = tmp_path / "bs.yaml"  # the flight starts once camera_node (other host) subscribes to the truth too
    cfg.write_text("scene_node:\n  ros__parameters:\n    wait_for_subscribers: 3\n    wait_timeout_s: 60.0\n"
                   f"bs_node:\n  ros__parameters:\n    vsi_wait_s: {VSI_WAIT_S}\n")
    cam_log, bs_log = open(tmp_path / "cam.log", "w"), open(tmp_path / "bs.log", "w")  # noqa: SIM115
    cam = _start(cam_ns, bs_ip, domain_id, ["--nodes", "camera_node", "--duration", str(DURATION_S + 60),
                                            "--seed", "0", "--out", str(tmp_path / "cam")], cam_log)
    bs = _start(bs_ns, cam_ip, domain_id, ["--nodes", "recorder_node,bs_node,v2eda_node,scene_node", "--config",
                                           str(cfg), "--duration", str(DURATION_S), "--fps", str(FPS), "--seed", "0",
                                           "--snr-db", str(SNR_DB),
                                           "--out", str(tmp_path / "bs")], bs_log)
    down_ns = up_ns = None
    try:
        # both sides up; the flight starts once camera_node's truth subscription is matched across the link
        for log in ("bs.log", "cam.log"):  # (a side that fails stops its launcher: the wait ends early)
            assert wait_for(lambda log=log: "graph up" in (tmp_path / log).read_text(), 90.0), (
                (tmp_path / log).read_text()[-3000:])
        scene_log = tmp_path / "bs" / "logs" / "scene_node.log"  # the flight may start late on a loaded machine
        assert wait_for(lambda: scene_log.is_file() and "flight started" in scene_log.read_text(), 90.0), (
            (tmp_path / "bs.log").read_text()[-3000:])
        time.sleep(LINK_DOWN_AT_S)
        down_ns = time.time_ns()
        _ip("-n", bs_ns, "link", "set", bs_dev, "down")
        time.sleep(LINK_DOWN_S)
        _ip("-n", bs_ns, "link", "set", bs_dev, "up")
        up_ns = time.time_ns()
        assert cam.poll() is None, "the camera host stopped: " + (tmp_path / "cam.log").read_text()[-3000:]
        assert bs.wait(timeout=DURATION_S + 120) == 0, (tmp_path / "bs.log").read_text()[-3000:]
    finally:
        for p in (bs, cam):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGINT)
        for p in (bs, cam):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        cam_log.close()
        bs_log.close()

    slots, _ = recovery.read_recording(tmp_path / "bs" / "graph.mcap")
    assert len(slots.frame_stamps_ns), "no flight was recorded: " + (tmp_path / "bs.log").read_text()[-3000:]
    outage = recovery.FaultWindow("link_down", down_ns, up_ns)
    before = recovery.FaultWindow("before", int(slots.frame_stamps_ns[0]), down_ns)
    m = recovery.recovery_metrics(slots, [outage])
    row = m["windows"][0]
    print(m)  # the measured figures (pytest -s)
    pre = recovery.window_recovery(slots, before)
    assert pre["decided"] > 0 and pre["track_continuity"] is not None and pre["track_continuity"] > 0.5, pre
    assert row["frames"] > 0 and row["decided"] >= MIN_DECIDED_FRACTION * row["frames"], row
    vsi = _vsi_stamps(tmp_path / "bs" / "graph.mcap")
    assert sum(down_ns <= s < up_ns for s in vsi) <= MAX_VSI_IN_OUTAGE, "the link was not down"
    assert any(s >= up_ns for s in vsi), "no VSI after the link came back"
    assert row["reacquired"] and row["reacquire_slots"] <= MAX_REACQUIRE_SLOTS, row


def _vsi_stamps(path) -> list[int]:
    from ccisac_msgs_py import convert, topics
    from ccisac_msgs_py.mcap_io import read_messages

    out = []
    for rec in read_messages(path, [topics.VSI.name]):
        v = convert.DECODERS[rec.topic](rec.deserialize())
        if v.valid:
            out.append(v.stamp_ns)
    return out

