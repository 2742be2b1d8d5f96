"""SE(3) helpers on (..., 4, 4) arrays, rotations, pinhole intrinsics, deprojection, and point-set
geometry (voxel thinning, RANSAC planes).

Frame convention: `T_a_b` maps points expressed in frame b into frame a,
`p_a = T_a_b @ p_b`. Units are metres and radians throughout.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Stack rotations (...,3,3) and translations (...,3) into transforms (...,4,4)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (...,4,4), using R^T rather than a general inverse."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_transform(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def backed_off(T: np.ndarray, distance) -> np.ndarray:
    """The poses (..., 4, 4) moved `distance` metres back along their own z (a grasp's approach):
    where a hand starts its straight approach to the grasp, the pre-grasp pose. `distance`: one
    number, or one per pose (...,)."""
    out = np.array(T, dtype=np.float64, copy=True)
    out[..., :3, 3] -= np.asarray(distance, dtype=np.float64)[..., None] * out[..., :3, 2]
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply one transform (4,4) to points (N,3); returns (N,3)."""
    T = np.asarray(T, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def finite_number(value, where: str, positive: bool = False) -> float:
    """A JSON/YAML/Python number as float: bools, strings and NaN/inf are refused (one-line
    InputError naming `where`), as are values <= 0 when `positive`. The one number check that
    camera.json, requests and the API share."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InputError(f"{where}: expected a number, got {_short(value)}")
    v = float(value)
    if not np.isfinite(v):
        raise InputError(f"{where}: must be finite, got {_short(value)}")
    if positive and v <= 0:
        raise InputError(f"{where}: must be positive, got {_short(value)}")
    return v


def _plain_numbers(value, depth: int) -> bool:
    """True when `value` is a `depth`-deep nest of lists/tuples of int/float leaves (no bools, strings)."""
    if depth == 0:
        return not isinstance(value, (bool, np.bool_)) and isinstance(value, (int, float, np.integer, np.floating))
    return isinstance(value, (list, tuple)) and all(_plain_numbers(v, depth - 1) for v in value)


def rigid_transform(value, where: str) -> np.ndarray:
    """A 4x4 rigid transform (nested lists or an array) as float64 (4,4), or a one-line InputError
    naming `where`: not numbers (bools and strings included), not 4x4, NaN/inf, or not rigid
    (scale, shear, reflection, last row not 0 0 0 1). The one check CLI, API and service share."""
    if isinstance(value, np.ndarray):
        ok = value.dtype.kind in "fiu"
    else:
        ok = _plain_numbers(value, 2)
    if not ok:
        raise InputError(f"{where}: not a 4x4 matrix of numbers")
    T = np.asarray(value, dtype=np.float64)
    if T.shape != (4, 4):
        raise InputError(f"{where}: expected a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError(f"{where}: contains NaN or infinite values")
    if not is_rigid(T):
        raise InputError(f"{where}: not a rigid transform (rotation not orthonormal with determinant +1, "
                         "or last row not 0 0 0 1)")
    return T


def is_rigid(T: np.ndarray, atol: float = 1e-4) -> bool:
    """True when T (4,4) is a proper rigid transform (orthonormal, det +1, last row 0 0 0 1)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (
        np.allclose(R @ R.T, np.eye(3), atol=atol)
        and abs(np.linalg.det(R) - 1.0) < atol
        and np.allclose(T[3], [0, 0, 0, 1], atol=atol)
    )


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (...,4) in x,y,z,w order to rotation matrices (...,3,3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (...,3,3) to unit quaternions (...,4), x,y,z,w, with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    batch = R.shape[:-2]
    m = R.reshape(-1, 3, 3)
    q = np.empty((m.shape[0], 4))
    tr = np.trace(m, axis1=1, axis2=2)
    # Pick the numerically largest of w, x, y, z per matrix (Shepperd's method).
    cands = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    k = np.argmax(cands, axis=1)
    for case in range(4):
        sel = k == case
        if not np.any(sel):
            continue
        a = m[sel]
        if case == 0:
            s = np.sqrt(tr[sel] + 1.0) * 2
            q[sel] = np.stack([(a[:, 2, 1] - a[:, 1, 2]) / s, (a[:, 0, 2] - a[:, 2, 0]) / s,
                               (a[:, 1, 0] - a[:, 0, 1]) / s, 0.25 * s], axis=1)
        elif case == 1:
            s = np.sqrt(1.0 + a[:, 0, 0] - a[:, 1, 1] - a[:, 2, 2]) * 2
            q[sel] = np.stack([0.25 * s, (a[:, 0, 1] + a[:, 1, 0]) / s,
                               (a[:, 0, 2] + a[:, 2, 0]) / s, (a[:, 2, 1] - a[:, 1, 2]) / s], axis=1)
        elif case == 2:
            s = np.sqrt(1.0 + a[:, 1, 1] - a[:, 0, 0] - a[:, 2, 2]) * 2
            q[sel] = np.stack([(a[:, 0, 1] + a[:, 1, 0]) / s, 0.25 * s,
                               (a[:, 1, 2] + a[:, 2, 1]) / s, (a[:, 0, 2] - a[:, 2, 0]) / s], axis=1)
        else:
            s = np.sqrt(1.0 + a[:, 2, 2] - a[:, 0, 0] - a[:, 1, 1]) * 2
            q[sel] = np.stack([(a[:, 0, 2] + a[:, 2, 0]) / s, (a[:, 1, 2] + a[:, 2, 1]) / s,
                               0.25 * s, (a[:, 1, 0] - a[:, 0, 1]) / s], axis=1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    return q.reshape(batch + (4,))


def axis_angle_to_matrix(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues: unit axes (...,3) and angles (...) in radians to rotations (...,3,3)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = np.asarray(angle, dtype=np.float64)
    x, y, z = np.moveaxis(axis, -1, 0)
    zero = np.zeros_like(x)
    K = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(axis.shape[:-1] + (3, 3))
    s = np.sin(angle)[..., None, None]
    c = np.cos(angle)[..., None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def rotation_about_z(yaw: float) -> np.ndarray:
    """Rotation (3,3) by `yaw` radians about +z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera pose T_world_camera (4,4) in the optical convention (+z forward, +y image-down)."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:  # looking straight along `up`: pick any x
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_transform(np.stack([x, y, z], axis=1), eye)


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of a width x height image, focal lengths and centre in pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def K(self) -> np.ndarray:
        """The 3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> "CameraIntrinsics":
        K = np.asarray(K, dtype=np.float64)
        return cls(int(width), int(height), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy}

    @classmethod
    def from_dict(cls, d: dict, source: str = "intrinsics") -> "CameraIntrinsics":
        """Build from a dict with width, height, fx, fy, cx, cy; errors name `source` and the field."""
        vals = {}
        for key in ("width", "height", "fx", "fy", "cx", "cy"):
            if key not in d:
                raise InputError(f"{source}: missing field '{key}'")
            vals[key] = finite_number(d[key], f"{source}: field '{key}'", positive=True)
        for key in ("width", "height"):
            if vals[key] != int(vals[key]):
                raise InputError(f"{source}: field '{key}' must be an integer, got {d[key]!r}")
        intr = cls(int(vals["width"]), int(vals["height"]), vals["fx"], vals["fy"], vals["cx"], vals["cy"])
        if not (0 < intr.cx < intr.width and 0 < intr.cy < intr.height):
            raise InputError(f"{source}: principal point (cx={intr.cx}, cy={intr.cy}) lies outside the "
                             f"{intr.width}x{intr.height} image")
        return intr

    def scaled(self, width: int, height: int) -> "CameraIntrinsics":
        """The same camera at another image resolution."""
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(width, height, self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy)


def deproject(depth_m: np.ndarray, intrinsics: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Depth image (H,W) in metres to camera-frame points.

    Returns `points_camera` (N,3) float64 for pixels with finite depth > 0, and
    `pixel_index` (N,) int64, the flat index v * W + u of each point's pixel.
    """
    depth_m = np.asarray(depth_m)
    H, W = depth_m.shape
    valid = np.isfinite(depth_m) & (depth_m > 0)
    pixel_index = np.flatnonzero(valid)
    v, u = np.divmod(pixel_index, W)
    z = depth_m.reshape(-1)[pixel_index].astype(np.float64)
    x = (u - intrinsics.cx) * z / intrinsics.fx
    y = (v - intrinsics.cy) * z / intrinsics.fy
    return np.stack([x, y, z], axis=1), pixel_index


def project(points_camera: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Camera-frame points (N,3) to pixel coordinates (N,2) as (u, v) floats."""
    p = np.asarray(points_camera, dtype=np.float64)
    z = np.where(np.abs(p[:, 2]) < 1e-12, 1e-12, p[:, 2])
    return np.stack([intrinsics.fx * p[:, 0] / z + intrinsics.cx, intrinsics.fy * p[:, 1] / z + intrinsics.cy], axis=1)


# ---- point sets ------------------------------------------------------------------------

def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N,) int64, one key per voxel of edge `voxel_size` (m) holding each of the (N,3) points,
    ordered as the voxels' (x, y, z) indices are lexicographically: np.unique on these keys
    groups and orders the voxels as np.unique(indices, axis=0) does, 10x faster (one integer
    sort, not a sort of rows)."""
    idx = np.floor(points / voxel_size).astype(np.int64)
    if len(idx) == 0:
        return np.zeros(0, np.int64)
    idx -= idx.min(axis=0)
    span = idx.max(axis=0) + 1
    if float(span[0]) * float(span[1]) * float(span[2]) >= 2.0 ** 62:
        # a cloud too wide for one int64 key (kilometres at millimetre voxels): rank the rows instead
        return np.unique(idx, axis=0, return_inverse=True)[1].reshape(-1).astype(np.int64)
    return (idx[:, 0] * span[1] + idx[:, 1]) * span[2] + idx[:, 2]


def voxel_centroids(points: np.ndarray, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """The mean of the (N,3) points in each occupied voxel of edge `voxel_size` (m), in
    voxel_keys' order: ((V,3) centroids, (N,) the voxel of each point)."""
    _, inverse, counts = np.unique(voxel_keys(points, voxel_size), return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    centroids = np.zeros((len(counts), 3))
    np.add.at(centroids, inverse, points)
    return centroids / counts[:, None], inverse


def voxel_downsample(points: np.ndarray, voxel_size: float,
                     normals: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """One point per occupied voxel (the first one met), so each kept point is a real
    measurement with its own pixel index. Returns (points, normals, kept_index)."""
    if voxel_size <= 0 or len(points) == 0:
        idx = np.arange(len(points))
        return points, normals, idx
    _, kept = np.unique(voxel_keys(points, voxel_size), return_index=True)
    kept.sort()
    return points[kept], (normals[kept] if normals is not None else None), kept


def fit_plane_ransac(points: np.ndarray, distance: float, rng: np.random.Generator, iterations: int = 256,
                     up: np.ndarray | None = None, max_tilt_deg: float = 90.0,
                     eval_points: int | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """RANSAC plane with the most inliers among (N,3) `points` (metres, any frame).

    `iterations` random point triplets (from `rng`) give one plane each; every plane's inliers
    (points within `distance` m) are counted at once, in chunks of points, on all points or on
    `eval_points` of them drawn at random; the best plane is refitted by least squares (SVD) to
    its inliers. With `up` (3,) only planes whose normal is within `max_tilt_deg` of it count,
    and the normal returned points along `up`.

    Returns (plane (4,) [a, b, c, d] with unit normal (a, b, c), distance n.p + d;
    inliers (N,) bool of the refitted plane), or None when no plane can be formed.
    """
    points = np.asarray(points, dtype=np.float64)
    n_pts = len(points)
    if n_pts < 3 or iterations < 1:
        return None
    tri = points[rng.integers(0, n_pts, size=(iterations, 3))]                  # (M,3,3)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])           # (M,3)
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-12                                                          # drop collinear triplets
    if up is not None:
        up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
        ok &= np.abs(normals @ up) >= np.cos(np.radians(max_tilt_deg)) * norm
    if not ok.any():
        return None
    normals = normals[ok] / norm[ok, None]
    d = -np.einsum("ij,ij->i", normals, tri[ok, 0])
    sample = points
    if eval_points is not None and n_pts > eval_points:
        sample = points[rng.choice(n_pts, size=eval_points, replace=False)]
    counts = np.zeros(len(normals), np.int64)
    chunk = max(1, (1 << 20) // len(normals))   # about a million distances (8 MiB) at a time
    for s in range(0, len(sample), chunk):
        counts += np.count_nonzero(np.abs(sample[s:s + chunk] @ normals.T + d) < distance, axis=0)
    best = int(np.argmax(counts))
    normal, d0 = normals[best], float(d[best])
    inliers = np.abs(points @ normal + d0) < distance
    if np.count_nonzero(inliers) >= 3:
        p_in = points[inliers]
        centre = p_in.mean(axis=0)
        refit = np.linalg.svd(p_in - centre, full_matrices=False)[2][2]
        normal = refit if refit @ normal >= 0 else -refit
        d0 = -float(normal @ centre)
        inliers = np.abs(points @ normal + d0) < distance
    if up is not None and normal @ up < 0:
        normal, d0 = -normal, -d0
    return np.concatenate([normal, [d0]]), inliers
