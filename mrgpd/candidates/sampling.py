"""Where GPD looks for grasps: the table plane, the points above it, and seeded samples.

Planes are (4,) arrays [a, b, c, d] with unit normal (a, b, c): the signed distance of a
point p is n . p + d, positive on the side the objects stand on (the camera's side).
"""
from __future__ import annotations

import numpy as np

from ..config import CandidatesConfig
from ..errors import InputError
from ..perception import fit_plane_ransac

TABLE_RANSAC_ITERATIONS = 200    # random triplets; the table holds most points, so few suffice
TABLE_RANSAC_EVAL_POINTS = 5000  # hypotheses are scored on this many random points (the refit uses all)


def check_points(points: np.ndarray, name: str) -> np.ndarray:
    """`points` as a float64 (N,3) array of finite values, or an InputError naming `name`."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{name}: expected shape (N,3), got {points.shape}")
    if not np.all(np.isfinite(points)):
        bad = int(np.count_nonzero(~np.all(np.isfinite(points), axis=1)))
        raise InputError(f"{name}: {bad} point(s) with NaN or infinite coordinates")
    return points


def find_table_plane(points: np.ndarray, cfg: CandidatesConfig, rng: np.random.Generator,
                     viewpoint: np.ndarray | None = None) -> np.ndarray | None:
    """The dominant plane of a scene cloud if it looks like a table, else None.

    points: (N,3) metres, any frame.  viewpoint: (3,) camera position in that frame, or None.
    RANSAC (`perception.fit_plane_ransac`, seeded from `rng`) with a least-squares refit on the
    inliers. It is a table only if it holds cfg.table_min_fraction of the points and the
    off-plane points lie on one side of it (objects stand on tables; a plane cut through a
    curved object has points on both sides). The normal is turned towards `viewpoint`, or
    towards the off-plane points when no viewpoint is given.
    """
    n = len(points)
    if n < 50:
        return None
    fit = fit_plane_ransac(points, cfg.table_distance, rng, iterations=TABLE_RANSAC_ITERATIONS,
                           eval_points=TABLE_RANSAC_EVAL_POINTS)
    if fit is None:
        return None
    plane, inliers = fit
    if np.count_nonzero(inliers) < cfg.table_min_fraction * n:
        return None
    normal, d = plane[:3], plane[3]
    dist = points @ normal + d
    # A table's inliers hug the plane (sensor noise); a band cut out of a curved object
    # fills the whole +-distance slab.
    if np.median(np.abs(dist[inliers])) > 0.3 * cfg.table_distance:
        return None
    off = np.abs(dist) > 2 * cfg.table_distance
    if viewpoint is not None:
        if normal @ np.asarray(viewpoint, dtype=np.float64) + d < 0:
            normal, d, dist = -normal, -d, -dist
    elif np.count_nonzero(off) and np.median(dist[off]) < 0:
        normal, d, dist = -normal, -d, -dist
    if np.count_nonzero(off) and np.mean(dist[off] > 0) < 0.9:
        return None  # off-plane points on both sides: not a table under objects
    return np.concatenate([normal, [d]])


def above_plane(points: np.ndarray, plane: np.ndarray | None, margin: float) -> np.ndarray:
    """Boolean mask (N,) of points more than `margin` metres above `plane` (all True without one)."""
    if plane is None:
        return np.ones(len(points), bool)
    return points @ plane[:3] + plane[3] > margin


def sample_indices(num_points: int, num_samples: int, rng: np.random.Generator) -> np.ndarray:
    """`num_samples` distinct point indices drawn uniformly (all points, sorted, when there are fewer)."""
    if num_samples <= 0 or num_points == 0:
        return np.zeros(0, np.int64)
    if num_points <= num_samples:
        return np.arange(num_points, dtype=np.int64)
    return np.sort(rng.choice(num_points, size=num_samples, replace=False)).astype(np.int64)
