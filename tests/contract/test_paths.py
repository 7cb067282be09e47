"""The one locator of package data (``paths.share_file``) and the one ROS parameter file reader
(``config.read_parameters``): installed prefix first, then the source tree; flattening; errors."""

import sys
from pathlib import Path

import pytest

from ccisac_msgs_py import config, node_runtime, paths

PKG = "ccisac_fake_pkg"
REPO_SRC = Path(__file__).resolve().parents[2] / "ros_ws" / "src"


def make_prefix(root: Path, package: str = PKG) -> Path:
    """An ament prefix holding ``package``: index marker + ``share/<package>/config/both.yaml``."""
    marker = root / "share" / "ament_index" / "resource_index" / "packages" / package
    marker.parent.mkdir(parents=True)
    marker.write_text("")
    (root / "share" / package / "config").mkdir(parents=True)
    (root / "share" / package / "config" / "both.yaml").write_text("installed\n")
    return root


def make_source(root: Path, package: str = PKG) -> Path:
    """``<root>/<package>``: package.xml, the module ``<package>/__init__.py`` and ``config/*.yaml``."""
    src = root / package
    (src / package).mkdir(parents=True)
    (src / package / "__init__.py").write_text("")
    (src / "package.xml").write_text("<package/>\n")
    (src / "config").mkdir()
    (src / "config" / "both.yaml").write_text("source\n")
    (src / "config" / "only_source.yaml").write_text("source only\n")
    return src


@pytest.fixture
def fake(tmp_path, monkeypatch):
    """A fake package installed in ``tmp/prefix`` and checked out in ``tmp/src`` (importable from there)."""
    prefix = make_prefix(tmp_path / "prefix")
    src = make_source(tmp_path / "src")
    monkeypatch.syspath_prepend(str(src))
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(prefix))
    return prefix, src


def test_installed_prefix_first_from_the_ament_index(fake):
    prefix, src = fake
    assert paths.share_file(PKG, "config", "both.yaml") == prefix / "share" / PKG / "config" / "both.yaml"
    assert paths.share_file(PKG, "config") == prefix / "share" / PKG / "config"  # a folder is found too


def test_venv_prefix_without_ament_prefix_path(fake, monkeypatch):
    prefix, _ = fake
    monkeypatch.delenv("AMENT_PREFIX_PATH")
    monkeypatch.setattr(sys, "prefix", str(prefix))
    assert paths.share_file(PKG, "config", "both.yaml") == prefix / "share" / PKG / "config" / "both.yaml"


def test_source_tree_when_the_prefix_lacks_the_file_or_the_package(fake, tmp_path, monkeypatch):
    prefix, src = fake
    assert paths.share_file(PKG, "config", "only_source.yaml") == src.resolve() / "config" / "only_source.yaml"
    # not installed anywhere (another prefix, not an ament prefix of it): the checkout answers
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path / "empty"))
    monkeypatch.setattr(sys, "prefix", str(tmp_path / "empty"))
    assert paths.share_file(PKG, "config", "both.yaml") == src.resolve() / "config" / "both.yaml"
    assert paths.source_dirs(PKG) == [src.resolve()]


def test_a_folder_without_package_xml_is_no_source_tree(fake, tmp_path, monkeypatch):
    _, src = fake
    (src / "package.xml").unlink()
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path / "empty"))
    monkeypatch.setattr(sys, "prefix", str(tmp_path / "empty"))
    assert paths.source_dirs(PKG) == []
    with pytest.raises(FileNotFoundError, match="no source tree"):
        paths.share_file(PKG, "config", "both.yaml")


def test_errors_name_what_was_looked_for_and_where(fake, tmp_path, monkeypatch):
    prefix, src = fake
    with pytest.raises(FileNotFoundError) as err:
        paths.share_file(PKG, "config", "nope.yaml")
    msg = str(err.value)
    assert f"{PKG}/config/nope.yaml" in msg
    assert str(prefix / "share" / PKG / "config" / "nope.yaml") in msg
    assert str(src.resolve() / "config" / "nope.yaml") in msg
    with pytest.raises(FileNotFoundError, match=f"node 'nope' of '{PKG}'.*{PKG}/config/nope.yaml"):
        paths.config_file(PKG, "nope")
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path / "empty"))
    monkeypatch.setattr(sys, "prefix", str(tmp_path / "empty"))
    with pytest.raises(FileNotFoundError, match="no installed package.*ccisac_not_a_package.*no source tree"):
        paths.share_file("ccisac_not_a_package", "config", "x.yaml")
    with pytest.raises(ValueError, match="a path inside the package"):
        paths.share_file(PKG)


def test_the_real_packages_resolve_to_copies_of_their_source_files():
    for package, rel in (("ccisac_bs", ("config", "bs_node.yaml")), ("ccisac_bs", ("config", "models.yaml")),
                         ("ccisac_camera", ("config", "scene_node.yaml")),
                         ("ccisac_bringup", ("config", "study.yaml")),
                         ("ccisac_msgs_py", ("config", "replay.yaml"))):
        found = paths.share_file(package, *rel)
        assert found.read_text() == REPO_SRC.joinpath(package, *rel).read_text(), (package, rel)


# --- the reader ------------------------------------------------------------------------------------

def test_read_parameters_flattens_to_dotted_keys(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text("other:\n  ros__parameters:\n    a: 9\n"
                 "n:\n  ros__parameters:\n    a: 1\n    echo.snr_db: -1.0\n    radar:\n      cfar: os\n"
                 "      deep: {x: 2, y: [1, 2]}\n    topics: ['']\n")
    assert config.read_parameters(f, "n") == {
        "a": 1, "echo.snr_db": -1.0, "radar.cfar": "os", "radar.deep.x": 2, "radar.deep.y": [1, 2], "topics": [""]}
    assert config.read_parameters(str(f), "other") == {"a": 9}
    assert node_runtime.load_defaults(f, "n") == config.read_parameters(f, "n")


@pytest.mark.parametrize("text", ["", "other:\n  ros__parameters: {a: 1}\n", "n: 3\n", "- n\n", "just text\n",
                                  "n:\n  parameters: {a: 1}\n", "n:\n  ros__parameters:\n",
                                  "n:\n  ros__parameters: [1, 2]\n"])
def test_a_bad_top_level_is_an_error_naming_the_file_and_the_node(tmp_path, text):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    expected = f"{f}: expected 'n: ros__parameters:' at the top level"
    with pytest.raises(config.ParameterFileError) as err:
        config.read_parameters(f, "n")
    assert str(err.value) == expected and isinstance(err.value, ValueError)
    with pytest.raises(node_runtime.ParameterError) as err:  # node_runtime's alias: its own error type
        node_runtime.load_defaults(f, "n")
    assert str(err.value) == expected


def test_a_missing_file_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError):
        config.read_parameters(tmp_path / "none.yaml", "n")
    with pytest.raises(FileNotFoundError):
        node_runtime.load_defaults(tmp_path / "none.yaml", "n")


def test_package_parameters_use_the_locator(fake):
    prefix, _ = fake
    (prefix / "share" / PKG / "config" / "my_node.yaml").write_text("my_node:\n  ros__parameters:\n    k.v: 2\n")
    (prefix / "share" / PKG / "config" / "study.yaml").write_text("sec:\n  ros__parameters:\n    s: [1]\n")
    assert config.package_parameters(PKG, "my_node") == {"k.v": 2}
    assert node_runtime.node_defaults(PKG, "my_node") == {"k.v": 2}
    assert config.package_parameters(PKG, "sec", "study.yaml") == {"s": [1]}
    with pytest.raises(FileNotFoundError, match=f"{PKG}/config/absent.yaml"):
        config.package_parameters(PKG, "sec", "absent.yaml")
