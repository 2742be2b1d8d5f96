from pathlib import Path

import pytest
import yaml

from mrgpd.config import Config, load_config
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


@pytest.mark.parametrize("override, match", [
    ("candidates.num_samples=abc", "integer"),
    ("screening.enabled=yes please", "true or false"),
    ("nosuch.key=1", "unknown key 'nosuch'"),
    ("candidates.nosuch=1", "unknown key 'nosuch'"),
    ("candidates.num_samples", "KEY=VALUE"),
    ("candidates.num_samples=__import__('os')", "integer"),
    ("perception.table_height=low", "number"),
])
def test_bad_overrides(override, match):
    with pytest.raises(InputError, match=match):
        load_config(None, [override])


def test_file_and_save(tmp_path):
    (tmp_path / "c.yaml").write_text("candidates:\n  num_samples: 123\n")
    cfg = load_config(tmp_path / "c.yaml")
    assert cfg.candidates.num_samples == 123
    cfg.save(tmp_path / "out.yaml")
    assert load_config(tmp_path / "out.yaml").candidates.num_samples == 123
    with pytest.raises(InputError, match="not found"):
        load_config(tmp_path / "none.yaml")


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
