"""The geometric segmenter: table-plane removal + Euclidean clustering (no colour, no classes).

It also completes another segmenter's masks (`add_unexplained_clusters`): scene points that
no mask holds and that lie away from every masked object are clustered the same way, and
each cluster becomes one more instance, labelled "object". An object the Mask R-CNN missed
is then still grasped, instead of ending a clutter-removal round with "nothing found".

For depth frames and for bare point clouds (docs/FORMATS.md, "Point clouds": `.pcd`/`.ply` input is
never segmented by Mask R-CNN). The table is the support plane (mrgpd.support_plane); what
lies above it is clustered with DBSCAN (Euclidean clustering with a density floor; `dbscan`,
Open3D's `cluster_dbscan` in numpy and scipy, the same labels). Clustering runs on voxel
centroids, not raw points, so its cost does not grow with the image resolution; every point
inherits its voxel's cluster.

A cluster that is a wall (`wall_clusters`: within cfg.wall_thickness of one plane that
stands steeper than 45 degrees, and wider than the gripper's opening in both directions of that
plane: a bin's or a box's side, a partition) is structure, not an object: no parallel jaw closes
round it, and its points stay obstacles in the scene cloud like every other point. Level
surfaces are left as they were: the top of a large object seen from above is one.

The plane's RANSAC is ours (`geometry.fit_plane_ransac`, numpy, vectorised over hypotheses)
rather than Open3D's `segment_plane`, because Open3D's draws from a global, unseeded
generator and our results must be reproducible from a seed.
"""
from __future__ import annotations

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..config import Config, SegmentationConfig
from ..geometry import transform_points, voxel_centroids
from ..gripper import GripperGeometry
from ..perception import crop_workspace, depth_to_points
from ..support_plane import SupportPlane, find_support_plane
from ..types import InstanceMasks, ObjectCloud, RGBDFrame

UP_WORLD = np.array([0.0, 0.0, 1.0])


def cluster_cloud(points: np.ndarray, cfg: SegmentationConfig, table_distance: float,
                  up: np.ndarray | None = None, seed: int = 0, viewpoint: np.ndarray | None = None,
                  support: SupportPlane | None = None, wall_extent: float = 0.0) -> np.ndarray:
    """Cluster label (N,) int64 of each of the (N,3) `points` (metres): 0..K-1 by cluster size
    (largest first), -1 for the support plane, points below it, noise and small clusters, and,
    where `wall_extent` (m, the gripper's opening; 0: none) is given and up is known (the
    support plane's normal, else `up`), walls (`wall_clusters`).

    `table_distance`: m, the table plane's smallest inlier band (perception.table_distance).
    `support`: the scene's support plane (mrgpd.support_plane) in the points' frame; None: found
    here (`find_support_plane`, band from table_distance, RANSAC seeded from `seed`) with
    `up` (3,), the world's up direction in the points' frame, and `viewpoint` (3,), the camera,
    where known; with neither, the cloud is taken to be in the camera frame (camera at the
    origin). Where the plane is refused, the points near the refusal's floor are dropped.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    labels = np.full(len(points), -1, np.int64)
    finite = np.all(np.isfinite(points), axis=1)
    idx = np.flatnonzero(finite)
    if len(idx) < cfg.cluster_min_points:
        return labels
    pts = points[idx]
    if support is None:
        vp = np.zeros(3) if up is None and viewpoint is None else viewpoint
        support = find_support_plane(pts, np.random.default_rng(seed), table_distance, cfg.plane_min_fraction,
                                     vp, up)
    if support.floor is not None:
        above = pts @ support.floor[:3] + support.floor[3] > max(table_distance, support.band)
        idx, pts = idx[above], pts[above]
    if len(idx) < cfg.cluster_min_points:
        return labels
    voxel_labels, inverse = _cluster_voxels(pts, cfg)
    point_labels = voxel_labels[inverse]
    # Drop small clusters (counted in points), then number the rest by size.
    valid = point_labels >= 0
    sizes = np.bincount(point_labels[valid], minlength=int(voxel_labels.max(initial=-1)) + 1)
    order = np.argsort(-sizes, kind="stable")
    keep = order[sizes[order] >= cfg.cluster_min_points]
    up_dir = support.plane[:3] if support.plane is not None else up
    if wall_extent > 0 and up_dir is not None and len(keep):
        keep = keep[~wall_clusters(pts, point_labels, keep, np.asarray(up_dir, np.float64), cfg.wall_thickness,
                                   wall_extent)]
    remap = np.full(len(sizes) + 1, -1, np.int64)  # last slot maps label -1 to -1
    remap[keep] = np.arange(len(keep))
    labels[idx] = remap[point_labels]
    return labels


def wall_clusters(points: np.ndarray, labels: np.ndarray, clusters: np.ndarray, up: np.ndarray,
                  thickness: float, min_extent: float) -> np.ndarray:
    """Per cluster id in `clusters` (K,), whether it is a wall: 95 % of its points within
    `thickness` (m) of its least-squares plane, that plane's normal more than 45 degrees from
    `up` (3,), and more than `min_extent` (m) across in both of the plane's principal directions
    (2.5-97.5 percentile spans, so a few stray points do not widen it). `points` (N,3), `labels`
    (N,) the cluster id of each point. thickness <= 0: none is.

    The front wall of the bin a PhoXi sees in ../shared/real/frames/gqcnn_phoxi_fcgqcnn_0 is
    37 x 15 cm and 7 mm thick at the 95th percentile; an object a jaw can hold is narrower than
    its opening in some direction.
    """
    out = np.zeros(len(clusters), bool)
    if thickness <= 0:
        return out
    up = up / np.linalg.norm(up)
    for i, k in enumerate(clusters):
        p = points[labels == k]
        centred = p - p.mean(axis=0)
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        proj = centred @ vt.T  # columns: the two in-plane principal directions, then the normal
        spans = np.percentile(proj[:, :2], 97.5, axis=0) - np.percentile(proj[:, :2], 2.5, axis=0)
        out[i] = (abs(vt[2] @ up) < np.sqrt(0.5) and np.percentile(np.abs(proj[:, 2]), 95) < thickness
                  and spans.min() > min_extent)
    return out


def dbscan(points: np.ndarray, eps: float, min_points: int) -> np.ndarray:
    """DBSCAN labels (N,) int64 of (N,3) `points` (metres): Open3D's `cluster_dbscan`, the same
    labels, vectorised. A point is core when at least `min_points` points (itself included) lie
    within `eps` of it; clusters are the connected groups of core points (linked within eps),
    numbered 0.. in the order of their lowest point index, as Open3D's scan finds them; a non-core
    point within eps of a core point joins the lowest-numbered such cluster (the one whose
    expansion reaches it first there); the rest are noise, -1.

    Ours rather than Open3D's: importing open3d costs a process 1.0-1.7 s and about 100 MB, on
    every frame whose masks leave points to cluster."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    n = len(points)
    labels = np.full(n, -1, np.int64)
    if n == 0:
        return labels
    pairs = cKDTree(points).query_pairs(eps, output_type="ndarray")            # (P,2), i < j
    core = 1 + np.bincount(pairs.reshape(-1), minlength=n) >= min_points
    core_idx = np.flatnonzero(core)
    if len(core_idx) == 0:
        return labels
    position = np.full(n, -1, np.int64)
    position[core_idx] = np.arange(len(core_idx))
    linked = pairs[core[pairs[:, 0]] & core[pairs[:, 1]]]
    graph = coo_matrix((np.ones(len(linked), np.int8), (position[linked[:, 0]], position[linked[:, 1]])),
                       shape=(len(core_idx), len(core_idx)))
    count, component = connected_components(graph, directed=False)
    _, first = np.unique(component, return_index=True)   # core_idx ascending: each one's lowest index
    rank = np.empty(count, np.int64)
    rank[np.argsort(core_idx[first], kind="stable")] = np.arange(count)
    labels[core_idx] = rank[component]
    # Border points: the lowest cluster among their core neighbours.
    lowest = np.full(n, count, np.int64)
    for a, b in ((0, 1), (1, 0)):
        edge = core[pairs[:, a]] & ~core[pairs[:, b]]
        np.minimum.at(lowest, pairs[edge, b], labels[pairs[edge, a]])
    border = ~core & (lowest < count)
    labels[border] = lowest[border]
    return labels


def _cluster_voxels(points: np.ndarray, cfg: SegmentationConfig) -> tuple[np.ndarray, np.ndarray]:
    """DBSCAN on voxel centroids: (voxel labels (V,), inverse (N,) voxel of each point)."""
    centroids, inverse = voxel_centroids(points, cfg.cluster_voxel)
    return dbscan(centroids, cfg.cluster_eps, cfg.cluster_density), inverse


class GeometricSegmenter:
    """Table removal + Euclidean clustering of a frame's depth, as masks labelled "object".

    The cloud is cropped to `cfg.perception` workspace (world frame) first; scores are 1.
    """

    def __init__(self, cfg: Config, seed: int = 0) -> None:
        self.cfg = cfg
        self.seed = seed
        self.wall_extent = GripperGeometry.load(cfg.gripper).max_width

    def segment(self, frame: RGBDFrame) -> InstanceMasks:
        H, W = frame.shape
        points_camera, pixel_index = depth_to_points(frame)
        points_world = transform_points(frame.T_world_camera, points_camera)
        inside = crop_workspace(points_world, self.cfg.perception.workspace_min, self.cfg.perception.workspace_max)
        labels = cluster_cloud(points_world[inside], self.cfg.segmentation, self.cfg.perception.table_distance,
                               up=UP_WORLD, seed=self.seed, viewpoint=np.asarray(frame.T_world_camera)[:3, 3],
                               wall_extent=self.wall_extent)
        ids = np.zeros(H * W, np.uint16)
        on = labels >= 0
        ids[pixel_index[inside][on]] = labels[on] + 1
        return InstanceMasks.from_id_image(ids.reshape(H, W))


UNEXPLAINED_LABEL = "object"


def _pixel_spacing(px: np.ndarray, W: int) -> int:
    """Median distance (pixels, rounded up, 1..15) from each of the flat pixel indices `px` to
    its nearest other one."""
    if len(px) < 2:
        return 1
    uv = np.c_[px % W, px // W].astype(np.float64)
    d, _ = cKDTree(uv).query(uv, k=2)
    return int(np.clip(np.ceil(np.median(d[:, 1])), 1, 15))


def _filled_mask(px: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H*W,) bool: the flat pixels `px` of a cluster's points, gaps closed. The scene cloud holds
    one point per voxel, a pixel every few pixels: a closing as wide as the points' typical
    spacing, then one pixel more, so the mask is filled, not dotted."""
    H, W = shape
    m = np.zeros(H * W, np.uint8)
    m[px] = 1
    r = _pixel_spacing(px, W)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    m = cv2.dilate(cv2.morphologyEx(m.reshape(H, W), cv2.MORPH_CLOSE, disc), np.ones((3, 3), np.uint8))
    return m.reshape(-1).astype(bool)


def add_unexplained_clusters(masks: InstanceMasks, scene: ObjectCloud, cfg: SegmentationConfig,
                             table_distance: float, shape: tuple[int, int], seed: int = 0,
                             support: SupportPlane | None = None, wall_extent: float = 0.0) -> InstanceMasks:
    """`masks` completed by the scene points that no mask holds: clustered as in `cluster_cloud`
    (those within cfg.unexplained_margin of a masked point left out: mask borders and a
    half-masked object's other side are not new objects), each cluster either joins a mask or
    becomes one more mask (label "object", score 0); walls wider than `wall_extent` (m, the
    gripper's opening) are neither (`wall_clusters`).

    A cluster joins the mask it lies against when at least cfg.unexplained_join_fraction of its
    points are within unexplained_margin + cluster_eps of that mask's points: it is the rest of
    an object the network masked short (on real piles such pieces were most of the new masks:
    fragments of 76-636 pixels on masked objects), and a separate object that touches a mask
    lies mostly beyond that band. The table is the scene's `support` plane (world frame; None:
    found as in `cluster_cloud`, its smallest band `table_distance`, perception.table_distance);
    clusters need cfg.cluster_min_points points.

    scene: the world-frame scene cloud (z up) with each point's pixel index in an image of
    `shape` (H,W). A cluster's pixels are its points' pixels, gaps closed (`_filled_mask`), less
    those another mask holds. Returns `masks` itself when nothing is unexplained.
    """
    H, W = shape
    if len(scene) == 0:
        return masks
    flat = masks.masks.reshape(len(masks), H * W)
    covered = flat.any(axis=0) if len(masks) else np.zeros(H * W, bool)
    pix = scene.pixel_index
    masked = (pix >= 0) & covered[np.maximum(pix, 0)]
    free = np.flatnonzero(~masked)
    if len(free) < cfg.cluster_min_points:
        return masks
    tree, owner = None, None
    if masked.any():
        # The masked objects' points, away from the table: those lying on it are its points.
        if support is None:
            support = find_support_plane(scene.points, np.random.default_rng(seed), table_distance,
                                         cfg.plane_min_fraction, None, UP_WORLD)
        plane = support.floor
        obj = masked if plane is None else masked & (scene.points @ plane[:3] + plane[3] >
                                                     max(table_distance, support.band))
        if obj.any():
            obj_idx = np.flatnonzero(obj)
            owner = flat[:, pix[obj_idx]].argmax(axis=0)  # the mask of each object point
            tree = cKDTree(scene.points[obj_idx])
            d, _ = tree.query(scene.points[free], distance_upper_bound=cfg.unexplained_margin)
            free = free[~np.isfinite(d)]
    labels = cluster_cloud(scene.points[free], cfg, table_distance, up=UP_WORLD, seed=seed, support=support,
                           wall_extent=wall_extent)
    if labels.max(initial=-1) < 0:
        return masks
    joined = flat.copy()
    new = []
    band = cfg.unexplained_margin + cfg.cluster_eps
    for k in range(int(labels.max()) + 1):
        members = free[labels == k]
        px = pix[members]
        filled = _filled_mask(px[px >= 0], shape) & ~covered
        if tree is not None:
            d, j = tree.query(scene.points[members], distance_upper_bound=band)
            near = np.isfinite(d)
            if near.mean() >= cfg.unexplained_join_fraction:
                to = int(np.bincount(owner[j[near]], minlength=len(masks)).argmax())
                joined[to] |= filled
                continue
        new.append(filled)
    if not new and np.array_equal(joined, flat):
        return masks
    next_id = int(masks.instance_ids.max(initial=0)) + 1
    all_masks = np.concatenate([joined, np.asarray(new, bool).reshape(len(new), H * W)]).reshape(-1, H, W)
    ids = np.r_[masks.instance_ids, np.arange(next_id, next_id + len(new))]
    return InstanceMasks(all_masks, ids, list(masks.labels) + [UNEXPLAINED_LABEL] * len(new),
                         np.r_[masks.scores, np.zeros(len(new))])
