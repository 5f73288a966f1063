"""appliance.config / appliance.base.settings: the example file, validation errors, paths, overrides, immutability."""

from __future__ import annotations

import dataclasses
import shutil
import typing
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


# -- non-finite numbers, every error at once, names checked at load ------------------------------


@pytest.mark.parametrize(
    ("yaml_text", "key", "message"),
    [
        (
            "spool: {directory: /srv/spool, poll_interval_s: .nan}",
            "spool.poll_interval_s",
            "nan is not a finite number",
        ),
        ("plc: {max_target_age_s: .nan}", "plc.max_target_age_s", "nan is not a finite number"),
        ("plc: {max_target_age_s: .inf}", "plc.max_target_age_s", "inf is not a finite number"),
        ("camera: {exposure_us: -.inf}", "camera.exposure_us", "-inf is not a finite number"),
    ],
)
def test_non_finite_number_is_refused_with_its_key(tmp_path: Path, yaml_text: str, key: str, message: str) -> None:
    # NaN compares false with every bound: a NaN poll interval never polls the spool again, a NaN age never expires.
    spool = "" if yaml_text.startswith("spool:") else "spool: {directory: /srv/spool}\n"
    path = tmp_path / "appliance.yaml"
    path.write_text(f"{spool}calibration: {{file: /srv/cal.yaml}}\n{yaml_text}\n", encoding="utf-8")
    err = raises_config_error(path, key)
    assert err.message == message
    assert str(err) == f"{path}: {key}: {message}"


def float_settings(cls: type[Any] = ApplianceConfig, prefix: str = "") -> dict[str, tuple[Any, list[str]]]:
    """Every setting holding floats -> (a non-finite value for it, the key paths that value is refused at)."""
    out: dict[str, tuple[Any, list[str]]] = {}
    for f in dataclasses.fields(cls):
        key, hint = f"{prefix}{f.name}", typing.get_type_hints(cls)[f.name]
        args = typing.get_args(hint)
        if dataclasses.is_dataclass(hint):
            out.update(float_settings(hint, f"{key}."))  # type: ignore[arg-type]
        elif hint is float or (float in args and typing.get_origin(hint) is not tuple):
            out[key] = (float("nan"), [key])
        elif typing.get_origin(hint) is tuple and args[1:] == (Ellipsis,) and args[0] is float:
            out[key] = ([1.0, float("inf")], [f"{key}[1]"])
        elif typing.get_origin(hint) is tuple and float in args:
            out[key] = ([float("-inf")] * len(args), [f"{key}[{i}]" for i in range(len(args))])
        else:
            assert "float" not in str(hint), f"{key}: {hint} needs a case here"
    return out


def test_every_float_setting_refuses_non_finite_numbers_all_reported_at_once(tmp_path: Path) -> None:
    settings = float_settings()
    assert {"spool.poll_interval_s", "plc.max_target_age_s", "locator.geometry.scale_range"} <= set(settings)
    data: dict[str, Any] = MINIMAL
    for key, (value, _keys) in settings.items():
        data = with_key(data, key, value)
    path = write_yaml(tmp_path, data)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    err = info.value
    expected = [k for _value, keys in settings.values() for k in keys]
    assert sorted(e.key for e in err.errors) == sorted(expected)
    assert all("is not a finite number" in e.message for e in err.errors)
    lines = str(err).splitlines()
    assert lines[0] == f"{path}: {len(expected)} configuration errors:"
    assert sorted(line.split(":")[0].strip() for line in lines[1:]) == sorted(expected)  # one line each, key first


def test_errors_of_every_kind_are_reported_together(tmp_path: Path) -> None:
    data = with_key(MINIMAL, "plc.modbus.prot", 502)
    data = with_key(data, "encoder.poll_hz", 0)
    data = with_key(data, "classes", {"gangue": "one", "coal": 2})
    data = with_key(data, "log_level", "info")
    data = with_key(data, "camera.width", 640)  # without height: a check across keys
    data = with_key(data, "locator.backend", "imsp")
    del data["spool"]
    path = write_yaml(tmp_path, data)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    got = {e.key: e.message for e in info.value.errors}
    assert set(got) == {
        "plc.modbus.prot", "encoder.poll_hz", "classes.gangue", "log_level", "spool.directory", "camera.width",
        "locator.backend",
    }  # fmt: skip
    assert got["log_level"].endswith("got 'info' (did you mean 'INFO'?)")
    assert got["spool.directory"] == "required key is missing"
    assert all(e.file == str(path) for e in info.value.errors)


def test_a_check_across_keys_is_left_out_when_one_of_its_keys_is_bad(tmp_path: Path) -> None:
    data = with_key(MINIMAL, "plc.modbus.reconnect_delay_s", float("nan"))
    data = with_key(data, "plc.modbus.reconnect_delay_max_s", 0.1)  # below the default 0.2 that stands in for NaN
    with pytest.raises(ConfigError) as info:
        load_config(write_yaml(tmp_path, data))
    assert [e.key for e in info.value.errors] == ["plc.modbus.reconnect_delay_s"]


MSRCR = "locator.imssp.msrcr"


def test_a_settings_class_own_check_is_reported_at_its_section_with_the_other_errors(tmp_path: Path) -> None:
    data = with_key(MINIMAL, f"{MSRCR}.weights", [0.5, 0.5])  # two weights for the three default sigmas
    data = with_key(data, "encoder.poll_hz", 0)
    path = write_yaml(tmp_path, data)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    got = {e.key: e.message for e in info.value.errors}
    assert set(got) == {MSRCR, "encoder.poll_hz"}
    assert got[MSRCR] == "need one weight per sigma, got (15.0, 80.0, 250.0) / (0.5, 0.5)"
    assert f"\n  {MSRCR}: need one weight per sigma" in str(info.value)
    assert all(e.file == str(path) for e in info.value.errors)


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"sigmas": [15.0, 80.0], "weights": [1.0]}, "need one weight per sigma, got (15.0, 80.0) / (1.0,)"),
        ({"sigmas": [], "weights": []}, "need one weight per sigma, got () / ()"),
        ({"sigmas": [0.0, 80.0], "weights": [0.5, 0.5]}, "sigmas must be > 0, got (0.0, 80.0)"),
        ({"lclip": 200.0, "hclip": 100.0}, "need 0 <= lclip < hclip <= 255, got 200.0, 100.0"),
    ],
)
def test_every_check_of_the_msrcr_settings_is_a_config_error_at_its_key(
    tmp_path: Path, values: dict[str, Any], message: str
) -> None:
    data = MINIMAL
    for name, value in values.items():
        data = with_key(data, f"{MSRCR}.{name}", value)
    err = raises_config_error(write_yaml(tmp_path, data), MSRCR)
    assert err.message == message


def test_a_settings_class_own_check_is_left_out_when_one_of_its_keys_is_bad(tmp_path: Path) -> None:
    data = with_key(MINIMAL, f"{MSRCR}.sigmas", "wide")  # refused: the default three sigmas stand in for it
    data = with_key(data, f"{MSRCR}.weights", [0.5, 0.5])
    with pytest.raises(ConfigError) as info:
        load_config(write_yaml(tmp_path, data))
    assert [e.key for e in info.value.errors] == [f"{MSRCR}.sigmas"]


def test_unknown_key_suggests_the_nearest(tmp_path: Path) -> None:
    err = raises_config_error(
        write_yaml(tmp_path, with_key(MINIMAL, "tracking.trigger_lin_mm", 3)), "tracking.trigger_lin_mm"
    )
    assert err.message.startswith("unknown key (did you mean 'trigger_line_mm'? valid keys here: ")
    err = raises_config_error(write_yaml(tmp_path, with_key(MINIMAL, "zzz", 1), "far.yaml"), "zzz")
    assert "did you mean" not in err.message and "valid keys here: calibration, camera" in err.message


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("locator.backend", "imsp",
         "unknown locator backend 'imsp' (did you mean 'imssp'? valid names: classical, imssp, superpoint+superglue)"),
        ("camera.backend", "file",
         "unknown camera backend 'file' (did you mean 'files'? valid names: aravis, files, v4l2)"),
        ("plc.backend", "modbustcp",
         "unknown PLC backend 'modbustcp' (did you mean 'modbus'? valid names: can, modbus)"),
        ("encoder.backend", "x", "unknown encoder backend 'x' (valid names: can, modbus)"),
        ("locator.delayed.inner", "clasical",
         "unknown locator backend 'clasical' (did you mean 'classical'? valid names: classical, imssp, "
         "superpoint+superglue)"),
    ],
)  # fmt: skip
def test_backend_names_are_checked_at_load(tmp_path: Path, key: str, value: str, message: str) -> None:
    err = raises_config_error(write_yaml(tmp_path, with_key(MINIMAL, key, value)), key)
    # The product's backends are listed; a test that imported the simulator has registered its own as well.
    head, _, names = message.partition("valid names: ")
    got_head, _, got_names = err.message.partition("valid names: ")
    assert got_head == head, err.message
    assert set(names.rstrip(")").split(", ")) <= set(got_names.rstrip(")").split(", ")), err.message


def test_matcher_names_of_the_backend_in_use_are_checked_against_its_manifest(tmp_path: Path) -> None:
    matchers = "lighterglue, lighterglue-belt-d4, lighterglue-d3, lighterglue-d4"
    key = "locator.imssp.onnx.matcher"
    err = raises_config_error(write_yaml(tmp_path, with_key(MINIMAL, key, "lighterglue-belt")), key)
    assert (
        err.message
        == f"unknown matcher model 'lighterglue-belt' (did you mean 'lighterglue-belt-d4'? valid names: {matchers})"
    )
    key = "locator.imssp.onnx.fallback_matcher"
    err = raises_config_error(write_yaml(tmp_path, with_key(MINIMAL, key, "lighterglue-belt-d4"), "same.yaml"), key)
    assert "is the matcher itself" in err.message
    key = "locator.superpoint_superglue.onnx.matcher"
    data = with_key(with_key(MINIMAL, key, "superglu"), "locator.backend", "superpoint+superglue")
    err = raises_config_error(write_yaml(tmp_path, data, "spsg.yaml"), key)
    assert "did you mean 'superglue'? valid names: superglue" in err.message
    # The classical backend uses no models: the imssp names are not looked up.
    data = with_key(with_key(MINIMAL, "locator.imssp.onnx.matcher", "nope"), "locator.backend", "classical")
    assert load_config(write_yaml(tmp_path, data, "classical.yaml")).locator.imssp.onnx.matcher == "nope"


def test_a_models_folder_without_manifest_is_refused_at_load(tmp_path: Path) -> None:
    key = "locator.imssp.onnx.models_dir"
    err = raises_config_error(write_yaml(tmp_path, with_key(MINIMAL, key, str(tmp_path / "none"))), key)
    assert "model manifest is missing" in err.message


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("spool: {directory: /s}\ncalibration: {file: /c}\nclasses: {gangue: " + "9" * 5000 + "}\n",
         "Exceeds the limit"),
        ("x: " + "[" * 20000 + "]" * 20000 + "\n", "not a usable YAML document: maximum recursion depth"),
        ("spool: {directory: /s}\ncalibration: {file: /c}\n1: 2\n", "1: unknown key"),
        ("spool: {directory: /s}\ncalibration: {file: /c}\nplc: {max_target_age_s: 1" + "0" * 400 + "}\n",
         "plc.max_target_age_s: an integer of about 401 digits is not a finite number"),
        ("spool: {directory: \"/s\\0x\"}\ncalibration: {file: /c}\n", "spool.directory: a path cannot hold a NUL"),
    ],
)  # fmt: skip
def test_hostile_yaml_gives_a_config_error(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "hostile.yaml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert message in str(info.value)


def test_a_file_that_is_not_yaml_is_refused_on_one_line_with_its_line_and_column(tmp_path: Path) -> None:
    path = tmp_path / "appliance.yaml"
    path.write_text("spool:\n  poll_interval_s: [0.1,\nplc: {}\n", encoding="utf-8")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    message = str(err.value)
    assert "\n" not in message and "not valid YAML" in message and "at line 4, column 1" in message, message
