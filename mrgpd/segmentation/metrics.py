"""Segmentation metrics: COCO mask AP (pycocotools), precision / recall at IoU 0.5, class accuracy.

`evaluate_segmentation(pred, gt, class_names)` compares lists of `InstanceMasks`, one pair
per image. Definitions (what the README's numbers mean):

- ``mask_ap``, ``mask_ap50``: COCO mask AP over IoU 0.50:0.95 and at 0.50, per class then
  averaged over the classes that occur in the ground truth (pycocotools `COCOeval`, segm).
- ``per_class_ap``: that AP (0.50:0.95) of each class present in the ground truth.
- ``precision``, ``recall``: one-to-one matching of predictions to ground truth per image
  (greedy by score, IoU >= 0.5, same class); precision = matches / predictions,
  recall = matches / ground-truth instances.
- ``agnostic_precision``, ``agnostic_recall``, ``agnostic_mask_ap``, ``agnostic_mask_ap50``:
  the same with classes ignored (the unseen-objects split, whose objects have no class).
- ``class_accuracy``: among class-agnostic matches, the fraction whose class is right.
- ``confusion``: among class-agnostic matches of ground truth with a known class, {true class:
  {predicted class: count}} (what class accuracy misses, and as what).
- ``pr_curve``: COCO's precision at its 101 recall points (``recall``) at mask IoU 0.5, up to
  100 detections per image: ``classes`` averaged over the classes present, ``agnostic`` with
  classes ignored (each {"precision": [...]}, or None without ground truth); what the report draws.

Predictions are taken as given (already thresholded by the segmenter). Metrics whose
denominator is empty are None (JSON null), never NaN.
"""
from __future__ import annotations

import contextlib
import io

import numpy as np
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from ..types import InstanceMasks

IOU_MATCH = 0.5
_RECALL_POINTS = np.linspace(0.0, 1.0, 101)  # COCOeval's recThrs


def mask_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix (Ka,Kb) of boolean masks a (Ka,H,W) and b (Kb,H,W)."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    fa = a.reshape(len(a), -1).astype(np.float32)
    fb = b.reshape(len(b), -1).astype(np.float32)
    inter = fa @ fb.T
    union = fa.sum(1)[:, None] + fb.sum(1)[None, :] - inter
    return inter / np.maximum(union, 1.0)


def greedy_match(iou: np.ndarray, scores: np.ndarray, allowed: np.ndarray | None = None,
                 threshold: float = IOU_MATCH) -> list[tuple[int, int]]:
    """Pairs (pred, gt): predictions in descending score take their best free ground truth
    with IoU >= threshold (and `allowed[p, g]`, e.g. same class)."""
    pairs = []
    if iou.size == 0:
        return pairs
    iou = np.where(allowed, iou, 0.0) if allowed is not None else iou.copy()
    free = np.ones(iou.shape[1], bool)
    for p in np.argsort(-scores, kind="stable"):  # K is small (objects in one image)
        cand = np.where(free, iou[p], 0.0)
        g = int(np.argmax(cand))
        if cand[g] >= threshold:
            pairs.append((int(p), g))
            free[g] = False
    return pairs


def _coco_ap(pred: list[InstanceMasks], gt: list[InstanceMasks], cat_of: dict[str, int] | None) -> dict:
    """COCO segm AP with pycocotools. `cat_of` maps label -> category id; None = class-agnostic."""
    def rle(m: np.ndarray) -> dict:
        r = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
        r["counts"] = r["counts"].decode("ascii")
        return r

    def cat(label: str) -> int | None:
        return 1 if cat_of is None else cat_of.get(label)

    images, anns, dets = [], [], []
    for img_id, (p, g) in enumerate(zip(pred, gt), start=1):
        H, W = g.masks.shape[1:]
        images.append({"id": img_id, "height": H, "width": W})
        for k in range(len(g)):
            c = cat(g.labels[k])
            if c is None:
                continue
            r = rle(g.masks[k])
            anns.append({"id": len(anns) + 1, "image_id": img_id, "category_id": c, "segmentation": r,
                         "area": float(g.masks[k].sum()), "bbox": list(mask_utils.toBbox(r)), "iscrowd": 0})
        for k in range(len(p)):
            c = cat(p.labels[k])
            if c is None:
                continue
            dets.append({"image_id": img_id, "category_id": c, "segmentation": rle(p.masks[k]),
                         "score": float(p.scores[k])})
    cats = [{"id": 1, "name": "object"}] if cat_of is None else [{"id": i, "name": n} for n, i in cat_of.items()]
    if not anns:
        return {"ap": None, "ap50": None, "per_class": {}, "pr50": None}
    with contextlib.redirect_stdout(io.StringIO()):  # pycocotools prints its progress
        coco_gt = COCO()
        coco_gt.dataset = {"images": images, "annotations": anns, "categories": cats}
        coco_gt.createIndex()
        if not dets:
            return {"ap": 0.0, "ap50": 0.0, "per_class": {n: 0.0 for n in _present(anns, cats)},
                    "pr50": [0.0] * len(_RECALL_POINTS)}
        coco_dt = coco_gt.loadRes(dets)
        ev = COCOeval(coco_gt, coco_dt, iouType="segm")
        ev.params.maxDets = [1, 10, 100]
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    precision = ev.eval["precision"]  # (T IoUs, R recalls, K cats, A areas, M maxDets)
    per_class = {}
    for k, cat_id in enumerate(ev.params.catIds):
        pr = precision[:, :, k, 0, -1]
        if (pr > -1).any():
            per_class[next(c["name"] for c in cats if c["id"] == cat_id)] = float(pr[pr > -1].mean())
    # The PR curve at IoU 0.5 (iouThrs[0]), all areas, 100 detections: the mean over the classes
    # present (-1 marks a class without ground truth) at each recall point.
    pr50 = precision[0, :, :, 0, -1]
    present = (pr50 > -1).any(axis=0)
    curve = pr50[:, present].mean(axis=1) if present.any() else np.zeros(len(_RECALL_POINTS))
    return {"ap": float(ev.stats[0]), "ap50": float(ev.stats[1]), "per_class": per_class,
            "pr50": [round(float(v), 4) for v in curve]}


def _present(anns: list[dict], cats: list[dict]) -> list[str]:
    ids = {a["category_id"] for a in anns}
    return [c["name"] for c in cats if c["id"] in ids]


def _ratio(num: int, den: int) -> float | None:
    return float(num) / den if den else None


def evaluate_segmentation(pred: list[InstanceMasks], gt: list[InstanceMasks], class_names: list[str]) -> dict:
    """Metrics over images (see the module docstring for definitions).

    pred, gt: one `InstanceMasks` per image, same order and same image sizes.
    class_names: the classes of the class-aware metrics; ground truth with any other
    label (e.g. the unseen objects) counts only in the class-agnostic metrics.
    """
    if len(pred) != len(gt):
        raise ValueError(f"{len(pred)} predictions for {len(gt)} ground-truth images")
    for i, (p, g) in enumerate(zip(pred, gt)):
        if p.masks.shape[1:] != g.masks.shape[1:]:
            raise ValueError(f"image {i}: prediction masks {p.masks.shape[1:]} vs ground truth {g.masks.shape[1:]}")
    known = set(class_names)
    n_pred = sum(len(p) for p in pred)
    n_gt = sum(len(g) for g in gt)
    n_gt_known = sum(sum(1 for lab in g.labels if lab in known) for g in gt)
    tp = tp_agnostic = correct_class = 0
    confusion: dict[str, dict[str, int]] = {}
    for p, g in zip(pred, gt):
        iou = mask_iou(p.masks, g.masks)
        same = np.array([[a == b for b in g.labels] for a in p.labels], bool).reshape(len(p), len(g))
        tp += len(greedy_match(iou, p.scores, same))
        agnostic = greedy_match(iou, p.scores)
        tp_agnostic += len(agnostic)
        correct_class += sum(1 for a, b in agnostic if p.labels[a] == g.labels[b])
        for a, b in agnostic:
            if g.labels[b] in known:
                row = confusion.setdefault(g.labels[b], {})
                row[p.labels[a]] = row.get(p.labels[a], 0) + 1
    cat_of = {n: i + 1 for i, n in enumerate(class_names)}
    coco = _coco_ap(pred, gt, cat_of)
    coco_agnostic = _coco_ap(pred, gt, None)
    return {
        "images": len(gt), "gt_instances": n_gt, "pred_instances": n_pred,
        "mask_ap": coco["ap"], "mask_ap50": coco["ap50"], "per_class_ap": coco["per_class"],
        # Class-aware figures only where some ground truth has a known class: real frames'
        # instances.png (no classes) and unseen objects can judge the class-agnostic ones alone.
        "precision": _ratio(tp, n_pred) if n_gt_known else None, "recall": _ratio(tp, n_gt_known),
        "class_accuracy": _ratio(correct_class, tp_agnostic) if n_gt_known else None,
        "confusion": {t: dict(sorted(row.items())) for t, row in sorted(confusion.items())},
        "agnostic_mask_ap": coco_agnostic["ap"], "agnostic_mask_ap50": coco_agnostic["ap50"],
        "agnostic_precision": _ratio(tp_agnostic, n_pred), "agnostic_recall": _ratio(tp_agnostic, n_gt),
        "pr_curve": {"iou": 0.5, "recall": [round(float(r), 2) for r in _RECALL_POINTS],
                     "classes": coco["pr50"] and {"precision": coco["pr50"]},
                     "agnostic": coco_agnostic["pr50"] and {"precision": coco_agnostic["pr50"]}},
    }
