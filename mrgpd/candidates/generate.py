"""GPD's candidate generation end to end: sample -> local frames -> hand search ->
collision against the whole observed scene.

`prepare_candidates` is GPD's preprocessing of the sampled cloud (table plane,
samples) and `search_candidates` its candidate generation (frames, hand search,
push, collision); `generate_candidates` runs both. The bench times them apart.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..config import CandidatesConfig
from ..errors import InputError
from ..gripper import GripperGeometry
from ..types import GraspSet, ObjectCloud
from .collision import SceneCollider
from .hand_search import hand_search
from .local_frame import local_frames
from .sampling import above_plane, check_points, find_table_plane, sample_indices


@dataclass
class CandidateInput:
    """What the hand search works on, all in the cloud's frame (metres).

    points/normals: (N,3) the sampled cloud (table removed). sample_index: (S,) into points.
    obstacles: (M,3) scene points above the table (the hand search's contacts).
    scene_points: (K,3) the whole observed scene, for the FCL check.
    table_plane: (4,) or None.  viewpoint: (3,) camera position or None.  frame, instance_id: from the input cloud.
    """

    points: np.ndarray
    normals: np.ndarray
    sample_index: np.ndarray
    obstacles: np.ndarray
    scene_points: np.ndarray
    table_plane: np.ndarray | None
    viewpoint: np.ndarray | None
    frame: str
    instance_id: int


def prepare_candidates(cloud: ObjectCloud, scene_points: np.ndarray | None, cfg: CandidatesConfig,
                       rng: np.random.Generator, viewpoint: np.ndarray | None = None) -> CandidateInput:
    """Validate, find the table (cfg.table_remove), drop it, draw cfg.num_samples samples.

    cloud: the cloud to sample on (one object, or a whole scene with instance_id 0), with
    normals facing the camera. scene_points: (K,3) the whole observed scene in the same
    frame (None: the cloud itself). viewpoint: (3,) camera position in that frame, if known.
    Raises InputError for NaN points or missing normals.
    """
    points = check_points(cloud.points, "cloud.points")
    if cloud.normals is None:
        raise InputError("cloud.normals: missing; estimate them first (mrgpd.perception.estimate_normals)")
    normals = np.asarray(cloud.normals, dtype=np.float64)
    if normals.shape != points.shape or not np.all(np.isfinite(normals)):
        raise InputError(f"cloud.normals: expected {points.shape} finite values, got shape {normals.shape}")
    scene = points if scene_points is None else check_points(scene_points, "scene_points")
    plane = find_table_plane(scene, cfg, rng, viewpoint) if cfg.table_remove else None
    keep = above_plane(points, plane, cfg.table_distance)
    points, normals = points[keep], normals[keep]
    obstacles = scene[above_plane(scene, plane, cfg.table_distance)]
    if len(obstacles) == 0:
        obstacles = points
    idx = sample_indices(len(points), cfg.num_samples, rng)
    vp = None if viewpoint is None else np.asarray(viewpoint, dtype=np.float64).reshape(3)
    return CandidateInput(points, normals, idx, obstacles, scene, plane, vp, cloud.frame, int(cloud.instance_id))


def search_candidates(inp: CandidateInput, gripper: GripperGeometry, cfg: CandidatesConfig,
                      workers: int = 1) -> GraspSet:
    """Frames at the samples, hand search against the obstacles, then the FCL check against
    the whole scene, at the grasp and along the approach (cfg.approach_distance). Returns
    collision-free grasps (scores 0) in `inp.frame`."""
    if len(inp.sample_index) == 0:
        return GraspSet.empty(inp.frame)
    tree = cKDTree(inp.points)
    frames = local_frames(inp.points, inp.normals, inp.sample_index, cfg.frame_radius, cfg.axis_radius,
                          tree=tree, workers=workers)
    hands = hand_search(frames, inp.obstacles, gripper, cfg, table_plane=inp.table_plane, viewpoint=inp.viewpoint,
                        workers=workers)
    if len(hands) == 0:
        return GraspSet.empty(inp.frame)
    collider = SceneCollider(inp.scene_points, inp.table_plane, cfg.point_radius, cfg.table_distance, workers)
    free = collider.approach_free(hands.poses, gripper, cfg.approach_distance)
    n = int(free.sum())
    return GraspSet(hands.poses[free], hands.widths[free], np.zeros(n), np.full(n, inp.instance_id, np.int64),
                    inp.frame)


def generate_candidates(cloud: ObjectCloud, scene_points: np.ndarray | None, gripper: GripperGeometry,
                        cfg: CandidatesConfig, rng: np.random.Generator, viewpoint: np.ndarray | None = None,
                        workers: int = 1) -> GraspSet:
    """Collision-free grasp candidates on `cloud` (see prepare_candidates for the inputs),
    poses `T_frame_grasp` in the cloud's frame, instance_ids = cloud.instance_id, scores 0."""
    return search_candidates(prepare_candidates(cloud, scene_points, cfg, rng, viewpoint), gripper, cfg, workers)
