"""Which grasps survive the depth camera's range error.

A depth camera's range error is largely one scale over the whole image (the benchmark's
"gamma" noise draws one factor per view, standard deviation about 3 %): every point lies
along its viewing ray at (s - 1) times its range from where it was seen. Seen from the
hand, the true scene is then shifted along the line of sight through the grasp by up to
`fraction` x range either way (about 1.8 cm at 0.6 m for 3 %).

The part of that shift along the approach is taken up by the executor's guarded approach
(it stops at the first contact and aims past the planned pose). The part across the
approach moves the object sideways in the hand: along the finger height (2 cm on the
Panda) it leaves the fingers on an edge, and along the closing direction a finger may
come down on the object. So a grasp is *tolerant* when, with the hand shifted by that
sideways part by any amount up to it either way, (1) the open hand still comes in along its approach without
touching the observed scene or the table, and (2) its closing region, fully open, still
holds `min_points_closing` points of its target.

The check is for the few best-scored candidates of each target (`tolerant_among_best`),
batched over all of them: shifted copies of each, in steps no longer than a finger's
thickness out to the full error either way, through the FCL collider.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..config import CandidatesConfig
from ..gripper import GripperGeometry
from ..parallel import map_in_threads, split_ranges
from ..types import GraspSet, ObjectCloud
from .collision import SceneCollider
from .local_frame import ball_pairs_unordered


def sideways_view_shift(poses: np.ndarray, viewpoint: np.ndarray, fraction: float) -> np.ndarray:
    """(N,3) the part across each grasp's approach of `fraction` x range along the line of
    sight from `viewpoint` (3,) to the grasp centre; poses (N,4,4), all in one frame, metres."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    ray = poses[:, :3, 3] - np.asarray(viewpoint, dtype=np.float64).reshape(1, 3)   # range x unit ray
    approach = poses[:, :3, 2]
    along = np.einsum("ij,ij->i", ray, approach)[:, None] * approach
    return fraction * (ray - along)


def closing_region_counts(poses: np.ndarray, points: np.ndarray, gripper: GripperGeometry,
                          offsets: np.ndarray) -> np.ndarray:
    """(K,N) how many of `points` (M,3) lie in the fully open closing region of each pose
    (N,4,4) moved by each of `offsets` (K,N,3), in the poses' frame.

    One neighbour query per pose serves every offset: the points are taken into the grasp
    frame once, and each offset moves the box there."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    offsets = np.asarray(offsets, np.float64)
    K, N = offsets.shape[:2]
    if N == 0 or len(points) == 0:
        return np.zeros((K, N), np.int64)
    tree = cKDTree(points)
    half = gripper.closing_region_half_extents()
    reach = float(np.linalg.norm(half)) + float(np.linalg.norm(offsets, axis=2).max())
    owner, idx = ball_pairs_unordered(tree, poses[:, :3, 3], reach)  # counted only: any order
    R = poses[:, :3, :3]
    local = np.einsum("pij,pi->pj", R[owner], points[idx] - poses[owner, :3, 3])  # R^T (p - t)
    offsets_local = np.einsum("nij,kni->knj", R, offsets)                           # R^T offset
    counts = np.empty((K, N), np.int64)
    for k in range(K):  # K is a handful of shifts
        inside = np.all(np.abs(local - offsets_local[k, owner]) <= half, axis=1)
        counts[k] = np.bincount(owner[inside], minlength=N)
    return counts


def depth_tolerant(grasps: GraspSet, objects: list[ObjectCloud], collider: SceneCollider, viewpoint: np.ndarray,
                   gripper: GripperGeometry, cfg: CandidatesConfig) -> np.ndarray:
    """(N,) True where each grasp passes both tests of the module docstring at every range error
    up to cfg.depth_tolerance either way, its target being the object cloud with its instance id
    (a grasp whose target is not among `objects` is not tolerant). All inputs in one frame
    (metres); viewpoint: (3,) the camera position.

    The shifts are checked in steps of at most a finger's thickness, so that no obstacle
    thinner than a finger lies between two checked positions unseen."""
    n = len(grasps)
    if n == 0:
        return np.zeros(0, bool)
    shift = sideways_view_shift(grasps.poses, viewpoint, cfg.depth_tolerance)
    # Each grasp's own steps (so that its verdict does not depend on the batch it came in),
    # the shorter lists padded with their last, full shift.
    steps = np.maximum(1, np.ceil(np.linalg.norm(shift, axis=1) / gripper.finger_thickness)).astype(np.int64)
    k = np.arange(1, int(steps.max()) + 1)[:, None]
    factors = np.minimum(k, steps[None]) / steps[None]                                     # (S,N) in (0, 1]
    offsets = np.concatenate([factors, -factors])[:, :, None] * shift[None]                # (K,N,3), K = 2S
    K = len(offsets)
    held = np.zeros(n, bool)
    for obj in objects:
        rows = np.flatnonzero(grasps.instance_ids == obj.instance_id)
        if len(rows) == 0 or len(obj.points) == 0:
            continue
        counts = closing_region_counts(grasps.poses[rows], np.asarray(obj.points, np.float64), gripper,
                                       offsets[:, rows])
        held[rows] = (counts >= cfg.min_points_closing).all(axis=0)
    # The collision check, the costly part, only for the grasps that still hold their target.
    rows = np.flatnonzero(held)
    if len(rows):
        shifted = np.tile(grasps.poses[rows], (K, 1, 1))                                   # copy k at rows k*R..
        shifted[:, :3, 3] += offsets[:, rows].reshape(-1, 3)
        free = collider.approach_free(shifted, gripper, cfg.approach_distance).reshape(K, len(rows))
        held[rows] = free.all(axis=0)
    return held


def tolerant_among_best(grasps: GraspSet, objects: list[ObjectCloud], collider: SceneCollider,
                        viewpoint: np.ndarray | None, gripper: GripperGeometry, cfg: CandidatesConfig,
                        threads: int = 1) -> np.ndarray:
    """(N,) True for depth-tolerant grasps among each target's cfg.depth_tolerance_top_k
    best-scored ones, such that the best-scored tolerant grasp of every target that has one is
    marked; all False when cfg.depth_tolerance is 0 or there is no viewpoint.

    A target's grasps are checked best first in widening rank blocks (4, 12, top_k), stopping
    at the first block that holds a tolerant one: the grasp chosen is the one a check of all
    top_k would choose, at a fraction of its cost. Grasps left unchecked are False. `threads`
    parts of a block are checked side by side (each verdict depends on its grasp alone)."""
    n = len(grasps)
    out = np.zeros(n, bool)
    if n == 0 or cfg.depth_tolerance <= 0.0 or viewpoint is None:
        return out
    order = np.lexsort((-grasps.scores, grasps.instance_ids))   # by target, best first within each
    ids_sorted = grasps.instance_ids[order]
    first = np.r_[0, np.flatnonzero(np.diff(ids_sorted)) + 1]
    target_of = np.repeat(np.arange(len(first)), np.diff(np.r_[first, n]))
    rank = np.arange(n) - first[target_of]
    open_target = np.ones(len(first), bool)
    lo = 0
    for hi in sorted({min(b, cfg.depth_tolerance_top_k) for b in (4, 12, cfg.depth_tolerance_top_k)}):
        block = (rank >= lo) & (rank < hi) & open_target[target_of]
        if block.any():
            rows = order[block]
            parts = split_ranges(len(rows), threads, min_part=8)
            verdicts = map_in_threads(lambda j: depth_tolerant(grasps[rows[parts[j][0]:parts[j][1]]], objects, collider,
                                                               viewpoint, gripper, cfg), len(parts), threads)
            out[rows] = np.concatenate(verdicts)
            found = np.zeros(len(first), bool)
            found[target_of[block][out[rows]]] = True
            open_target &= ~found
        lo = hi
    return out
