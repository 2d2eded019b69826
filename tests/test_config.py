"""Config loading: inheritance, strict keys and types, overrides, the shipped files."""
from __future__ import annotations

from pathlib import Path

import pytest

from stamics_warp.config import CONFIG_DIR, ConfigError, SLAMConfig, config_to_dict, load_config
from stamics_warp.data import DatasetKind


def test_every_shipped_config_loads():
    names = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))
    assert {"base", "default", "replica", "tum", "scannet"} <= set(names)
    for name in names:
        cfg = load_config(name)
        assert isinstance(cfg, SLAMConfig)


def test_inheritance_and_dataset_defaults():
    replica, tum, default = load_config("replica.yaml"), load_config("tum"), load_config("default")
    assert (replica.tracking.iters, replica.mapping.iters, replica.mapping.window) == (40, 60, 24)
    assert (tum.tracking.iters, tum.mapping.iters, tum.mapping.window) == (200, 30, 20)
    assert tum.data.kind is DatasetKind.TUM and replica.data.kind is DatasetKind.REPLICA
    assert default.data.kind is DatasetKind.GENERATED
    # keys not set by the child come from base.yaml
    assert tum.mapping.lr_opacity == replica.mapping.lr_opacity == 0.05


def test_overrides():
    cfg = load_config("default", ["tracking.iters=7", "data.resize=[64, 48]", "device=cpu"])
    assert cfg.tracking.iters == 7 and cfg.data.resize == [64, 48] and cfg.device == "cpu"


def test_unknown_key_lists_valid_keys(tmp_path: Path):
    f = tmp_path / "bad.yaml"
    f.write_text("extends: {}\ntracking:\n  iterz: 3\n".format(CONFIG_DIR / "base.yaml"))
    with pytest.raises(ConfigError, match=r"bad.yaml.*tracking.*unknown key\(s\) \['iterz'\].*valid keys.*'iters'"):
        load_config(f)


@pytest.mark.parametrize(
    "override, message",
    [
        ("tracking.iters=fast", "tracking.iters: expected an integer"),
        ("tracking.lr_rotation=[1]", "expected a number"),
        ("data.kind=kitti", "not one of"),
        ("nosuch.key=1", "unknown key"),
        ("tracking.iters", "must look like"),
        ("output.export_usd=3", "expected true/false"),
    ],
)
def test_bad_override(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config("default", [override])


def test_bad_override_is_named_not_the_file():
    with pytest.raises(ConfigError, match=r"^override 'tracking.itrs=3': config.tracking: unknown key\(s\) \['itrs'\]") as err:
        load_config("default", ["tracking.iters=5", "tracking.itrs=3"])
    assert "default.yaml" not in str(err.value)


def test_missing_and_circular(tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="nosuch"):
        load_config("nosuch")
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    a.write_text("extends: b.yaml\n")
    b.write_text("extends: a.yaml\n")
    with pytest.raises(ConfigError, match="circular"):
        load_config(a)
    c = tmp_path / "c.yaml"
    c.write_text("extends: missing.yaml\n")
    with pytest.raises(ConfigError, match="missing.yaml"):
        load_config(c)
    d = tmp_path / "d.yaml"
    d.write_text("tracking: [1, 2\n")
    with pytest.raises(ConfigError, match="d.yaml: not valid YAML"):
        load_config(d)


def test_round_trip_through_dict():
    cfg = load_config("tum", ["tracking.iters=11"])
    again = load_config(None, [f"{k}={v!r}" for k, v in []])
    assert config_to_dict(again) == config_to_dict(SLAMConfig())
    import yaml

    text = yaml.safe_dump(config_to_dict(cfg))
    path_cfg = yaml.safe_load(text)
    from stamics_warp.config import build_dataclass

    assert config_to_dict(build_dataclass(SLAMConfig, path_cfg)) == config_to_dict(cfg)


def test_bad_render_settings_are_config_errors():
    with pytest.raises(ConfigError, match="tile_size"):
        load_config("default", ["render.tile_size=0"])
    with pytest.raises(ConfigError, match="screen_dilation"):
        load_config("default", ["render.screen_dilation=-0.1"])


def test_binary_config_file_is_named(tmp_path):
    path = tmp_path / "binary.yaml"
    path.write_bytes(b"\xff\xfe\x00\x9c" * 8)
    with pytest.raises(ConfigError, match="binary.yaml: not a text"):
        load_config(str(path))
