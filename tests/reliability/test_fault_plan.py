"""The fault plans without rclpy: ``faults.FaultPlan``, bs_node's per-slot faults (``ccisac_bs.bs_faults``)
and the camera's (``ccisac_camera.frame_pipeline``), on fake clocks and fake renderers. Deterministic."""

from __future__ import annotations

from collections import Counter, defaultdict

import numpy as np
import pytest

from ccisac_msgs_py import faults
from ccisac_msgs_py.timing import FakeClock
from ccisac_msgs_py.types import Crop, Detection, UAVTruth

pytestmark = pytest.mark.reliability

T0_NS = 10**18  # frame 0 of the flight


def at(t_s: float) -> int:
    """The stamp [ns] of flight time ``t_s``."""
    return T0_NS + int(round(t_s * 1e9))


# --- FaultPlan ----------------------------------------------------------------------------------------

def test_an_empty_plan_is_off_and_records_nothing():
    plan, counters = faults.FaultPlan(), {}
    assert not plan.on and plan.flight_time_s(at(0), counters) == 0.0 and counters == {}
    assert plan.flight_time_s(at(2.5), counters) == 2.5  # frame 0 = the first stamp asked


def test_the_plan_records_its_configuration_once_frame_0_is_known():
    plan = faults.FaultPlan()
    plan.add_windows(faults.ECHO_LOSS_BURST, "p", "1:2,4:5")
    plan.add_steps(faults.SNR_STEP, "q", "3:-150", base=-2.0)
    plan.add_value("fault.clock_jitter_s", 0.0)  # zero: not recorded
    plan.add_value("fault.detector_miss_rate", 0.3)
    counters = defaultdict(int)
    plan.flight_time_s(at(7), counters)
    assert counters[faults.T0_KEY] == at(7)
    assert counters["fault.echo_loss_burst.1.start_s"] == 4.0 and counters["fault.snr_step.0.value"] == -150.0
    assert counters["fault.snr_step.base"] == -2.0 and counters["fault.detector_miss_rate"] == 0.3
    assert "fault.clock_jitter_s" not in counters
    counters[faults.T0_KEY] = 0  # written once: a later frame does not write it again
    plan.flight_time_s(at(8), counters)
    assert counters[faults.T0_KEY] == 0
    rec = faults.faults_from_diagnostics({k: str(v) for k, v in plan.config.items()}, horizon_s=10.0)
    assert rec.windows == {"echo_loss_burst": ((1.0, 2.0), (4.0, 5.0)), "snr_step": ((3.0, 10.0),)}


def test_windows_periodic_windows_and_steps_over_flight_time():
    plan = faults.FaultPlan(T0_NS)
    plan.add_windows("w", "p", "2:4")
    plan.add_periodic("w", 5.0, 1.0, "period", "duration")
    plan.add_steps("s", "q", "4:-60,6:0", base=-1.0)
    t = [plan.flight_time_s(at(x)) for x in (1.0, 2.0, 3.9, 4.0, 5.5, 6.0, 10.2, 11.0)]
    assert [plan.active("w", x) for x in t] == [False, True, True, False, True, False, True, False]
    assert [plan.value("s", x) for x in t] == [-1.0, -1.0, -1.0, -60.0, -60.0, 0.0, 0.0, 0.0]
    assert not plan.active("unknown", 3.0)


def test_bad_plans_name_the_parameter():
    plan = faults.FaultPlan()
    with pytest.raises(ValueError, match="parameter 'x'"):
        plan.add_windows("w", "parameter 'x'", "4:2")
    with pytest.raises(ValueError, match="parameter 'd'.*0 < duration < p = 5 s, got 5"):
        plan.add_periodic("w", 5.0, 5.0, "p", "parameter 'd'")
    with pytest.raises(ValueError, match="parameter 's'"):
        plan.add_steps("s", "parameter 's'", "1:500", 0.0, -200.0, 100.0)
    plan.add_periodic("w", 0.0, 0.0, "p", "d")  # period 0: off, no record
    assert not plan.on


# --- bs_node's faults ---------------------------------------------------------------------------------

BS_OFF = {"fault.t0_ns": 0, "fault.echo_loss_bursts": "", "fault.snr_steps": "", "fault.clock_jitter_s": 0.0}


@pytest.fixture(scope="module")
def physics():
    from ccisac_bs.physics_config import load_physics_config

    return load_physics_config()


def bs_faults(physics, **params):
    from ccisac_bs.bs_faults import BsFaults
    from ccisac_bs.radar import EchoSimulator

    return BsFaults({**BS_OFF, **params}, physics, EchoSimulator(physics))


def test_bs_faults_off_draw_nothing_and_record_nothing(physics):
    f, rng, counters = bs_faults(physics), np.random.default_rng(1), Counter()
    state = np.random.default_rng(1).random()
    burst, sim, jitter = f.slot_state(at(0), rng, counters)
    assert (burst, jitter) == (False, 0.0) and sim is f.sims[f.base_snr_db] and counters == Counter()
    assert rng.random() == state  # the echo generator did not move: seeded runs without faults unchanged


def test_bs_faults_schedule_and_records(physics):
    f = bs_faults(physics, **{"fault.echo_loss_bursts": "1:2", "fault.snr_steps": "3:-150,4:-100",
                              "fault.t0_ns": T0_NS})
    rng, counters = np.random.default_rng(0), Counter()
    states = [f.slot_state(at(t), rng, counters) for t in (0.5, 1.5, 3.5, 4.5, 5.0)]
    assert [s[0] for s in states] == [False, True, False, False, False]
    assert [s[1].cfg.echo.snr_db for s in states] == [f.base_snr_db, f.base_snr_db, -150.0, -100.0, -100.0]
    assert states[0][1] is states[1][1] and states[3][1] is states[4][1] and len(f.sims) == 3  # one per SNR
    assert counters["fault.snr_step_slots"] == 3 and counters["fault.snr_db_now"] == -100.0
    assert counters[faults.T0_KEY] == T0_NS and counters["fault.echo_loss_burst.0.end_s"] == 2.0


def test_bs_clock_jitter_is_one_normal_draw_per_slot_from_the_echo_generator(physics):
    f, rng, counters = bs_faults(physics, **{"fault.clock_jitter_s": 0.002}), np.random.default_rng(7), Counter()
    ref = np.random.default_rng(7)
    jitters = [f.slot_state(at(k / 30), rng, counters)[2] for k in range(3)]
    assert jitters == [float(ref.normal(0.0, 0.002)) for _ in range(3)]
    assert counters["fault.clock_jitter_s"] == 0.002


@pytest.mark.parametrize(("params", "match"), [({"fault.echo_loss_bursts": "1:3,2:4"}, "fault.echo_loss_bursts"),
                                               ({"fault.snr_steps": "5:500"}, "fault.snr_steps")])
def test_bs_faults_reject_bad_parameters_by_name(physics, params, match):
    with pytest.raises(ValueError, match=match):
        bs_faults(physics, **params)


# --- the camera's faults ------------------------------------------------------------------------------

CAM_OFF = {"fault.t0_ns": 0, "fault.camera_blackout": "", "fault.occlusion": "", "fault.camera_blackout_period_s": 0.0,
           "fault.camera_blackout_duration_s": 0.0, "fault.detector_miss_rate": 0.0, "seed": 3}


def camera_faults(**params):
    from ccisac_camera.frame_pipeline import CameraFaults

    return CameraFaults({**CAM_OFF, **params})


def test_camera_blackout_windows_and_periodic_blackout():
    f = camera_faults(**{"fault.camera_blackout": "2:4", "fault.camera_blackout_period_s": 5.0,
                         "fault.camera_blackout_duration_s": 1.0})
    assert [f.blackout(t) for t in (1.0, 3.0, 4.5, 5.2, 6.1, 10.0)] == [False, True, False, True, False, True]
    assert f.plan.config["fault.camera_blackout_periodic.period_s"] == 5.0


def test_camera_periodic_blackout_needs_a_duration_below_its_period():
    with pytest.raises(ValueError, match="fault.camera_blackout_duration_s"):
        camera_faults(**{"fault.camera_blackout_period_s": 5.0})


def test_detector_misses_draw_from_their_own_seeded_stream_only_when_on():
    off = camera_faults()
    assert not any(off.miss() for _ in range(50))
    a, b = camera_faults(**{"fault.detector_miss_rate": 0.5}), camera_faults(**{"fault.detector_miss_rate": 0.5})
    draws = [a.miss() for _ in range(200)]
    assert draws == [b.miss() for _ in range(200)] and 60 < sum(draws) < 140


class FakeDiag:
    def __init__(self):
        self.counters = defaultdict(int)
        self.latencies = defaultdict(list)

    def count(self, name, n=1):
        self.counters[name] += n

    def latency(self, stage, seconds):
        self.latencies[stage].append(seconds)


class FakeDetector:
    """Detects a 'UAV' in every frame and records what it was shown."""

    def __init__(self):
        self.counts, self.resets, self.seen = {"full": 0}, 0, []

    def reset(self):
        self.resets += 1

    def detect(self, rgb, stamp_ns):
        self.seen.append(rgb.copy())
        self.counts["full"] += 1
        return Detection(stamp_ns, True, 0.5, 0.5, 0.1, 0.2, 0.9), Crop(stamp_ns, np.zeros((64, 64, 3), np.uint8))


class FakeRenderer:
    def render(self, truth):
        rgb = np.full((100, 200, 3), 120, np.uint8)
        rgb[40:60, 90:110] = 10  # the "UAV"
        return rgb


def uav(stamp_ns: int, flight_id: int = 0) -> UAVTruth:
    return UAVTruth(stamp_ns, (50.0, -60.0, 40.0), (0.0, 0.0, 0.0), in_view=True, box_xywh=(0.5, 0.5, 0.1, 0.2),
                    visible_fraction=1.0, flight_id=flight_id)


def pipeline(max_age_s=0.0, clock=None, **params):
    from ccisac_camera.frame_pipeline import FramePipeline

    diag, det = FakeDiag(), FakeDetector()
    warns = []
    p = FramePipeline(FakeRenderer(), det, camera_faults(**{"fault.t0_ns": T0_NS, **params}), max_age_s,
                      clock or FakeClock(T0_NS), diag, lambda key, text: warns.append(key))
    return p, diag, det, warns


def test_a_frame_older_than_max_frame_age_s_is_dropped():
    clock = FakeClock(at(1.0))
    p, diag, det, _ = pipeline(max_age_s=0.5, clock=clock)
    assert p.process(uav(at(0.4))) is None and diag.counters["dropped_frames"] == 1 and det.seen == []
    assert p.process(uav(at(0.5))) is not None  # exactly max_frame_age_s old: kept


def test_a_blacked_out_frame_is_the_explicit_no_detection_without_a_render():
    p, diag, det, _ = pipeline(**{"fault.camera_blackout": "1:2"})
    out = p.process(uav(at(1.5)))
    assert out.detection == Detection.none(at(1.5)) and out.crop is None and out.rgb is None and det.seen == []
    assert diag.counters["fault.camera_blackout_frames"] == 1 and diag.counters[faults.T0_KEY] == T0_NS
    assert p.process(uav(at(2.5))).detection.detected


def test_an_occluded_frame_reaches_the_detector_with_the_uav_painted_over():
    p, diag, det, _ = pipeline(**{"fault.occlusion": "0:1"})
    p.process(uav(at(0.5)))
    p.process(uav(at(1.5)))
    assert np.all(det.seen[0] == 120) and det.seen[1].min() == 10  # painted over, then not
    assert diag.counters["fault.occluded_frames"] == 1 and diag.counters["detections"] == 2


def test_a_missed_detection_and_a_failed_detector_give_no_detection_counted():
    p, diag, det, warns = pipeline(**{"fault.detector_miss_rate": 1.0})
    out = p.process(uav(at(0.1)))
    assert not out.detection.detected and out.crop is None and out.rgb is not None
    assert diag.counters["fault.detector_misses"] == 1 and diag.counters["detections"] == 0
    p, diag, det, warns = pipeline()
    det.detect = lambda rgb, stamp: (_ for _ in ()).throw(RuntimeError("bug"))
    out = p.process(uav(at(0.1)))
    assert not out.detection.detected and diag.counters["detect_errors"] == 1 and warns == ["detect"]


def test_the_detector_is_reset_at_each_new_flight():
    p, _, det, _ = pipeline()
    for stamp, flight in ((at(0.0), 0), (at(0.1), 0), (at(0.2), 1)):
        p.process(uav(stamp, flight))
    assert det.resets == 2  # the first frame (flight 0 after none) and flight 1


def test_occlude_paints_the_box_with_the_sky_around_it():
    from ccisac_camera.frame_pipeline import occlude

    rgb = FakeRenderer().render(None)
    occlude(rgb, (0.5, 0.5, 0.1, 0.2))
    assert np.all(rgb == 120)
    edge = np.full((50, 50, 3), 200, np.uint8)
    occlude(edge, (0.0, 0.0, 0.2, 0.2))  # clipped by the image corner, not an error
    assert edge.dtype == np.uint8


# --- the camera's truth pairing -----------------------------------------------------------------------

def test_truth_halves_pair_by_stamp_and_a_half_that_will_never_pair_is_dropped():
    from ccisac_camera.frame_pipeline import CAM, ODOM, UNPAIRED_HORIZON_S, TruthPairing

    unpaired = []
    pairs = TruthPairing(FakeClock(), unpaired.append)
    assert pairs.add(ODOM, 100, "o100") is None
    assert pairs.add(CAM, 100, "c100") == ("o100", "c100")
    assert pairs.add(ODOM, 200, "o200") is None  # its camera half never comes
    assert pairs.add(ODOM, 200 + int(UNPAIRED_HORIZON_S * 1e9), "o-later") is None
    assert unpaired == [] and pairs.join.has(ODOM, 200)  # exactly the horizon: kept
    pairs.add(ODOM, 201 + int(UNPAIRED_HORIZON_S * 1e9), "o-later2")
    assert unpaired == [1] and not pairs.join.has(ODOM, 200)
