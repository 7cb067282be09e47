"""ccisac-launch's pure parts, without DDS: the fault-flag table, the parameters of a run, where the
executables are, the verdict and the summary. (Runs of the launcher: test_launcher.py.)"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from ccisac_bringup import demo
from ccisac_bringup.launcher import cli, fault_flags, graph, supervisor
from ccisac_bringup.launcher.fault_flags import FAULT_FLAGS, KillFault, parse_faults
from ccisac_bs.tracker import SYNC_OFFSET_MODES
from ccisac_msgs_py.summary import json_safe
from ccisac_msgs_py.types import LEVEL_MAX, LEVEL_MIN, Method

# --- the fault-flag table ---------------------------------------------------------------------------------------


def help_examples() -> list[str]:
    """The KIND=VALUE examples of the ``--fault`` help, as ccisac-launch --help prints them."""
    parser_help = next(a.help for a in cli.build_parser()._actions if "--fault" in a.option_strings)
    listed = re.search(r"flight time\): (.*); see docs/reliability\.md", parser_help).group(1)
    return [re.sub(r" \(.*\)$", "", item) for item in listed.split(", ")]


def test_the_help_lists_every_kind_once_in_table_order():
    examples = help_examples()
    assert [e.partition("=")[0] for e in examples] == list(FAULT_FLAGS)
    assert "kill=bs_node@5 (needs --respawn)" in fault_flags.help_text()


@pytest.mark.parametrize("example", help_examples())
def test_every_kind_parses_its_example_from_the_help(example):
    row = FAULT_FLAGS[example.partition("=")[0]]
    params, kills = parse_faults([example])
    if row.node:
        assert kills == [] and set(params) == {row.node}
        assert set(params[row.node]) <= set(row.params) and params[row.node]
    else:
        assert params == {} and kills == [KillFault("bs_node", 5.0)]


def test_every_row_names_a_node_of_the_graph_and_its_parameters():
    names = {s.name for s in graph.GRAPH}
    for kind, row in FAULT_FLAGS.items():
        assert row.kind == kind and row.example.startswith(f"{kind}=")
        if row.node:
            assert row.node in names and row.node in graph.FAULT_NODES and row.params, kind
            assert all(isinstance(p, str) and p for p in row.params), kind


#: A bad value of every kind -> what the error must say besides the flag (the syntax or the rule broken).
BAD_FAULTS = [
    (["camera-blackout=4:2"], "START < END"),
    (["camera-blackout=2"], "START:END"),
    (["camera-blackout-every=5"], "PERIOD:DURATION"),
    (["camera-blackout-every=1:5"], "0 < DURATION < PERIOD"),
    (["camera-blackout-every=a:1"], "PERIOD:DURATION"),
    (["occlusion=1:x"], "time"),
    (["detector-miss=1.5"], r"probability in \[0, 1\]"),
    (["detector-miss=often"], "probability"),
    (["echo-loss-burst=1:3", "echo-loss-burst=2:4"], "overlap"),
    (["echo-loss=-0.1"], r"probability in \[0, 1\]"),
    (["snr-step=4"], "T:VALUE"),
    (["snr-step=5:0", "snr-step=4:1"], "increase"),
    (["clock-jitter=2"], r"time in \[0, 1\] s"),
    (["sync-offset=sideways"], re.escape("MODE[:MAX_S]")),
    (["sync-offset=random:3"], "MAX_S"),
    (["kill=bs_node"], "NODE@T"),
    (["kill=scene_node@1"], "cannot be killed"),
    (["kill=bs_node@-1"], "T <="),
    (["blackout=2:4"], "KIND=VALUE"),
    (["camera-blackout"], "KIND=VALUE"),
]


def test_every_kind_has_an_error_case():
    assert {v[-1].partition("=")[0] for v, _ in BAD_FAULTS} >= set(FAULT_FLAGS)


@pytest.mark.parametrize(("values", "syntax"), BAD_FAULTS)
def test_errors_name_the_flag_and_the_syntax(values, syntax):
    with pytest.raises(ValueError, match=rf"^{re.escape('--fault ' + values[-1])}: .*{syntax}"):
        parse_faults(values)


def test_an_unknown_kind_lists_the_kinds():
    with pytest.raises(ValueError) as err:
        parse_faults(["nope=1"])
    assert str(err.value) == f"--fault nope=1: expected KIND=VALUE with KIND one of {sorted(FAULT_FLAGS)}"


def test_sync_offset_modes_come_from_the_tracker():
    for mode in SYNC_OFFSET_MODES:
        assert parse_faults([f"sync-offset={mode}"])[0] == {"bs_node": {"sync_offset_mode": mode}}
    with pytest.raises(ValueError, match=re.escape(str(list(SYNC_OFFSET_MODES)))):
        parse_faults(["sync-offset=sideways"])
    assert parse_faults(["sync-offset=random:0.0167"])[0] == {
        "bs_node": {"sync_offset_mode": "random", "sync_offset_max_s": 0.0167}}


def test_windows_and_steps_accumulate_values_are_replaced_kills_sorted():
    params, kills = parse_faults(["occlusion=1:2", "echo-loss=0.1", "occlusion=3:4", "echo-loss=0.2",
                                  "snr-step=4:-60", "snr-step=6:0", "kill=camera_node@9", "kill=bs_node@5"])
    assert params == {"camera_node": {"fault.occlusion": "1:2,3:4"},
                      "bs_node": {"echo_loss_rate": 0.2, "fault.snr_steps": "4:-60,6:0"}}
    assert kills == [KillFault("bs_node", 5.0), KillFault("camera_node", 9.0)]
    assert parse_faults(None) == ({}, [])


def test_kills_need_respawn_processes_and_their_node():
    kills = [KillFault("bs_node", 2.0)]
    fault_flags.check_kills(kills, graph.GRAPH, respawn=True, single_process=False)
    fault_flags.check_kills([], graph.GRAPH, respawn=False, single_process=True)
    with pytest.raises(ValueError, match=r"^--fault kill=bs_node@2: needs --respawn"):
        fault_flags.check_kills(kills, graph.GRAPH, respawn=False, single_process=False)
    with pytest.raises(ValueError, match="not with --single-process"):
        fault_flags.check_kills(kills, graph.GRAPH, respawn=True, single_process=True)
    with pytest.raises(ValueError, match=r"bs_node is not in the graph \(--nodes\)"):
        fault_flags.check_kills(kills, graph.select_graph("recorder_node"), respawn=True, single_process=False)


# --- the parameters of a run ------------------------------------------------------------------------------------


def test_flags_map_to_node_parameters(tmp_path):
    params = graph.build_params(None, {"seed": 7, "snr_db": -2.0, "level": 5, "method": "kf", "fps": None}, tmp_path)
    assert params["scene_node"]["seed"] == 7 and params["camera_node"]["seed"] == 7
    assert params["bs_node"]["echo.snr_db"] == -2.0 and params["bs_node"]["codebook.level"] == 5
    assert params["bs_node"]["method"] == "kf" and "fps" not in params["scene_node"]
    assert params["recorder_node"]["output"] == str(tmp_path / "graph.mcap")
    assert params["v2eda_node"] == {}
    with pytest.raises(ValueError, match="unknown"):
        graph.select_graph("bs_node,ghost_node")


def test_every_flag_of_the_table_is_a_launcher_flag_and_lands_on_its_nodes(tmp_path):
    args = cli.parse_args([])
    for flag, targets in graph.FLAG_PARAMS.items():
        assert hasattr(args, flag), flag  # the argparse dest the table is keyed by
        params = graph.build_params(None, {flag: 3}, tmp_path)
        for node, key in targets:
            assert params[node][key] == 3, (flag, node, key)
    with pytest.raises(ValueError, match="unknown launcher flag"):
        graph.build_params(None, {"colour": 1}, tmp_path)


def test_config_then_flags_then_faults(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("bs_node:\n  ros__parameters:\n    method: kf\n    vsi_wait_s: 0.4\n"
                   "scene_node:\n  ros__parameters:\n    wait_for_subscribers: 1\n")
    params = graph.build_params(cfg, {"method": "echo-only", "level": None}, tmp_path,
                                faults={"bs_node": {"fault.snr_steps": "4:-60"}, "ghost": {"x": 1}})
    assert params["bs_node"] == {"method": "echo-only", "vsi_wait_s": 0.4, "fault.snr_steps": "4:-60"}
    assert params["scene_node"]["wait_for_subscribers"] == 1  # the config's value stands
    assert "ghost" not in params


def test_the_flight_waits_for_every_truth_subscriber_of_the_run(tmp_path):
    assert graph.build_params(None, {}, tmp_path)["scene_node"]["wait_for_subscribers"] == 3
    sub = graph.select_graph("scene_node,recorder_node")
    assert graph.build_params(None, {}, tmp_path, sub)["scene_node"]["wait_for_subscribers"] == 1
    params = graph.build_params(None, {}, tmp_path, sub, launcher_truth_subscribers=1)
    assert params["scene_node"]["wait_for_subscribers"] == 2


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("- a\n- b\n", "expected a ROS parameter YAML"),
        ("ghost_node:\n  ros__parameters: {}\n", "unknown node 'ghost_node'"),
        ("bs_node:\n  method: kf\n", "node 'bs_node' needs a 'ros__parameters' mapping"),
        ("bs_node: 3\n", "needs a 'ros__parameters' mapping"),
    ],
)
def test_config_file_errors_name_the_file_and_the_problem(tmp_path, text, match):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text)
    with pytest.raises(ValueError, match=rf"^{re.escape(str(cfg))}: .*{re.escape(match)}"):
        graph.build_params(cfg, {}, tmp_path)


def test_a_missing_config_file_is_an_os_error(tmp_path):
    with pytest.raises(OSError):
        graph.build_params(tmp_path / "none.yaml", {}, tmp_path)


def test_an_empty_config_file_changes_nothing(tmp_path):
    cfg = tmp_path / "empty.yaml"
    cfg.write_text("")
    assert graph.build_params(cfg, {}, tmp_path) == graph.build_params(None, {}, tmp_path)


def test_params_file_is_a_ros_parameter_yaml(tmp_path):
    params = graph.build_params(None, {"seed": 4}, tmp_path)
    graph.write_params_file(params, tmp_path / "p.yaml")
    doc = yaml.safe_load((tmp_path / "p.yaml").read_text())
    assert doc["scene_node"]["ros__parameters"]["seed"] == 4
    assert "v2eda_node" not in doc  # nothing to override


def test_the_summary_reads_the_bs_configuration_back(tmp_path):
    from ccisac_msgs_py.node_runtime import node_defaults

    defaults = node_defaults("ccisac_bs", "bs_node")
    got = graph.summary_params(graph.build_params(None, {"level": 3}, tmp_path))
    assert got == {"level": 3, "method": defaults["method"], "snr_db": defaults["echo.snr_db"]}
    assert set(graph.SUMMARY_PARAMS) == {"level", "method", "snr_db"}
    no_bs = graph.build_params(None, {"level": 3}, tmp_path, graph.select_graph("scene_node"))
    assert graph.summary_params(no_bs) == {}


def test_level_and_method_choices_come_from_their_registries():
    parser = cli.build_parser()
    by_dest = {a.dest: a for a in parser._actions}
    assert list(by_dest["level"].choices) == list(range(LEVEL_MIN, LEVEL_MAX + 1))
    assert list(by_dest["method"].choices) == [m.cli_name for m in Method]
    for m in Method:
        assert cli.parse_args(["--method", m.cli_name]).method == m.cli_name
    with pytest.raises(SystemExit):
        cli.parse_args(["--level", str(LEVEL_MAX + 1)])


def test_bad_flags_exit_2_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "o"
    assert cli.main(["--fault", "nope=1", "--out", str(out)]) == 2
    assert "ccisac-launch: --fault nope=1: expected KIND=VALUE" in capsys.readouterr().err
    assert cli.main(["--fault", "kill=bs_node@2", "--out", str(out)]) == 2
    assert "needs --respawn" in capsys.readouterr().err
    assert not out.exists()  # nothing is written before the arguments are valid


# --- where the executables are ----------------------------------------------------------------------------------


def ament_prefix(root: Path, *packages: str) -> Path:
    """An ament prefix whose index knows ``packages`` (share/ament_index/resource_index/packages/<pkg>)."""
    index = root / "share" / "ament_index" / "resource_index" / "packages"
    index.mkdir(parents=True)
    for p in packages:
        (index / p).write_text("")
    return root


def test_executables_are_found_through_the_ament_index(tmp_path, monkeypatch):
    a = ament_prefix(tmp_path / "a", "ccisac_bs")
    b = ament_prefix(tmp_path / "b", "ccisac_camera", "ccisac_bs")
    monkeypatch.setenv("AMENT_PREFIX_PATH", f"{a}:{b}")
    assert graph.executable("ccisac_bs", "bs_node") == a / "lib" / "ccisac_bs" / "bs_node"  # the first prefix wins
    assert graph.NODES["scene_node"].executable == b / "lib" / "ccisac_camera" / "scene_node"
    # a package the index does not know: an error naming it and the index, not a guess at this interpreter's prefix
    with pytest.raises(graph.ExecutableNotFound, match=r"ccisac_msgs_py/recorder_node: not in the ament index"):
        graph.executable("ccisac_msgs_py", "recorder_node")


def test_without_an_index_the_error_says_so(monkeypatch):
    monkeypatch.delenv("AMENT_PREFIX_PATH", raising=False)
    with pytest.raises(graph.ExecutableNotFound, match="AMENT_PREFIX_PATH is not set.*source the install space"):
        graph.executable("ccisac_bs", "bs_node")


def test_a_node_not_installed_is_named_by_its_path(tmp_path, monkeypatch):
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(ament_prefix(tmp_path / "p", "ccisac_bs")))
    lau = supervisor.Launcher(tmp_path, tmp_path / "p.yaml", graph=(graph.NODES["bs_node"],), log=lambda s: None)
    with pytest.raises(FileNotFoundError, match=re.escape(str(tmp_path / "p/lib/ccisac_bs/bs_node"))):
        lau.start()


def test_the_demo_checks_the_launchers_graph_where_the_launcher_looks(tmp_path, monkeypatch, capsys):
    packages = {s.package for s in graph.GRAPH} | {"ccisac_bringup"}
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(ament_prefix(tmp_path / "empty", *packages)))
    assert demo.main([]) == 1
    listed = [ln.strip()[2:] for ln in capsys.readouterr().out.splitlines() if ln.strip().startswith("- ")]
    assert listed == [f"{s.package}/{s.name}" for s in reversed(graph.GRAPH)] + ["ccisac_bringup/ccisac-launch"]


def test_the_demo_uses_the_scanning_constant():
    from ccisac_bs import scanning

    assert demo.HIERARCHICAL_SCANS_PER_LEVEL is scanning.HIERARCHICAL_SCANS_PER_LEVEL


# --- the verdict and the summary --------------------------------------------------------------------------------


def test_the_verdict_fails_a_run_only_for_deaths_during_it_or_an_unfinished_recording():
    run_verdict = supervisor.run_verdict
    ok = {"recorder_node": 0, "bs_node": 0, "v2eda_node": 0}
    assert run_verdict(ok, {}, {}) == ({}, {})
    # v2eda_node hung in its teardown after a complete run: reported, the run stands
    bad, unclean = run_verdict({**ok, "v2eda_node": -9}, {}, {"v2eda_node": "SIGKILL"})
    assert bad == {} and unclean == {"v2eda_node": {"exit_code": -9, "escalated_to": "SIGKILL"}}
    bad, unclean = run_verdict({**ok, "bs_node": 1}, {}, {})
    assert bad == {} and unclean == {"bs_node": {"exit_code": 1, "escalated_to": None}}
    # a node that had died before the stop: the run failed
    assert run_verdict({**ok, "bs_node": 1}, {"bs_node": 1}, {}) == ({"bs_node": 1}, {})
    # the recorder must finish its file: any other exit, or a SIGTERM it obeyed, fails the run
    assert run_verdict({**ok, "recorder_node": -9}, {}, {"recorder_node": "SIGKILL"})[0] == {"recorder_node": -9}
    assert run_verdict(ok, {}, {"recorder_node": "SIGTERM"})[0] == {"recorder_node": 0}
    # a node that was never started (None) or stopped cleanly is neither
    assert run_verdict({"bs_node": None}, {}, {}) == ({}, {})


def test_json_safe_writes_null_for_non_finite_numbers():
    obj = {"a": math.nan, "b": [1.0, math.inf, (-math.inf, 2)], "c": {"d": np.float64("nan"), "e": "x"}, "f": 3}
    assert json_safe(obj) == {"a": None, "b": [1.0, None, [None, 2]], "c": {"d": None, "e": "x"}, "f": 3}
    json.dumps(json_safe(obj), allow_nan=False)


def test_the_summary_of_a_run_without_a_recording(tmp_path):
    result = supervisor.RunResult(codes={"bs_node": 0, "recorder_node": 0}, respawns={"bs_node": 1},
                                  resources={"bs_node": {"peak_rss_mb": math.nan, "cpu_s": 1.0}},
                                  escalated={"bs_node": "SIGTERM"}, kills=[{"node": "bs_node", "kill_s": 2.0,
                                                                            "respawn_s": None}], t0_ns=5)
    params = graph.build_params(None, {"level": 6}, tmp_path, graph.select_graph("bs_node,recorder_node"))
    layout = {"name": "per-node", "executor": "single", "processes": {"bs_node": ["bs_node"]}}
    bad, unclean = cli.write_summary(tmp_path, result, params, ["kill=bs_node@2"], 1.5, layout)
    assert bad == {} and unclean == {"bs_node": {"exit_code": 0, "escalated_to": "SIGTERM"}}
    s = json.loads((tmp_path / "summary.json").read_text())
    assert list(s) == ["node_exit_codes", "respawns", "wall_s", "mcap", "node_resources", "faults", "level",
                       "method", "snr_db", "layout", "unclean_stops"]
    assert s["layout"] == layout
    assert s["node_resources"]["bs_node"]["peak_rss_mb"] is None and s["level"] == 6
    assert s["faults"] == {"flags": ["kill=bs_node@2"], "kills": result.kills, "t0_ns": 5}
