"""GPD's grasp images, built for every candidate at once.

A grasp image describes the observed geometry inside a hand-aligned volume
(the "image volume"): a box in the grasp frame (docs/FORMATS.md) that starts
at the hand base and reaches `volume_depth` along the approach (z), spans
`volume_width` across the closing direction (y) and +-`volume_half_height`
along the hand axis (x). With the defaults derived from the gripper this is
GPD's default volume (6 cm x 10 cm x 4 cm for the Panda-like hand).

Unit coordinates inside the volume, each in [0, 1):
    a = approach (0 at the hand base), c = closing (0 at -y), h = hand axis (0 at -x).

Three orthographic projections, as GPD lays them out (rows are drawn with the
first coordinate growing upwards, i.e. row = size - 1 - cell):
    view 0: rows a, columns c, depth h   (looking along the hand axis)
    view 1: rows h, columns c, depth a   (looking along the approach)
    view 2: rows h, columns a, depth c   (looking along the closing direction)

The 15-channel image holds, per view v, channels 5v .. 5v+4:
    |n_a|, |n_c|, |n_h|  absolute normal components (hand frame) of the points in a cell;
    depth                1 - depth coordinate of the cell's nearest point (a height map; near = bright);
    occluded             the fraction of the cell's column (along the view's depth axis) that
                         lies behind the observed surface as seen from the camera.
The 3-channel image is view 0's three normal channels (GPD's 3-channel variant).

Differences from GPD, on purpose: a cell with several points keeps each channel's largest
value (GPD averages; at 3 mm voxels and 1-1.7 mm cells nearly every cell holds one point,
and a max-scatter needs no sort); channels keep absolute values in [0, 1] instead of
GPD's per-image min-max stretch (so the network sees where the surface sits
between the fingers); the occluded space is tested against a z-buffer of the
whole cloud (occluders outside the volume count too) on a coarse grid instead of
GPD's sampled shadow rays. Like GPD, every channel is dilated by a 3x3 max filter
to close the gaps between points.
"""
from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError
from ..gripper import GripperGeometry
from ..parallel import map_in_threads, split_ranges
from ..types import GraspSet

NUM_VIEWS = 3
CHANNELS_PER_VIEW = 5
_HANDS_PER_CHUNK = 256
# (row axis, column axis, depth axis) per view, indices into unit coords (a, c, h).
VIEW_AXES = ((0, 1, 2), (2, 1, 0), (2, 0, 1))


def image_volume(gripper: GripperGeometry, volume_depth: float = 0.0, volume_width: float = 0.0,
                 volume_half_height: float = 0.0) -> tuple[float, float, float]:
    """(depth, width, half_height) of the image volume in metres; zeros take GPD's gripper-derived defaults."""
    depth = volume_depth or gripper.finger_depth + 0.01
    width = volume_width or gripper.max_width + 2 * gripper.finger_thickness
    half_height = volume_half_height or gripper.hand_height
    return float(depth), float(width), float(half_height)


def _dilate3(img: np.ndarray) -> np.ndarray:
    """3x3 max filter over the last two axes of (..., H, W); a new array."""
    out = img.copy()
    np.maximum(out[..., 1:, :], img[..., :-1, :], out=out[..., 1:, :])
    np.maximum(out[..., :-1, :], img[..., 1:, :], out=out[..., :-1, :])
    rows = out.copy()
    np.maximum(out[..., :, 1:], rows[..., :, :-1], out=out[..., :, 1:])
    np.maximum(out[..., :, :-1], rows[..., :, 1:], out=out[..., :, :-1])
    return out


def _dilate3_stack(img: np.ndarray) -> np.ndarray:
    """3x3 max filter of uint8 images (..., H, W), each image on its own; a new array.

    OpenCV's SIMD dilation runs on the whole stack as one tall image; then the first and
    last row of each image, which saw a row of the neighbouring image, are redone alone.
    """
    H, W = img.shape[-2:]
    stack = img.reshape(-1, H, W)
    kernel = np.ones((3, 3), np.uint8)
    out = cv2.dilate(stack.reshape(-1, W), kernel).reshape(stack.shape)
    row = np.ones((1, 3), np.uint8)
    for r, nb in ((0, 1), (H - 1, H - 2)):
        both = np.maximum(stack[:, r], stack[:, nb])                 # (K, W): the row and its in-image neighbour
        out[:, r] = cv2.dilate(np.ascontiguousarray(both), row)
    return out.reshape(img.shape)


def _viewer_basis(points: np.ndarray, viewpoint: np.ndarray) -> np.ndarray:
    """Rotation (3,3) whose rows are a virtual pinhole camera at `viewpoint` looking at the cloud's mean."""
    forward = points.mean(axis=0) - viewpoint
    forward /= max(np.linalg.norm(forward), 1e-12)
    helper = np.array([1.0, 0.0, 0.0]) if abs(forward[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    right = np.cross(helper, forward)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward])


MAX_TAN = 4.0  # tangent of the largest off-axis angle the z-buffer covers


class _ZBuffer:
    """Nearest observed depth per angular bin, as seen from `viewpoint` (tangent-plane pinhole)."""

    def __init__(self, points: np.ndarray, viewpoint: np.ndarray, pixel_rad: float) -> None:
        self.viewpoint = viewpoint
        self.R = _viewer_basis(points, viewpoint)
        self.pixel = pixel_rad
        q = (points - viewpoint) @ self.R.T
        front = q[:, 2] > 1e-6
        q = q[front]
        uv = q[:, :2] / q[:, 2:3]
        # Keep a bounded field of view (about 76 degrees off axis): a viewpoint inside the cloud
        # (a complete scan) would otherwise spread points over an unbounded tangent plane.
        in_view = np.all(np.abs(uv) < MAX_TAN, axis=1)
        q, uv = q[in_view], uv[in_view]
        if len(q) == 0:
            q, uv = np.array([[0.0, 0.0, np.inf]]), np.zeros((1, 2))
        self.lo = uv.min(axis=0) - 2 * pixel_rad
        ij = np.floor((uv - self.lo) / pixel_rad).astype(np.int64)
        self.shape = (int(ij[:, 0].max()) + 3, int(ij[:, 1].max()) + 3)
        flat = ij[:, 0] * self.shape[1] + ij[:, 1]
        zbuf = np.full(self.shape[0] * self.shape[1], np.inf)
        np.minimum.at(zbuf, flat, q[:, 2])
        zbuf = zbuf.reshape(self.shape)
        # Close one-bin holes between points (a 3x3 min filter), so a gap in the
        # sampling does not read as a window onto free space.
        self.zbuf = -_dilate3(-zbuf)

    def occluded_viewer(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, margin: float) -> np.ndarray:
        """Boolean, same shape as x: points given in the viewer frame (x right, y down, z forward, metres)
        that lie behind the observed surface along their ray by more than `margin`."""
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / z
            i = np.floor((x * inv - self.lo[0]) / self.pixel)
            j = np.floor((y * inv - self.lo[1]) / self.pixel)
        inside = (z > 1e-6) & (i >= 0) & (i < self.shape[0]) & (j >= 0) & (j < self.shape[1])
        flat = np.where(inside, i * self.shape[1] + j, 0).astype(np.int64)
        return inside & (z > self.zbuf.reshape(-1)[flat] + margin)


def _check_inputs(points, normals, grasps: GraspSet) -> tuple[np.ndarray, np.ndarray]:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"grasp_images: points must have shape (N,3), got {points.shape}")
    if normals is None:
        raise InputError("grasp_images: normals are required (estimate them first)")
    normals = np.asarray(normals, dtype=np.float64)
    if normals.shape != points.shape:
        raise InputError(f"grasp_images: normals shape {normals.shape} does not match points {points.shape}")
    if not isinstance(grasps, GraspSet):
        raise InputError(f"grasp_images: grasps must be a GraspSet, got {type(grasps).__name__}")
    finite = np.all(np.isfinite(points), axis=1) & np.all(np.isfinite(normals), axis=1)
    return points[finite], normals[finite]


def points_in_hand_boxes(points: np.ndarray, poses: np.ndarray, lower: np.ndarray, extent: np.ndarray,
                         tree: cKDTree | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (hand, point) pair with the point inside that hand's box, for all hands at once.

    points: (M,3) metres; poses: (N,4,4) `T_frame_grasp` in the points' frame; the box is
    [lower, lower + extent) in grasp-frame (a, c, h) = (z, y, x) coordinates, metres.
    Returns hand index (K,), point index (K,) and the point's unit coordinates (K,3) float32
    in the box, (a, c, h) order, each in [0, 1). `tree`: a cKDTree of `points`, if already built.
    """
    lower = np.asarray(lower, dtype=np.float64)
    extent = np.asarray(extent, dtype=np.float64)
    R_ach = poses[:, :3, :3][:, :, ::-1]               # columns z, y, x
    t = poses[:, :3, 3]
    # Per hand, the affine map cloud frame -> unit coordinates: unit = A^T p - B.
    A = (R_ach / extent).astype(np.float32)
    B = ((np.einsum("nij,ni->nj", R_ach, t) + lower) / extent).astype(np.float32)
    centres = t + np.einsum("nij,j->ni", R_ach, lower + extent / 2)
    radius = float(np.linalg.norm(extent / 2)) + 1e-6
    # One ball query between two KD-trees (box centres x cloud) gives every pair within
    # each box's bounding sphere as flat arrays.
    tree = cKDTree(points) if tree is None else tree
    pairs = cKDTree(centres).sparse_distance_matrix(tree, radius, output_type="ndarray")
    g = pairs["i"].astype(np.int64)
    p = pairs["j"].astype(np.int64)
    del pairs
    cols = points.T.astype(np.float32)               # (3,M) contiguous columns for fast gathers
    unit = np.empty((len(p), 3), np.float32)
    # One axis at a time, the thinnest first, dropping pairs outside the box as soon as they fail.
    for j in np.argsort(extent):
        u = cols[0, p] * A[g, 0, j] + cols[1, p] * A[g, 1, j] + cols[2, p] * A[g, 2, j] - B[g, j]
        inside = (u >= 0) & (u < 1)
        p, g, unit, u = p[inside], g[inside], unit[inside], u[inside]
        unit[:, j] = u
    return g, p, unit


def grasp_images(points: np.ndarray, normals: np.ndarray, grasps: GraspSet, gripper: GripperGeometry,
                 image_size: int = 60, channels: int = 15, *, viewpoint: np.ndarray | None = None,
                 volume_depth: float = 0.0, volume_width: float = 0.0, volume_half_height: float = 0.0,
                 shadow_resolution: int = 10, shadow_pixel_deg: float = 0.25,
                 dtype: type | str = np.float32) -> np.ndarray:
    """Grasp images (N, C, S, S) of every grasp in `grasps`, C = `channels` (15 or 3), S = `image_size`.

    points: (M,3) observed cloud, metres, in the frame of `grasps.poses` (non-finite rows dropped).
    normals: (M,3) unit normals of `points` (sign irrelevant: images use absolute components).
    viewpoint: (3,) camera position in that frame, for the occluded-space channels; None = the
        origin, i.e. a cloud in the camera frame. Pass `T_world_camera[:3, 3]` for world-frame clouds.
    dtype: np.float32 (values in [0, 1]) or np.uint8 (0..255, a quarter of the memory: 1,400
        15-channel images are 300 MB in float32 and 75 MB in uint8).
    The layout is the module docstring's; zeros volume_* take GPD's gripper-derived defaults.
    """
    if channels not in (3, 15):
        raise InputError(f"descriptors.channels: expected 3 or 15, got {channels}")
    if image_size < 4:
        raise InputError(f"descriptors.image_size: expected at least 4, got {image_size}")
    dtype = np.dtype(dtype)
    if dtype not in (np.dtype(np.float32), np.dtype(np.uint8)):
        raise InputError(f"descriptors.dtype: expected float32 or uint8, got {dtype}")
    points, normals = _check_inputs(points, normals, grasps)
    n, S = len(grasps), int(image_size)
    if n == 0 or len(points) == 0:
        out = np.zeros((n, channels, S, S), np.uint8)
        return out if dtype == np.uint8 else out.astype(np.float32)
    vp = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64).reshape(3)
    depth, width, half_h = image_volume(gripper, volume_depth, volume_width, volume_half_height)
    extent = np.array([depth, width, 2 * half_h])

    R_ach = grasps.poses[:, :3, :3][:, :, ::-1]       # (N,3,3) columns z, y, x = the a, c, h axes
    t = grasps.poses[:, :3, 3]
    lower = np.array([-gripper.finger_depth / 2, -width / 2, -half_h])   # volume corner, (a, c, h) metres
    out = np.zeros((n, channels, S, S), np.uint8)
    flat_out = out.reshape(-1)
    views = (0,) if channels == 3 else range(NUM_VIEWS)
    tree = cKDTree(points)
    ncols = normals.T.astype(np.float32)
    Rf = R_ach.astype(np.float32)
    # Hands in chunks: the (hand, point) pairs of a chunk are the transient memory (tens of MB).
    for s0 in range(0, n, _HANDS_PER_CHUNK):
        g, p, unit = points_in_hand_boxes(points, grasps.poses[s0:s0 + _HANDS_PER_CHUNK], lower, extent, tree)
        n_local = np.abs(np.stack([ncols[0, p] * Rf[s0 + g, 0, j] + ncols[1, p] * Rf[s0 + g, 1, j]
                                   + ncols[2, p] * Rf[s0 + g, 2, j] for j in range(3)], axis=1))  # |n_a|, |n_c|, |n_h|
        cells = np.minimum((unit * S).astype(np.int64), S - 1)
        # uint8 channel values of each pair's point: |n_a|, |n_c|, |n_h| and, per depth axis, 1 - depth
        # (near the viewer is bright; an occupied cell never reads 0).
        q_normals = np.rint(n_local * 255).astype(np.uint8)
        q_near = np.maximum(np.rint((1 - unit) * 255), 1).astype(np.uint8)
        for v in views:
            ra, ca, da = VIEW_AXES[v]
            pixel = (S - 1 - cells[:, ra]) * S + cells[:, ca]
            base = ((s0 + g) * channels + CHANNELS_PER_VIEW * v) * (S * S) + pixel
            # Each cell keeps the largest value of its points (one unbuffered max-scatter per channel):
            # for the depth channel that is the point nearest the viewer, a height map.
            for k in range(3):
                np.maximum.at(flat_out, base + k * (S * S), q_normals[:, k])
            if channels == 15:
                np.maximum.at(flat_out, base + 3 * (S * S), q_near[:, da])
    for s0 in range(0, n, _HANDS_PER_CHUNK):   # in place, a chunk at a time: no second full-size array
        out[s0:s0 + _HANDS_PER_CHUNK] = _dilate3_stack(out[s0:s0 + _HANDS_PER_CHUNK])
    if channels == 15:   # coarse blocks: painted after the dilation, which they do not need
        _occluded_channels(out, points, vp, R_ach, t, lower, extent, shadow_resolution,
                           np.deg2rad(shadow_pixel_deg))
    return out if dtype == np.uint8 else out.astype(np.float32) * np.float32(1 / 255)


def _occluded_channels(out: np.ndarray, points: np.ndarray, viewpoint: np.ndarray, R_ach: np.ndarray,
                       t: np.ndarray, lower: np.ndarray, extent: np.ndarray, res: int, pixel_rad: float) -> None:
    """Fill channel 5v+4 of `out` (N,15,S,S) uint8 with the occluded fraction of each view's columns.

    A res^3 grid of cell centres per hand is tested against a z-buffer of the cloud; the
    occluded fraction along each view's depth axis is upsampled (nearest) to S x S.
    """
    n, S = out.shape[0], out.shape[-1]
    zbuf = _ZBuffer(points, viewpoint, pixel_rad)
    ticks = (np.arange(res) + 0.5) / res
    grid_unit = np.stack(np.meshgrid(ticks, ticks, ticks, indexing="ij"), axis=-1).reshape(-1, 3)  # (a,c,h)
    grid_local = (lower + grid_unit * extent).astype(np.float32)                                   # (G,3)
    # Each hand's grid straight into the z-buffer's viewer frame: q = M g + b.
    M = np.einsum("ij,njk->nik", zbuf.R, R_ach).astype(np.float32)        # (N,3,3)
    b = ((t - viewpoint) @ zbuf.R.T).astype(np.float32)                     # (N,3)
    # Margin: the surface itself (and its 3 mm voxels) is not occluded space.
    margin = 0.5 * float(np.min(extent)) / res + 0.003
    occ = np.empty((n, res ** 3), bool)
    chunk = max(1, 400_000 // len(grid_local))
    for s in range(0, n, chunk):   # chunks bound memory; each chunk is one vectorised test
        m, bb = M[s:s + chunk], b[s:s + chunk]
        q = [bb[:, i, None] + m[:, i, 0, None] * grid_local[:, 0] + m[:, i, 1, None] * grid_local[:, 1]
             + m[:, i, 2, None] * grid_local[:, 2] for i in range(3)]
        occ[s:s + chunk] = zbuf.occluded_viewer(q[0], q[1], q[2], margin)
    occ = occ.reshape(n, res, res, res)
    idx = (np.arange(S) * res) // S      # fine pixel -> coarse cell
    for v in range(NUM_VIEWS):
        ra, ca, da = VIEW_AXES[v]
        count = occ.sum(axis=1 + da, dtype=np.int32)   # (N, r, r) over the remaining two axes in (a,c,h) order
        coarse = ((count * 255 + res // 2) // res).astype(np.uint8)
        rem = [ax for ax in range(3) if ax != da]
        if rem.index(ra) == 1:           # make (rows, cols) = (ra, ca)
            coarse = coarse.transpose(0, 2, 1)
        out[:, CHANNELS_PER_VIEW * v + 4] = coarse[:, idx[::-1]][:, :, idx]   # rows drawn bottom-up


def grasp_images_for(cloud, grasps: GraspSet, gripper: GripperGeometry, cfg, viewpoint: np.ndarray | None,
                     threads: int = 1) -> np.ndarray:
    """`grasp_images` of `grasps` on an `ObjectCloud` (the observed scene, in the grasps' frame)
    with every setting from a `DescriptorsConfig`; the pipeline's and the training data's one call.

    viewpoint: (3,) the camera position in the cloud's frame (`T_world_camera[:3, 3]` for world
    clouds; None only for camera-frame clouds). threads: the grasps split into that many parts
    imaged side by side (each image depends on its grasp alone: the same images).
    """
    parts = split_ranges(len(grasps), threads)

    def part(k: int) -> np.ndarray:
        a, b = parts[k]
        return grasp_images(cloud.points, cloud.normals, grasps[a:b], gripper, cfg.image_size, cfg.channels,
                            viewpoint=viewpoint, volume_depth=cfg.volume_depth, volume_width=cfg.volume_width,
                            volume_half_height=cfg.volume_half_height, shadow_resolution=cfg.shadow_resolution,
                            shadow_pixel_deg=cfg.shadow_pixel_deg, dtype=cfg.dtype)

    images = map_in_threads(part, len(parts), threads)
    return images[0] if len(images) == 1 else np.concatenate(images)


class GraspImageDescriber:
    """The pipeline's descriptor stage: GPD's grasp images of each candidate (`grasp_images_for`
    with cfg's settings), `threads` parts imaged side by side."""

    def __init__(self, cfg, gripper: GripperGeometry, threads: int = 1) -> None:
        self.cfg, self.gripper, self.threads = cfg, gripper, max(1, threads)

    def describe(self, scene, grasps: GraspSet, camera_world: np.ndarray | None) -> np.ndarray:
        """(N, channels, size, size) images of `grasps` on the observed `scene` cloud."""
        return grasp_images_for(scene, grasps, self.gripper, self.cfg, camera_world, threads=self.threads)
