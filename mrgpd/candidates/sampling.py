"""Where GPD looks for grasps: the table (support) plane, the points above it, and seeded samples.

Planes are (4,) arrays [a, b, c, d] with unit normal (a, b, c): the signed distance of a
point p is n . p + d, positive on the side the objects stand on (the camera's side).
"""
from __future__ import annotations

import numpy as np

from ..config import PerceptionConfig
from ..errors import InputError
from ..support_plane import SupportPlane, find_support_plane


def check_points(points: np.ndarray, name: str) -> np.ndarray:
    """`points` as a float64 (N,3) array of finite values, or an InputError naming `name`."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{name}: expected shape (N,3), got {points.shape}")
    if not np.all(np.isfinite(points)):
        bad = int(np.count_nonzero(~np.all(np.isfinite(points), axis=1)))
        raise InputError(f"{name}: {bad} point(s) with NaN or infinite coordinates")
    return points


def find_table_plane(points: np.ndarray, perception: PerceptionConfig, rng: np.random.Generator,
                     viewpoint: np.ndarray | None = None, up: np.ndarray | None = None) -> SupportPlane:
    """The support plane of a scene cloud (mrgpd.support_plane.find_support_plane with
    perception.table_distance as the smallest band and perception.table_min_fraction), or its refusal.

    points: (N,3) metres, any frame.  viewpoint: (3,) camera position in that frame, or None.
    up: (3,) the set-up's up axis in that frame, or None. RANSAC draws from `rng`.
    """
    return find_support_plane(points, rng, perception.table_distance, perception.table_min_fraction, viewpoint, up)


def above_plane(points: np.ndarray, plane: np.ndarray | None, margin: float | None) -> np.ndarray:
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
