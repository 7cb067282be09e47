"""The real graph under injected faults (ccisac-launch --fault): the BS keeps its track or re-acquires it.

One launcher run carries every fault at a separate time (10 fps, seed 0: one flight, the UAV in the
camera's view throughout), then ``ccisac_bringup.study.recovery`` measures the recording. The run is
``--clock lockstep`` (docs/graph.md, "Clocks"): every slot gets its frame's VSI and no camera frame is
dropped whatever the host's load; in wall mode a loaded host delivered VSIs after their slot, and the
respawned bs_node (no history) stayed IDLE for 13 slots, past the bound, in a run beside a CPU hog. While
bs_node is down the clock gives each frame up after the watchdog (10 s of host time), so the kill costs
frames, not re-acquisition. The bounds (docs/reliability.md) are slot counts with a wide margin over the
measured values, so other echo physics do not break them; no wall-clock timing is asserted.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from ccisac_bringup.launcher import fault_flags
from ccisac_bringup.study import recovery

pytestmark = pytest.mark.reliability

LAUNCH = [sys.executable, "-m", "ccisac_bringup.launcher"]
FPS = 10.0
DURATION_S = 30.0
#: Transmit SNR of the run [dB]: well above the echo detection threshold of any link-gain calibration
#: (docs/physics.md), so the faults, not the physics, decide what is lost.
SNR_DB = 20.0
#: Fault schedule [s of flight time, simulated under lockstep]: each fault clears >= 1.5 s before the next
#: one starts; the kill comes last, with 18.5 s of flight left after it.
BLACKOUT = (1.5, 3.0)
ECHO_BURST = (4.5, 5.5)
SNR_LOW = (7.0, 8.0)
OCCLUSION = (9.5, 10.5)
KILL_AT_S = 11.5
#: SNR of the step [dB below SNR_DB]: far below any detection threshold.
SNR_DROP_DB = 100.0
#: Bounds (docs/reliability.md, "Bounds"): slots after the fault clears before the scan finds the
#: UAV again. Measured 0-1 for every fault; the bound leaves a margin for dropped camera frames.
MAX_REACQUIRE_SLOTS = 10
#: The track must hold through an echo-loss burst: vision keeps predicting (MMFE with VSI).
MIN_CONTINUITY_ECHO_BURST = 0.8


@pytest.fixture(scope="module")
def faulted_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("faults")
    out = tmp / "run"
    base, low = SNR_DB, SNR_DB - SNR_DROP_DB
    faults = [
        f"camera-blackout={BLACKOUT[0]}:{BLACKOUT[1]}",
        f"echo-loss-burst={ECHO_BURST[0]}:{ECHO_BURST[1]}",
        f"snr-step={SNR_LOW[0]}:{low}", f"snr-step={SNR_LOW[1]}:{base}",
        f"occlusion={OCCLUSION[0]}:{OCCLUSION[1]}",
        f"kill=bs_node@{KILL_AT_S}",
    ]
    args = [*LAUNCH, "--clock", "lockstep", "--duration", str(DURATION_S), "--fps", str(FPS), "--seed", "0",
            "--snr-db", str(SNR_DB), "--respawn", "--out", str(out)]
    for f in faults:
        args += ["--fault", f]
    r = subprocess.run(args, capture_output=True, text=True, timeout=600)  # ~100 s beside a CPU hog
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    slots, windows = recovery.read_recording(out / "graph.mcap")
    metrics = recovery.recovery_metrics(slots, windows)
    print(json.dumps(metrics["by_kind"], indent=1))  # the measured figures (pytest -s)
    return out, metrics


def test_every_fault_is_recorded_in_the_mcap(faulted_run):
    out, m = faulted_run
    kinds = set(m["by_kind"])
    assert {"camera_blackout", "echo_loss_burst", "snr_step", "occlusion", "kill.bs_node"} <= kinds, kinds
    summary = json.loads((out / "summary.json").read_text())
    assert summary["respawns"] == {"bs_node": 1}
    assert [k["node"] for k in summary["faults"]["kills"]] == ["bs_node"]
    assert summary["faults"]["kills"][0]["respawn_s"] is not None


@pytest.mark.parametrize("kind", ["camera_blackout", "echo_loss_burst", "snr_step", "occlusion", "kill.bs_node"])
def test_the_bs_reacquires_within_the_bound_after_each_fault(faulted_run, kind):
    _, m = faulted_run
    agg = m["by_kind"][kind]
    assert agg["reacquired"] == agg["windows"], (kind, agg)
    assert agg["reacquire_slots"]["max"] <= MAX_REACQUIRE_SLOTS, (kind, agg)


def test_faults_really_hurt_and_the_track_holds_where_it_should(faulted_run):
    _, m = faulted_run
    rows = {r["kind"]: r for r in m["windows"]}
    # the SNR step leaves nothing to detect: no slot inside it is in TRACK for long
    assert rows["snr_step"]["track_continuity"] is not None and rows["snr_step"]["track_continuity"] < 0.5
    # an echo-loss burst loses the ESI, not the beam: MMFE keeps tracking from the VSI
    assert rows["echo_loss_burst"]["track_continuity"] >= MIN_CONTINUITY_ECHO_BURST
    # the killed bs_node decided nothing until its respawn was up, then started from IDLE (history lost)
    assert rows["kill.bs_node"]["first_slot_after_s"] is not None and rows["kill.bs_node"]["first_slot_after_s"] > 0


def test_fault_flags_are_validated_with_the_flag_named(tmp_path):
    with pytest.raises(ValueError, match="--fault camera-blackout=4:2"):
        fault_flags.parse_faults(["camera-blackout=4:2"])
    with pytest.raises(ValueError, match="overlap"):
        fault_flags.parse_faults(["echo-loss-burst=1:3", "echo-loss-burst=2:4"])
    with pytest.raises(ValueError, match="cannot be killed"):
        fault_flags.parse_faults(["kill=recorder_node@3"])
    params, kills = fault_flags.parse_faults(["camera-blackout=2:4", "camera-blackout=6:7", "snr-step=4:-60",
                                         "detector-miss=0.3", "camera-blackout-every=5:1", "kill=bs_node@5"])
    assert params["camera_node"] == {"fault.camera_blackout": "2:4,6:7", "fault.detector_miss_rate": 0.3,
                                     "fault.camera_blackout_period_s": 5.0, "fault.camera_blackout_duration_s": 1.0}
    assert params["bs_node"] == {"fault.snr_steps": "4:-60"} and kills == [fault_flags.KillFault("bs_node", 5.0)]
    r = subprocess.run([*LAUNCH, "--fault", "kill=bs_node@2", "--out", str(tmp_path)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "needs --respawn" in r.stderr


def test_ccisac_eval_adds_the_recovery_section(faulted_run, tmp_path):
    out, _ = faulted_run
    r = subprocess.run([sys.executable, "-m", "ccisac_bringup.study.recording", str(out / "graph.mcap"), "--out",
                        str(tmp_path), "--levels", "4"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert set(metrics["recovery"]["by_kind"]) >= {"camera_blackout", "snr_step", "kill.bs_node"}
    report = (tmp_path / "report.md").read_text()
    assert "## Recovery after injected faults" in report and "| kill.bs_node |" in report
