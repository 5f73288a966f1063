"""appliance.config / appliance.base.settings: the example file, validation errors, paths, overrides, immutability."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import Any

import pytest
import yaml

from appliance.base.errors import ConfigError
from appliance.base.paths import REPO_ROOT
from appliance.base.settings import describe
from appliance.config import ApplianceConfig, load_config

EXAMPLE = REPO_ROOT / "config" / "appliance.example.yaml"
REGISTER_MAP = REPO_ROOT / "config" / "modbus_map.yaml"

MINIMAL = {"spool": {"directory": "/srv/spool"}, "calibration": {"file": "/srv/cal.yaml"}}


def write_yaml(tmp_path: Path, data: Any, name: str = "appliance.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


def with_key(data: dict[str, Any], dotted: str, value: Any) -> dict[str, Any]:
    """A deep copy of ``data`` with ``dotted`` set to ``value`` (intermediate mappings created)."""
    out = yaml.safe_load(yaml.safe_dump(data))
    node = out
    *parents, leaf = dotted.split(".")
    for part in parents:
        node = node.setdefault(part, {})
    node[leaf] = value
    return out


def raises_config_error(path: Path, key: str) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_config(path)
    err = info.value
    assert err.file == str(path)
    assert err.key == key
    assert path.name in str(err)
    if key:
        assert key in str(err)
    return err


# -- the example file --------------------------------------------------------------------------


def test_example_loads_with_its_values() -> None:
    cfg = load_config(EXAMPLE)
    assert isinstance(cfg, ApplianceConfig)
    assert cfg.spool.directory == Path("/var/lib/gangue/spool")
    assert cfg.encoder.modbus.host == "192.0.2.10"
    assert cfg.plc.modbus.retries == 2
    assert cfg.locator.geometry.scale_range == (0.25, 6.0)
    assert dict(cfg.classes) == {"gangue": 1, "coal": 2}
    # "register_map: modbus_map.yaml" is relative to config/, where the shipped map lives.
    assert cfg.encoder.modbus.register_map.resolve() == REGISTER_MAP.resolve()
    assert cfg.plc.modbus.register_map.resolve() == REGISTER_MAP.resolve()


def test_example_sets_every_key_explicitly() -> None:
    doc = yaml.safe_load(EXAMPLE.read_text(encoding="utf-8"))
    rows = describe(ApplianceConfig)
    keys = [row[0] for row in rows]
    # Sanity: describe walks nested sections and inherited fields.
    assert "plc.modbus.retries" in keys
    assert "plc.modbus.word_order" in keys
    assert "encoder.modbus.port" in keys
    assert "classes" in keys
    assert len(keys) == len(set(keys))
    missing = []
    for key in keys:
        node: Any = doc
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                missing.append(key)
                break
            node = node[part]
    assert missing == [], f"keys not set in {EXAMPLE.name}: {missing}"


def test_example_has_no_key_the_code_does_not_know() -> None:
    doc = yaml.safe_load(EXAMPLE.read_text(encoding="utf-8"))
    known = {row[0] for row in describe(ApplianceConfig)}

    def leaves(node: Any, prefix: str) -> list[str]:
        if isinstance(node, dict) and prefix not in known:
            return [leaf for k, v in node.items() for leaf in leaves(v, f"{prefix}.{k}" if prefix else k)]
        return [prefix]

    assert set(leaves(doc, "")) == known


def test_example_values_equal_the_documented_defaults_where_it_says_so() -> None:
    cfg = load_config(EXAMPLE)
    defaults = ApplianceConfig(spool=cfg.spool, calibration=cfg.calibration)
    assert cfg.tracking == defaults.tracking
    assert cfg.locator == defaults.locator


# -- errors name the file and the key ----------------------------------------------------------


def test_unknown_top_level_key(tmp_path: Path) -> None:
    path = write_yaml(tmp_path, {**MINIMAL, "spoool": {}})
    err = raises_config_error(path, "spoool")
    assert "unknown key" in err.message
    assert "spool" in err.message  # the valid keys are listed


def test_unknown_nested_key(tmp_path: Path) -> None:
    path = write_yaml(tmp_path, with_key(MINIMAL, "plc.modbus.prot", 502))
    err = raises_config_error(path, "plc.modbus.prot")
    assert "unknown key" in err.message
    assert "port" in err.message


def test_wrong_type(tmp_path: Path) -> None:
    path = write_yaml(tmp_path, with_key(MINIMAL, "plc.modbus.port", "abc"))
    err = raises_config_error(path, "plc.modbus.port")
    assert "integer" in err.message
    assert "'abc'" in err.message


def test_bool_is_not_a_number(tmp_path: Path) -> None:
    path = write_yaml(tmp_path, with_key(MINIMAL, "encoder.poll_hz", True))
    raises_config_error(path, "encoder.poll_hz")


def test_out_of_bounds(tmp_path: Path) -> None:
    path = write_yaml(tmp_path, with_key(MINIMAL, "encoder.poll_hz", 0))
    err = raises_config_error(path, "encoder.poll_hz")
    assert ">= 1" in err.message

    path = write_yaml(tmp_path, with_key(MINIMAL, "plc.modbus.port", 70000), "high.yaml")
    err = raises_config_error(path, "plc.modbus.port")
    assert "<= 65535" in err.message


def test_robust_fit_confidence_of_one_is_refused_before_opencv_sees_it(tmp_path: Path) -> None:
    # cv2.estimateAffinePartial2D asserts confidence < 1 (the similarity fallback): a service with 1 would
    # start and fail at its first refused homography.
    path = write_yaml(tmp_path, with_key(MINIMAL, "locator.geometry.confidence", 1.0))
    err = raises_config_error(path, "locator.geometry.confidence")
    assert "<= 0.999999999" in err.message


def test_bounds_accept_the_limits(tmp_path: Path) -> None:
    data = with_key(with_key(MINIMAL, "encoder.poll_hz", 1), "plc.modbus.port", 65535)
    cfg = load_config(write_yaml(tmp_path, data))
    assert cfg.encoder.poll_hz == 1.0
    assert isinstance(cfg.encoder.poll_hz, float)
    assert cfg.plc.modbus.port == 65535


def test_bad_literal(tmp_path: Path) -> None:
    path = write_yaml(tmp_path, with_key(MINIMAL, "encoder.modbus.word_order", "XYZW"))
    err = raises_config_error(path, "encoder.modbus.word_order")
    assert "'ABCD'" in err.message and "'CDAB'" in err.message and "'XYZW'" in err.message


def test_missing_required_key(tmp_path: Path) -> None:
    path = write_yaml(tmp_path, {"spool": {"poll_interval_s": 0.05}, "calibration": {"file": "cal.yaml"}})
    err = raises_config_error(path, "spool.directory")
    assert "required" in err.message


def test_missing_required_section(tmp_path: Path) -> None:
    path = write_yaml(tmp_path, {"calibration": {"file": "cal.yaml"}})
    raises_config_error(path, "spool.directory")


def test_tuple_length_and_cross_checks(tmp_path: Path) -> None:
    path = write_yaml(tmp_path, with_key(MINIMAL, "locator.geometry.scale_range", [0.5]))
    raises_config_error(path, "locator.geometry.scale_range")
    path = write_yaml(tmp_path, with_key(MINIMAL, "locator.geometry.scale_range", [2.0, 1.0]), "inv.yaml")
    raises_config_error(path, "locator.geometry.scale_range")
    path = write_yaml(tmp_path, with_key(MINIMAL, "classes", {"gangue": 70000}), "cls.yaml")
    raises_config_error(path, "classes.gangue")
    data = with_key(with_key(MINIMAL, "plc.modbus.reconnect_delay_s", 2.0), "plc.modbus.reconnect_delay_max_s", 1.0)
    raises_config_error(write_yaml(tmp_path, data, "backoff.yaml"), "plc.modbus.reconnect_delay_max_s")


def test_invalid_yaml(tmp_path: Path) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text("spool:\n  directory: [unclosed\n", encoding="utf-8")
    err = raises_config_error(path, "")
    assert "YAML" in err.message


def test_top_level_not_a_mapping(tmp_path: Path) -> None:
    path = tmp_path / "list.yaml"
    path.write_text("- a\n- b\n", encoding="utf-8")
    err = raises_config_error(path, "")
    assert "mapping" in err.message


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.yaml"
    err = raises_config_error(path, "")
    assert "cannot read" in err.message


def test_file_that_is_not_text(tmp_path: Path) -> None:
    path = tmp_path / "binary.yaml"
    path.write_bytes(b"spool:\n  directory: \xff\xfe\x00\x81\n")
    err = raises_config_error(path, "")
    assert "cannot read" in err.message


# -- paths, overrides, immutability -------------------------------------------------------------


def test_relative_paths_resolve_against_the_config_directory(tmp_path: Path) -> None:
    etc = tmp_path / "etc" / "gangue"
    etc.mkdir(parents=True)
    shutil.copy(REGISTER_MAP, etc / "plc_map.yaml")
    data = {
        "spool": {"directory": "spool"},
        "calibration": {"file": "calibration/sorting.yaml"},
        "plc": {"modbus": {"register_map": "plc_map.yaml"}},
        "encoder": {"modbus": {"register_map": "/abs/map.yaml"}},
    }
    cfg = load_config(write_yaml(etc, data))
    assert cfg.spool.directory == etc / "spool"
    assert cfg.calibration.file == etc / "calibration" / "sorting.yaml"
    assert cfg.plc.modbus.register_map == etc / "plc_map.yaml"
    assert cfg.plc.modbus.register_map.is_file()
    assert cfg.encoder.modbus.register_map == Path("/abs/map.yaml")


def test_default_register_map_is_the_shipped_one(tmp_path: Path) -> None:
    cfg = load_config(write_yaml(tmp_path, MINIMAL))
    assert cfg.plc.modbus.register_map == REGISTER_MAP
    assert cfg.plc.modbus.register_map.is_file()


def test_overrides_deep_merge(tmp_path: Path) -> None:
    data = with_key(with_key(MINIMAL, "plc.modbus.host", "10.0.0.5"), "plc.modbus.port", 1502)
    path = write_yaml(tmp_path, data)
    cfg = load_config(path, overrides={"plc": {"modbus": {"port": 5020}}, "log_level": "DEBUG"})
    assert cfg.plc.modbus.port == 5020
    assert cfg.plc.modbus.host == "10.0.0.5"  # sibling of the overridden key survives
    assert cfg.spool.directory == Path("/srv/spool")
    assert cfg.log_level == "DEBUG"
    # Overrides are validated like the file.
    with pytest.raises(ConfigError) as info:
        load_config(path, overrides={"plc": {"modbus": {"port": 0}}})
    assert info.value.key == "plc.modbus.port"


def test_loaded_config_is_frozen(tmp_path: Path) -> None:
    cfg = load_config(EXAMPLE)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.log_level = "DEBUG"  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.plc.modbus.port = 1  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.spool.directory = tmp_path  # type: ignore[misc]
    with pytest.raises(TypeError):
        cfg.classes["gangue"] = 5  # type: ignore[index]
    assert isinstance(cfg.locator.geometry.scale_range, tuple)
