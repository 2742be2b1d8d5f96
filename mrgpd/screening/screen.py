"""Segmentation-based screening, in 3D, as MR-GPD does it.

The seed papers screen grasp rectangles against instance masks with two
ratios: the share of the grasp region on the target (IoU_i, kept when above
0.7) and on any other instance (IoU_j, kept when below 0.1). Here the grasp
region is the candidate's closing region in 3D, and each observed point is
labelled with the instance whose mask holds its pixel. A candidate also must
not sweep a finger through another instance on its way in (from the pre-grasp,
back along the approach, to the closed position).

Without segmentation (the ablation), each candidate goes to the object whose
centroid is nearest its closing-region centre, as GPD would.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import ScreeningConfig
from ..gripper import GripperGeometry
from ..types import GraspSet, InstanceMasks, ObjectCloud

_CHUNK = 64  # candidates per vectorised block: bounds memory at 64 x M x 3 floats


def label_points(pixel_index: np.ndarray, masks: InstanceMasks) -> np.ndarray:
    """Instance id (N,) of each point from the mask holding its pixel; 0 for background or unknown pixel."""
    ids = masks.to_id_image().reshape(-1).astype(np.int64)
    pixel_index = np.asarray(pixel_index, np.int64)
    out = np.zeros(len(pixel_index), np.int64)
    ok = pixel_index >= 0
    out[ok] = ids[pixel_index[ok]]
    return out


def _in_boxes(points_grasp: np.ndarray, centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    """points_grasp (n,M,3) in each grasp frame; centre/half (n,3) or (3,). Returns (n,M) bool."""
    d = np.abs(points_grasp - centre[:, None, :] if centre.ndim == 2 else points_grasp - centre)
    h = half[:, None, :] if half.ndim == 2 else half
    return np.all(d <= h, axis=-1)


@dataclass
class ScreeningResult:
    """Per candidate: the share of its closing-region points on its target (`target_fraction`),
    the largest share on any other instance (`other_fraction`), whether a finger sweeps through
    another instance (`finger_hits_other`) and whether it passed (`keep`). All (N,)."""

    target_fraction: np.ndarray
    other_fraction: np.ndarray
    finger_hits_other: np.ndarray
    keep: np.ndarray


def screen_candidates(grasps: GraspSet, points: np.ndarray, point_ids: np.ndarray, gripper: GripperGeometry,
                      cfg: ScreeningConfig, approach_distance: float = 0.05) -> ScreeningResult:
    """Judge each grasp against its target `grasps.instance_ids` with labelled points.

    points: (M,3) observed scene points, same frame as the grasp poses.  point_ids: (M,)
    instance id of each point (0 = background/table). approach_distance: how far back along
    the approach the fingers travel in (the pre-grasp offset), in metres.
    """
    n = len(grasps)
    target_fraction = np.zeros(n)
    other_fraction = np.zeros(n)
    finger_hits = np.zeros(n, bool)
    if n == 0 or len(points) == 0:
        return ScreeningResult(target_fraction, other_fraction, finger_hits, np.zeros(n, bool))
    points = np.asarray(points, np.float64)
    point_ids = np.asarray(point_ids, np.int64)
    labelled = point_ids > 0
    uniq = np.unique(point_ids[labelled])
    # One-hot over instances, for the per-instance counts of all candidates at once.
    onehot = (point_ids[:, None] == uniq[None, :]).astype(np.float32)  # (M,U)
    # Points near any grasp only: a cheap sphere prefilter.
    reach = np.linalg.norm([gripper.palm_height, gripper.max_width + 2 * gripper.finger_thickness,
                            gripper.finger_depth + approach_distance]) / 2 + approach_distance
    for start in range(0, n, _CHUNK):
        sl = slice(start, min(n, start + _CHUNK))
        T = grasps.poses[sl]
        near = np.any(np.linalg.norm(points[None, :, :] - T[:, None, :3, 3], axis=2) < reach, axis=0)
        if not np.any(near):
            continue
        P = points[near]
        # points in each grasp frame: R^T (p - t)
        pg = np.einsum("nji,nmj->nmi", T[:, :3, :3], P[None, :, :] - T[:, None, :3, 3])
        widths = grasps.widths[sl]
        half_close = np.stack([np.full(len(widths), gripper.hand_height / 2), widths / 2,
                               np.full(len(widths), gripper.finger_depth / 2)], axis=1)
        inside = _in_boxes(pg, np.zeros(3), half_close).astype(np.float32)  # (n,m)
        counts = inside @ onehot[near]  # (n,U): closing-region points per instance
        total = inside.sum(axis=1)
        tgt = grasps.instance_ids[sl]
        col = np.searchsorted(uniq, tgt)
        has = (col < len(uniq)) & (uniq[np.minimum(col, len(uniq) - 1)] == tgt)
        on_target = np.where(has, counts[np.arange(len(tgt)), np.minimum(col, len(uniq) - 1)], 0.0)
        others = counts.copy()
        others[np.arange(len(tgt))[has], col[has]] = 0.0
        safe_total = np.maximum(total, 1.0)
        target_fraction[sl] = on_target / safe_total
        other_fraction[sl] = others.max(axis=1, initial=0.0) / safe_total
        # Finger sweep: each finger box at the opening width, stretched back along -z by the approach.
        centres, half = gripper.finger_boxes(widths)
        other_pt = (point_ids[near][None, :] > 0) & (point_ids[near][None, :] != tgt[:, None])
        for f in range(2):
            c = centres[:, f].copy()
            h = half[:, f].copy()
            c[:, 2] -= approach_distance / 2
            h[:, 2] += approach_distance / 2
            finger_hits[sl] |= np.any(_in_boxes(pg, c, h) & other_pt, axis=1)
    keep = (target_fraction > cfg.iou_i) & (other_fraction < cfg.iou_j) & ~finger_hits
    return ScreeningResult(target_fraction, other_fraction, finger_hits, keep)


def assign_nearest_object(grasps: GraspSet, objects: list[ObjectCloud]) -> GraspSet:
    """The no-screening ablation: each grasp goes to the object with the nearest centroid."""
    if len(grasps) == 0 or not objects:
        return grasps
    centroids = np.stack([o.points.mean(axis=0) for o in objects])
    ids = np.array([o.instance_id for o in objects])
    d = np.linalg.norm(grasps.positions[:, None, :] - centroids[None], axis=2)
    return grasps.with_instance_ids(ids[np.argmin(d, axis=1)])


def select_best_per_target(grasps: GraspSet, keep: np.ndarray | None = None) -> GraspSet:
    """The best-scored kept grasp of each instance id, best first."""
    if keep is not None:
        grasps = grasps[np.asarray(keep, bool)]
    if len(grasps) == 0:
        return grasps
    order = np.argsort(-grasps.scores, kind="stable")
    _, first = np.unique(grasps.instance_ids[order], return_index=True)
    best = order[first]
    return grasps[best].sorted_by_score()
