"""ONNX files derived without torch: weights read with numpy (mrgpd.pt_files) and put into the
graph templates (mrgpd.onnx_templates), giving torch's exporter's files byte for byte."""
import json
import os
import pickle
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from mrgpd import onnx_files, onnx_templates
from mrgpd.config import SegmentationConfig, with_values
from mrgpd.errors import InputError
from mrgpd.pt_files import read_pt
from mrgpd.scoring import default_weights_path
from mrgpd.scoring.cnn import LeNetScorerNet, save_weights as save_scorer
from mrgpd.scoring.cnn_export import cut_template as cut_scorer
from mrgpd.scoring.cnn_export import export_onnx as export_scorer
from mrgpd.scoring.cnn_onnx import EXPORT_VERSION as SCORER_VERSION
from mrgpd.scoring.cnn_onnx import derive_onnx as derive_scorer
from mrgpd.scoring.cnn_onnx import weights_structure as scorer_structure
from mrgpd.segmentation import SHIPPED_WEIGHTS
from mrgpd.segmentation.maskrcnn_export import export_onnx as export_maskrcnn
from mrgpd.segmentation.maskrcnn_onnx import EXPORT_VERSION, OnnxMaskRCNNSegmenter, baked_settings
from mrgpd.segmentation.maskrcnn_onnx import derive_onnx as derive_maskrcnn
from mrgpd.segmentation.maskrcnn_onnx import weights_structure

from test_onnx_backend import FP32, SCENE, tiny_ws  # noqa: F401  (a fixture)
from test_segmentation import make_frame

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("MRGPD_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache" / "onnx"


# ---- reading .pt files without torch ------------------------------------------------------

@pytest.mark.parametrize("path", [SHIPPED_WEIGHTS, default_weights_path(15)], ids=["maskrcnn", "scorer"])
def test_a_weights_file_reads_with_numpy_as_torch_reads_it(path):
    got = read_pt(path, "weights")
    want = torch.load(path, map_location="cpu", weights_only=True)
    assert set(got) == set(want) and got["format"] == want["format"]
    assert set(got["state_dict"]) == set(want["state_dict"])
    for k, v in want["state_dict"].items():
        a = got["state_dict"][k]
        assert a.shape == tuple(v.shape) and a.dtype == v.numpy().dtype, k
        assert np.array_equal(a, v.numpy()), k


def test_a_strided_tensor_in_a_weights_file_reads_as_its_values(tmp_path):
    base = torch.arange(24, dtype=torch.float32).reshape(4, 6)
    torch.save({"t": base.t(), "s": base[1:3, ::2], "e": torch.zeros(0, 3)}, tmp_path / "w.pt")
    got = read_pt(tmp_path / "w.pt", "weights")
    assert np.array_equal(got["t"], base.t().numpy()) and np.array_equal(got["s"], base[1:3, ::2].numpy())
    assert got["e"].shape == (0, 3)


class _Runs:
    def __reduce__(self):
        return (os.system, ("touch pwned",))


def test_a_broadcast_tensor_of_any_size_is_refused_not_allocated(tmp_path):
    torch.save({"w": torch.zeros(1).expand(10 ** 6, 10 ** 6)}, tmp_path / "w.pt")   # stride 0: 8 TB as an array
    with pytest.raises(InputError, match="more values than its storage"):
        read_pt(tmp_path / "w.pt", "weights")


def test_a_weights_file_that_names_a_function_is_refused_and_runs_nothing(tmp_path):
    path = tmp_path / "evil.pt"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("evil/data.pkl", pickle.dumps({"format": "mrgpd-scorer-1", "x": _Runs()}))
    match = r"evil.pt: not a weights file we can read \(UnpicklingError: it names posix\.system"
    with pytest.raises(InputError, match=match):
        read_pt(path, "weights")
    assert not (tmp_path / "pwned").exists() and not Path("pwned").exists()


@pytest.mark.parametrize("damage", ["truncated", "not a zip", "two pickles"])
def test_a_damaged_weights_file_is_a_one_line_error(tmp_path, damage):
    path = tmp_path / "w.pt"
    data = default_weights_path(15).read_bytes()
    if damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "not a zip":
        path.write_bytes(b"plain text")
    else:
        with zipfile.ZipFile(path, "w") as z:
            z.writestr("a/data.pkl", pickle.dumps({}))
            z.writestr("b/data.pkl", pickle.dumps({}))
    with pytest.raises(InputError, match="w.pt: not a weights file") as e:
        read_pt(path, "weights")
    assert "\n" not in str(e.value)


# ---- templates --------------------------------------------------------------------------

def test_the_shipped_mask_rcnn_derives_from_its_template_as_torch_exports_it(fresh_cache, tmp_path):
    """The shipped weights have a shipped template (no torch used to derive), and the file made
    from it is the exporter's, byte for byte."""
    seg = SegmentationConfig()
    key = onnx_templates.template_key("maskrcnn", EXPORT_VERSION, baked_settings(seg),
                                      weights_structure(read_pt(SHIPPED_WEIGHTS, "w")))
    assert onnx_templates.shipped_template("maskrcnn", key) is not None, "run scripts/onnx_templates.py"
    derived = derive_maskrcnn(SHIPPED_WEIGHTS, seg)
    assert not list((fresh_cache / "templates").iterdir())  # the shipped template served: none cut
    exported = export_maskrcnn(SHIPPED_WEIGHTS, tmp_path / "m.onnx", seg)
    assert derived.read_bytes() == exported.read_bytes()


@pytest.mark.parametrize("channels", [15, 3])
def test_the_shipped_scorers_derive_from_their_templates_as_torch_exports_them(fresh_cache, tmp_path, channels):
    weights = default_weights_path(channels)
    key = onnx_templates.template_key("scorer", SCORER_VERSION, {}, scorer_structure(read_pt(weights, "w")))
    assert onnx_templates.shipped_template("scorer", key) is not None, "run scripts/onnx_templates.py"
    derived = derive_scorer(weights)
    assert derived.read_bytes() == export_scorer(weights, tmp_path / "s.onnx").read_bytes()


def test_weights_of_a_new_structure_get_a_template_cut_once_into_the_cache(fresh_cache, tmp_path, tiny_ws):
    """A fresh network (its norms all ones, weight-standardised convolutions) has no shipped
    template: one is cut (with torch) into the cache, and the file filled from it runs as the
    torch-exported one. Other weights of that structure reuse it."""
    cfg, path = tiny_ws
    cfg = with_values(cfg, FP32)
    derived = derive_maskrcnn(path, cfg.segmentation)
    cut = list((fresh_cache / "templates").iterdir())
    assert len(cut) == 1 and cut[0].stat().st_size < 2e6
    frame = make_frame()
    got = OnnxMaskRCNNSegmenter(cfg, onnx_path=derived).segment(frame)
    want = OnnxMaskRCNNSegmenter(cfg, onnx_path=export_maskrcnn(path, tmp_path / "t.onnx", cfg.segmentation)).segment(
        frame)
    assert len(want) > 0 and got.labels == want.labels
    np.testing.assert_allclose(got.scores, want.scores, atol=1e-5)
    # Other weights of the same structure: the same template, no second cut.
    blob = torch.load(path, weights_only=True)
    blob["state_dict"] = {k: (v * 1.01 if v.is_floating_point() else v) for k, v in blob["state_dict"].items()}
    other = tmp_path / "other.pt"
    torch.save(blob, other)
    os.utime(cut[0], (1, 1))
    derive_maskrcnn(other, cfg.segmentation)
    assert list((fresh_cache / "templates").iterdir()) == cut and cut[0].stat().st_mtime == 1


def test_other_scorer_weights_fold_their_batchnorm_in_numpy_as_torch_folds_it(fresh_cache, tmp_path):
    torch.manual_seed(5)
    net = LeNetScorerNet(15, 60)
    with torch.no_grad():  # running statistics of a trained network, not the fresh 0 and 1
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    path = save_scorer(tmp_path / "s.pt", net.eval())
    derived = derive_scorer(path)
    assert not list((fresh_cache / "templates").iterdir())  # the shipped scorer's structure: its template
    exported = onnx.load(export_scorer(path, tmp_path / "s.onnx"))
    got = {i.name: onnx.numpy_helper.to_array(i) for i in onnx.load(derived).graph.initializer}
    for init in exported.graph.initializer:
        np.testing.assert_array_equal(got[init.name], onnx.numpy_helper.to_array(init), err_msg=init.name)


def _one_initializer_model(values: np.ndarray) -> onnx.ModelProto:
    init = onnx.numpy_helper.from_array(values.astype(np.float32), "w")
    node = onnx.helper.make_node("Add", ["x", "w"], ["y"])
    x, y = (onnx.helper.make_tensor_value_info(n, onnx.TensorProto.FLOAT, [3]) for n in "xy")
    graph = onnx.helper.make_graph([node], "g", [x], [y], [init])
    return onnx.helper.make_model(graph)


def test_a_template_needs_each_initializer_to_name_one_tensor(tmp_path):
    model = _one_initializer_model(np.ones(3))
    with pytest.raises(ValueError, match="w \\(3,\\): 2 tensors of the weights match it"):
        onnx_templates.make_template(model, {"a.weight": np.ones(3, np.float32), "b.weight": np.ones(3, np.float32)})
    with pytest.raises(ValueError, match="w \\(3,\\): 0 tensors"):   # a value the weights do not hold
        onnx_templates.make_template(model, {"a.weight": np.full(3, 2.0, np.float32)})
    state = {"a.weight": np.ones(3, np.float32), "b.weight": np.zeros(3, np.float32)}
    template = onnx_templates.make_template(model, state)
    assert len(template.graph.initializer[0].raw_data) == 0 and list(template.graph.initializer[0].dims) == [3]
    path = onnx_templates.save_template(template, tmp_path / "t.onnx")
    filled = onnx_templates.fill_template(path, {"a.weight": np.arange(3, dtype=np.float32)}, "w")
    filled = onnx.load_from_string(filled)
    assert np.array_equal(onnx.numpy_helper.to_array(filled.graph.initializer[0]), [0, 1, 2])
    assert onnx_templates.TEMPLATE_KEY not in {p.key for p in filled.metadata_props}
    # Cut from a fresh scorer (norms all ones, running statistics 0 and 1): distinct_state makes it cut.
    assert isinstance(cut_scorer(save_scorer(tmp_path / "s.pt", LeNetScorerNet(15, 60).eval())), onnx.ModelProto)


def test_weights_that_do_not_fit_their_template_are_a_one_line_error(fresh_cache, tmp_path):
    blob = torch.load(default_weights_path(15), weights_only=True)
    del blob["state_dict"]["classifier.4.weight"]
    torch.save(blob, tmp_path / "cut.pt")
    with pytest.raises(InputError, match="cut.pt: has no tensor 'classifier.4.weight'"):
        derive_scorer(tmp_path / "cut.pt")
    torch.save({"format": "something else", "state_dict": {}}, tmp_path / "foreign.pt")
    with pytest.raises(InputError, match="foreign.pt: not an mrgpd scorer weights file"):
        derive_scorer(tmp_path / "foreign.pt")
    assert not list(fresh_cache.glob("scorer-*.onnx"))


# ---- no torch installed ---------------------------------------------------------------------

NO_TORCH_INSTALLED = """
import json, sys
sys.modules["torch"] = None          # as if torch were not installed: `import torch` raises ImportError
sys.modules["torchvision"] = None
from mrgpd.cli import main
rc = main(sys.argv[1:])
print(json.dumps({"rc": rc}))
"""


def _without_torch(args, cache, tmp_path):
    env = dict(os.environ, MRGPD_CACHE=str(cache), OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-c", NO_TORCH_INSTALLED, *args], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)


def test_detect_derives_both_networks_and_plans_without_torch_installed(tmp_path):
    """An empty cache and no torch: detect derives the shipped networks' ONNX files from their
    templates and plans the shipped scene as it does with torch at hand (the same grasps)."""
    run = _without_torch(["detect", str(SCENE), "--json", str(tmp_path / "d.json")], tmp_path / "c1", tmp_path)
    assert run.returncode == 0 and json.loads(run.stdout.splitlines()[-1]) == {"rc": 0}, run.stderr[-2000:]
    assert sorted(p.name.split("-")[0] for p in (tmp_path / "c1" / "onnx").glob("*-*-*.onnx")
                  if "ort" not in p.name) == ["maskrcnn", "scorer"]
    from mrgpd.cli import main
    assert main(["detect", str(SCENE), "--json", str(tmp_path / "w.json")]) == 0
    got, want = json.loads((tmp_path / "d.json").read_text()), json.loads((tmp_path / "w.json").read_text())
    assert len(got["grasps"]) == 4 and got["grasps"] == want["grasps"]


def test_without_torch_weights_of_a_new_structure_and_training_are_one_line_errors(tmp_path, tiny_ws):
    cfg, path = tiny_ws
    run = _without_torch(["detect", str(SCENE), "--json", str(tmp_path / "d.json"), "--set",
                          f"segmentation.weights={path}"], tmp_path / "c2", tmp_path)
    assert run.returncode == 0 and json.loads(run.stdout.splitlines()[-1]) == {"rc": 2}
    err = run.stderr.strip().splitlines()
    assert len(err) == 1 and "no shipped ONNX template fits" in err[0] and "mrgpd[train]" in err[0], err
    run = _without_torch(["train-scorer", "--data", str(tmp_path)], tmp_path / "c2", tmp_path)
    assert run.returncode == 0 and json.loads(run.stdout.splitlines()[-1]) == {"rc": 2}, run.stderr[-2000:]
    err = run.stderr.strip().splitlines()
    assert len(err) == 1 and "needs torch" in err[0] and "mrgpd[train]" in err[0], err


def test_the_templates_are_small_and_packaged():
    files = sorted(onnx_templates.SHIPPED_TEMPLATES.glob("*.template.onnx"))
    assert len(files) == 3 and sum(f.stat().st_size for f in files) < 2e6
    toml = (REPO / "pyproject.toml").read_text()
    assert '"weights/templates/*.onnx"' in toml
    assert onnx_files.cache_dir().name == "onnx"
