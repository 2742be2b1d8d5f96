"""Segmentation input modes (rgb / depth / rgbd), the generic "object" class, the cheap-training
options, and domain-randomised rendering. Networks run at a tiny 128x96 input to stay fast."""
import json

import numpy as np
import pytest
import torch

from mrgpd import io
from mrgpd.config import Config, with_values
from mrgpd.errors import InputError
from mrgpd.geometry import CameraIntrinsics
from mrgpd.segmentation import GENERIC_CLASS
from mrgpd.segmentation.backbone import WSConv2d
from mrgpd.segmentation.datasets import Augment, SceneFolderSource, SegmentationDataset
from mrgpd.segmentation.inputs import channel_names, depth_channel, encode_input, normal_channels
from mrgpd.segmentation.maskrcnn import (SIZE_KEYS, MaskRCNNSegmenter, arch_from_config, build_maskrcnn,
                                         save_weights)
from mrgpd.segmentation.train import TrainOptions, adapt_state_dict, training_class_names
from mrgpd.torch_utils import autocast
from mrgpd.types import InstanceMasks, ObjectInfo, RGBDFrame

from test_segmentation import CLASSES, TINY_SEG, tiny_cfg  # the same tiny network settings


def make_frame(h=96, w=128, third_label="mug") -> RGBDFrame:
    """Camera 0.6 m above a table, looking straight down; three 10 cm tall boxes."""
    rng = np.random.default_rng(1)
    color = rng.integers(90, 110, (h, w, 3), dtype=np.uint8)
    depth = np.full((h, w), 0.6, np.float32)
    inst = np.zeros((h, w), np.uint16)
    objs = []
    for iid, (v0, v1, u0, u1), label, rgb in [(3, (10, 40, 10, 50), "box", (200, 30, 30)),
                                              (5, (50, 90, 70, 120), "mug", (30, 30, 200)),
                                              (6, (10, 40, 80, 110), third_label, (30, 200, 30))]:
        depth[v0:v1, u0:u1] = 0.5
        inst[v0:v1, u0:u1] = iid
        color[v0:v1, u0:u1] = rgb
        objs.append(ObjectInfo(iid, label, f"objects/{label}.obj", 1.0, np.eye(4)))
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[2, 3] = 0.6
    return RGBDFrame(color, depth, CameraIntrinsics(w, h, 110.0, 110.0, w / 2, h / 2), T, inst, objs, name="synthetic")


# ---- input encodings ---------------------------------------------------------------------------

def test_depth_channel_is_relative_to_the_median_and_holes_read_far():
    d = np.full((10, 10), 0.8, np.float32)
    d[:3] = 0.7
    d[9, 9] = 0.0
    ch = depth_channel(d, 0.25)
    assert ch[5, 5] == pytest.approx(0.5)                 # the median depth
    assert ch[0, 0] == pytest.approx(0.5 + 0.1 / 0.5)     # 10 cm nearer: brighter by 0.1 / (2 * 0.25)
    assert ch[9, 9] == 0.0
    np.testing.assert_allclose(depth_channel(d + 0.5, 0.25)[:9], ch[:9], atol=1e-6)  # a farther camera: same


def test_normals_of_a_tilted_plane_face_the_camera():
    H, W, f = 60, 80, 100.0
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    # plane z = 1 + 0.5 x (camera frame): depth along each ray solves z = 1 + 0.5 z (u - cx) / f
    z = 1.0 / (1.0 - 0.5 * (u - W / 2) / f)
    n = normal_channels(z.astype(np.float32), K)[5:-5, 5:-5] * 2 - 1
    expected = np.array([0.5, 0.0, -1.0]) / np.linalg.norm([0.5, 0.0, -1.0])
    np.testing.assert_allclose(n.reshape(-1, 3).mean(axis=0), expected, atol=1e-3)
    # a mirrored image (what the flip augmentation does, cx mirrored) mirrors the normal's x
    Km = K.copy()
    Km[0, 2] = W - 1 - K[0, 2]
    nm = normal_channels(np.ascontiguousarray(z[:, ::-1]).astype(np.float32), Km)[5:-5, 5:-5] * 2 - 1
    np.testing.assert_allclose(nm.reshape(-1, 3).mean(axis=0), expected * [-1, 1, 1], atol=1e-3)


def test_encode_input_channels_and_errors():
    frame = make_frame()
    K = frame.intrinsics.K
    assert encode_input(frame.color, None, None, "rgb", True, 0.25).shape == (3, 96, 128)
    assert encode_input(None, frame.depth_m, K, "depth", True, 0.25).shape == (4, 96, 128)
    assert encode_input(None, frame.depth_m, K, "depth", False, 0.25).shape == (1, 96, 128)
    x = encode_input(frame.color, frame.depth_m, K, "rgbd", True, 0.25)
    assert x.shape == (7, 96, 128) and x.dtype == torch.float32 and 0 <= float(x.min()) <= float(x.max()) <= 1
    assert channel_names("rgbd", False) == ["r", "g", "b", "depth"]
    with pytest.raises(InputError, match="depth"):
        encode_input(frame.color, None, K, "rgbd", True, 0.25)
    with pytest.raises(InputError, match="segmentation.input"):
        encode_input(frame.color, frame.depth_m, K, "thermal", True, 0.25)


# ---- every input mode: build, one training step, inference -------------------------------------

# One network per mode; the cheap-step options ride on the depth one.
MODES = [dict(input="rgb"),
         dict(input="depth", weight_std=True, channels_last=True, rpn_pre_nms_top_n_train=100,
              rpn_post_nms_top_n_train=50, rpn_batch_size_per_image=64, box_batch_size_per_image=32),
         dict(input="depth", depth_normals=False), dict(input="rgbd")]


@pytest.mark.parametrize("seg", MODES, ids=lambda s: "-".join(f"{k}={v}" for k, v in s.items()))
def test_every_input_mode_trains_a_step_and_segments(seg, tmp_path):
    cfg = tiny_cfg(score_thresh=0.0, **seg)
    io.write_scene(tmp_path / "d" / "s0", make_frame())
    arch = arch_from_config(cfg.segmentation)
    ds = SegmentationDataset([SceneFolderSource(tmp_path / "d", CLASSES + [GENERIC_CLASS])], 128, 96,
                             augment=Augment(), seed=1, input_mode=cfg.segmentation.input,
                             depth_normals=arch.get("depth_normals", False))
    image, target = ds[0]
    assert image.shape[0] == len(channel_names(cfg.segmentation.input, arch.get("depth_normals", False)))
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = build_maskrcnn(len(CLASSES) + 2, cfg.segmentation)
    assert model.backbone.body.stem.conv.in_channels == image.shape[0]
    if cfg.segmentation.weight_std:
        assert isinstance(model.backbone.body.stem.conv, WSConv2d)
        assert model.backbone.body.stem.conv.weight.is_contiguous(memory_format=torch.channels_last)
    model.train()
    with autocast(torch.device("cpu"), "fp32"):  # bf16 steps: test_segmentation's slow variants
        losses = model([image], [target])
    total = sum(v.float() for v in losses.values())
    assert torch.isfinite(total) and len(losses) == 5
    total.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    model.eval()
    out = MaskRCNNSegmenter(cfg, model=model, class_names=CLASSES + [GENERIC_CLASS]).segment(make_frame(72, 96))
    assert isinstance(out, InstanceMasks) and out.masks.shape[1:] == (72, 96) and len(out) > 0


def test_weights_record_their_input_and_refuse_another(tmp_path):
    cfg = tiny_cfg(input="depth")
    model = build_maskrcnn(len(CLASSES) + 1, cfg.segmentation)
    save_weights(tmp_path / "d.pt", model, CLASSES, arch_from_config(cfg.segmentation))
    seg = MaskRCNNSegmenter(cfg, weights=tmp_path / "d.pt")
    assert seg.input_mode == "depth" and seg.segment(make_frame()).masks.shape[1:] == (96, 128)
    with pytest.raises(InputError, match="segmentation.input=depth"):
        MaskRCNNSegmenter(tiny_cfg(), weights=tmp_path / "d.pt")
    with pytest.raises(InputError, match="segment_frames"):
        seg.segment_batch([make_frame().color])
    # a file from before input modes (no 'input' in its arch) is an rgb network (the size keys,
    # which came later, say what the tiny network is)
    rgb = build_maskrcnn(len(CLASSES) + 1, tiny_cfg().segmentation)
    size = {k: TINY_SEG[k] for k in SIZE_KEYS}
    save_weights(tmp_path / "old.pt", rgb, CLASSES,
                 {"norm": "group", "mask_head_channels": TINY_SEG["mask_head_channels"], "mask_head_layers": 4, **size})
    assert MaskRCNNSegmenter(tiny_cfg(), weights=tmp_path / "old.pt").input_mode == "rgb"
    with pytest.raises(InputError, match="segmentation.input=rgb"):
        MaskRCNNSegmenter(tiny_cfg(input="rgbd"), weights=tmp_path / "old.pt")


def test_shipped_weights_read_rgbd_with_the_generic_class():
    seg = MaskRCNNSegmenter(Config())
    assert seg.input_mode == "rgbd" and seg.class_names[-1] == GENERIC_CLASS
    assert seg.target_classes == seg.class_names[:-1]  # --target names the classes, never "object"
    assert arch_from_config(Config().segmentation)["input"] == "rgbd"


def test_a_file_whose_tensors_do_not_fit_its_arch_is_one_clear_error(tmp_path):
    """Weights of the tiny network written as if they were ResNet-50's (their arch without the
    size keys): an InputError naming the file, not a state_dict traceback."""
    rgb = build_maskrcnn(len(CLASSES) + 1, tiny_cfg().segmentation)
    save_weights(tmp_path / "w.pt", rgb, CLASSES,
                 {"norm": "group", "mask_head_channels": TINY_SEG["mask_head_channels"], "mask_head_layers": 4})
    with pytest.raises(InputError, match="w.pt: weights do not fit the network"):
        MaskRCNNSegmenter(tiny_cfg(), weights=tmp_path / "w.pt")


def test_network_size_keys_build_that_network_and_are_recorded():
    """backbone_depth 26 and width 32: two blocks a stage, stage widths 32..256 (x4 out), and the
    arch written with the weights carries exactly the keys that differ from ResNet-50's."""
    cfg = tiny_cfg(backbone_depth=26, backbone_width=32)
    model = build_maskrcnn(len(CLASSES) + 1, cfg.segmentation)
    body = model.backbone.body
    assert [len(s.blocks) for s in body.stages] == [2, 2, 2, 2] and body.stage_channels == (128, 256, 512, 1024)
    assert model.backbone.out_channels == 32 and model.roi_heads.box_head.fc7.out_features == 128
    arch = arch_from_config(cfg.segmentation)
    assert {k: arch[k] for k in SIZE_KEYS} == {"backbone_depth": 26, "backbone_width": 32, "fpn_channels": 32,
                                               "box_head_size": 128}
    with pytest.raises(InputError, match="backbone_depth must be one of"):
        build_maskrcnn(4, tiny_cfg(backbone_depth=18).segmentation)
    # GroupNorm's 32 groups: a width that doubles to 48, or a 33-channel head, is refused by key
    for key, value, culprit in (("backbone_width", 24, "48 channels"), ("mask_head_channels", 33, "33 channels"),
                                ("fpn_channels", 40, "40 channels")):
        with pytest.raises(InputError, match=f"segmentation.{key}: {culprit}"):
            build_maskrcnn(4, tiny_cfg(**{key: value}).segmentation)
    build_maskrcnn(4, tiny_cfg(norm="batch", backbone_width=24).segmentation)  # BatchNorm splits nothing


# ---- the generic class -------------------------------------------------------------------------

def test_unknown_shapes_are_trained_as_object(tmp_path):
    io.write_scene(tmp_path / "d" / "s0", make_frame(third_label="random_obj_042"))
    src = SceneFolderSource(tmp_path / "d", CLASSES + [GENERIC_CLASS])
    assert src.load(0).labels.tolist() == [1, 2, 3]
    with pytest.raises(InputError, match="not one of"):
        SceneFolderSource(tmp_path / "d", CLASSES).load(0)  # no generic class: still an error
    names = training_class_names(TrainOptions(data=[str(tmp_path / "d")]), Config())
    assert names[-1] == GENERIC_CLASS and names.count(GENERIC_CLASS) == 1 and len(names) > 1
    seg = MaskRCNNSegmenter(tiny_cfg(), model=build_maskrcnn(4, tiny_cfg().segmentation),
                            class_names=CLASSES + [GENERIC_CLASS])
    assert seg.target_classes == CLASSES


def test_adapt_rgb_weights_to_rgbd_with_the_generic_class():
    old_cfg, new_cfg = tiny_cfg(), tiny_cfg(input="rgbd")
    old = build_maskrcnn(len(CLASSES) + 1, old_cfg.segmentation).state_dict()
    new = build_maskrcnn(len(CLASSES) + 2, new_cfg.segmentation).state_dict()
    out = adapt_state_dict(new, old, arch_from_config(old_cfg.segmentation), arch_from_config(new_cfg.segmentation),
                           CLASSES, ["mug", "box", GENERIC_CLASS])
    w = out["backbone.body.stem.conv.weight"]
    assert w.shape[1] == 7 and torch.equal(w[:, :3], old["backbone.body.stem.conv.weight"]) and not w[:, 3:].any()
    cls = out["roi_heads.box_predictor.cls_score.weight"]
    old_cls = old["roi_heads.box_predictor.cls_score.weight"]
    assert torch.equal(cls[0], old_cls[0]) and torch.equal(cls[1], old_cls[2]) and torch.equal(cls[2], old_cls[1])
    assert torch.equal(cls[3], new["roi_heads.box_predictor.cls_score.weight"][3])  # the new class: fresh
    box = out["roi_heads.box_predictor.bbox_pred.weight"]
    assert torch.equal(box[4:8], old["roi_heads.box_predictor.bbox_pred.weight"][8:12])
    assert torch.equal(out["backbone.fpn.layer_blocks.0.0.weight"], old["backbone.fpn.layer_blocks.0.0.weight"])


def test_adapted_run_counts_its_steps_and_schedule_from_zero(tmp_path):
    """--adapt starts a new run: from a checkpoint at step 2, `--steps 1` trains one step of the
    rgbd network (warm-up learning rate of step 0), not 'nothing left to train'."""
    from mrgpd.segmentation.train import train_segmentation

    from mrgpd.segmentation.maskrcnn import save_weights

    io.write_scene(tmp_path / "d" / "s0", make_frame())
    rgb = build_maskrcnn(len(CLASSES) + 1, tiny_cfg().segmentation)
    save_weights(tmp_path / "rgb.pt", rgb, CLASSES, arch_from_config(tiny_cfg().segmentation), extra={"step": 2})
    cfg = with_values(tiny_cfg(input="rgbd"), {"train_seg.batch": 1, "train_seg.warmup": 4, "train_seg.lr": 1e-4,
                                               "train_seg.log_every": 1, "train_seg.checkpoint_every": 100})
    res = train_segmentation(TrainOptions(out=str(tmp_path / "rgbd"), steps=1, resume=str(tmp_path / "rgb.pt"),
                                          adapt=True, data=[str(tmp_path / "d")], class_names=CLASSES + [GENERIC_CLASS]),
                             cfg, progress=False)
    assert res["step"] == 1 and res["last_losses"]
    log = [json.loads(x) for x in (tmp_path / "rgbd" / "log.jsonl").read_text().splitlines()]
    assert log[0]["data"]["start_step"] == 0
    assert [r["lr"] for r in log if "lr" in r] == [pytest.approx(1e-4 / 4)]  # lr_factor(0, 4, 1) = 1/4


# ---- the training cache ------------------------------------------------------------------------

def test_training_cache_gives_the_same_items(tmp_path):
    io.write_scene(tmp_path / "d" / "s0", make_frame(144, 192))
    src = SceneFolderSource(tmp_path / "d", CLASSES + [GENERIC_CLASS])
    kw = dict(augment=Augment(), seed=2, input_mode="rgbd")
    plain = SegmentationDataset([src], 128, 96, **kw)
    cached = SegmentationDataset([src], 128, 96, cache_dir=tmp_path / "cache", **kw)
    for _ in range(2):  # the first read fills the cache, the second reads it
        a, b = plain[0], cached[0]
        assert torch.equal(a[0], b[0]) and all(torch.equal(a[1][k], b[1][k]) for k in a[1])
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 1


# ---- randomised rendering ----------------------------------------------------------------------

def _record(tmp_path, name, seed, randomize=True):
    from mrgpd.config import load_config
    from mrgpd.sim.record import record_scenes

    cfg = load_config(None, [f"render.randomize={str(randomize).lower()}", "camera.noise=gamma"])
    return record_scenes(tmp_path / name, 1, "packed", 2, seed, "train+random_train", cfg, progress=False)[0]


def test_randomised_rendering_is_reproducible_from_its_seed(tmp_path):
    a, b, c = (io.read_scene(_record(tmp_path, n, s)) for n, s in (("a", 4), ("b", 4), ("c", 5)))
    np.testing.assert_array_equal(a.color, b.color)
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
    np.testing.assert_array_equal(a.instances, b.instances)
    assert a.intrinsics == b.intrinsics
    assert not np.array_equal(a.color, c.color) and a.intrinsics != c.intrinsics
    info = json.loads((tmp_path / "a" / "scene_00000" / "sim.json").read_text())["render"]
    assert 380 <= info["fx"] <= 620 and 0.4 <= info["distance"] <= 1.2
    assert a.intrinsics.fx == pytest.approx(info["fx"])
    assert set(np.unique(a.instances)) - {0} == {o.instance_id for o in a.objects}  # distractors are background
    plain = io.read_scene(_record(tmp_path, "p", 4, randomize=False))
    assert plain.intrinsics.fx == Config().camera.fx  # off by default: the usual camera


def test_procedural_textures_are_varied_images():
    from mrgpd.sim.randomize import TEXTURE_KINDS, make_texture

    for k, kind in enumerate(TEXTURE_KINDS):
        t = make_texture(kind, 32, np.random.default_rng(k))
        assert t.shape == (32, 32, 3) and t.dtype == np.uint8 and t.std() > 3, kind
    with pytest.raises(InputError, match="texture kind"):
        make_texture("plaid", 32, np.random.default_rng(0))


def test_bad_render_setting_is_an_input_error():
    from mrgpd.config import load_config
    from mrgpd.sim.randomize import SceneRandomizer

    with pytest.raises(InputError, match="render.distance_range"):
        SceneRandomizer(load_config(None, ["render.distance_range=[1.0, 0.5]"]))


def test_mixed_arrangement_is_reproducible_and_keeps_its_objects(tmp_path):
    from mrgpd.config import load_config
    from mrgpd.sim.record import record_scenes

    cfg = load_config(None, ["render.randomize=true", "render.arrangement=mixed", "camera.noise=none"])
    a, b = (io.read_scene(record_scenes(tmp_path / n, 1, "packed", 3, 8, "train", cfg, progress=False)[0])
            for n in ("a", "b"))
    assert 1 <= len(a.objects) <= 3 and [o.label for o in a.objects] == [o.label for o in b.objects]
    np.testing.assert_array_equal(a.instances, b.instances)
    np.testing.assert_array_equal(a.color, b.color)
    assert json.loads((tmp_path / "a" / "scene_00000" / "sim.json").read_text())["arrangement"] == "mixed"
