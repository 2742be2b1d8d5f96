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
from scipy.spatial import cKDTree

from ..candidates.local_frame import ball_pairs_unordered
from ..config import ScreeningConfig
from ..gripper import GripperGeometry
from ..parallel import map_in_threads, split_ranges
from ..types import GraspSet, InstanceMasks, ObjectCloud


def label_points(pixel_index: np.ndarray, masks: InstanceMasks) -> np.ndarray:
    """Instance id (N,) of each point from the mask holding its pixel; 0 for background or unknown pixel."""
    ids = masks.to_id_image().reshape(-1).astype(np.int64)
    pixel_index = np.asarray(pixel_index, np.int64)
    out = np.zeros(len(pixel_index), np.int64)
    ok = pixel_index >= 0
    out[ok] = ids[pixel_index[ok]]
    return out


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
                      cfg: ScreeningConfig, approach_distance: float = 0.05, threads: int = 1) -> ScreeningResult:
    """Judge each grasp against its target `grasps.instance_ids` with labelled points.

    points: (M,3) observed scene points, same frame as the grasp poses.  point_ids: (M,)
    instance id of each point (0 = background/table). approach_distance: how far back along
    the approach the fingers travel in (the pre-grasp offset), in metres.
    Vectorised over (grasp, nearby point) pairs from one KD-tree query; `threads` parts of
    the grasps are judged side by side (each verdict depends on its grasp alone).
    """
    n = len(grasps)
    if n == 0 or len(points) == 0:
        return ScreeningResult(np.zeros(n), np.zeros(n), np.zeros(n, bool), np.zeros(n, bool))
    points = np.asarray(points, np.float64)
    point_ids = np.asarray(point_ids, np.int64)
    # The trees belong to the scene, built once for all parts: all points (closing region) and,
    # per target, the points of the other instances (finger sweep).
    scene_tree = cKDTree(points)
    objects = point_ids > 0
    sweep_trees = {}
    for u in np.unique(grasps.instance_ids):
        others = np.flatnonzero(objects & (point_ids != u))
        if len(others):
            sweep_trees[int(u)] = (others, cKDTree(points[others]))
    parts = split_ranges(n, threads)
    results = map_in_threads(lambda k: _screen(grasps[parts[k][0]:parts[k][1]], points, point_ids, scene_tree,
                                               sweep_trees, gripper, cfg, approach_distance), len(parts), threads)
    if len(results) == 1:
        return results[0]
    return ScreeningResult(*(np.concatenate([getattr(r, f) for r in results]) for f in
                             ("target_fraction", "other_fraction", "finger_hits_other", "keep")))


def _screen(grasps: GraspSet, points: np.ndarray, point_ids: np.ndarray, scene_tree, sweep_trees: dict,
            gripper: GripperGeometry, cfg: ScreeningConfig, approach_distance: float) -> ScreeningResult:
    """screen_candidates on one part of the grasps; `scene_tree` holds all `points`,
    `sweep_trees[u]` = (indices, tree) of the points of instances other than target u."""
    n = len(grasps)
    tgt_all = grasps.instance_ids
    R, t = grasps.poses[:, :3, :3], grasps.positions

    # Closing region: all points (table included, it is not the target either). The pairs within
    # the box's bounding sphere come as flat arrays in no order (only counts are taken of them);
    # the thin x extent (hand_height) drops most before the full transform, with a margin so
    # that the test on the transformed points alone decides.
    r_close = float(np.linalg.norm(gripper.closing_region_half_extents()))
    owner, idx = ball_pairs_unordered(scene_tree, t, r_close)
    x_axis = R[:, :, 0]
    x = np.einsum("pi,pi->p", points[idx], x_axis[owner]) - np.einsum("ni,ni->n", t, x_axis)[owner]
    near = np.abs(x) <= gripper.hand_height / 2 + 1e-9
    owner, idx = owner[near], idx[near]
    local = np.einsum("pij,pi->pj", R[owner], points[idx] - t[owner])
    w = grasps.widths[owner]
    in_closing = ((np.abs(local[:, 0]) <= gripper.hand_height / 2) & (np.abs(local[:, 1]) <= w / 2)
                  & (np.abs(local[:, 2]) <= gripper.finger_depth / 2))
    pid = point_ids[idx]
    target = tgt_all[owner]
    total = np.bincount(owner[in_closing], minlength=n).astype(np.float64)
    on_target = np.bincount(owner[in_closing & (pid == target)], minlength=n)
    # Largest count on one other instance: count (grasp, instance) pairs, then max per grasp.
    other = in_closing & (pid > 0) & (pid != target)
    other_max = np.zeros(n)
    if np.any(other):
        pairs, counts = np.unique(np.stack([owner[other], pid[other]], axis=1), axis=0, return_counts=True)
        np.maximum.at(other_max, pairs[:, 0], counts)
    safe_total = np.maximum(total, 1.0)
    target_fraction = on_target / safe_total
    other_fraction = other_max / safe_total
    # Finger sweep: each finger box at the opening, stretched back along -z over the approach.
    # Only points of instances other than the grasp's target can make it fail, so each target
    # gets one tree of those points, queried with a ball around each stretched finger box.
    centres, half = gripper.finger_boxes(grasps.widths)            # (n,2,3) in grasp frames
    centres = centres.copy()
    centres[:, :, 2] -= approach_distance / 2
    half = half.copy()
    half[:, :, 2] += approach_distance / 2
    r_sweep = float(np.linalg.norm(half[0, 0]))  # the same for every finger
    centres_world = t[:, None, :] + np.einsum("nij,nkj->nki", R, centres)  # (n,2,3)
    finger_hits = np.zeros(n, bool)
    for u in np.unique(tgt_all):
        if int(u) not in sweep_trees:
            continue
        others, tree = sweep_trees[int(u)]
        g = np.flatnonzero(tgt_all == u)
        q, j = ball_pairs_unordered(tree, centres_world[g].reshape(-1, 3), r_sweep)
        if len(q) == 0:
            continue
        grasp, finger = g[q // 2], q % 2
        local = np.einsum("pji,pj->pi", R[grasp], points[others[j]] - t[grasp])  # R^T (p - t)
        inside = np.all(np.abs(local - centres[grasp, finger]) <= half[grasp, finger], axis=1)
        finger_hits[grasp[inside]] = True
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


def select_best_per_target(grasps: GraspSet, keep: np.ndarray | None = None,
                           prefer: np.ndarray | None = None) -> tuple[GraspSet, np.ndarray]:
    """The best kept grasp of each instance id, best first, and whether each was a preferred one.

    keep: (N,) bool, the grasps that may be chosen (None: all). prefer: (N,) bool or int, grasps
    chosen before any other of their target and, across targets, ranked first (the depth-tolerant
    ones; an int ranks tiers, higher first; None: none); then by score. Returns (GraspSet, (T,)
    prefer of each, as given)."""
    n = len(grasps)
    prefer = np.zeros(n, bool) if prefer is None else np.asarray(prefer)
    if prefer.dtype != bool:
        prefer = prefer.astype(np.int64)
    if keep is not None:
        keep = np.asarray(keep, bool)
        grasps, prefer = grasps[keep], prefer[keep]
    if len(grasps) == 0:
        return grasps, np.zeros(0, prefer.dtype)
    rank = -prefer.astype(np.int64)
    order = np.lexsort((-grasps.scores, rank))
    _, first = np.unique(grasps.instance_ids[order], return_index=True)
    best = order[first]
    best = best[np.lexsort((-grasps.scores[best], rank[best]))]
    return grasps[best], prefer[best]
