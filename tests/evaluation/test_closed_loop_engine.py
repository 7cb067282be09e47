"""The offline closed-loop engine (``ccisac_bringup.engine.closed_loop``) on a few frames: deterministic, the
camera cache gives what the camera computes, lockstep stamps, a VSI for every frame, records through JSON."""

from __future__ import annotations

import pytest

from ccisac_bringup.engine import closed_loop as cl
from ccisac_bringup.engine.camera_part import CameraCache, camera_cache_key
from ccisac_bringup.engine.record_io import read_records, write_records
from ccisac_msgs_py.timing import lockstep_stamp_ns

START = 2 * 240 + 60  # flight 2, frame 60
FRAMES = 4
OVERRIDES = {"scene_node": {"start_frame": START, "duration_s": FRAMES / 30.0},
             "bs_node": {"latency_ms": 33.0, "codebook.level": 5, "seed": 4}}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    cache = CameraCache(tmp_path_factory.mktemp("camera_cache"))
    plain = cl.run_closed_loop(OVERRIDES)  # camera computed, no cache
    s_miss, s_hit = cl.EngineStats(), cl.EngineStats()
    miss = cl.run_closed_loop(OVERRIDES, cache=cache, stats=s_miss)
    hit = cl.run_closed_loop(OVERRIDES, cache=cache, stats=s_hit)
    return {"plain": plain, "miss": miss, "hit": hit, "stats": (s_miss, s_hit), "cache": cache}


def test_the_engine_is_deterministic_and_the_camera_cache_changes_nothing(runs):
    assert runs["plain"] == runs["miss"] == runs["hit"]
    s_miss, s_hit = runs["stats"]
    assert (runs["cache"].misses, runs["cache"].hits) == (1, 1)
    assert not s_miss.camera_cached and s_hit.camera_cached and s_hit.frames == FRAMES


def test_one_record_per_frame_at_the_lockstep_stamps_each_with_its_vsi(runs):
    recs = runs["plain"]
    assert [r.stamp_ns for r in recs] == [lockstep_stamp_ns(START + n, 30.0) for n in range(FRAMES)]
    assert [r.frame_index for r in recs] == [60 + n for n in range(FRAMES)]
    assert all(r.truth.flight_id == 2 and r.truth.stamp_ns == r.stamp_ns for r in recs)
    assert all(r.vsi is not None and r.vsi.stamp_ns == r.stamp_ns for r in recs)  # lockstep: no slot without one
    assert all(r.beam.level == 5 and r.beam.stamp_ns == r.esi.stamp_ns == r.stamp_ns for r in recs)


def test_records_read_back_from_json_bitwise(runs, tmp_path):
    path = tmp_path / "records.json"
    write_records(path, runs["plain"], {"n": FRAMES})
    back, meta = read_records(path)
    assert back == runs["plain"] and meta == {"n": FRAMES}


def test_the_cache_key_follows_what_the_frames_depend_on():
    p = cl.engine_parameters(OVERRIDES)
    key = camera_cache_key(p["scene_node"], p["camera_node"], FRAMES)
    assert key == camera_cache_key(p["scene_node"], {**p["camera_node"], "publish_image": "none"}, FRAMES)
    assert key != camera_cache_key(p["scene_node"], {**p["camera_node"], "top_k": 3}, FRAMES)
    assert key != camera_cache_key({**p["scene_node"], "seed": 1}, p["camera_node"], FRAMES)
    assert key != camera_cache_key(p["scene_node"], p["camera_node"], FRAMES + 1)


def test_engine_parameters_refuse_unknown_names_and_a_measured_latency():
    with pytest.raises(ValueError, match="unknown nodes"):
        cl.engine_parameters({"radar_node": {}})
    with pytest.raises(ValueError, match="unknown parameters"):
        cl.engine_parameters({"bs_node": {"latency": 3}})
    with pytest.raises(ValueError, match="fixed latency"):
        cl.ClosedLoop(cl.engine_parameters({"bs_node": {"latency_ms": -1.0}}))
    with pytest.raises(ValueError, match="at least one frame"):
        cl.run_length({"duration_s": 0.0, "fps": 30.0})


def test_cli_overrides_mirror_the_launcher_flags():
    args = cl.build_parser().parse_args(["--flight", "7", "--seed", "3", "--level", "6", "--latency-ms", "66",
                                         "--set", "bs_node.echo_loss_rate=0.2"])
    ov = cl.flight_overrides(args)
    assert ov["scene_node"] == {"seed": 3, "start_frame": 7 * 240, "duration_s": 8.0}
    assert ov["camera_node"] == {"seed": 3}
    assert ov["bs_node"] == {"codebook.level": 6, "latency_ms": 66.0, "echo_loss_rate": 0.2}
