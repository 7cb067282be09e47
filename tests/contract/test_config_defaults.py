"""Each default lives once: the code defaults of every config that mirrors a YAML default file are pinned
equal to that file (read through the one reader and locator, ``ccisac_msgs_py.config.package_parameters``).

Pinned here (the dataclass or signature keeps literal defaults because partial constructions use them):
PhysicsConfig and its stages (bs_node.yaml), TrackerConfig (bs_node.yaml), SceneConfig (scene_node.yaml),
the detector's TrainConfig and the Detector / TrackedDetector / OnnxDetector arguments (camera_node.yaml).
"""

import dataclasses
import inspect

import pytest

from ccisac_msgs_py.config import package_parameters


@pytest.fixture(scope="module")
def bs_yaml() -> dict:
    return package_parameters("ccisac_bs", "bs_node")


@pytest.fixture(scope="module")
def camera_yaml() -> dict:
    return package_parameters("ccisac_camera", "camera_node")


def _same(a, b) -> bool:
    """Equal value and kind: a YAML float must not be an int default, a bool not an int, a list a tuple's items."""
    if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
        return (isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and len(a) == len(b)
                and all(_same(x, y) for x, y in zip(a, b)))
    return type(a) is type(b) and a == b


def test_physics_dataclass_defaults_equal_bs_node_yaml(bs_yaml):
    from ccisac_bs import physics_config as pc

    stages = pc._STAGES
    yaml_keys = {k for k in bs_yaml if k.split(".", 1)[0] in stages}
    field_keys = {f"{s}.{f.name}" for s, cls in stages.items() for f in dataclasses.fields(cls)}
    assert yaml_keys == field_keys  # every field has its YAML default, every physics key a field
    default = pc.PhysicsConfig()
    for key in sorted(field_keys):
        stage, name = key.split(".", 1)
        code = getattr(getattr(default, stage), name)
        assert _same(code, pc._coerce(stages[stage], name, bs_yaml[key])), (key, code, bs_yaml[key])
    assert default == pc.load_physics_config()
    for stage, cls in stages.items():  # the stage classes constructed alone (MusicConfig(), RadarConfig(...))
        assert cls() == getattr(pc.load_physics_config(), stage)


def test_tracker_config_defaults_equal_bs_node_yaml(bs_yaml):
    from ccisac_bs.tracker import TrackerConfig

    cfg = TrackerConfig()
    assert cfg.level == bs_yaml["codebook.level"]
    assert cfg.method.cli_name == bs_yaml["method"]


def test_scene_config_defaults_equal_scene_node_yaml():
    from ccisac_camera.scene import SceneConfig

    yaml = package_parameters("ccisac_camera", "scene_node")
    default = SceneConfig()
    for f in dataclasses.fields(SceneConfig):
        assert f.name in yaml, f"SceneConfig.{f.name}: no key in scene_node.yaml"
        assert _same(getattr(default, f.name), yaml[f.name]), (f.name, getattr(default, f.name), yaml[f.name])
    assert SceneConfig.from_yaml() == default


def test_detector_train_config_defaults_equal_the_train_keys(camera_yaml):
    from ccisac_camera.detector.train import TrainConfig

    default = TrainConfig()
    for name in ("seed", "steps", "frames_per_step", "lr", "seed_first", "seed_last"):
        assert _same(getattr(default, name), camera_yaml[f"train_{name}"]), name
    assert TrainConfig.from_yaml() == default


def test_detector_train_config_stages_read_every_key_from_the_file(tmp_path, camera_yaml):
    from ccisac_camera.detector.train import TrainConfig

    ft, rf = TrainConfig.finetune_from_yaml(), TrainConfig.refine_from_yaml()
    for prefix, cfg in (("finetune", ft), ("refine", rf)):
        for name in ("seed", "steps", "lr", "positives_per_frame", "hard_share", "iou_loss_start", "warmup_steps"):
            assert _same(getattr(cfg, name), camera_yaml[f"{prefix}_{name}"]), (prefix, name)
    assert rf.stage2_only and not ft.stage2_only
    bad = tmp_path / "camera_node.yaml"
    bad.write_text("camera_node:\n  ros__parameters:\n    train_seed: 0\n")
    with pytest.raises(ValueError, match="train_steps"):
        TrainConfig.from_yaml(bad)


def test_detector_arguments_default_to_camera_node_yaml(camera_yaml):
    from ccisac_camera.detector.infer import Detector, TrackedDetector
    from ccisac_camera.detector.onnx_backend import OnnxDetector

    def defaults(fn) -> dict:
        return {k: p.default for k, p in inspect.signature(fn).parameters.items()
                if p.default is not inspect.Parameter.empty}

    det = defaults(Detector.__init__)
    assert _same(det["score_threshold"], camera_yaml["score_threshold"])
    assert _same(det["top_k"], camera_yaml["top_k"])
    assert _same(det["flips"], camera_yaml["flips"])
    tracked = defaults(TrackedDetector.__init__)
    for name in ("full_every", "passes", "max_gap_s"):
        assert _same(tracked[name], camera_yaml[f"track.{name}"]), name
    onnx = defaults(OnnxDetector.__init__)
    assert tuple(onnx["input_hw"]) == (camera_yaml["onnx.input_h"], camera_yaml["onnx.input_w"])
    assert onnx["layout"] == camera_yaml["onnx.layout"]
    assert onnx["class_index"] == camera_yaml["onnx.class_index"]
    assert _same(onnx["score_threshold"], camera_yaml["score_threshold"])
