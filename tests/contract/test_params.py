"""Run-time parameters without DDS (``ccisac_msgs_py.params`` and the cores' retune methods): what is
accepted, what is refused and why, and that an accepted change reaches the core at its next slot/frame."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from ccisac_msgs_py import frames
from ccisac_msgs_py.node_runtime import node_defaults
from ccisac_msgs_py.params import Param, ParameterChanges, ParameterError
from ccisac_msgs_py.timing import FakeClock, StampJoin, seconds_to_ns
from ccisac_msgs_py.types import Phase, UAVTruth

SPECS = (
    Param("method", "predictor", choices=("mmfe", "kf"), dynamic=True),
    Param("rate", "a probability", lo=0.0, hi=1.0, dynamic=True),
    Param("level", "read-only", lo=2, hi=6),
    Param("label", "free text", dynamic=True),
)
START = {"method": "mmfe", "rate": 0.0, "level": 4, "label": ""}


# --- the validation core --------------------------------------------------------------------------
def test_a_valid_change_of_a_dynamic_parameter_waits_for_the_next_slot_once():
    ch = ParameterChanges(SPECS, START)
    assert ch.propose({"method": "kf", "rate": 0.5}) is None
    assert ch.values["method"] == "kf" and ch.pending
    assert ch.take() == {"method": "kf", "rate": 0.5}
    assert ch.take() == {} and not ch.pending


@pytest.mark.parametrize("changes, words", [
    ({"method": "bogus"}, ["'method'", "one of", "'mmfe'", "'kf'", "'bogus'"]),
    ({"rate": 1.5}, ["'rate'", "[0.0, 1.0]", "1.5"]),
    ({"rate": math.nan}, ["'rate'", "nan"]),
    ({"level": 5}, ["'level'", "read-only"]),
    ({"rate": 0.5, "method": "bogus"}, ["'method'"]),  # one bad value refuses the whole request
])
def test_a_bad_change_is_refused_whole_with_a_reason_naming_it(changes, words):
    ch = ParameterChanges(SPECS, START)
    reason = ch.propose(changes)
    assert reason is not None and all(w in reason for w in words), reason
    assert ch.values == START and ch.take() == {}


def test_the_node_check_of_the_whole_set_can_refuse_it():
    seen = []

    def validate(values, changed):
        seen.append((dict(values), changed))
        if values["rate"] > 0 and values["method"] == "kf":
            raise ValueError("parameter 'rate': kf takes no rate")

    ch = ParameterChanges(SPECS, START, validate)
    assert ch.propose({"method": "kf"}) is None
    assert ch.propose({"rate": 0.3}) == "parameter 'rate': kf takes no rate"
    assert seen[-1] == ({**START, "method": "kf", "rate": 0.3}, frozenset({"rate"}))
    assert ch.values["rate"] == 0.0 and ch.take() == {"method": "kf"}


def test_names_that_are_not_the_nodes_are_left_to_rclpy():
    ch = ParameterChanges(SPECS, START, validate=lambda *_: pytest.fail("nothing of ours changed"))
    assert ch.propose({"use_sim_time": True}) is None and ch.take() == {}


def test_param_check_and_constraints_text():
    assert SPECS[0].check("kf") == "kf"
    with pytest.raises(ParameterError, match="expected one of"):
        SPECS[0].check("x")
    with pytest.raises(ParameterError, match=r"expected a number in \[0.0, 1.0\]"):
        SPECS[1].check("0.5")
    assert SPECS[0].constraints() == "one of ['mmfe', 'kf']; dynamic: takes effect at the next slot/frame"
    assert SPECS[2].constraints() == "[2, 6]; read-only: set at start-up"
    assert SPECS[3].constraints() == "dynamic: takes effect at the next slot/frame"


# --- every node's table ---------------------------------------------------------------------------
def test_the_dynamic_parameters_of_every_node_have_yaml_defaults_and_a_core_that_applies_them():
    from ccisac_bs import bs_node, bs_params, v2eda_node
    from ccisac_camera import camera_node, scene_node
    from ccisac_camera import frame_pipeline as fp

    bs_dyn = {p.name for p in (*bs_node.NODE_PARAMS, *bs_node.DYNAMIC_PHYSICS.values()) if p.dynamic}
    assert bs_dyn == bs_params.DYNAMIC_KEYS
    assert set(bs_node.DYNAMIC_PHYSICS) <= set(node_defaults("ccisac_bs", "bs_node"))
    cam_dyn = {p.name for p in camera_node.NODE_PARAMS if p.dynamic}
    assert cam_dyn == fp.DYNAMIC_KEYS | {"image_every_n", "jpeg_quality"}
    assert {p.name for p in v2eda_node.PARAMS if p.dynamic} == {"crop_wait_s"}
    assert not any(p.dynamic for p in scene_node.NODE_PARAMS)
    for table, node in ((bs_node.NODE_PARAMS, "bs_node"), (camera_node.NODE_PARAMS, "camera_node"),
                        (v2eda_node.PARAMS, "v2eda_node")):
        pkg = "ccisac_camera" if node == "camera_node" else "ccisac_bs"
        defaults = node_defaults(pkg, node)
        for p in table:  # every start-up value passes its own check (choices included)
            assert p.check(defaults[p.name]) == defaults[p.name], p.name


# --- the timing cores -----------------------------------------------------------------------------
def test_stamp_join_set_wait_s_moves_the_deadlines_of_waiting_entries():
    clock = FakeClock(1_000)
    join = StampJoin(("a", "b"), 8, clock, wait_s=0.1, deadline_parts=("a",))
    join.add("a", 5, "x")
    assert join.deadline(5) == 1_000 + seconds_to_ns(0.1)
    join.set_wait_s(0.5)
    assert join.next_deadline() == 1_000 + seconds_to_ns(0.5)
    join.set_wait_s(None)
    assert join.next_deadline() is None
    with pytest.raises(ValueError, match="wait_s >= 0"):
        join.set_wait_s(-1.0)


def _truth(k: int) -> UAVTruth:
    pos = frames.bs_polar_to_enu(math.radians(128.0), math.radians(42.0), 100.0)
    return UAVTruth(1_000_000_000 + k * 33_333_333, tuple(pos), (0.0, 0.0, 0.0))


def test_slot_scheduler_retune_holds_for_the_slots_waiting_and_after():
    from ccisac_bs.slots import SlotConfig, SlotScheduler

    clock, ran = FakeClock(5_000_000_000), []
    s = SlotScheduler(SlotConfig(0.1, 0.2, 64), clock, ran.append, lambda: Phase.IDLE)
    s.add_truth(_truth(0))
    s.retune(vsi_wait_s=0.5)
    clock.advance(0.2)
    s.poll()
    assert ran == []  # the old wait (0.1 s) has passed, the new one has not
    clock.advance(0.3)
    s.poll()
    assert [x.stamp_ns for x in ran] == [_truth(0).stamp_ns]
    assert s.config.vsi_wait_s == 0.5 and s.config.late_vsi_max_age_s == 0.2
    with pytest.raises(ValueError):
        s.retune(late_vsi_max_age_s=-1.0)
    assert s.config.late_vsi_max_age_s == 0.2


# --- the BS ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bs_values():
    return node_defaults("ccisac_bs", "bs_node")


def test_bs_faults_retune_keeps_frame_0_and_switches_the_echo_simulator(bs_values):
    from ccisac_bs.bs_faults import BsFaults
    from ccisac_bs.physics_config import physics_config_from_parameters
    from ccisac_bs.radar import EchoSimulator

    physics = physics_config_from_parameters(
        {k: v for k, v in bs_values.items() if k.split(".")[0] in ("echo", "radar", "music", "codebook", "scan")})
    f = BsFaults(bs_values, physics, EchoSimulator(physics))
    counters, rng = Counter(), np.random.default_rng(0)
    t0 = 7_000_000_000
    assert f.slot_state(t0, rng, counters)[0] is False  # frame 0 known from here on
    f.retune({**bs_values, "echo.snr_db": -3.0, "fault.echo_loss_bursts": "1:2"}, counters)
    burst, sim, _ = f.slot_state(t0 + 1_500_000_000, rng, counters)
    assert burst and sim.cfg.echo.snr_db == -3.0 and f.base_snr_db == -3.0
    assert counters["fault.t0_ns"] == t0 and counters["fault.echo_loss_burst.0.start_s"] == 1.0
    assert f.slot_state(t0 + 2_500_000_000, rng, counters)[0] is False
    f.retune({**bs_values, "echo.snr_db": -3.0}, counters)  # bursts off again: the record goes too
    assert "fault.echo_loss_burst.0.start_s" not in counters and "fault.t0_ns" not in counters
    with pytest.raises(ValueError, match="fault.snr_steps"):
        f.retune({**bs_values, "fault.snr_steps": "x"}, counters)
    assert f.base_snr_db == -3.0


def test_bs_retuner_validates_then_applies_between_slots(bs_values):
    from ccisac_bs.bs_params import BsRetuner
    from ccisac_bs.slot_physics import BsParameterError, SlotCore, bs_from_parameters, load_predictor
    from ccisac_bs.slots import SlotConfig, SlotScheduler
    from ccisac_msgs_py.types import Method

    bs = bs_from_parameters(bs_values)
    core = SlotCore(bs, None)
    sched = SlotScheduler(SlotConfig(0.1, 0.2, 64), FakeClock(0), core.run, lambda: bs.tracker.phase)
    loads = []

    def load(values):
        loads.append(values["method"])
        if values["method"] == "kf":
            raise BsParameterError("parameter 'weights_dir': cannot load the kf weights: (test)")
        return load_predictor(values)

    r = BsRetuner(bs, core, sched, Counter(), load=load)
    with pytest.raises(ValueError, match="kf weights"):
        r.validate({**bs_values, "method": "kf"}, frozenset({"method"}))
    with pytest.raises(ValueError, match="codebook.level"):
        r.validate({**bs_values, "codebook.level": 5}, frozenset({"codebook.level"}))
    with pytest.raises(ValueError, match="echo_loss_rate"):
        r.validate({**bs_values, "echo_loss_rate": 2.0}, frozenset({"echo_loss_rate"}))
    new = {**bs_values, "method": "echo-only", "echo_loss_rate": 1.0, "vsi_wait_s": 0.3}
    r.validate(new, frozenset({"method", "echo_loss_rate", "vsi_wait_s"}))
    assert loads == ["kf", "echo-only"]  # loaded once, while validating
    r.apply({"method": "echo-only", "echo_loss_rate": 1.0, "vsi_wait_s": 0.3}, new)
    assert loads == ["kf", "echo-only"]
    assert bs.tracker.predictor.method is Method.ECHO_ONLY and bs.tracker.cfg.method is Method.ECHO_ONLY
    assert core.config.echo_loss_rate == 1.0 and sched.config.vsi_wait_s == 0.3
    run = core.run(_slot_with_vsi(bs_values))  # the next slot: its echo is lost
    assert run.echo_lost and not run.outcome.esi.valid


def _slot_with_vsi(_values):
    from ccisac_bs.slots import Slot
    from ccisac_msgs_py.types import VSI

    t = _truth(0)
    return Slot(t.stamp_ns, t, VSI(t.stamp_ns, True, math.radians(128.0) + 0.01, math.radians(42.0) - 0.01, 0.9))


# --- the camera -----------------------------------------------------------------------------------
class _Diag:
    def __init__(self):
        self.counters = Counter()

    def count(self, name, n=1):
        self.counters[name] += n

    def latency(self, *_):
        pass


class _Inner:
    score_threshold, top_k = 0.5, 6


class _Detector:
    def __init__(self):
        self.detector, self.counts = _Inner(), {}

    def reset(self):
        pass

    def detect(self, rgb, stamp):
        from ccisac_msgs_py.types import Detection

        return Detection(stamp, True, 0.5, 0.5, 0.1, 0.1, 0.9), None


def test_frame_pipeline_retune_reaches_the_detector_and_the_faults():
    from ccisac_camera import frame_pipeline as fp

    values = node_defaults("ccisac_camera", "camera_node")
    clock = FakeClock(10_000_000_000)
    pipe = fp.FramePipeline(None, _Detector(), fp.CameraFaults(values), 0.1, clock, _Diag(), lambda *_: None)
    rgb = np.zeros((8, 8, 3), np.uint8)
    assert pipe.process_frame(rgb, clock.now_ns()).detection.detected
    new = {**values, "score_threshold": 0.8, "top_k": 3, "fault.detector_miss_rate": 1.0, "max_frame_age_s": 0.0}
    pipe.retune({"score_threshold": 0.8, "top_k": 3, "fault.detector_miss_rate": 1.0, "max_frame_age_s": 0.0}, new)
    assert (pipe.detector.detector.score_threshold, pipe.detector.detector.top_k) == (0.8, 3)
    out = pipe.process_frame(rgb, clock.now_ns() - 5_000_000_000)  # 5 s old: kept (max age 0 = never drop)
    assert out is not None and not out.detection.detected and pipe.diag.counters["fault.detector_misses"] == 1
    with pytest.raises(ValueError, match="fault.camera_blackout"):
        fp.CameraFaults.check({**values, "fault.camera_blackout": "nope"})
