"""Depth to clouds: deprojection, workspace crop, voxels (geometry.voxel_downsample), normals, per-object clouds.

Clouds keep, for each point, the flat pixel index (v * W + u) it came from, so
instance masks can label points (screening) and points can be drawn back onto
the image. Normals are oriented towards the camera, as GPD and Open3D do.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.spatial import cKDTree

from .config import PerceptionConfig
from .errors import InputError
from .geometry import deproject, transform_points, voxel_downsample
from .types import InstanceMasks, ObjectCloud, RGBDFrame


def depth_to_points(frame: RGBDFrame) -> tuple[np.ndarray, np.ndarray]:
    """`points_camera` (N,3) metres and `pixel_index` (N,) for every pixel with a valid depth."""
    return deproject(frame.depth_m, frame.intrinsics)


def crop_workspace(points: np.ndarray, lo, hi) -> np.ndarray:
    """Boolean mask (N,) of points inside the axis-aligned box [lo, hi] (same frame as points)."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    return np.all((points >= lo) & (points <= hi), axis=1)


def smallest_eigenvectors(cov: np.ndarray) -> np.ndarray:
    """Unit eigenvector (N,3) of the smallest eigenvalue of each symmetric (N,3,3) matrix.

    Closed form, vectorised (about 4x faster than `np.linalg.eigh` on a stack of 3x3s, which
    calls LAPACK once per matrix): the smallest eigenvalue by the trigonometric solution of
    the characteristic cubic, its eigenvector as the longest cross product of two rows of
    (C - lambda I). Where that is ill-conditioned (two equal smallest eigenvalues, a zero
    matrix) the rows go to `np.linalg.eigh`.
    """
    a, b, c = cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2]
    d, e, f = cov[:, 0, 1], cov[:, 1, 2], cov[:, 0, 2]
    q = (a + b + c) / 3.0
    aq, bq, cq = a - q, b - q, c - q
    p = np.sqrt((aq * aq + bq * bq + cq * cq + 2.0 * (d * d + e * e + f * f)) / 6.0)
    det = aq * (bq * cq - e * e) - d * (d * cq - e * f) + f * (d * e - bq * f)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.clip(det / (2.0 * p ** 3), -1.0, 1.0)
    lam = q + 2.0 * p * np.cos(np.arccos(np.nan_to_num(r)) / 3.0 + 2.0 * np.pi / 3.0)
    r0 = np.stack([a - lam, d, f], axis=1)
    r1 = np.stack([d, b - lam, e], axis=1)
    r2 = np.stack([f, e, c - lam], axis=1)
    cross = np.stack([np.cross(r0, r1), np.cross(r0, r2), np.cross(r1, r2)], axis=1)   # (N,3,3)
    sq = np.einsum("nij,nij->ni", cross, cross)
    best = np.argmax(sq, axis=1)
    vec = np.take_along_axis(cross, best[:, None, None], axis=1)[:, 0]
    length = np.sqrt(np.take_along_axis(sq, best[:, None], axis=1)[:, 0])
    # The cross product's length scales as p^2; far below that the rows are (nearly) parallel.
    bad = ~(length > 1e-6 * p * p) | ~np.isfinite(length)
    out = vec / np.where(bad, 1.0, length)[:, None]
    if np.any(bad):
        out[bad] = np.linalg.eigh(cov[bad])[1][:, :, 0]
    return out


def estimate_normals(points: np.ndarray, viewpoint: np.ndarray, radius: float, max_nn: int,
                     outward_from_centroid: bool = False, workers: int = -1) -> np.ndarray:
    """Unit normals (N,3) of (N,3) `points` (metres, any frame) by local PCA, flipped to face
    `viewpoint` (3,, same frame), or, for a complete scan of one object, to point away from its centroid.

    The neighbourhood of a point is its `max_nn` nearest points (itself included) within `radius` m,
    Open3D's hybrid search; the normal is the eigenvector of the smallest eigenvalue of their
    covariance (`smallest_eigenvectors`). A point with fewer than 3 neighbours gets the unit vector towards `viewpoint`.
    `workers`: threads for the neighbour search (-1: all cores).
    """
    points = np.asarray(points, dtype=np.float64)
    n = len(points)
    viewpoint = np.asarray(viewpoint, dtype=np.float64)
    if n == 0:
        return np.zeros((0, 3))

    k = int(min(max(max_nn, 1), n))
    dist, idx = cKDTree(points).query(points, k=k, distance_upper_bound=radius, workers=workers)
    dist, idx = dist.reshape(n, k), idx.reshape(n, k)
    valid = dist <= radius            # missing neighbours come back as inf (index n)
    count = valid.sum(axis=1)
    # Neighbourhood sums of the first and second moments as one sparse (N,N) x (N,9) product,
    # about the cloud's centroid so the subtraction below keeps float64 precision.
    x = points - points.mean(axis=0)
    moments = np.empty((n, 9))
    moments[:, :3] = x
    moments[:, 3:6] = x * x[:, :1]               # xx xy xz
    moments[:, 6:8] = x[:, 1:] * x[:, 1:2]       # yy yz
    moments[:, 8] = x[:, 2] * x[:, 2]            # zz
    adjacency = csr_matrix((np.ones(int(count.sum())), idx[valid], np.concatenate([[0], np.cumsum(count)])),
                           shape=(n, n))
    s = (adjacency @ moments) / np.maximum(count, 1)[:, None]
    m = s[:, :3]
    cov = np.empty((n, 3, 3))
    cov[:, 0, :] = s[:, 3:6] - m[:, :1] * m
    cov[:, 1, 1:] = s[:, 6:8] - m[:, 1:2] * m[:, 1:]
    cov[:, 2, 2] = s[:, 8] - m[:, 2] * m[:, 2]
    cov[:, 1, 0], cov[:, 2, 0], cov[:, 2, 1] = cov[:, 0, 1], cov[:, 0, 2], cov[:, 1, 2]
    normals = smallest_eigenvectors(cov)
    to_view = viewpoint - points
    few = count < 3
    if np.any(few):
        norm = np.linalg.norm(to_view[few], axis=1, keepdims=True)
        normals[few] = np.where(norm > 0, to_view[few] / np.maximum(norm, 1e-300), [0.0, 0.0, 1.0])
    if outward_from_centroid:
        flip = np.einsum("ij,ij->i", normals, points - points.mean(axis=0)) < 0
    else:
        flip = np.einsum("ij,ij->i", normals, to_view) < 0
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
    cfg.workspace_min/max), voxel-filtered, normals towards the camera, pixel indices kept.
    The depth is taken as it is: a calibrated frame is mrgpd.depth_scale's."""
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
