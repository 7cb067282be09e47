"""The physics defaults come from config/bs_node.yaml (ROS parameter format), one source for all users."""

from pathlib import Path

import pytest
import yaml

from ccisac_bs import physics_config as pc

SOURCE = Path(__file__).resolve().parents[2] / "ros_ws" / "src" / "ccisac_bs" / "config" / "bs_node.yaml"


def test_yaml_is_in_ros_parameter_format_and_loads_every_key():
    doc = yaml.safe_load(SOURCE.read_text())
    params = doc["bs_node"]["ros__parameters"]
    cfg = pc.load_physics_config(SOURCE)
    physics = [k for k in params if k.split(".", 1)[0] in ("echo", "radar", "music", "codebook", "scan")]
    assert len(physics) >= 30
    for key in physics:
        value = params[key]
        stage, name = key.split(".", 1)
        assert getattr(getattr(cfg, stage), name) == value, key
    assert cfg.echo.carrier_hz == 28e9 and cfg.echo.bandwidth_hz == 128e6  # YAML 1.1 floats parsed as floats


def test_installed_default_path_points_at_a_copy_of_the_same_file():
    assert pc.default_config_path().read_text() == SOURCE.read_text()


def test_unknown_keys_and_bad_values_are_errors_naming_the_key(tmp_path):
    bad = tmp_path / "bs_node.yaml"
    bad.write_text("bs_node:\n  ros__parameters:\n    echo.bandwith_hz: 1.0\n")
    with pytest.raises(ValueError, match="echo.bandwith_hz"):
        pc.load_physics_config(bad)
    with pytest.raises(ValueError, match="radar.cfar_pfa"):
        pc.load_physics_config(SOURCE, radar__cfar_pfa=2.0)
    with pytest.raises(ValueError, match="chirp_period_s"):
        pc.load_physics_config(SOURCE, echo__chirp_period_s=1e-6)
    with pytest.raises(ValueError, match="ros__parameters"):
        (tmp_path / "x.yaml").write_text("other: 1\n")
        pc.load_physics_config(tmp_path / "x.yaml")
    cfg = pc.load_physics_config(SOURCE, echo__snr_db=-2)
    assert cfg.echo.snr_db == -2.0 and isinstance(cfg.echo.snr_db, float)
