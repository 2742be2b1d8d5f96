"""Segmentation: pre-activation backbone, Mask R-CNN segmenter, training, datasets, metrics,
oracle and geometric segmenters. Networks run at a tiny 128x96 input to stay fast."""
import dataclasses
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from mrgpd import io
from mrgpd.config import Config, with_values
from mrgpd.errors import InputError
from mrgpd.geometry import CameraIntrinsics, transform_points
from mrgpd.perception import depth_to_points
from mrgpd.segmentation import load_segmenter
from mrgpd.segmentation.backbone import PreActBottleneck, PreActResNet, PreActResNetFPN
from mrgpd.segmentation.datasets import CocoSource, SceneFolderSource, SegmentationDataset, Augment, collate
from mrgpd.segmentation.geometric import cluster_cloud
from mrgpd.segmentation.maskrcnn import SHIPPED_WEIGHTS, MaskRCNNSegmenter, build_maskrcnn, load_weights
from mrgpd.segmentation.metrics import evaluate_segmentation
from mrgpd.segmentation.oracle import OracleSegmenter
from mrgpd.segmentation.train import TrainOptions, train_segmentation
from mrgpd.torch_utils import autocast
from mrgpd.types import InstanceMasks, ObjectInfo, RGBDFrame

FIXTURES = Path(__file__).parent / "fixtures"
CLASSES = ["box", "mug"]


# Small images, training samples (proposals, RoIs, anchors) and a narrow mask head on few
# detections (an untrained network keeps up to max_detections, each through the mask head): the
# same code paths as the defaults, a fraction of their cost (test_commands passes them as --set).
# A small network of the same code (a ResNet-14 of a quarter the width, a 32-channel FPN and
# heads): the tests of training and inference mechanics run in seconds.
# The tests' tiny network reads colour (the shipped one reads rgbd): most tests feed it colour
# images; test_seg_inputs builds each input mode.
TINY_SEG = dict(input="rgb", input_width=128, input_height=96,
                rpn_pre_nms_top_n_train=200, rpn_post_nms_top_n_train=100, mask_head_channels=32, max_detections=10,
                rpn_batch_size_per_image=64, box_batch_size_per_image=64,
                backbone_depth=14, backbone_width=16, fpn_channels=32, box_head_size=128)


def tiny_cfg(**seg) -> Config:
    return with_values(Config(), {f"segmentation.{k}": v for k, v in {**TINY_SEG, **seg}.items()})


def make_frame(h=144, w=192, objects=True) -> RGBDFrame:
    """Camera 0.6 m above a table (z = 0), looking straight down; two 10 cm tall boxes."""
    rng = np.random.default_rng(1)
    color = rng.integers(90, 110, (h, w, 3), dtype=np.uint8)
    depth = np.full((h, w), 0.6, np.float32)
    inst = np.zeros((h, w), np.uint16)
    objs = []
    if objects:
        for iid, (v0, v1, u0, u1), label, rgb in [(3, (20, 60, 20, 70), "box", (200, 30, 30)),
                                                  (5, (80, 130, 110, 170), "mug", (30, 30, 200))]:
            depth[v0:v1, u0:u1] = 0.5
            inst[v0:v1, u0:u1] = iid
            color[v0:v1, u0:u1] = rgb
            objs.append(ObjectInfo(iid, label, f"objects/{label}.obj", 1.0, np.eye(4)))
    T_world_camera = np.eye(4)
    T_world_camera[:3, :3] = np.diag([1.0, -1.0, -1.0])  # optical z points down at the table
    T_world_camera[2, 3] = 0.6
    intr = CameraIntrinsics(w, h, 160.0, 160.0, w / 2, h / 2)
    return RGBDFrame(color, depth, intr, T_world_camera, inst, objs, name="synthetic")


# ---- backbone ----------------------------------------------------------------------------

def test_every_block_applies_norm_and_relu_before_each_conv():
    net = PreActResNet(norm="group")
    calls: list[tuple[PreActBottleneck, str, nn.Module]] = []
    blocks = [m for m in net.modules() if isinstance(m, PreActBottleneck)]
    assert len(blocks) == 3 + 4 + 6 + 3
    handles = []
    for b in blocks:
        for name, m in b.named_children():
            handles.append(m.register_forward_hook(
                lambda mod, inp, out, b=b, name=name: calls.append((b, name, inp[0], out))))
    net(torch.randn(1, 3, 64, 64))
    for h in handles:
        h.remove()
    for b in blocks:
        seq = [(n, i, o) for bb, n, i, o in calls if bb is b]
        names = [n for n, _, _ in seq]
        steps = [n for n in names if n != "shortcut"]
        assert steps == ["norm1", "relu", "conv1", "norm2", "relu", "conv2", "norm3", "relu", "conv3"]
        assert all(isinstance(getattr(b, f"norm{k}"), nn.GroupNorm) for k in (1, 2, 3))
        # each conv consumes exactly the output of the ReLU just before it
        main = [x for x in seq if x[0] != "shortcut"]
        for k in (2, 5, 8):
            assert main[k][1] is main[k - 1][2]
        if b.shortcut is not None:  # projection reads the pre-activated input (output of the first ReLU)
            sc_in = next(i for n, i, _ in seq if n == "shortcut")
            assert sc_in is seq[names.index("relu")][2]
    # projections only where the shape changes: the first block of each stage
    assert sum(b.shortcut is not None for b in blocks) == 4


def test_identity_shortcut_is_clean_and_stage_outputs_are_normalised():
    torch.manual_seed(0)
    block = PreActBottleneck(256, 64, 1, lambda c: nn.GroupNorm(32, c))
    assert block.shortcut is None
    nn.init.zeros_(block.conv3.weight)
    x = torch.randn(2, 256, 8, 8)
    assert torch.equal(block(x), x)  # nothing on the residual stream but the sum
    net = PreActResNet(norm="batch").eval()
    assert all(isinstance(s.out_norm, nn.BatchNorm2d) for s in net.stages)
    outs = net(torch.randn(1, 3, 64, 96))
    assert [o.shape[1] for o in outs] == [256, 512, 1024, 2048]
    assert [o.shape[2:] for o in outs] == [(16, 24), (8, 12), (4, 6), (2, 3)]
    assert all((o >= 0).all() for o in outs)  # each stage tap ends in ReLU


def test_fpn_levels_and_out_channels():
    fpn = PreActResNetFPN().eval()
    feats = fpn(torch.randn(1, 3, 96, 128))
    assert fpn.out_channels == 256
    assert list(feats) == ["0", "1", "2", "3", "pool"]
    assert [tuple(f.shape[2:]) for f in feats.values()] == [(24, 32), (12, 16), (6, 8), (3, 4), (2, 2)]


# ---- Mask R-CNN segmenter ------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_model():
    cfg = tiny_cfg(score_thresh=0.0)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = build_maskrcnn(len(CLASSES) + 1, cfg.segmentation)
    return model


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_segmenter_masks_at_input_resolution(tiny_model, precision):
    cfg = with_values(tiny_cfg(score_thresh=0.0), {"runtime.precision": precision})
    seg = MaskRCNNSegmenter(cfg, model=tiny_model, class_names=CLASSES)
    frame = make_frame(144, 192)
    out = seg.segment(frame)
    assert isinstance(out, InstanceMasks)
    assert out.masks.dtype == bool and out.masks.shape[1:] == (144, 192)
    assert len(out) > 0  # score threshold 0: an untrained net still proposes something
    assert out.instance_ids.tolist() == list(range(1, len(out) + 1))
    assert set(out.labels) <= set(CLASSES)
    assert np.all(np.diff(out.scores) <= 0) and out.scores.dtype == np.float64
    assert out.masks.sum(axis=0).max() <= 1  # exclusive masks: no pixel in two instances


def test_segmenter_empty_result_and_bad_input(tiny_model):
    seg = MaskRCNNSegmenter(tiny_cfg(), model=tiny_model, class_names=CLASSES)
    old, seg.model.roi_heads.score_thresh = seg.model.roi_heads.score_thresh, 1.01  # nothing can pass
    try:
        out = seg.segment(make_frame(96, 128))
    finally:
        seg.model.roi_heads.score_thresh = old
    assert out.masks.shape == (0, 96, 128) and out.labels == []
    with pytest.raises(InputError, match="uint8"):
        seg.segment_batch([np.zeros((10, 10), np.float32)])


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_training_step_finite_losses_with_and_without_objects(tiny_model, precision):
    tiny_model.train()
    image = torch.rand(3, 96, 128)
    masks = torch.zeros(1, 96, 128, dtype=torch.uint8)
    masks[0, 20:50, 30:80] = 1
    with_obj = {"boxes": torch.tensor([[30.0, 20.0, 80.0, 50.0]]), "labels": torch.tensor([2]), "masks": masks}
    empty = {"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.int64),
             "masks": torch.zeros(0, 96, 128, dtype=torch.uint8)}
    for target in (with_obj, empty):
        with autocast(torch.device("cpu"), precision):
            losses = tiny_model([image], [target])
        assert set(losses) == {"loss_classifier", "loss_box_reg", "loss_mask", "loss_objectness", "loss_rpn_box_reg"}
        total = sum(v.float() for v in losses.values())
        assert torch.isfinite(total)
        tiny_model.zero_grad()
        total.backward()
        assert all(torch.isfinite(p.grad).all() for p in tiny_model.parameters() if p.grad is not None)
    tiny_model.eval()


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_train_resume_export_load(tmp_path, precision):
    data = tmp_path / "data"
    io.write_scene(data / "s0", make_frame(96, 128))
    io.write_scene(data / "s1", make_frame(96, 128, objects=False))
    cfg = with_values(tiny_cfg(), {"runtime.precision": precision, "train_seg.batch": 1, "train_seg.val_scenes": 1,
                                   "train_seg.val_every": 100, "train_seg.checkpoint_every": 100,
                                   "train_seg.log_every": 1, "train_seg.warmup": 1})
    opts = TrainOptions(data=[str(data)], out=str(tmp_path / "run"), steps=1, val=[str(data)], class_names=CLASSES)
    res = train_segmentation(opts, cfg, progress=False)
    assert res["step"] == 1 and (tmp_path / "run" / "last.pt").exists()
    val = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines() if '"val"' in x]
    assert val and {"mask_ap", "precision", "recall"} <= set(val[0]["val"])
    # resume to step 2, then export fp16 weights and load them as the segmenter would
    opts.steps, opts.resume, opts.val = 2, str(tmp_path / "run" / "last.pt"), []
    opts.export = str(tmp_path / "w.pt")
    res = train_segmentation(opts, cfg, progress=False)
    assert res["step"] == 2
    lines = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    losses = [x for x in lines if "loss" in x]
    assert [x["step"] for x in losses] == [1, 2] and all(math.isfinite(x["loss"]) for x in losses)
    raw = torch.load(tmp_path / "w.pt", weights_only=True)
    assert raw["class_names"] == CLASSES
    assert all(v.dtype == torch.float16 for v in raw["state_dict"].values() if v.is_floating_point())
    assert all(v.dtype == torch.float32 for v in load_weights(tmp_path / "w.pt")["state_dict"].values()
               if v.is_floating_point())
    # export only, from the checkpoint, without data
    only = train_segmentation(TrainOptions(steps=0, resume=str(tmp_path / "run" / "last.pt"),
                                           export=str(tmp_path / "w2.pt"), out=str(tmp_path / "run2")), cfg)
    assert only["step"] == 2 and (tmp_path / "w2.pt").exists()
    seg = MaskRCNNSegmenter(cfg, weights=tmp_path / "w.pt")
    assert seg.class_names == CLASSES and seg.segment(make_frame(96, 128)).masks.shape[1:] == (96, 128)


def test_missing_weights_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="not found"):
        MaskRCNNSegmenter(tiny_cfg(), weights=tmp_path / "nope.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="bad.pt"):
        MaskRCNNSegmenter(tiny_cfg(), weights=tmp_path / "bad.pt")


# ---- datasets ------------------------------------------------------------------------------

def _write_coco_images(folder: Path) -> None:
    folder.mkdir()
    for name in ("img_a.png", "img_b.png"):
        cv2.imwrite(str(folder / name), np.full((24, 32, 3), 128, np.uint8))


def test_coco_fixture_polygons_rle_and_empty_images(tmp_path):
    _write_coco_images(tmp_path / "images")
    src = CocoSource(FIXTURES / "coco_tiny.json", tmp_path / "images")
    assert src.class_names == ["mug", "box"]  # categories sorted by id (3, 7)
    a, b = src.load(0), src.load(1)
    assert a.masks.shape == (3, 24, 32) and a.labels.tolist() == [1, 2, 2]  # crowd annotation skipped
    assert 70 <= a.masks[0].sum() <= 110 and a.masks[0][8, 9] and not a.masks[0][20, 20]   # polygon
    expected = np.zeros((24, 32), bool)
    expected[14:20, 18:28] = True
    np.testing.assert_array_equal(a.masks[1], expected)                                  # compressed RLE
    expected = np.zeros((24, 32), bool)
    expected[2:6, 24:30] = True
    np.testing.assert_array_equal(a.masks[2], expected)                                  # uncompressed RLE
    assert b.masks.shape == (0, 24, 32) and b.labels.shape == (0,)
    ds = SegmentationDataset([src], 64, 48, augment=Augment(), seed=3)
    image, target = ds[0]
    assert image.shape == (3, 48, 64) and image.dtype == torch.float32
    assert target["masks"].shape[1:] == (48, 64) and target["boxes"].shape == (len(target["labels"]), 4)
    assert torch.equal(ds[0][0], image)  # same seed and item: same augmentation
    images, targets = collate([ds[k] for k in range(2)])
    assert len(images) == 2 and any(len(t["labels"]) == 0 for t in targets)


def test_coco_errors(tmp_path):
    _write_coco_images(tmp_path / "images")
    with pytest.raises(InputError, match="not one of the training classes"):
        CocoSource(FIXTURES / "coco_tiny.json", tmp_path / "images", class_names=["box"])
    (tmp_path / "x.json").write_text('{"images": []}')
    with pytest.raises(InputError, match="annotations"):
        CocoSource(tmp_path / "x.json", tmp_path / "images")


def test_scene_dataset_boxes_match_masks(tmp_path):
    io.write_scene(tmp_path / "d" / "s0", make_frame(96, 128))
    src = SceneFolderSource(tmp_path / "d", CLASSES)
    ds = SegmentationDataset([src], 128, 96, augment=None)
    _, target = ds[0]
    assert target["labels"].tolist() == [1, 2]  # instance 3 is a box, 5 a mug
    # box: rows 20:60, cols 20:70; mug: rows 80:130, cols 110:170 clipped by the 96x128 image
    assert target["boxes"].tolist() == [[20.0, 20.0, 70.0, 60.0], [110.0, 80.0, 128.0, 96.0]]
    with pytest.raises(InputError, match="objects.json"):
        SceneFolderSource(tmp_path / "d", ["box"]).load(0)


# ---- oracle, geometric -----------------------------------------------------------------------

def test_oracle_reproduces_ground_truth():
    frame = make_frame()
    out = OracleSegmenter().segment(frame)
    assert out.instance_ids.tolist() == [3, 5] and out.labels == ["box", "mug"]
    np.testing.assert_array_equal(out.to_id_image(), frame.instances)
    frame.instances = None
    with pytest.raises(InputError, match="ground truth"):
        OracleSegmenter().segment(frame)


def test_geometric_segmenter_finds_the_two_boxes():
    frame = make_frame()
    cfg = with_values(Config(), {"segmentation.kind": "geometric", "perception.workspace_min": [-1, -1, -0.05],
                                 "perception.workspace_max": [1, 1, 1]})
    out = load_segmenter(cfg).segment(frame)
    assert len(out) == 2 and out.labels == ["object", "object"] and out.masks.shape[1:] == frame.shape
    gt = OracleSegmenter().segment(frame)
    for m in gt.masks:
        iou = (out.masks & m).sum(axis=(1, 2)) / (out.masks | m).sum(axis=(1, 2))
        assert iou.max() > 0.9


def test_cluster_cloud_on_a_bare_cloud():
    rng = np.random.default_rng(0)
    table = np.c_[rng.uniform(-0.2, 0.2, (4000, 2)), np.zeros(4000)]
    a = rng.normal([0.05, 0.0, 0.04], 0.01, (800, 3))
    b = rng.normal([-0.08, 0.05, 0.04], 0.01, (800, 3))
    pts = np.vstack([table, a, b, [[np.nan, 0, 0]]])
    cfg = Config()
    labels = cluster_cloud(pts, cfg.segmentation, cfg.perception.table_distance, up=np.array([0, 0, 1.0]))
    assert labels.shape == (len(pts),) and labels[-1] == -1
    assert np.mean(labels[:4000] == -1) > 0.99
    la, lb = np.bincount(labels[4000:4800][labels[4000:4800] >= 0]).argmax(), \
        np.bincount(labels[4800:5600][labels[4800:5600] >= 0]).argmax()
    assert la != lb and np.mean(labels[4000:4800] == la) > 0.9 and np.mean(labels[4800:5600] == lb) > 0.9
    assert (cluster_cloud(np.zeros((0, 3)), cfg.segmentation, cfg.perception.table_distance) == -1).all()


def test_a_wall_wider_than_the_opening_is_no_object():
    """A bin's wall (40 x 15 cm, 4 mm of noise) is no target once the gripper's opening (8 cm) is
    given; a plate 6 cm wide the jaw can close across, and a box-sized blob, stay objects."""
    rng = np.random.default_rng(1)
    table = np.c_[rng.uniform(-0.25, 0.25, (6000, 2)), np.zeros(6000)]
    wall = np.c_[rng.uniform(-0.2, 0.2, 8000), 0.18 + rng.uniform(-0.002, 0.002, 8000), rng.uniform(0, 0.15, 8000)]
    plate = np.c_[rng.uniform(-0.15, -0.09, 3000), -0.1 + rng.uniform(-0.002, 0.002, 3000), rng.uniform(0, 0.12, 3000)]
    blob = rng.normal([0.08, 0.0, 0.04], 0.01, (800, 3))
    pts = np.vstack([table, wall, plate, blob])
    parts = np.repeat([0, 1, 2, 3], [len(table), len(wall), len(plate), len(blob)])
    cfg = Config()
    up = np.array([0, 0, 1.0])

    def objects(wall_extent):
        labels = cluster_cloud(pts, cfg.segmentation, cfg.perception.table_distance, up=up,
                               wall_extent=wall_extent)
        # each part is an object when most of its points carry one cluster label
        return [np.mean(labels[parts == k] >= 0) > 0.8 and len(np.unique(labels[(parts == k) & (labels >= 0)])) == 1
                for k in (1, 2, 3)]

    assert objects(0.0) == [True, True, True]
    assert objects(0.08) == [False, True, True]
    # the wall lies within 1 cm of one plane: with a thickness test of 1 mm it is no wall
    cfg = with_values(cfg, {"segmentation.wall_thickness": 0.001})
    assert objects(0.08) == [True, True, True]
    # laid flat (a level 40 x 15 cm slab 5 cm above the table) it is the top of an object
    pts[parts == 1] = np.c_[pts[parts == 1][:, 0], pts[parts == 1][:, 2] + 0.03, 0.05 + pts[parts == 1][:, 1] - 0.18]
    cfg = Config()
    assert objects(0.08) == [True, True, True]


def test_the_phoxi_bins_front_wall_is_no_object(shared_file):
    """In the real PhoXi bin frame the bin's front wall stands at world y < -0.125 m (measured on
    the frame: 37 x 15 cm, all background in its instances.png); the geometric segmenter makes it
    an object only when the wall rule is off."""
    frame = io.read_scene(shared_file("real/frames/gqcnn_phoxi_fcgqcnn_0"))
    points_camera, pixel_index = depth_to_points(frame)
    y_world = transform_points(frame.T_world_camera, points_camera)[:, 1]

    def wall_masks(thickness):
        cfg = with_values(Config(), {"segmentation.kind": "geometric", "segmentation.wall_thickness": thickness})
        masks = load_segmenter(cfg).segment(frame)
        on = masks.masks.reshape(len(masks), -1)[:, pixel_index]
        return int(sum(np.mean(y_world[m] < -0.125) > 0.5 for m in on))

    assert wall_masks(0.0) == 1
    assert wall_masks(0.01) == 0


# ---- metrics ------------------------------------------------------------------------------------

def test_metrics_perfect_missing_and_wrong_class():
    gt = OracleSegmenter().segment(make_frame())
    perfect = evaluate_segmentation([gt], [gt], CLASSES)
    assert perfect["mask_ap"] == pytest.approx(1.0) and perfect["mask_ap50"] == pytest.approx(1.0)
    assert perfect["precision"] == 1.0 and perfect["recall"] == 1.0 and perfect["class_accuracy"] == 1.0
    assert set(perfect["per_class_ap"]) == set(CLASSES)
    one = InstanceMasks(gt.masks[:1], [1], ["box"], [0.9])
    half = evaluate_segmentation([one], [gt], CLASSES)
    assert half["precision"] == 1.0 and half["recall"] == 0.5 and half["per_class_ap"]["mug"] == 0.0
    swapped = InstanceMasks(gt.masks, [1, 2], ["mug", "box"], [0.9, 0.8])
    wrong = evaluate_segmentation([swapped], [gt], CLASSES)
    assert wrong["recall"] == 0.0 and wrong["class_accuracy"] == 0.0 and wrong["agnostic_recall"] == 1.0
    unseen = InstanceMasks(gt.masks, [1, 2], ["object", "object"], [1, 1])
    u = evaluate_segmentation([gt], [unseen], CLASSES)
    assert u["agnostic_recall"] == 1.0 and u["mask_ap"] is None and u["agnostic_mask_ap"] == pytest.approx(1.0)
    # No ground truth of a known class (unseen objects, a real frame's instances.png): nothing
    # class-aware can be judged, so those figures are None, not 0.
    assert u["precision"] is None and u["recall"] is None and u["class_accuracy"] is None
    assert u["agnostic_precision"] == 1.0
    json.dumps(u)  # no NaN, JSON-safe


def _rect(rows, cols, shape=(40, 40)) -> np.ndarray:
    m = np.zeros(shape, bool)
    m[rows[0]:rows[1], cols[0]:cols[1]] = True
    return m


def _masks(masks, labels, scores) -> InstanceMasks:
    return InstanceMasks(np.stack(masks), np.arange(1, len(masks) + 1), labels, scores)


# COCO AP by hand (pycocotools' COCOeval): for each IoU threshold t in 0.50, 0.55, ..., 0.95
# (a match needs IoU >= t), detections pooled over the images in descending score give a
# precision-recall curve; precision is made non-increasing from the right and read at the 101
# recalls 0, 0.01, ..., 1 (0 beyond the last recall reached); AP is the mean over the 101
# recalls and the 10 thresholds, then over the classes present in the ground truth.

def test_metrics_with_a_false_positive_ranked_above_and_below_the_true_one():
    box = _rect((0, 10), (0, 10))
    gt = _masks([box], ["box"], [1.0])
    stray = _rect((20, 30), (20, 30))           # overlaps nothing
    # FP (0.9) before TP (0.8): at every threshold the PR curve is (recall 0, precision 0),
    # (1, 1/2); made non-increasing it is 1/2 at every recall from 0 to 1: AP = 1/2.
    first = evaluate_segmentation([_masks([stray, box], ["box", "box"], [0.9, 0.8])], [gt], CLASSES)
    assert first["mask_ap"] == pytest.approx(0.5) and first["mask_ap50"] == pytest.approx(0.5)
    assert first["precision"] == 0.5 and first["recall"] == 1.0       # 1 match of 2 predictions, 1 object
    assert first["per_class_ap"] == {"box": pytest.approx(0.5)}        # mug absent from the ground truth
    # TP first: precision 1 up to recall 1, so AP = 1; precision and recall do not see the order.
    second = evaluate_segmentation([_masks([stray, box], ["box", "box"], [0.8, 0.9])], [gt], CLASSES)
    assert second["mask_ap"] == pytest.approx(1.0) and second["precision"] == 0.5 and second["recall"] == 1.0


def test_metrics_with_partial_overlaps_between_ap_thresholds():
    box, mug = _rect((0, 10), (0, 10)), _rect((20, 30), (20, 30))   # 100 pixels each
    gt = _masks([box, mug], ["box", "mug"], [1, 1])
    box_pred = _rect((0, 8), (0, 9))                                # 72 pixels inside: IoU 0.72
    mug_pred = _rect((20, 26), (20, 30)) | _rect((26, 27), (20, 22))  # 62 pixels inside: IoU 0.62
    m = evaluate_segmentation([_masks([box_pred, mug_pred], ["box", "mug"], [0.9, 0.8])], [gt], CLASSES)
    # IoU 0.72 matches at 0.50 .. 0.70 (5 of 10 thresholds), 0.62 at 0.50 .. 0.60 (3 of 10).
    assert m["per_class_ap"] == {"box": pytest.approx(0.5), "mug": pytest.approx(0.3)}
    assert m["mask_ap"] == pytest.approx(0.4) and m["mask_ap50"] == pytest.approx(1.0)
    # Class-agnostic, the two objects share one curve: at 0.50 .. 0.60 both match (AP 1); at
    # 0.65 and 0.70 only the box (0.9) does, then the mug's prediction is a false positive, so
    # recalls 0 .. 0.50 read precision 1 (51/101); above 0.70 nothing matches.
    assert m["agnostic_mask_ap"] == pytest.approx((3 * 1 + 2 * 51 / 101) / 10)
    assert m["precision"] == 1.0 and m["recall"] == 1.0 and m["class_accuracy"] == 1.0
    # Under IoU 0.5 it is no match: 48 of 100 pixels.
    low = evaluate_segmentation([_masks([_rect((0, 6), (0, 8))], ["box"], [0.9])], [gt], CLASSES)
    assert low["precision"] == 0.0 and low["recall"] == 0.0 and low["mask_ap50"] == 0.0


def test_metrics_pool_detections_over_scenes():
    a, b = _rect((0, 10), (0, 10)), _rect((5, 15), (20, 30))
    stray = _rect((30, 38), (30, 38))
    gt = [_masks([a], ["box"], [1]), _masks([b], ["box"], [1])]
    pred = [_masks([a], ["box"], [0.9]),                                  # scene 1: TP 0.9
            _masks([stray, b], ["box", "box"], [0.8, 0.7])]               # scene 2: FP 0.8, TP 0.7
    m = evaluate_segmentation(pred, gt, CLASSES)
    # Pooled: TP .9, FP .8, TP .7 over 2 objects: recall .5 .5 1, precision 1 .5 2/3, made
    # non-increasing 1 2/3 2/3. Recalls 0 .. 0.50 (51 of the 101) read 1, the other 50 read 2/3;
    # every IoU is 1, so all thresholds agree. (Averaging the scenes instead would give 0.75.)
    assert m["mask_ap"] == pytest.approx((51 + 50 * 2 / 3) / 101) and m["mask_ap50"] == pytest.approx(m["mask_ap"])
    assert m["precision"] == pytest.approx(2 / 3) and m["recall"] == 1.0
    assert (m["images"], m["gt_instances"], m["pred_instances"]) == (2, 2, 3)


# ---- shipped weights ---------------------------------------------------------------------------

SHIPPED_SCENE = FIXTURES / "scene_packed"  # test-split instances of the trained classes


# What the shipped weights find on this scene (4 objects) at the default 0.5 score threshold.
# The rgb network before them found all 4 with the right class at IoU 0.86-0.93. The rgbd
# network (issue 14: real-frame class-agnostic recall 0.43 -> 0.80, held-out class accuracy up)
# finds all 4 at IoU 0.89-0.94 but calls both mugs "cylinder" (scores 0.998 and 1.00): a class
# it has still to learn here, not a loading fault. Raise the floors as the weights improve.
SHIPPED_FLOOR_FOUND = 4          # ground-truth objects matched at IoU >= 0.5
SHIPPED_FLOOR_RIGHT_CLASS = 2    # of those, with the right class
SHIPPED_FLOOR_IOU = 0.7          # every match at least this


def shipped_weights_matches(precision: str) -> tuple[list[tuple[str, str, float]], InstanceMasks]:
    """(ground-truth label, predicted label, IoU) of each object of the shipped scene that the
    shipped network finds at IoU >= 0.5 (best-IoU prediction, one-to-one), and its masks."""
    assert SHIPPED_WEIGHTS.exists(), "the shipped Mask R-CNN weights are part of the package"
    frame = io.read_scene(SHIPPED_SCENE)
    seg = MaskRCNNSegmenter(with_values(Config(), {"runtime.precision": precision}))
    assert seg.class_names[:4] == ["box", "cylinder", "bottle", "mug"] and "prism" in seg.class_names
    pred = seg.segment(frame)
    assert pred.masks.shape[1:] == frame.shape and pred.masks.sum(axis=0).max() <= 1
    found, used = [], set()
    for iid in np.unique(frame.instances[frame.instances > 0]):
        truth = frame.instances == iid
        label = next(o.label for o in frame.objects if o.instance_id == iid)
        # IoU counted by hand from the instance image, not by the metrics module.
        iou = [(pred.masks[k] & truth).sum() / (pred.masks[k] | truth).sum() for k in range(len(pred))]
        k = int(np.argmax(iou)) if iou else -1
        if k >= 0 and iou[k] >= 0.5 and k not in used:
            used.add(k)
            found.append((label, pred.labels[k], float(iou[k])))
    return found, pred


def test_shipped_maskrcnn_finds_the_floor_of_objects_on_the_shipped_scene():
    """The default segmenter's weights load and run, at fp32 (bf16 autocast is emulated on CPUs
    without AVX512-BF16 and takes minutes there: the default-precision run is the slow test below)."""
    found, pred = shipped_weights_matches("fp32")
    assert len(found) >= SHIPPED_FLOOR_FOUND, found
    assert sum(g == p for g, p, _ in found) >= SHIPPED_FLOOR_RIGHT_CLASS, found
    assert all(iou > SHIPPED_FLOOR_IOU for _, _, iou in found), found
    assert all(0.5 < s <= 1.0 for s in pred.scores)


@pytest.mark.slow
def test_shipped_maskrcnn_at_the_default_precision_finds_the_same_floor():
    found, _ = shipped_weights_matches(Config().runtime.precision)
    assert len(found) >= SHIPPED_FLOOR_FOUND, found
    assert sum(g == p for g, p, _ in found) >= SHIPPED_FLOOR_RIGHT_CLASS, found


def test_weights_file_inference_matches_the_training_model(tiny_model, tmp_path):
    """Loaded weights keep conv/linear parameters in bf16 for speed where the precision is bf16
    (runtime.precision auto resolves to it only on hardware with native bf16); results must not
    change."""
    from mrgpd.segmentation.maskrcnn import arch_from_config, save_weights
    from mrgpd.torch_utils import resolve_precision

    cfg = tiny_cfg(score_thresh=0.0)
    save_weights(tmp_path / "w.pt", tiny_model, CLASSES, arch_from_config(cfg.segmentation))
    loaded = MaskRCNNSegmenter(cfg, weights=tmp_path / "w.pt")
    bf16 = resolve_precision(cfg.runtime.precision, torch.device("cpu")) == "bf16"
    assert loaded.model.backbone.body.stem.conv.weight.dtype == (torch.bfloat16 if bf16 else torch.float32)
    a = loaded.segment(make_frame(96, 128))
    tiny_model.half().float()  # the same fp16 rounding as the file
    b = MaskRCNNSegmenter(cfg, model=tiny_model, class_names=CLASSES).segment(make_frame(96, 128))
    assert len(a) == len(b) > 0
    np.testing.assert_allclose(a.scores, b.scores, atol=1e-6)
    np.testing.assert_array_equal(a.masks, b.masks)


def test_second_detection_of_one_object_is_dropped_and_a_neighbour_kept():
    from mrgpd.segmentation.maskrcnn import detections_to_masks

    probs = torch.zeros(3, 1, 20, 20)
    probs[0, 0, 2:12, 2:12] = 0.9     # a bottle
    probs[1, 0, 3:12, 2:12] = 0.8     # the same bottle again, as a can: 90 % under the first
    probs[2, 0, 10:18, 10:18] = 0.7   # a real neighbour, overlapping the bottle's corner
    det = {"scores": torch.tensor([0.95, 0.9, 0.6]), "labels": torch.tensor([1, 2, 2]), "masks": probs}
    m = detections_to_masks(det, ["bottle", "can"], 0.5, exclusive=True, min_exclusive_fraction=0.5)
    assert m.labels == ["bottle", "can"] and len(m) == 2
    assert m.masks[0].sum() == 100 and m.masks[1].sum() == 64 - 4  # the corner stays the bottle's
    assert not np.any(m.masks[0] & m.masks[1])
    kept_all = detections_to_masks(det, ["bottle", "can"], 0.5, exclusive=True, min_exclusive_fraction=0.0)
    assert len(kept_all) == 2  # the duplicate's 0 own pixels: dropped either way
    probs[1, 0, 12:14, 2:12] = 0.8    # now 20 of its 110 pixels are its own
    assert len(detections_to_masks(det, ["bottle", "can"], 0.5, True, 0.0)) == 3
    assert len(detections_to_masks(det, ["bottle", "can"], 0.5, True, 0.5)) == 2


def test_unexplained_points_beside_a_masked_object_join_it_or_are_an_object_of_their_own():
    """A masked 3 x 3 x 4 cm block on a table (z = 0) and an unmasked wall beside it, two sheets
    1 mm apart, 3 cm wide and 3 cm tall, 2 mm grid. 8-9 mm from the block's face it is the block's
    unmasked fringe (within unexplained_margin 1 cm: left as it is); 13-14 mm away it lies within
    margin + cluster_eps (2 cm) of the block: the rest of the block, joined to its mask; 25 mm away
    it is an object of its own; with a 5 mm margin the near wall is not fringe and joins."""
    from mrgpd.segmentation.geometric import add_unexplained_clusters
    from mrgpd.types import ObjectCloud

    g = np.arange(-0.15, 0.1501, 0.005)
    table = np.stack(np.meshgrid(g, g, [0.0], indexing="ij"), -1).reshape(-1, 3)
    s = np.arange(-0.015, 0.01501, 0.002)
    block = np.stack(np.meshgrid(s, s, np.arange(0.0, 0.0401, 0.002), indexing="ij"), -1).reshape(-1, 3)
    cfg, table_distance = Config().segmentation, Config().perception.table_distance
    assert cfg.unexplained_margin == 0.01 and cfg.cluster_eps == 0.01
    for gap, margin, outcome in ((0.008, 0.01, "fringe"), (0.013, 0.01, "joins"), (0.025, 0.01, "new"),
                                 (0.008, 0.005, "joins")):
        x = 0.015 + gap + np.array([0.0, 0.001])
        wall = np.stack(np.meshgrid(x, s, np.arange(0.006, 0.0361, 0.002), indexing="ij"), -1).reshape(-1, 3)
        points = np.concatenate([table, block, wall])
        shape = (100, 100)                       # one pixel per point, in this order
        pix = np.arange(len(points))
        scene = ObjectCloud(0, "scene", points, None, pix, frame="world")
        block_mask = np.zeros(shape[0] * shape[1], bool)
        block_mask[len(table):len(table) + len(block)] = True
        wall_pixels = np.zeros(shape[0] * shape[1], bool)
        wall_pixels[len(table) + len(block):len(points)] = True
        masks = InstanceMasks(block_mask.reshape(1, *shape), [1], ["box"], [0.9])
        out = add_unexplained_clusters(masks, scene, dataclasses.replace(cfg, unexplained_margin=margin),
                                       table_distance, shape)
        if outcome == "fringe":
            assert out is masks, (gap, margin)
        elif outcome == "joins":
            assert len(out) == 1 and out.labels == ["box"] and out.scores[0] == 0.9, (gap, margin)
            grown = out.masks[0].reshape(-1)
            assert grown[block_mask].all() and grown[wall_pixels].mean() > 0.95
        else:
            assert len(out) == 2, (gap, margin)
            new = out.masks[1].reshape(-1)
            assert out.labels[1] == "object" and out.instance_ids[1] == 2
            # the wall, never the block's pixels; the block's mask unchanged
            assert new[wall_pixels].mean() > 0.95 and not (new & block_mask).any()
            assert np.array_equal(out.masks[0].reshape(-1), block_mask)


def test_unexplained_clusters_find_the_object_a_segmenter_missed():
    from mrgpd.perception import scene_cloud
    from mrgpd.segmentation.geometric import add_unexplained_clusters

    frame = io.read_scene(FIXTURES / "scene_packed")
    cfg = Config()
    scene = scene_cloud(frame, cfg.perception)
    gt = OracleSegmenter().segment(frame)
    # Every object masked: nothing is left to explain.
    table_distance = cfg.perception.table_distance
    assert add_unexplained_clusters(gt, scene, cfg.segmentation, table_distance, frame.shape) is gt
    for k in range(len(gt)):
        keep = np.arange(len(gt)) != k
        missed = InstanceMasks(gt.masks[keep], gt.instance_ids[keep], [gt.labels[i] for i in np.flatnonzero(keep)],
                               gt.scores[keep])
        out = add_unexplained_clusters(missed, scene, cfg.segmentation, table_distance, frame.shape)
        added = slice(len(missed), len(out))
        assert len(out) > len(missed) and set(out.labels[added]) == {"object"} and not out.scores[added].any()
        assert not set(out.instance_ids[added]) & set(missed.instance_ids)
        new, truth = out.masks[added], gt.masks[k]
        assert not (new & missed.masks.any(axis=0)).any()  # never takes another mask's pixels
        # Each cluster's pixels (voxel pixels, dilated) lie mostly on the missed object, and
        # together they cover most of it (a mug's handle may come out as a cluster of its own).
        assert np.all((new & truth).sum(axis=(1, 2)) > 0.8 * new.sum(axis=(1, 2)))
        assert (new.any(axis=0) & truth).sum() > 0.8 * truth.sum()
    # No masks at all: the clusters are the objects, the table is none of them.
    none = add_unexplained_clusters(InstanceMasks.empty(*frame.shape), scene, cfg.segmentation, table_distance,
                                    frame.shape)
    assert len(none) >= 1 and (none.masks.any(axis=0) & gt.masks.any(axis=0)).sum() > 0.8 * none.masks.sum()


def test_object_scores_keep_an_object_whose_probability_splits_between_classes(tiny_model):
    """Two foreground classes at 0.4 each and background at 0.2: torchvision's per-class scores
    (0.4) fall below a 0.5 threshold; objectness (0.8) keeps one detection, labelled by the
    likelier class and boxed by that class's regression. A second proposal on nearly the same
    box (objectness 0.7, another class) is suppressed across classes; a background one dropped."""
    import types as pytypes

    from mrgpd.segmentation.maskrcnn import object_scored_detections

    heads = tiny_model.roi_heads
    old = heads.score_thresh, heads.nms_thresh
    heads.score_thresh, heads.nms_thresh = 0.5, 0.5
    try:
        proposals = [torch.tensor([[10.0, 10.0, 50.0, 40.0], [11.0, 10.0, 51.0, 40.0], [60.0, 5.0, 90.0, 30.0]])]
        p = torch.tensor([[0.2, 0.35, 0.45], [0.3, 0.4, 0.3], [0.9, 0.05, 0.05]])
        logits = p.log()
        regression = torch.zeros(3, 3 * 4)
        regression[0, 4:8] = torch.tensor([1.0, 0.0, 0.0, 0.0])  # class 1's box would be shifted
        from torchvision.models.detection.roi_heads import RoIHeads

        per_class = RoIHeads.postprocess_detections(heads, logits, regression, proposals, [(96, 128)])
        assert len(per_class[1][0]) == 0  # no class reaches 0.5: nothing survives per class
        boxes, scores, labels = object_scored_detections(heads, logits, regression, proposals, [(96, 128)])
        assert labels[0].tolist() == [2] and scores[0].tolist() == pytest.approx([0.8])
        torch.testing.assert_close(boxes[0], torch.tensor([[10.0, 10.0, 50.0, 40.0]]))  # class 2's (zero) regression
        # through the network: the config switch installs it
        model = build_maskrcnn(len(CLASSES) + 1, tiny_cfg(object_scores=True).segmentation)
        assert isinstance(model.roi_heads.postprocess_detections, pytypes.MethodType)
        assert model.roi_heads.postprocess_detections.__func__ is object_scored_detections
        model = build_maskrcnn(len(CLASSES) + 1, tiny_cfg(object_scores=False).segmentation)
        assert model.roi_heads.postprocess_detections.__func__ is RoIHeads.postprocess_detections
    finally:
        heads.score_thresh, heads.nms_thresh = old


def test_a_resumed_run_trains_as_an_uninterrupted_one(tmp_path):
    """Two steps in one run, and one step then a resumed second (the checkpoint's tensors, optimiser
    and RNG): the same losses and the same weights, exactly."""
    io.write_scene(tmp_path / "d" / "s0", make_frame(96, 128))
    io.write_scene(tmp_path / "d" / "s1", make_frame(96, 128, objects=False))
    cfg = with_values(tiny_cfg(), {"runtime.precision": "fp32", "train_seg.batch": 1, "train_seg.log_every": 1,
                                   "train_seg.checkpoint_every": 100, "train_seg.warmup": 1})

    def run(name, steps, resume=""):
        return train_segmentation(TrainOptions(data=[str(tmp_path / "d")], out=str(tmp_path / name), steps=steps,
                                               resume=resume, class_names=CLASSES), cfg, progress=False)

    torch.manual_seed(3)
    whole = run("whole", 2)
    torch.manual_seed(3)
    run("split", 1)
    split = run("split", 2, resume=str(tmp_path / "split" / "last.pt"))
    assert split["last_losses"] == whole["last_losses"]
    a = torch.load(tmp_path / "whole" / "last.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "split" / "last.pt", weights_only=True)["model"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_time_limit_stops_cleanly_and_the_resumed_run_is_the_uninterrupted_one(tmp_path):
    """`--time-limit`: the run stops after the step that passes it, checkpoint written and the
    stop logged; resumed, it ends where an uninterrupted run ends, weights equal."""
    io.write_scene(tmp_path / "d" / "s0", make_frame(96, 128))
    cfg = with_values(tiny_cfg(), {"runtime.precision": "fp32", "train_seg.batch": 1, "train_seg.log_every": 1,
                                   "train_seg.checkpoint_every": 100, "train_seg.warmup": 1})

    def run(name, limit_s=0.0, resume=""):
        return train_segmentation(TrainOptions(data=[str(tmp_path / "d")], out=str(tmp_path / name), steps=3,
                                               resume=resume, class_names=CLASSES, time_limit_s=limit_s),
                                  cfg, progress=False)

    torch.manual_seed(4)
    whole = run("whole")
    torch.manual_seed(4)
    first = run("split", limit_s=1e-9)
    assert first["step"] == 1 and (tmp_path / "split" / "last.pt").exists()
    log = [json.loads(x) for x in (tmp_path / "split" / "log.jsonl").read_text().splitlines()]
    assert log[-1]["stopped"] == "time limit" and log[-1]["step"] == 1
    split = run("split", resume=str(tmp_path / "split" / "last.pt"))
    assert split["step"] == whole["step"] == 3
    a = torch.load(tmp_path / "whole" / "last.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "split" / "last.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_progressive_resizing_schedule_and_network_size():
    from mrgpd.segmentation.inputs import channel_names
    from mrgpd.segmentation.train import input_scale_at, set_input_scale
    cfg = with_values(Config(), {"train_seg.low_res_scale": 0.5, "train_seg.full_size_steps": 100})
    assert [input_scale_at(s, 1000, cfg) for s in (0, 899, 900, 999)] == [0.5, 0.5, 1.0, 1.0]
    assert input_scale_at(0, 1000, Config()) == 1.0  # off by default
    model = build_maskrcnn(3, tiny_cfg().segmentation)
    seg = tiny_cfg().segmentation
    set_input_scale(model, seg, 0.5)
    model.eval()
    with torch.no_grad():
        images, _ = model.transform([torch.zeros(len(channel_names(seg.input, seg.depth_normals)), seg.input_height, seg.input_width)])
    assert images.image_sizes[0] == (round(seg.input_height * 0.5), round(seg.input_width * 0.5))
    set_input_scale(model, seg, 1.0)
    with torch.no_grad():
        images, _ = model.transform([torch.zeros(len(channel_names(seg.input, seg.depth_normals)), seg.input_height, seg.input_width)])
    assert images.image_sizes[0] == (seg.input_height, seg.input_width)
