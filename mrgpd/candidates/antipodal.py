"""GPD's antipodal test (candidate/antipodal): does a grasp close on two opposite contacts
whose normals lie inside the friction cone?

For each grasp, the surface points inside the closing region (fingers fully open, so
everything the fingers will close on) are taken in the grasp frame. The fingers close
along y: the left pad (at -y) meets the points within `contact_thresh` of the lowest
y first, the right pad those within `contact_thresh` of the highest y. A contact
counts when its outward normal points at its pad within the friction cone:
n . (-y) >= cos(friction) on the left, n . y >= cos(friction) on the right. A grasp is
antipodal when both sides hold at least `min_contacts` such points. Vectorised over
grasps and points (KD-tree neighbourhoods, segment reductions).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..gripper import GripperGeometry
from .local_frame import ball_pairs


@dataclass(frozen=True)
class AntipodalResult:
    """Per grasp (N,): contact counts inside the friction cone on the left (-y) and right (+y)
    pad, points in the closing region, and the mean cosine between contact normals and the
    pad directions (0 where a side has no contact)."""

    left: np.ndarray
    right: np.ndarray
    closing_points: np.ndarray
    alignment: np.ndarray
    min_contacts: int

    @property
    def antipodal(self) -> np.ndarray:
        """(N,) both pads have at least min_contacts good contacts (GPD's full grasp)."""
        return (self.left >= self.min_contacts) & (self.right >= self.min_contacts)

    @property
    def half(self) -> np.ndarray:
        """(N,) exactly one pad has enough good contacts (GPD's half grasp)."""
        return (self.left >= self.min_contacts) ^ (self.right >= self.min_contacts)

    def quality(self) -> np.ndarray:
        """(N,) heuristic score in [0, 2]: antipodal grasps first, then by contact support and
        normal alignment. The antipodal-heuristic scorer ranks by this."""
        support = np.minimum(np.minimum(self.left, self.right) / max(self.min_contacts, 1), 1.0)
        return self.antipodal.astype(np.float64) + 0.5 * support + 0.5 * self.alignment


def antipodal_test(poses: np.ndarray, points: np.ndarray, normals: np.ndarray, gripper: GripperGeometry,
                   friction_deg: float = 20.0, min_contacts: int = 6, contact_thresh: float = 0.003,
                   tree: cKDTree | None = None, workers: int = 1, chunk: int = 256) -> AntipodalResult:
    """Antipodal test of grasps `poses` (N,4,4) against a surface: `points` (N_p,3) with
    outward unit `normals` (N_p,3), all in the poses' frame, metres. Grasps go `chunk` at a time."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    N = len(poses)
    zeros = np.zeros(N, np.int64)
    if N == 0 or len(points) == 0:
        return AntipodalResult(zeros, zeros.copy(), zeros.copy(), np.zeros(N), min_contacts)
    tree = cKDTree(points) if tree is None else tree
    parts = [_antipodal_chunk(poses[i:i + chunk], points, normals, gripper, friction_deg, contact_thresh, tree,
                              workers) for i in range(0, N, chunk)]  # chunks bound memory on dense clouds
    left, right, closing, align = (np.concatenate([p[k] for p in parts]) for k in range(4))
    return AntipodalResult(left, right, closing, align, min_contacts)


def _antipodal_chunk(poses, points, normals, gripper, friction_deg, contact_thresh, tree, workers):
    N = len(poses)
    zeros = np.zeros(N, np.int64)
    half = gripper.closing_region_half_extents()
    owner, idx = ball_pairs(tree, poses[:, :3, 3], float(np.linalg.norm(half)), workers)
    R, t = poses[:, :3, :3], poses[:, :3, 3]
    local = np.einsum("pij,pi->pj", R[owner], points[idx] - t[owner])
    inside = np.all(np.abs(local) <= half, axis=1)
    owner, idx, y = owner[inside], idx[inside], local[inside, 1]
    if len(owner) == 0:
        return zeros, zeros.copy(), zeros.copy(), np.zeros(N)
    n_closing = np.bincount(owner, minlength=N)
    y_lo = np.full(N, np.inf)
    y_hi = np.full(N, -np.inf)
    np.minimum.at(y_lo, owner, y)
    np.maximum.at(y_hi, owner, y)
    n_y = np.einsum("pi,pi->p", normals[idx], R[owner][:, :, 1])  # normal along the closing axis
    cos_f = np.cos(np.deg2rad(friction_deg))
    left = (y <= y_lo[owner] + contact_thresh) & (-n_y >= cos_f)
    right = (y >= y_hi[owner] - contact_thresh) & (n_y >= cos_f)
    n_left = np.bincount(owner[left], minlength=N)
    n_right = np.bincount(owner[right], minlength=N)
    align_l = np.bincount(owner[left], weights=-n_y[left], minlength=N) / np.maximum(n_left, 1)
    align_r = np.bincount(owner[right], weights=n_y[right], minlength=N) / np.maximum(n_right, 1)
    return n_left, n_right, n_closing, (align_l + align_r) / 2
