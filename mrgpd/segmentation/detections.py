"""Mask R-CNN detections to `InstanceMasks`, in numpy: what both backends (torch,
mrgpd.segmentation.maskrcnn; ONNX Runtime, mrgpd.segmentation.maskrcnn_onnx) do after the network.

`paste_masks` is torchvision's `paste_masks_in_image` (eager mode) for the ONNX Runtime backend,
whose graph ends at the 28x28 mask probabilities: pasting in numpy computes only each box's
pixels, where the traced loop of torchvision's ONNX path grows a full-image stack per mask.
"""
from __future__ import annotations

import numpy as np

from ..types import InstanceMasks
from . import GENERIC_CLASS


def masks_from_detections(scores: np.ndarray, labels: np.ndarray, probs: np.ndarray, class_names: list[str],
                          mask_thresh: float, exclusive: bool, min_exclusive_fraction: float = 0.0) -> InstanceMasks:
    """One image's detections to InstanceMasks: scores (K,), labels (K,) int class indices (1 =
    class_names[0]; others read as the generic class), probs (K,H,W) mask probabilities at the
    image's resolution.

    Instance ids are 1..K in descending score. With `exclusive`, each pixel goes to the
    best-scored mask that claims it, so masks never overlap (screening labels points by pixel),
    and a mask left with less than `min_exclusive_fraction` of its own pixels is dropped: it
    was a second detection of an object already taken (torchvision's NMS is per class, so
    one bottle can come back as a bottle and as a can).
    """
    scores = np.asarray(scores, np.float32)
    order = np.argsort(-scores, kind="stable")
    probs = np.asarray(probs)[order]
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
    labels_idx = np.asarray(labels)[order]
    keep &= masks.any(axis=(1, 2))
    names = [class_names[int(i) - 1] if 0 < int(i) <= len(class_names) else GENERIC_CLASS for i in labels_idx[keep]]
    masks = masks[keep]
    if len(masks) == 0:
        return InstanceMasks.empty(H, W)
    return InstanceMasks(masks, np.arange(1, len(masks) + 1), names, scores[order][keep])


def _bilinear_taps(out_size: int, in_size: int, start: int, stop: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source indices (i0, i1) and weights of i1 for output samples start..stop-1 of a bilinear
    resize from in_size to out_size (F.interpolate, align_corners=False: half-pixel centres,
    sources below 0 clamped to 0)."""
    scale = np.float32(in_size) / np.float32(out_size)  # float32 division, as torch computes it
    src = (np.arange(start, stop, dtype=np.float32) + np.float32(0.5)) * scale - np.float32(0.5)
    src = np.maximum(src, np.float32(0.0))
    i0 = np.minimum(src.astype(np.int64), in_size - 1)
    i1 = np.minimum(i0 + 1, in_size - 1)
    return i0, i1, src - i0.astype(np.float32)


def paste_masks(probs: np.ndarray, boxes: np.ndarray, height: int, width: int, padding: int = 1) -> np.ndarray:
    """Mask R-CNN's (K,M,M) box-relative mask probabilities pasted into (K,height,width) float32
    images, as torchvision's paste_masks_in_image: each mask padded by `padding` cells of 0, its
    box (K,4) x0,y0,x1,y1 pixels grown by the same (M + 2 padding) / M and truncated to integers,
    the mask resized bilinearly onto the box (w = x1 - x0 + 1 pixels) and clipped to the image."""
    probs = np.asarray(probs, np.float32)
    boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
    out = np.zeros((len(probs), height, width), np.float32)
    if len(probs) == 0:
        return out
    M = probs.shape[-1]
    padded = np.pad(probs, ((0, 0), (padding, padding), (padding, padding)))
    scale = np.float32((M + 2 * padding) / M)
    half_w = (boxes[:, 2] - boxes[:, 0]) * np.float32(0.5) * scale
    half_h = (boxes[:, 3] - boxes[:, 1]) * np.float32(0.5) * scale
    cx = (boxes[:, 2] + boxes[:, 0]) * np.float32(0.5)
    cy = (boxes[:, 3] + boxes[:, 1]) * np.float32(0.5)
    grown = np.stack([cx - half_w, cy - half_h, cx + half_w, cy + half_h], axis=1).astype(np.int64)  # toward 0
    size = padded.shape[-1]
    for k, (x0, y0, x1, y1) in enumerate(grown):
        w, h = max(int(x1 - x0 + 1), 1), max(int(y1 - y0 + 1), 1)
        u0, u1 = max(x0, 0), min(x1 + 1, width)
        v0, v1 = max(y0, 0), min(y1 + 1, height)
        if u1 <= u0 or v1 <= v0:
            continue
        # only the rows and columns of the box inside the image are interpolated
        r0, r1, rw = _bilinear_taps(h, size, v0 - y0, v1 - y0)
        c0, c1, cw = _bilinear_taps(w, size, u0 - x0, u1 - x0)
        m = padded[k]
        rows = m[r0] * (1 - rw)[:, None] + m[r1] * rw[:, None]          # (rows, size)
        out[k, v0:v1, u0:u1] = rows[:, c0] * (1 - cw) + rows[:, c1] * cw
    return out


__all__ = ["masks_from_detections", "paste_masks"]
