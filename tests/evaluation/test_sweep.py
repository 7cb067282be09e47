"""ccisac-sweep (ccisac_bringup.sweep, docs/sweeps.md): the sweep file, the grid and seeds, a tiny sweep on a
2-worker LocalCluster (the table), the resume path (stopped after two tasks, resumed: the same table) and the
same table on one worker; bad sweep files exit 2 with one line naming the key."""

from __future__ import annotations

import json
import logging
import shutil

import pytest
import yaml

from ccisac_bringup.sweep import runner
from ccisac_bringup.sweep.report import read_table
from ccisac_bringup.sweep.spec import SweepError, load, parse, task_seed

#: 2 cells x 2 flights of 1 s at 10 fps (10 slots each) through the engine's closed loop.
TINY = {
    "name": "tiny", "seed": 1,
    "scenario": {"seed": 0, "flights": [0, 1], "duration_s": 1.0},
    "protocol": "closed_loop",
    "fixed": {"scene_node.fps": 10.0},
    "axes": {"bs_node.codebook.level": [3, 5]},
    "metrics": ["closed_loop.track_beams", "closed_loop.search_beams", "closed_loop.beams_per_slot",
                "closed_loop.hit_fraction", "closed_loop.rmse_deg.az", "closed_loop.esi_rmse_deg.az",
                "closed_loop.counts.slots"],
}


@pytest.fixture(scope="module")
def client2():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                                  silence_logs=logging.ERROR) as cluster, distributed.Client(cluster) as client:
        yield client


@pytest.fixture(scope="module")
def full(client2, tmp_path_factory):
    """The tiny sweep run whole on 2 workers: (out dir, run info)."""
    out = tmp_path_factory.mktemp("sweep2")
    info = runner.run_sweep(parse(TINY), out, client=client2, progress=False)
    return out, info


# --- the sweep file, the grid, the seeds ---------------------------------------------------------------------

def test_grid_labelled_axis_ranges_and_fixed():
    s = parse({"scenario": {"flights": {"range": [2, 5]}}, "seed": 3,
               "fixed": {"bs_node.latency_ms": 10},
               "axes": {"case": {"a": {"bs_node.echo.snr_db": -1}, "b": {"bs_node.echo_loss_rate": 0.2}},
                        "bs_node.codebook.level": {"range": [2, 7, 2]}}})
    assert s.flights == (2, 3, 4) and s.protocols == ("closed_loop",) and s.fixed == {"bs_node.latency_ms": 10.0}
    cells = s.cells()
    assert [c.labels for c in cells] == [{"case": a, "bs_node.codebook.level": lv} for a in "ab" for lv in (2, 4, 6)]
    assert cells[0].overrides == {"bs_node": {"latency_ms": 10.0, "echo.snr_db": -1.0, "codebook.level": 2}}
    assert cells[5].overrides == {"bs_node": {"latency_ms": 10.0, "echo_loss_rate": 0.2, "codebook.level": 6}}
    tasks = s.tasks()
    assert len(tasks) == 18 and len({t["id"] for t in tasks}) == 18
    assert [t["flight"] for t in tasks[:3]] == [2, 3, 4]
    lin = parse({"scenario": {"flights": [0]}, "axes": {"bs_node.latency_ms": {"linspace": [0, 100, 3]}}})
    assert lin.axes[0].labels == (0.0, 50.0, 100.0)


def test_seeds_depend_on_the_cell_and_flight_not_the_order_and_common_random_numbers():
    axes = {"bs_node.codebook.level": [3, 4], "bs_node.method": ["mmfe", "kf"]}
    a = parse({"scenario": {"flights": [0, 1]}, "axes": axes})
    b = parse({"scenario": {"flights": [1, 0]}, "axes": dict(reversed(list(axes.items())))})
    seeds_a = {(json.dumps(t["labels"], sort_keys=True), t["flight"]): t["seed"] for t in a.tasks()}
    seeds_b = {(json.dumps(t["labels"], sort_keys=True), t["flight"]): t["seed"] for t in b.tasks()}
    assert seeds_a == seeds_b and len(set(seeds_a.values())) == 8
    crn = parse({"scenario": {"flights": [0, 1]}, "axes": axes, "common_random_numbers": ["bs_node.method"]})
    by = {(t["labels"]["bs_node.codebook.level"], t["labels"]["bs_node.method"], t["flight"]): t["seed"]
          for t in crn.tasks()}
    assert by[(3, "mmfe", 0)] == by[(3, "kf", 0)] != by[(4, "kf", 0)] and by[(3, "kf", 0)] != by[(3, "kf", 1)]
    assert task_seed(0, {"x": 1}, (), 0) != task_seed(1, {"x": 1}, (), 0)


def test_shipped_sweep_files_parse():
    paper = load("paper")
    assert paper.protocols == ("paper", "closed_loop") and paper.camera == "study"
    assert len(paper.cells()) == 8 * 5 * 6 and paper.closed_loop_flights == 8
    tasks = paper.tasks()
    assert sum("closed_loop" in t["protocols"] for t in tasks) == 240 * 8
    lat = load("latency_level")
    assert len(lat.cells()) == 6 * 5 * 2 and len(lat.flights) == 4


# --- the sweep on Dask ------------------------------------------------------------------------------------

def test_tiny_sweep_on_two_workers_writes_the_table(full):
    out, info = full
    assert info["complete"] and info["done_now"] == 4 and info["workers"] == 2 and not info["failed"]
    table = read_table(out / "table.csv")
    assert [(r["cell"], r["bs_node.codebook.level"], r["flight"]) for r in table] == [
        ("0", "3", "0"), ("0", "3", "1"), ("1", "5", "0"), ("1", "5", "1")]
    assert list(table[0])[-len(TINY["metrics"]):] == TINY["metrics"]
    for r in table:
        assert r["closed_loop.counts.slots"] == "10"
        assert 0.0 <= float(r["closed_loop.hit_fraction"]) <= 1.0 and float(r["closed_loop.beams_per_slot"]) > 0.0
        assert 0.0 < float(r["closed_loop.esi_rmse_deg.az"]) < 5.0  # the physical echo's MUSIC error [deg]
    assert len({r["seed"] for r in table}) == 4
    # the camera part: computed once per flight, shared by both cells (the level is not in its key)
    assert len(list((out / "cache" / "camera").glob("camera_*.npz"))) == 2
    assert len(list((out / "parts").glob("*.json"))) == 4
    md = (out / "report.md").read_text()
    assert "4 tasks, complete" in md and "closed_loop.track_beams" in md
    assert len(list((out / "figures").glob("main_*.png"))) == len(TINY["metrics"])


def test_resume_after_a_stop_gives_the_same_table(full, client2, tmp_path):
    out = tmp_path / "resumed"
    shutil.copytree(full[0] / "cache", out / "cache")  # the camera parts (a hit gives the same frames bitwise)
    info = runner.run_sweep(parse(TINY), out, client=client2, max_tasks=2, progress=False)
    assert info["stopped"] and not info["complete"] and info["done_now"] == 2
    assert len(list((out / "parts").glob("*.json"))) == 2 and len(read_table(out / "table.csv")) == 2
    with pytest.raises(SweepError, match="--resume"):
        runner.run_sweep(parse(TINY), out, client=client2, progress=False)
    other = {**TINY, "seed": 2}
    with pytest.raises(SweepError, match="another sweep"):
        runner.run_sweep(parse(other), out, client=client2, resume=True, progress=False)
    info = runner.run_sweep(parse(TINY), out, client=client2, resume=True, progress=False)
    assert info["done_before"] == 2 and info["done_now"] == 2 and info["complete"]
    assert (out / "table.csv").read_text() == (full[0] / "table.csv").read_text()


def test_one_worker_gives_the_table_of_two(full, tmp_path):
    out = tmp_path / "one"
    shutil.copytree(full[0] / "cache", out / "cache")
    info = runner.run_sweep(parse(TINY), out, workers=1, dashboard=":0", progress=False)
    assert info["workers"] == 1 and info["complete"]
    assert (out / "table.csv").read_text() == (full[0] / "table.csv").read_text()


@pytest.mark.slow
def test_paper_protocol_task_is_shared_by_levels_and_methods(tmp_path):
    """A (case, flight) of the paper's protocol is evaluated once: the cells of other levels and methods (common
    random numbers) read that evaluation, each its own method's and level's metrics; hierarchical-only has none."""
    from ccisac_bringup.sweep.tasks import run_task

    doc = {"seed": 0, "scenario": {"flights": {"held_out": 1}}, "protocol": "paper",
           "axes": {"bs_node.codebook.level": [2, 6], "bs_node.method": ["mmfe", "echo-only", "hierarchical-only"]},
           "common_random_numbers": ["bs_node.codebook.level", "bs_node.method"],
           "metrics": ["paper.rmse_az_deg", "paper.track_beams", "paper.search_beams", "paper.hierarchical_beams",
                       "paper.windows"]}
    tasks = parse(doc).tasks()
    assert len({t["seed"] for t in tasks}) == 1
    rows = {(t["labels"]["bs_node.codebook.level"], t["labels"]["bs_node.method"]): run_task(t, str(tmp_path))["row"]
            for t in tasks}
    assert len(list((tmp_path / "paper").glob("eval_*.json"))) == 1  # one evaluation for the six cells
    (m,) = [json.loads(p.read_text()) for p in (tmp_path / "paper").glob("eval_*.json")]
    for (s, method), row in rows.items():
        assert row["paper.windows"] == m["windows"] > 0
        assert row["paper.search_beams"] == m["steering_overhead"][f"s{s}"]["v2eda"]
        assert row["paper.hierarchical_beams"] == 2.5 * s  # Table 2: 2.5 beams per level
        if method == "hierarchical-only":
            assert row["paper.rmse_az_deg"] is None and row["paper.track_beams"] is None
        else:
            assert row["paper.rmse_az_deg"] == m["rmse_deg"][method]["az"] > 0.0
            assert row["paper.track_beams"] == m["tracking_overhead"][method][f"s{s}"] >= 1.0
    assert rows[(6, "mmfe")]["paper.search_beams"] > rows[(2, "mmfe")]["paper.search_beams"]  # finer beams, more scans


# --- bad sweep files: exit 2, one line naming the key ---------------------------------------------------------

BAD = [
    ({**TINY, "axes": {"bs_node.codebook.levl": [3]}}, "axes.bs_node.codebook.levl: bs_node has no parameter"),
    ({**TINY, "axes": {"bs_node.method": ["mmfe", "mmfee"]}}, "axes.bs_node.method[1]: bs_node.method expects"),
    ({**TINY, "axes": {"bs_node.latency_ms": ["fast"]}}, "axes.bs_node.latency_ms[0]: bs_node.latency_ms expects"),
    ({**TINY, "axes": {"robot.speed": [1]}}, "axes.robot.speed: expected NODE.PARAM"),
    ({**TINY, "metrics": ["closed_loop.track_beam"]}, "metrics[0]: unknown metric"),
    ({**TINY, "metrics": ["paper.rmse_az_deg"]}, "metrics[0]: paper.rmse_az_deg is a paper metric"),
    ({**TINY, "protocol": "both"}, "scene_node.fps changes the camera part"),
    ({**TINY, "protocl": "paper"}, "protocl: unknown key"),
    ({**TINY, "scenario": {"flights": []}}, "scenario.flights: expected at least one flight"),
    ({**TINY, "common_random_numbers": ["level"]}, "common_random_numbers[0]: 'level' is not an axis"),
    ({"scenario": {"flights": [0]}, "protocol": "paper", "axes": {"bs_node.latency_ms": [0.0, 10.0]}},
     "axes.bs_node.latency_ms: the paper protocol does not read bs_node.latency_ms"),
]


@pytest.mark.parametrize("doc,message", BAD, ids=[m.split(":")[0] for _, m in BAD])
def test_bad_sweep_file_exits_2_with_one_line(doc, message, tmp_path, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(doc))
    assert runner.main([str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "out").exists()


def test_unreadable_sweep_file_exits_2(tmp_path, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text("axes: [unclosed\n")
    assert runner.main([str(path), "--out", str(tmp_path / "out")]) == 2
    assert runner.main([str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and "not YAML" in err[0] and "does not exist" in err[1]
