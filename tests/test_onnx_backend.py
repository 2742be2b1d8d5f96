"""The ONNX Runtime backend (`runtime.backend: onnx`): both networks exported from their .pt
weights, run without torch, and held to the torch backend (fp32) on the shipped scene."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torchvision.models.detection.roi_heads import paste_masks_in_image

from mrgpd import io, onnx_files
from mrgpd.config import Config, with_values
from mrgpd.errors import InputError
from mrgpd.geometry import CameraIntrinsics
from mrgpd.scoring import default_weights_path, load_scorer
from mrgpd.scoring.cnn import CNNScorer
from mrgpd.scoring.cnn_export import export_onnx as export_scorer
from mrgpd.scoring.cnn_onnx import EXPORT_VERSION as SCORER_EXPORT_VERSION
from mrgpd.scoring.cnn_onnx import OnnxCNNScorer
from mrgpd.segmentation import SHIPPED_WEIGHTS
from mrgpd.segmentation.backbone import PreActBottleneck, WSConv2d
from mrgpd.segmentation.detections import paste_masks
from mrgpd.segmentation.maskrcnn import MaskRCNNSegmenter, arch_from_config, build_maskrcnn, save_weights
from mrgpd.segmentation.maskrcnn_export import export_onnx as export_maskrcnn
from mrgpd.segmentation.maskrcnn_export import fold_weight_standardisation
from mrgpd.segmentation.maskrcnn_onnx import EXPORT_VERSION, OnnxMaskRCNNSegmenter, baked_settings
from mrgpd.types import RGBDFrame

from test_scoring import fixture_images, labelled_box_grasps
from test_segmentation import CLASSES, make_frame, tiny_cfg

REPO = Path(__file__).resolve().parents[1]
SCENE = REPO / "tests" / "fixtures" / "scene_packed"
FP32 = {"runtime.precision": "fp32", "runtime.threads": 1}


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A fresh MRGPD_CACHE for the module: the first ONNX run derives the shipped networks' files into it."""
    root = tmp_path_factory.mktemp("mrgpd_cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MRGPD_CACHE", str(root))
        yield root


@pytest.fixture(scope="module")
def scene():
    return io.read_scene(SCENE)


@pytest.fixture(scope="module")
def shipped_onnx(cache):
    """The ONNX Runtime segmenter on the shipped weights, its file derived into the cache."""
    return OnnxMaskRCNNSegmenter(with_values(Config(), {**FP32, "runtime.backend": "onnx"}))


@pytest.fixture(scope="module")
def shipped_torch():
    torch.set_num_threads(1)
    return MaskRCNNSegmenter(with_values(Config(), FP32))


def _ious(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array([(x & y).sum() / max((x | y).sum(), 1) for x, y in zip(a, b)])


# ---- Mask R-CNN -----------------------------------------------------------------------

def test_shipped_maskrcnn_on_onnx_runtime_matches_torch_on_the_shipped_scene(shipped_onnx, shipped_torch, scene,
                                                                          cache):
    assert shipped_onnx.onnx_path.parent == cache / "onnx" and shipped_onnx.onnx_path.is_file()
    got, want = shipped_onnx.segment(scene), shipped_torch.segment(scene)
    assert len(want) >= 3  # the packed scene's objects are found: the comparison is of real masks
    assert len(got) == len(want)
    assert got.labels == want.labels
    assert got.masks.shape == want.masks.shape == (len(want), *scene.shape)
    assert _ious(got.masks, want.masks).min() >= 0.99
    np.testing.assert_allclose(got.scores, want.scores, atol=1e-3)
    assert shipped_onnx.class_names == shipped_torch.class_names
    assert shipped_onnx.target_classes == shipped_torch.target_classes


def _flat_table(scene: RGBDFrame) -> RGBDFrame:
    """The scene's view of its bare table (world z = 0): a plane of depth and one grey."""
    K, T = scene.intrinsics.K, scene.T_world_camera
    H, W = scene.shape
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)  # z = 1: depth units
    t = -T[2, 3] / (rays @ T[:3, :3].T)[..., 2]
    color = np.full((H, W, 3), 128, np.uint8)
    return RGBDFrame(color, t.astype(np.float32), scene.intrinsics, T, name="flat_table")


def test_an_empty_scene_gives_zero_masks_without_error(shipped_onnx, shipped_torch, scene):
    frame = _flat_table(scene)
    boxes, _, _, probs = shipped_onnx.session.run(None, {"image": shipped_onnx._input(frame)})
    assert boxes.shape == (0, 4) and probs.shape == (0, 28, 28)  # the mask head did run on no RoIs
    masks = shipped_onnx.segment(frame)
    assert len(masks) == 0 and masks.masks.shape == (0, *scene.shape)
    assert len(shipped_torch.segment(frame)) == 0


def test_the_image_size_stays_dynamic(shipped_onnx, shipped_torch, scene):
    """A 320x240 frame (the network's own size: no resize) through the same exported file."""
    i = scene.intrinsics
    half = CameraIntrinsics(320, 240, i.fx / 2, i.fy / 2, i.cx / 2, i.cy / 2)
    small = RGBDFrame(scene.color[::2, ::2].copy(), scene.depth_m[::2, ::2].copy(), half, scene.T_world_camera,
                      name="half")
    got, want = shipped_onnx.segment(small), shipped_torch.segment(small)
    assert len(got) == len(want) >= 3 and got.masks.shape[1:] == (240, 320)
    assert got.labels == want.labels and _ious(got.masks, want.masks).min() >= 0.99


@pytest.fixture(scope="module")
def tiny_ws(tmp_path_factory):
    """An untrained tiny network with weight-standardised convolutions and non-zero skip gains."""
    torch.manual_seed(3)
    cfg = tiny_cfg(weight_std=True)
    model = build_maskrcnn(len(CLASSES) + 1, cfg.segmentation).eval()
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, PreActBottleneck):
                m.skip_gain.fill_(0.5)  # SkipInit starts at 0: every branch would be skipped
    path = tmp_path_factory.mktemp("tiny") / "tiny_ws.pt"
    save_weights(path, model, CLASSES, arch_from_config(cfg.segmentation))
    return cfg, path


def test_weight_standardisation_is_folded_into_plain_convolutions(tiny_ws):
    cfg, path = tiny_ws
    seg = MaskRCNNSegmenter(with_values(cfg, FP32), weights=path)
    x = torch.rand(1, 3, 96, 128)
    body = seg.model.backbone
    assert any(isinstance(m, WSConv2d) for m in body.modules())
    with torch.no_grad():
        want = body(x)
        fold_weight_standardisation(body)
        got = body(x)
    assert not any(isinstance(m, WSConv2d) for m in body.modules())
    for k in want:
        torch.testing.assert_close(got[k], want[k], rtol=1e-4, atol=1e-4)


def test_a_weight_standardised_network_exports_and_matches_torch(tiny_ws, tmp_path):
    cfg, path = tiny_ws
    cfg = with_values(cfg, FP32)
    onnx_path = export_maskrcnn(path, tmp_path / "tiny.onnx", cfg.segmentation)
    frame = make_frame()
    got = OnnxMaskRCNNSegmenter(cfg, onnx_path=onnx_path).segment(frame)
    want = MaskRCNNSegmenter(cfg, weights=path).segment(frame)
    assert len(want) > 0  # an untrained network still detects: there is something to compare
    assert len(got) == len(want) and got.labels == want.labels
    assert _ious(got.masks, want.masks).min() >= 0.99
    np.testing.assert_allclose(got.scores, want.scores, atol=1e-3)


def test_paste_masks_is_torchvisions_paste():
    rng = np.random.default_rng(0)
    probs = rng.random((6, 28, 28)).astype(np.float32)
    # inside, across every edge, tiny (under a pixel: w = 1) and fractional boxes
    boxes = np.array([[10.3, 20.7, 80.2, 60.9], [-5.0, -3.0, 30.0, 25.0], [100.0, 70.0, 140.0, 100.0],
                      [50.0, 50.0, 50.4, 50.3], [0.0, 0.0, 127.9, 95.9], [60.5, 10.25, 61.75, 90.0]], np.float32)
    want = paste_masks_in_image(torch.from_numpy(probs)[:, None], torch.from_numpy(boxes), (96, 128))[:, 0].numpy()
    got = paste_masks(probs, boxes, 96, 128)
    assert got.shape == want.shape == (6, 96, 128)
    np.testing.assert_allclose(got, want, atol=1e-5)
    assert paste_masks(np.zeros((0, 28, 28), np.float32), np.zeros((0, 4), np.float32), 96, 128).shape == (0, 96, 128)


def test_the_cache_key_follows_weights_and_baked_settings(cache, shipped_onnx, tmp_path):
    seg = Config().segmentation
    path = shipped_onnx.onnx_path
    assert onnx_files.derived_path("maskrcnn", SHIPPED_WEIGHTS, EXPORT_VERSION, baked_settings(seg)) == path
    other = with_values(Config(), {"segmentation.score_thresh": 0.3}).segmentation
    assert onnx_files.derived_path("maskrcnn", SHIPPED_WEIGHTS, EXPORT_VERSION, baked_settings(other)) != path
    assert onnx_files.derived_path("maskrcnn", SHIPPED_WEIGHTS, EXPORT_VERSION + 1, baked_settings(seg)) != path
    copy = tmp_path / "w.pt"
    data = SHIPPED_WEIGHTS.read_bytes()
    copy.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))  # one bit of another file: another key
    assert onnx_files.derived_path("maskrcnn", copy, EXPORT_VERSION, baked_settings(seg)) != path


def test_an_onnx_file_for_other_settings_or_another_network_is_refused(shipped_onnx, tmp_path):
    cfg = with_values(Config(), {**FP32, "runtime.backend": "onnx", "segmentation.score_thresh": 0.3})
    with pytest.raises(InputError, match="segmentation.score_thresh"):
        OnnxMaskRCNNSegmenter(cfg, onnx_path=shipped_onnx.onnx_path)
    scorer_file = export_scorer(default_weights_path(15), tmp_path / "scorer.onnx")
    with pytest.raises(InputError, match="not an mrgpd maskrcnn ONNX file"):
        OnnxMaskRCNNSegmenter(with_values(Config(), FP32), onnx_path=scorer_file)
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(InputError, match="not an ONNX model"):
        OnnxCNNScorer(default_weights_path(15), onnx_path=tmp_path / "junk.onnx")
    with pytest.raises(InputError, match="input=rgbd"):
        OnnxMaskRCNNSegmenter(with_values(Config(), {**FP32, "segmentation.input": "rgb"}),
                              onnx_path=shipped_onnx.onnx_path)


def test_a_link_in_the_cache_is_never_followed(tmp_path, monkeypatch):
    monkeypatch.setenv("MRGPD_CACHE", str(tmp_path / "c"))
    weights = default_weights_path(15)
    target = onnx_files.derived_path("scorer", weights, SCORER_EXPORT_VERSION, {})
    target.parent.mkdir(parents=True, exist_ok=True)   # the weights' digest record may have made it
    real = export_scorer(weights, tmp_path / "elsewhere.onnx")
    target.symlink_to(real)
    with pytest.raises(InputError, match="not a regular file"):
        OnnxCNNScorer(weights)
    target.unlink()
    assert OnnxCNNScorer(weights).onnx_path == target and target.is_file() and not target.is_symlink()


def test_the_mask_rcnn_opens_from_the_optimised_graph_kept_beside_its_file(shipped_onnx, scene, tmp_path):
    """The first session saved ORT's optimised graph beside the cached file; later ones open from it
    (the masks above were its), and a link in its place is refused, never followed."""
    optimised = onnx_files.optimised_path(shipped_onnx.onnx_path)
    assert optimised.is_file() and not optimised.is_symlink()
    assert not list(optimised.parent.glob(".opt-*"))  # the private folder ORT wrote in is gone
    again = OnnxMaskRCNNSegmenter(with_values(Config(), {**FP32, "runtime.backend": "onnx"}))
    np.testing.assert_array_equal(again.segment(scene).masks, shipped_onnx.segment(scene).masks)
    moved = tmp_path / "optimised.onnx"
    optimised.rename(moved)
    optimised.symlink_to(moved)
    try:
        with pytest.raises(InputError, match="not a regular file"):
            OnnxMaskRCNNSegmenter(with_values(Config(), {**FP32, "runtime.backend": "onnx"}))
    finally:
        optimised.unlink()
        moved.rename(optimised)


def test_the_onnx_backend_runs_fp32_on_the_cpu_only():
    for key, value in (("runtime.precision", "bf16"), ("runtime.device", "cuda")):
        with pytest.raises(InputError, match=key):
            OnnxCNNScorer(default_weights_path(15), **{key.split(".")[1]: value})
    with pytest.raises(InputError, match="runtime.backend"):
        with_values(Config(), {"runtime.backend": "tensorrt"})


# ---- scorer ---------------------------------------------------------------------------

@pytest.mark.parametrize("channels", [15, 3])
def test_the_scorer_on_onnx_runtime_matches_torch(cache, channels):
    cfg = with_values(Config(), {**FP32, "descriptors.channels": channels, "runtime.backend": "onnx"})
    grasps, labels = labelled_box_grasps()
    images = fixture_images(cfg, grasps)
    rng = np.random.default_rng(channels)
    noisy = np.clip(images.astype(np.int16) + rng.integers(-40, 41, images.shape), 0, 255).astype(np.uint8)
    batch = np.concatenate([images, noisy])
    ort_scorer = load_scorer(cfg)
    assert isinstance(ort_scorer, OnnxCNNScorer) and ort_scorer.onnx_path.parent == cache / "onnx"
    torch_scorer = CNNScorer(default_weights_path(channels), "fp32", "cpu", batch_size=7, cpu_threads=1)
    want = torch_scorer.score(batch)
    assert want.min() < 0.2 and want.max() > 0.8  # good and bad grasps: the outputs span the range
    for scorer in (ort_scorer, OnnxCNNScorer(default_weights_path(channels), batch_size=7, parallel=2)):
        np.testing.assert_allclose(scorer.score(batch), want, atol=1e-3)
        np.testing.assert_allclose(scorer.score(batch.astype(np.float32) / 255), want, atol=1e-3)
    assert ort_scorer.score(np.zeros((0, channels, 60, 60), np.uint8)).shape == (0,)
    with pytest.raises(InputError, match="expected images"):
        ort_scorer.score(np.zeros((2, 18 - channels, 60, 60), np.uint8))


# ---- no torch -------------------------------------------------------------------------

NO_TORCH = """
import json, sys
import numpy as np
from mrgpd import io
from mrgpd.config import Config, with_values
from mrgpd.scoring import load_scorer
from mrgpd.segmentation import load_segmenter
cfg = with_values(Config(), {"runtime.backend": "onnx", "runtime.threads": 1})
seg = load_segmenter(cfg)
masks = seg.segment(io.read_scene(sys.argv[1]))
scores = load_scorer(cfg).score(np.zeros((3, 15, 60, 60), np.uint8))
assert "torch" not in sys.modules, sorted(m for m in sys.modules if m.startswith("torch"))[:5]
print(json.dumps({"segmenter": type(seg).__name__, "labels": masks.labels, "scores": len(scores)}))
"""


def test_the_onnx_path_runs_without_importing_torch(cache, shipped_onnx, scene):
    load_scorer(with_values(Config(), {**FP32, "runtime.backend": "onnx"}))  # the scorer's file in the cache too
    env = dict(os.environ, MRGPD_CACHE=str(cache), OMP_NUM_THREADS="1")
    run = subprocess.run([sys.executable, "-c", NO_TORCH, str(SCENE)], cwd=REPO, env=env, capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out == {"segmenter": "OnnxMaskRCNNSegmenter", "labels": shipped_onnx.segment(scene).labels, "scores": 3}


NO_TORCH_CLI = """
import sys
from mrgpd.cli import main
rc = main(["detect", sys.argv[1], "--json", sys.argv[2]])
assert rc == 0, rc
assert "torch" not in sys.modules, sorted(m for m in sys.modules if m.startswith("torch"))[:5]
assert "onnx" not in sys.modules, "onnx (the templates' library, 1 s to import) imported with the files in the cache"
"""


def test_detect_by_default_runs_onnx_without_importing_torch(cache, shipped_onnx, tmp_path):
    """The default config's `mrgpd detect` (runtime.backend: onnx) plans the shipped scene with
    both networks on ONNX Runtime, and neither torch nor onnx is imported (the files are in the cache)."""
    assert Config().runtime.backend == "onnx"
    load_scorer(Config())  # the default scorer's file in the cache too
    env = dict(os.environ, MRGPD_CACHE=str(cache), OMP_NUM_THREADS="1")
    run = subprocess.run([sys.executable, "-c", NO_TORCH_CLI, str(SCENE), str(tmp_path / "d.json")], cwd=REPO,
                         env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    doc = json.loads((tmp_path / "d.json").read_text())
    assert len(doc["grasps"]) == 4


def test_the_weights_digest_is_remembered_by_the_files_stat_and_a_rewrite_is_hashed_anew(tmp_path, monkeypatch):
    monkeypatch.setenv("MRGPD_CACHE", str(tmp_path / "c"))
    weights = tmp_path / "w.pt"
    weights.write_bytes(b"first weights")
    assert onnx_files.weights_sha256(weights) == onnx_files.file_sha256(weights)
    record = onnx_files.cache_dir() / onnx_files.DIGESTS_FILE
    assert record.is_file()
    calls = []
    real = onnx_files.file_sha256
    monkeypatch.setattr(onnx_files, "file_sha256", lambda p: calls.append(p) or real(p))
    assert onnx_files.weights_sha256(weights) == real(weights) and calls == []   # remembered
    weights.write_bytes(b"other weights")           # same path, new content: a new stat key
    assert onnx_files.weights_sha256(weights) == real(weights) and len(calls) == 1
    assert len(__import__("json").loads(record.read_text())) == 1   # the old entry replaced
    # A foreign record is ignored and rewritten; a link in its place is never followed or replaced.
    record.write_text("[1, 2]")
    assert onnx_files.weights_sha256(weights) == real(weights)
    elsewhere = tmp_path / "elsewhere.json"
    elsewhere.write_text("{}")
    record.unlink()
    record.symlink_to(elsewhere)
    assert onnx_files.weights_sha256(weights) == real(weights)
    assert record.is_symlink() and elsewhere.read_text() == "{}"
    with pytest.raises(InputError, match="not found|no such"):
        onnx_files.weights_sha256(tmp_path / "missing.pt")
