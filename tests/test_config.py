"""Config files load into frozen dataclasses; unknown keys fail; defaults are defined once."""

from __future__ import annotations

import pytest

from hdmap.config import from_dict, packaged_config, read_toml
from hdmap.data.simulate.log import SimulationConfig
from hdmap.errors import ConfigError, MissingFileError
from hdmap.model.config import load_model_config


def test_packaged_simulation_config_equals_the_dataclass_defaults():
    path = packaged_config("simulation")
    assert from_dict(SimulationConfig, read_toml(path), str(path)) == SimulationConfig()


def test_overrides_win_and_none_is_ignored():
    config = from_dict(SimulationConfig, {"frames": 50, "world": {"grid_nodes": [3, 4]}}, "x",
                       frames=7, seed=None)
    assert config.frames == 7 and config.seed == 0 and config.world.grid_nodes == (3, 4)


def test_unknown_keys_are_rejected_with_the_file_name(tmp_path):
    path = tmp_path / "sim.toml"
    path.write_text("frames = 3\n[world]\ngrid = 4\n")
    with pytest.raises(ConfigError, match=r"sim.toml \[world\]: unknown keys \['grid'\]"):
        from_dict(SimulationConfig, read_toml(path), str(path))


def test_bad_toml_and_missing_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("frames = = 3")
    with pytest.raises(ConfigError, match="bad.toml: not valid TOML"):
        read_toml(path)
    with pytest.raises(MissingFileError, match="nope.toml"):
        read_toml(tmp_path / "nope.toml")


def test_invalid_values_are_config_errors():
    with pytest.raises(ConfigError, match="frames"):
        from_dict(SimulationConfig, {"frames": 0}, "x")


def test_scalar_values_of_another_type_are_refused_naming_the_source(tmp_path):
    path = tmp_path / "model.toml"
    path.write_text('[model]\nname = "m"\n\n[model.input]\nrectify = "false"\n')
    with pytest.raises(ConfigError, match=r"model\.toml \[input\]: rectify = 'false'; expected bool"):
        load_model_config(path)
    with pytest.raises(ConfigError, match="frames = 2.5; expected int"):
        from_dict(SimulationConfig, {"frames": 2.5}, "x")
    with pytest.raises(ConfigError, match="frames = True; expected int"):
        from_dict(SimulationConfig, {"frames": True}, "x")
    path.write_text('[model]\nname = "m"\n\n[model.input]\nfocal_px = 300\n')
    assert load_model_config(path).input.focal_px == 300  # an integer where a float is asked is fine
