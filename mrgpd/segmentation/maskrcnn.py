"""Mask R-CNN (torchvision's heads and ops) on our pre-activation ResNet-50 + FPN.

`build_maskrcnn` makes the network; `MaskRCNNSegmenter` runs it on an `RGBDFrame`
(colour, depth or both: `segmentation.input`, see mrgpd.segmentation.inputs) at
`cfg.segmentation.input_width x input_height` and returns boolean masks at the frame's own
resolution. Weights files (`save_weights` / `load_weights`) carry the class names and the
architecture settings (input mode included) beside an fp16 state dict.

The class list may hold the generic class `GENERIC_CLASS` ("object": every shape that is not
of a named class is trained as it); a target may only name the other classes.
"""
from __future__ import annotations

import types
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torchvision.models.detection import MaskRCNN
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
from torchvision.ops import boxes as box_ops

from ..config import Config, SegmentationConfig
from ..errors import InputError
from ..torch_utils import autocast, fp16_state, fp32_state, load_file, pick_device, resolve_precision, save_atomic
from ..types import InstanceMasks, RGBDFrame
from . import GENERIC_CLASS, SHIPPED_WEIGHTS, WEIGHTS_FORMAT
from .backbone import EXPANSION, PreActResNetFPN, norm_factory, stage_layout, standardize_convs
from .detections import masks_from_detections
from .inputs import channel_names, check_mode, encode_input, mean_std

# Architecture settings stored with the weights (everything that changes tensor shapes or what
# the network computes). Weights files from before a key existed have the value in LEGACY_ARCH.
ARCH_KEYS = ("norm", "mask_head_channels", "mask_head_layers", "input", "depth_normals", "depth_range", "weight_std",
             "backbone_depth", "backbone_width", "fpn_channels", "box_head_size")
LEGACY_ARCH = {"input": "rgb", "depth_normals": False, "depth_range": 0.25, "weight_std": False,
               "backbone_depth": 50, "backbone_width": 64, "fpn_channels": 256, "box_head_size": 1024}
# The network's size: ResNet-50, a 256-channel FPN and a 1024-wide box head unless said otherwise.
SIZE_KEYS = ("backbone_depth", "backbone_width", "fpn_channels", "box_head_size")


def arch_from_config(seg: SegmentationConfig) -> dict:
    arch = {"norm": seg.norm, "mask_head_channels": seg.mask_head_channels, "mask_head_layers": seg.mask_head_layers}
    arch.update({k: int(getattr(seg, k)) for k in SIZE_KEYS if getattr(seg, k) != LEGACY_ARCH[k]})
    mode = check_mode(seg.input)
    if mode != "rgb" or seg.weight_std:  # an rgb network without them is written as before
        arch.update(input=mode, depth_normals=bool(seg.depth_normals and mode != "rgb"),
                    depth_range=float(seg.depth_range), weight_std=bool(seg.weight_std))
    return arch


def full_arch(arch: dict) -> dict:
    """A weights file's `arch` with the keys it predates filled in (LEGACY_ARCH)."""
    return dict(LEGACY_ARCH, **arch)


def check_input_mode(arch: dict, seg: SegmentationConfig, where: str) -> None:
    """An InputError when weights of input `arch['input']` are loaded with `segmentation.input` another."""
    mode = full_arch(arch)["input"]
    if mode != check_mode(seg.input):
        raise InputError(f"{where}: these weights take segmentation.input={mode}, but the config says "
                         f"{seg.input} (set --set segmentation.input={mode}, or give weights trained on {seg.input})")


def _check_buildable(arch: dict) -> None:
    """An InputError naming the key for an arch the network cannot be built from: an unknown norm
    or backbone depth, a width not a multiple of 8, or (GroupNorm: 32 groups, fewer below 32
    channels) a channel count it cannot split, of a stage, the FPN or the mask head."""
    try:
        norm_factory(arch["norm"])
        _, widths = stage_layout(int(arch["backbone_depth"]), int(arch["backbone_width"]))
    except ValueError as e:
        raise InputError(str(e)) from None
    if arch["norm"] != "group":
        return
    counts = {"backbone_width": [c for w in widths for c in (w, w * EXPANSION)],
              "fpn_channels": [int(arch["fpn_channels"])], "mask_head_channels": [int(arch["mask_head_channels"])]}
    for key, channels in counts.items():
        bad = [c for c in channels if c >= 32 and c % 32]
        if bad:
            raise InputError(f"segmentation.{key}: {bad[0]} channels cannot be split into GroupNorm's 32 groups "
                             f"(use a value below 32 or a multiple of 32{', doubled each stage' if key == 'backbone_width' else ''})")


def build_maskrcnn(num_classes: int, seg: SegmentationConfig, arch: dict | None = None) -> MaskRCNN:
    """Mask R-CNN with `num_classes` classes *including* background (index 0).

    `arch` (a weights file's) overrides the config's architecture keys; keys it lacks take the
    config's, except those of LEGACY_ARCH when `arch` is given (an old file means an rgb net).
    The internal transform resizes every image so that it fits
    `seg.input_width x seg.input_height` (aspect ratio kept: a 640x480 frame runs at
    exactly 320x240 by default); `postprocess` pastes masks back at the input size.
    """
    arch = full_arch(arch_from_config(seg)) if arch is None else dict(arch_from_config(seg), **full_arch(arch))
    mode = check_mode(arch["input"])
    in_channels = len(channel_names(mode, arch["depth_normals"]))
    _check_buildable(arch)
    backbone = PreActResNetFPN(norm=arch["norm"], out_channels=int(arch["fpn_channels"]), in_channels=in_channels,
                               weight_std=arch["weight_std"], depth=int(arch["backbone_depth"]),
                               width=int(arch["backbone_width"]))
    # Objects span roughly 15-150 px at 320x240, so the anchors start at 16 px on P2.
    anchors = AnchorGenerator(sizes=((16,), (32,), (64,), (128,), (256,)), aspect_ratios=((0.5, 1.0, 2.0),) * 5)
    box_size = int(arch["box_head_size"])
    box_head = TwoMLPHead(backbone.out_channels * 7 * 7, box_size)
    mask_head = MaskRCNNHeads(backbone.out_channels, [arch["mask_head_channels"]] * arch["mask_head_layers"], 1,
                              norm_layer=norm_factory(arch["norm"]))
    if arch["weight_std"]:
        standardize_convs(mask_head)
    mask_predictor = MaskRCNNPredictor(arch["mask_head_channels"], arch["mask_head_channels"], num_classes)
    image_mean, image_std = mean_std(mode, arch["depth_normals"])
    model = MaskRCNN(
        backbone,
        num_classes=None,  # given by the two predictors
        min_size=min(seg.input_width, seg.input_height),
        max_size=max(seg.input_width, seg.input_height),
        rpn_anchor_generator=anchors,
        image_mean=image_mean, image_std=image_std,
        rpn_pre_nms_top_n_train=seg.rpn_pre_nms_top_n_train, rpn_post_nms_top_n_train=seg.rpn_post_nms_top_n_train,
        rpn_batch_size_per_image=seg.rpn_batch_size_per_image,
        rpn_pre_nms_top_n_test=seg.rpn_pre_nms_top_n, rpn_post_nms_top_n_test=seg.rpn_post_nms_top_n,
        box_head=box_head,
        box_predictor=FastRCNNPredictor(box_size, num_classes),
        box_score_thresh=seg.score_thresh,
        box_nms_thresh=seg.nms_thresh,
        box_detections_per_img=seg.max_detections,
        box_batch_size_per_image=seg.box_batch_size_per_image,
        mask_head=mask_head,
        mask_predictor=mask_predictor,
    )
    if seg.object_scores:  # inference only: training never calls postprocess_detections
        model.roi_heads.postprocess_detections = types.MethodType(object_scored_detections, model.roi_heads)
    model.input_mode = mode  # what `frame_input` feeds it
    model.depth_normals = bool(arch["depth_normals"])
    model.depth_range = float(arch["depth_range"])
    if seg.channels_last:
        model.to(memory_format=torch.channels_last)
    return model


def object_scored_detections(heads, class_logits: torch.Tensor, box_regression: torch.Tensor,
                             proposals: list[torch.Tensor], image_shapes: list[tuple[int, int]]):
    """RoIHeads.postprocess_detections by objectness (`segmentation.object_scores`): each
    proposal is one detection scored 1 - p(background), labelled with its likeliest foreground
    class and boxed by that class's regression; score threshold, small-box removal and one NMS
    across classes, then the top `detections_per_img`. Per image: boxes (K,4) in input pixels,
    scores (K,), labels (K,) int64 >= 1."""
    boxes_per_image = [p.shape[0] for p in proposals]  # shape, not len: an ONNX trace keeps it dynamic
    pred_boxes = heads.box_coder.decode(box_regression, proposals)  # (R, C, 4)
    probs = torch.softmax(class_logits.float(), -1)                  # (R, C)
    out_boxes, out_scores, out_labels = [], [], []
    for boxes, p, shape in zip(pred_boxes.split(boxes_per_image), probs.split(boxes_per_image), image_shapes):
        boxes = box_ops.clip_boxes_to_image(boxes, shape)
        labels = p[:, 1:].argmax(dim=1) + 1
        scores = 1.0 - p[:, 0]
        boxes = boxes[torch.arange(labels.shape[0], device=labels.device), labels]
        keep = torch.where(scores > heads.score_thresh)[0]
        boxes, scores, labels = boxes[keep], scores[keep], labels[keep]
        keep = box_ops.remove_small_boxes(boxes, min_size=1e-2)
        boxes, scores, labels = boxes[keep], scores[keep], labels[keep]
        keep = box_ops.nms(boxes, scores, heads.nms_thresh)[: heads.detections_per_img]
        out_boxes.append(boxes[keep])
        out_scores.append(scores[keep].to(class_logits.dtype))
        out_labels.append(labels[keep])
    return out_boxes, out_scores, out_labels


# ---- weights files --------------------------------------------------------------------

def maskrcnn_with_weights(num_classes: int, seg: SegmentationConfig, arch: dict, state_dict: dict,
                          where: str) -> MaskRCNN:
    """`build_maskrcnn` holding `state_dict`'s tensors. Built without storage (the meta device)
    and given the tensors: the random initialisation of 44 M parameters, a second of every load,
    is skipped. A state that does not fit (missing, unexpected or unset tensors) is an
    InputError naming `where`."""
    with torch.device("meta"):
        model = build_maskrcnn(num_classes, seg, arch)
    try:
        missing, unexpected = model.load_state_dict(state_dict, strict=False, assign=True)
    except RuntimeError as e:  # tensors of another shape: the file's arch does not describe them
        first = str(e).split("\n\t")[1] if "\n\t" in str(e) else str(e)
        raise InputError(f"{where}: weights do not fit the network ({first.strip()[:200]})") from None
    unset = [n for n, t in [*model.named_parameters(), *model.named_buffers()] if t.is_meta]
    if missing or unexpected or unset:
        raise InputError(f"{where}: weights do not fit the network "
                         f"(missing {(missing or unset)[:3]}, unexpected {unexpected[:3]})")
    return model


def save_weights(path: str | Path, model: nn.Module, class_names: list[str], arch: dict,
                 extra: dict | None = None) -> None:
    """Write an fp16 state dict with `class_names` (without background) and `arch` (atomically)."""
    save_atomic({"format": WEIGHTS_FORMAT, "class_names": list(class_names), "arch": dict(arch),
                 "state_dict": fp16_state(model.state_dict()), "extra": extra or {}}, path)


def load_weights(path: str | Path) -> dict:
    """Read a weights file: {'class_names', 'arch', 'state_dict' (fp32), 'extra'}."""
    payload = load_file(path, WEIGHTS_FORMAT, "Mask R-CNN weights", "train them with `mrgpd train-seg`")
    payload["state_dict"] = fp32_state(payload["state_dict"])
    return payload


def color_to_tensor(color: np.ndarray) -> torch.Tensor:
    """(H,W,3) uint8 RGB to (3,H,W) float32 in [0,1]."""
    return torch.from_numpy(np.ascontiguousarray(color)).permute(2, 0, 1).float().div_(255.0)


def frame_input(frame: RGBDFrame, model: MaskRCNN) -> torch.Tensor:
    """The (C,H,W) float32 input of `model` (its input mode) for one frame."""
    mode = getattr(model, "input_mode", "rgb")
    if mode == "rgb":
        c = np.asarray(frame.color)
        if c.ndim != 3 or c.shape[2] != 3 or c.dtype != np.uint8:
            raise InputError(f"color: expected an (H,W,3) uint8 RGB image, got {c.dtype} {c.shape}")
        return color_to_tensor(c)
    return encode_input(frame.color, frame.depth_m, frame.intrinsics.K, mode, model.depth_normals, model.depth_range)


def detections_to_masks(det: dict[str, torch.Tensor], class_names: list[str], mask_thresh: float,
                        exclusive: bool, min_exclusive_fraction: float = 0.0) -> InstanceMasks:
    """One torchvision detection dict (masks (K,1,H,W) probabilities at input size) to InstanceMasks
    (detections.masks_from_detections: ids 1..K by score, exclusive masks, duplicates dropped)."""
    return masks_from_detections(det["scores"].float().cpu().numpy(), det["labels"].cpu().numpy(),
                                 det["masks"][:, 0].float().cpu().numpy(), class_names, mask_thresh, exclusive,
                                 min_exclusive_fraction)


def store_matmul_weights_bf16(model: nn.Module) -> None:
    """Keep conv and linear parameters in bf16 (norms stay fp32), for inference under bf16
    autocast: autocast would otherwise re-cast all ~44 M weights on every call, which
    costs about as much as the convolutions themselves on a CPU. Only for a model that is
    not trained further."""
    for m in model.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
            m.to(torch.bfloat16)


class MaskRCNNSegmenter:
    """Instance segmentation of a frame's colour image with our Mask R-CNN.

    `segment(frame)` -> InstanceMasks, masks (K,H,W) bool at the frame's resolution.
    """

    def __init__(self, cfg: Config, weights: str | Path | None = None, model: MaskRCNN | None = None,
                 class_names: list[str] | None = None) -> None:
        self.cfg = cfg
        self.device = pick_device(cfg.runtime.device)
        self.precision = resolve_precision(cfg.runtime.precision, self.device)
        seg = cfg.segmentation
        if model is not None:
            if class_names is None:
                raise ValueError("class_names are needed with an explicit model")
            self.class_names = list(class_names)
            self.model = model
        else:
            path = Path(weights or seg.weights or SHIPPED_WEIGHTS)
            payload = load_weights(path)
            check_input_mode(payload["arch"], seg, str(path))
            self.class_names = list(payload["class_names"])
            self.model = maskrcnn_with_weights(len(self.class_names) + 1, seg, payload["arch"],
                                               payload["state_dict"], str(path))
            if self.precision == "bf16":
                store_matmul_weights_bf16(self.model)
        self.model.to(self.device).eval()

    @property
    def input_mode(self) -> str:
        return getattr(self.model, "input_mode", "rgb")

    @property
    def target_classes(self) -> list[str]:
        """The classes a target may name: all but the generic one."""
        return [c for c in self.class_names if c != GENERIC_CLASS]

    @torch.inference_mode()
    def _run(self, images: list[torch.Tensor]) -> list[InstanceMasks]:
        with autocast(self.device, self.precision):
            dets = self.model([im.to(self.device) for im in images])
        seg = self.cfg.segmentation
        return [detections_to_masks(d, self.class_names, seg.mask_thresh, seg.exclusive_masks,
                                    seg.min_exclusive_fraction) for d in dets]

    def segment_batch(self, colors: list[np.ndarray]) -> list[InstanceMasks]:
        """Segment several (H,W,3) uint8 RGB images at once (a network of input rgb only)."""
        if not colors:
            return []
        if self.input_mode != "rgb":
            raise InputError(f"segment_batch: this network takes segmentation.input={self.input_mode}, "
                             "not colour images alone (use segment_frames)")
        images = []
        for c in colors:
            c = np.asarray(c)
            if c.ndim != 3 or c.shape[2] != 3 or c.dtype != np.uint8:
                raise InputError(f"color: expected an (H,W,3) uint8 RGB image, got {c.dtype} {c.shape}")
            images.append(color_to_tensor(c))
        return self._run(images)

    def segment_frames(self, frames: list[RGBDFrame]) -> list[InstanceMasks]:
        """Segment several frames at once, each fed as the network's input mode asks."""
        return self._run([frame_input(f, self.model) for f in frames]) if frames else []

    def segment(self, frame: RGBDFrame) -> InstanceMasks:
        if self.input_mode == "rgb":
            return self.segment_batch([frame.color])[0]
        return self.segment_frames([frame])[0]
