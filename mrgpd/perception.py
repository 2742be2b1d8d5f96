"""Depth to clouds: deprojection, workspace crop, voxels, normals, per-object clouds.

Clouds keep, for each point, the flat pixel index (v * W + u) it came from, so
instance masks can label points (screening) and points can be drawn back onto
the image. Normals are oriented towards the camera, as GPD and Open3D do.
"""
from __future__ import annotations

import numpy as np

from .config import PerceptionConfig
from .errors import InputError
from .geometry import deproject, transform_points
from .types import InstanceMasks, ObjectCloud, RGBDFrame


def depth_to_points(frame: RGBDFrame) -> tuple[np.ndarray, np.ndarray]:
    """`points_camera` (N,3) metres and `pixel_index` (N,) for every pixel with a valid depth."""
    return deproject(frame.depth_m, frame.intrinsics)


def crop_workspace(points: np.ndarray, lo, hi) -> np.ndarray:
    """Boolean mask (N,) of points inside the axis-aligned box [lo, hi] (same frame as points)."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    return np.all((points >= lo) & (points <= hi), axis=1)


def voxel_downsample(points: np.ndarray, voxel_size: float,
                     normals: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """One point per occupied voxel (the first one met), so each kept point is a real
    measurement with its own pixel index. Returns (points, normals, kept_index)."""
    if voxel_size <= 0 or len(points) == 0:
        idx = np.arange(len(points))
        return points, normals, idx
    keys = np.floor(points / voxel_size).astype(np.int64)
    _, kept = np.unique(keys, axis=0, return_index=True)
    kept.sort()
    return points[kept], (normals[kept] if normals is not None else None), kept


def estimate_normals(points: np.ndarray, viewpoint: np.ndarray, radius: float, max_nn: int,
                     outward_from_centroid: bool = False) -> np.ndarray:
    """Unit normals (N,3) from local PCA (Open3D hybrid KD-tree search), flipped to face `viewpoint` (3,),
    or, for a complete scan of one object, to point away from its centroid."""
    import open3d as o3d

    if len(points) == 0:
        return np.zeros((0, 3))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    normals = np.asarray(pcd.normals, dtype=np.float64).copy()
    # Orient by hand (vectorised, same rule as orient_normals_towards_camera_location).
    if outward_from_centroid:
        flip = np.einsum("ij,ij->i", normals, points - points.mean(axis=0)) < 0
    else:
        flip = np.einsum("ij,ij->i", normals, np.asarray(viewpoint, dtype=np.float64) - points) < 0
    normals[flip] *= -1
    return normals


def points_to_cloud(points: np.ndarray, viewpoint: np.ndarray, cfg: PerceptionConfig, frame: str,
                    pixel_index: np.ndarray | None = None, normals: np.ndarray | None = None,
                    crop: bool = False, instance_id: int = 0, label: str = "scene",
                    outward_from_centroid: bool = False) -> ObjectCloud:
    """A cloud from raw points: drop non-finite points, optional workspace crop, voxel filter,
    normals towards `viewpoint` (estimated unless given). `pixel_index` -1 when unknown."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points: expected shape (N,3), got {points.shape}")
    pix = np.full(len(points), -1, np.int64) if pixel_index is None else np.asarray(pixel_index, np.int64)
    keep = np.all(np.isfinite(points), axis=1)
    if crop:
        keep &= crop_workspace(points, cfg.workspace_min, cfg.workspace_max)
    points, pix = points[keep], pix[keep]
    normals = normals[keep] if normals is not None else None
    points, normals, kept = voxel_downsample(points, cfg.voxel_size, normals)
    pix = pix[kept]
    if normals is None:
        normals = estimate_normals(points, viewpoint, cfg.normal_radius, cfg.normal_max_nn, outward_from_centroid)
    return ObjectCloud(instance_id, label, points, normals, pix, 1.0, frame)


def scene_cloud(frame: RGBDFrame, cfg: PerceptionConfig) -> ObjectCloud:
    """The observed scene in the world frame: deprojected, workspace-cropped (world box
    cfg.workspace_min/max), voxel-filtered, normals towards the camera, pixel indices kept."""
    points_camera, pixel_index = depth_to_points(frame)
    points_world = transform_points(frame.T_world_camera, points_camera)
    camera_world = np.asarray(frame.T_world_camera)[:3, 3]
    return points_to_cloud(points_world, camera_world, cfg, "world", pixel_index, crop=True)


def object_clouds(frame: RGBDFrame, masks: InstanceMasks, cfg: PerceptionConfig,
                  scene: ObjectCloud | None = None) -> list[ObjectCloud]:
    """One `ObjectCloud` per mask: the scene-cloud points whose pixel lies inside the mask.

    Objects with fewer than cfg.min_object_points points are dropped (too little to grasp).
    Normals come from the whole scene cloud, so they are not biased at mask borders.
    """
    scene = scene_cloud(frame, cfg) if scene is None else scene
    if len(masks) == 0 or len(scene) == 0:
        return []
    H, W = frame.depth_m.shape
    if masks.masks.shape[1:] != (H, W):
        raise InputError(f"masks: size {masks.masks.shape[2]}x{masks.masks.shape[1]} differs from the "
                         f"{W}x{H} depth image")
    flat = masks.masks.reshape(len(masks), -1)
    valid = scene.pixel_index >= 0
    clouds = []
    for k in range(len(masks)):  # one per object, not per point: K is small
        sel = np.zeros(len(scene), bool)
        sel[valid] = flat[k, scene.pixel_index[valid]]
        if sel.sum() < cfg.min_object_points:
            continue
        clouds.append(ObjectCloud(int(masks.instance_ids[k]), masks.labels[k], scene.points[sel],
                                  scene.normals[sel] if scene.normals is not None else None,
                                  scene.pixel_index[sel], float(masks.scores[k]), scene.frame))
    return clouds
