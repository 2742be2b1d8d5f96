import dataclasses
from pathlib import Path

import pytest
import yaml

from mrgpd.config import Config, load_config, with_values
from mrgpd.errors import InputError

ROOT = Path(__file__).resolve().parents[1]


def test_default_yaml_matches_dataclass_defaults():
    with open(ROOT / "configs" / "default.yaml") as f:
        assert yaml.safe_load(f) == Config().to_dict()


def test_typed_overrides():
    cfg = load_config(None, ["candidates.num_samples=200", "screening.enabled=false", "camera.fx=600"])
    assert cfg.candidates.num_samples == 200 and cfg.screening.enabled is False
    assert isinstance(cfg.camera.fx, float) and cfg.camera.fx == 600.0
    # an optional number: null, or a number
    assert load_config(None, ["perception.table_height=0"]).perception.table_height == 0.0
    assert load_config(None, ["perception.table_height=null"]).perception.table_height is None
    # 1e-4 without a dot is a string to YAML 1.1; a number is meant, on the command line and in a file
    assert load_config(None, ["train_seg.lr=1e-4"]).train_seg.lr == 1e-4
    assert load_config(None, ["train_seg.lr=2.5E-3"]).train_seg.lr == 2.5e-3


@pytest.mark.parametrize("override, match", [
    ("candidates.num_samples=abc", "integer"),
    ("screening.enabled=yes please", "true or false"),
    ("nosuch.key=1", "unknown key 'nosuch'"),
    ("candidates.nosuch=1", "unknown key 'nosuch'"),
    ("candidates.num_samples", "KEY=VALUE"),
    ("candidates.num_samples=__import__('os')", "integer"),
    ("perception.table_height=low", "number"),
    ("train_seg.lr=1e-4x", "number"),
    ("train_seg.lr=e-4", "number"),
])
def test_bad_overrides(override, match):
    with pytest.raises(InputError, match=match):
        load_config(None, [override])


def test_file_and_save(tmp_path):
    (tmp_path / "c.yaml").write_text("candidates:\n  num_samples: 123\n")
    cfg = load_config(tmp_path / "c.yaml")
    assert cfg.candidates.num_samples == 123
    (tmp_path / "out.yaml").write_text(cfg.to_yaml())
    assert load_config(tmp_path / "out.yaml").candidates.num_samples == 123
    with pytest.raises(InputError, match="not found"):
        load_config(tmp_path / "none.yaml")


def test_a_config_is_frozen():
    cfg = load_config(None, [])
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.sim.objects = 3
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.gripper = "robotiq_2f85"
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.sim = cfg.sim


def test_with_values_returns_a_changed_copy():
    cfg = Config()
    new = with_values(cfg, {"sim.objects": 3, "screening.enabled": False, "gripper": "robotiq_2f85",
                            "camera.fx": 600, "perception.workspace_min": [-0.1, -0.1, -0.05]})
    assert new.sim.objects == 3 and new.screening.enabled is False and new.gripper == "robotiq_2f85"
    assert isinstance(new.camera.fx, float) and new.camera.fx == 600.0  # coerced as YAML values are
    assert new.perception.workspace_min == [-0.1, -0.1, -0.05]
    assert cfg == Config()                                  # the original is untouched
    assert new.candidates is cfg.candidates                 # sections not named are shared, not copied
    assert with_values(cfg, {}) == cfg


@pytest.mark.parametrize("values, match", [
    ({"sim.objects": "three"}, "my test: sim.objects: expected an integer"),
    ({"screening.enabled": "no"}, "my test: screening.enabled: expected true or false"),
    ({"sim.objects": -1}, "my test: sim.objects: must not be negative"),
    ({"camera.near": 3.0}, "my test: camera.near 3.0 must be below camera.far"),
    ({"sim.nosuch": 1}, "my test: sim: unknown key 'nosuch'"),
    ({"nosuch.key": 1}, "my test: unknown key 'nosuch'"),
    ({"sim": 1}, "my test: sim: expected a mapping"),
])
def test_with_values_refuses_a_bad_value_or_key(values, match):
    with pytest.raises(InputError, match=match):
        with_values(Config(), values, "my test")


@pytest.mark.parametrize("old, new", [
    ("sim.gripper", "gripper"),
    ("sim.pregrasp_offset", "candidates.approach_distance"),
    ("candidates.table_distance", "perception.table_distance"),
    ("candidates.table_min_fraction", "perception.table_min_fraction"),
    ("segmentation.plane_distance", "perception.table_distance"),
])
def test_a_moved_key_names_its_new_name(tmp_path, old, new):
    value = "panda" if old == "sim.gripper" else 0.01
    with pytest.raises(InputError) as e:
        load_config(None, [f"{old}={value}"])
    assert str(e.value) == f"--set {old}={value}: '{old}' is now '{new}'"
    section, key = old.split(".")
    (tmp_path / "old.yaml").write_text(f"{section}:\n  {key}: {value}\n")   # a config saved before the move
    with pytest.raises(InputError, match=f"old.yaml: '{old}' is now '{new}'"):
        load_config(tmp_path / "old.yaml")
    with pytest.raises(InputError, match=f"with_values: '{old}' is now '{new}'"):
        with_values(Config(), {old: value})
    assert load_config(None, [f"{new}={value}"])  # the new name takes the value


def test_gripper_is_a_top_level_key(tmp_path):
    assert Config().gripper == "panda" and Config().to_dict()["gripper"] == "panda"
    (tmp_path / "c.yaml").write_text("gripper: robotiq_2f85\n")
    cfg = load_config(tmp_path / "c.yaml", ["sim.objects=2"])
    assert cfg.gripper == "robotiq_2f85"
    (tmp_path / "saved.yaml").write_text(cfg.to_yaml())
    assert load_config(tmp_path / "saved.yaml") == cfg  # a saved config reads back as it was
    with pytest.raises(InputError, match="gripper: expected a string"):
        load_config(None, ["gripper=3"])


def test_precision_auto_is_bf16_only_where_the_cpu_has_it():
    import torch

    from mrgpd.torch_utils import autocast, resolve_precision

    cpu = torch.device("cpu")
    native = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    assert resolve_precision("auto", cpu) == ("bf16" if native else "fp32")
    assert resolve_precision("fp32", cpu) == "fp32" and resolve_precision("bf16", cpu) == "bf16"
    with autocast(cpu, "auto"):
        y = torch.nn.functional.linear(torch.ones(2, 3), torch.ones(4, 3))
    assert y.dtype == (torch.bfloat16 if native else torch.float32)
    with pytest.raises(InputError, match="runtime.precision"):
        resolve_precision("fp16", cpu)


def test_the_strict_protocol_is_a_preset_of_the_executor_keys_and_a_set_still_wins():
    cfg = load_config(None, ["sim.protocol=strict"])
    assert (cfg.sim.protocol, cfg.sim.approach_contact, cfg.sim.pregrasp_opening) == ("strict", "strict", "width")
    assert load_config(None, ["sim.protocol=strict", "sim.pregrasp_opening=full"]).sim.pregrasp_opening == "full"
    assert (Config().sim.approach_contact, Config().sim.pregrasp_opening) == ("stop", "full")
    with pytest.raises(InputError, match="expected one of mrgpd, giga, strict"):
        load_config(None, ["sim.protocol=lenient"])
