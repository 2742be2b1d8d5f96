"""Mask R-CNN (torchvision's heads and ops) on our pre-activation ResNet-50 + FPN.

`build_maskrcnn` makes the network; `MaskRCNNSegmenter` runs it on an `RGBDFrame`
(colour only) at `cfg.segmentation.input_width x input_height` and returns boolean
masks at the frame's own resolution. Weights files (`save_weights` / `load_weights`)
carry the class names and the architecture settings beside an fp16 state dict.
"""
from __future__ import annotations

from pathlib import Path
import numpy as np
import torch
from torch import nn
from torchvision.models.detection import MaskRCNN
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor

from ..config import Config, RuntimeConfig, SegmentationConfig
from ..errors import InputError
from ..torch_utils import autocast, fp16_state, fp32_state, load_file, pick_device, resolve_precision, save_atomic
from ..types import InstanceMasks, RGBDFrame
from .backbone import PreActResNetFPN, norm_factory

#: where the shipped weights live
SHIPPED_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "maskrcnn_preact50.pt"
WEIGHTS_FORMAT = "mrgpd-maskrcnn-preact50-v1"

# Architecture settings stored with the weights (everything that changes tensor shapes).
ARCH_KEYS = ("norm", "mask_head_channels", "mask_head_layers")


def arch_from_config(seg: SegmentationConfig) -> dict:
    return {"norm": seg.norm, "mask_head_channels": seg.mask_head_channels, "mask_head_layers": seg.mask_head_layers}


def build_maskrcnn(num_classes: int, seg: SegmentationConfig, arch: dict | None = None) -> MaskRCNN:
    """Mask R-CNN with `num_classes` classes *including* background (index 0).

    The internal transform resizes every image so that it fits
    `seg.input_width x seg.input_height` (aspect ratio kept: a 640x480 frame runs at
    exactly 320x240 by default); `postprocess` pastes masks back at the input size.
    """
    arch = dict(arch_from_config(seg), **(arch or {}))
    backbone = PreActResNetFPN(norm=arch["norm"])
    # Objects span roughly 15-150 px at 320x240, so the anchors start at 16 px on P2.
    anchors = AnchorGenerator(sizes=((16,), (32,), (64,), (128,), (256,)), aspect_ratios=((0.5, 1.0, 2.0),) * 5)
    box_head = TwoMLPHead(backbone.out_channels * 7 * 7, 1024)
    mask_head = MaskRCNNHeads(backbone.out_channels, [arch["mask_head_channels"]] * arch["mask_head_layers"], 1,
                              norm_layer=norm_factory(arch["norm"]))
    mask_predictor = MaskRCNNPredictor(arch["mask_head_channels"], arch["mask_head_channels"], num_classes)
    model = MaskRCNN(
        backbone,
        num_classes=None,  # given by the two predictors
        min_size=min(seg.input_width, seg.input_height),
        max_size=max(seg.input_width, seg.input_height),
        rpn_anchor_generator=anchors,
        rpn_pre_nms_top_n_train=1000, rpn_post_nms_top_n_train=1000,
        rpn_pre_nms_top_n_test=seg.rpn_pre_nms_top_n, rpn_post_nms_top_n_test=seg.rpn_post_nms_top_n,
        box_head=box_head,
        box_predictor=FastRCNNPredictor(1024, num_classes),
        box_score_thresh=seg.score_thresh,
        box_nms_thresh=seg.nms_thresh,
        box_detections_per_img=seg.max_detections,
        box_batch_size_per_image=seg.box_batch_size_per_image,
        mask_head=mask_head,
        mask_predictor=mask_predictor,
    )
    return model


# ---- weights files --------------------------------------------------------------------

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


def detections_to_masks(det: dict[str, torch.Tensor], class_names: list[str], mask_thresh: float,
                        exclusive: bool, min_exclusive_fraction: float = 0.0) -> InstanceMasks:
    """One torchvision detection dict (masks (K,1,H,W) probabilities at input size) to InstanceMasks.

    Instance ids are 1..K in descending score. With `exclusive`, each pixel goes to the
    best-scored mask that claims it, so masks never overlap (screening labels points by pixel),
    and a mask left with less than `min_exclusive_fraction` of its own pixels is dropped: it
    was a second detection of an object already taken (torchvision's NMS is per class, so
    one bottle can come back as a bottle and as a can).
    """
    scores = det["scores"].float().cpu().numpy()
    order = np.argsort(-scores, kind="stable")
    probs = det["masks"][:, 0].float().cpu().numpy()[order]
    H, W = probs.shape[1:]
    masks = probs > mask_thresh
    keep = np.ones(len(masks), bool)
    if exclusive and len(masks) > 1:
        # Best first, each mask keeps the pixels no better kept mask holds; a duplicate is
        # dropped whole, so its pixels stay free for the masks below it. Worked on the pixels
        # some mask claims (a small part of the image).
        claimed = np.flatnonzero(masks.any(axis=0))
        flat = masks.reshape(len(masks), -1)
        sub = flat[:, claimed]
        area = sub.sum(axis=1)
        taken = np.zeros(len(claimed), bool)
        for k in range(len(sub)):
            sub[k] &= ~taken
            if sub[k].sum() < min_exclusive_fraction * max(area[k], 1):
                keep[k] = False
                continue
            taken |= sub[k]
        flat[:, claimed] = sub
        masks = flat.reshape(masks.shape)
    labels_idx = det["labels"].cpu().numpy()[order]
    keep &= masks.any(axis=(1, 2))
    labels = [class_names[int(i) - 1] if 0 < int(i) <= len(class_names) else "object" for i in labels_idx[keep]]
    masks = masks[keep]
    if len(masks) == 0:
        return InstanceMasks.empty(H, W)
    return InstanceMasks(masks, np.arange(1, len(masks) + 1), labels, scores[order][keep])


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
            self.class_names = list(payload["class_names"])
            self.model = build_maskrcnn(len(self.class_names) + 1, seg, payload["arch"])
            missing, unexpected = self.model.load_state_dict(payload["state_dict"], strict=False)
            if missing or unexpected:
                raise InputError(f"{path}: weights do not fit the network "
                                 f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
            if self.precision == "bf16":
                store_matmul_weights_bf16(self.model)
        self.model.to(self.device).eval()

    @torch.inference_mode()
    def segment_batch(self, colors: list[np.ndarray]) -> list[InstanceMasks]:
        """Segment several (H,W,3) uint8 RGB images at once."""
        if not colors:
            return []
        images = []
        for c in colors:
            c = np.asarray(c)
            if c.ndim != 3 or c.shape[2] != 3 or c.dtype != np.uint8:
                raise InputError(f"color: expected an (H,W,3) uint8 RGB image, got {c.dtype} {c.shape}")
            images.append(color_to_tensor(c).to(self.device))
        with autocast(self.device, self.precision):
            dets = self.model(images)
        seg = self.cfg.segmentation
        return [detections_to_masks(d, self.class_names, seg.mask_thresh, seg.exclusive_masks,
                                    seg.min_exclusive_fraction) for d in dets]

    def segment(self, frame: RGBDFrame) -> InstanceMasks:
        return self.segment_batch([frame.color])[0]
