"""Local reference frames at sample points, as GPD's candidate/local_frame does.

From the normals of the points around a sample: the normal (the dominant direction of
the neighbour normals), the principal curvature axis (the direction along which the
normals change least) and their cross product, the binormal. On a cylinder the axis
runs along the cylinder, so hands rotated about it close across the diameter.

Flat patches leave GPD's axis undefined (every neighbour normal is the same). There we
take it from a wider ring of normals projected into the tangent plane: near a box edge
the side face's normals fix the axis along the edge, so hands close across the box.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


def ball_pairs(tree: cKDTree, centres: np.ndarray, radius: float, workers: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """All (centre, point) pairs within `radius` metres: owner (P,) centre index, ascending,
    and index (P,) into the tree's points."""
    if len(centres) == 0 or tree.n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    lists = tree.query_ball_point(centres, r=radius, workers=workers, return_sorted=False)
    lengths = np.fromiter(map(len, lists), dtype=np.int64, count=len(lists))
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    index = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64, count=total)
    owner = np.repeat(np.arange(len(centres), dtype=np.int64), lengths)
    return owner, index


def ball_pairs_unordered(tree: cKDTree, centres: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """`ball_pairs` in no particular order: owner (P,) centre index and index (P,) into the tree's
    points, as flat arrays straight from a tree-to-tree query (no Python lists: 2-3x faster on
    millions of pairs). For callers that only count or take extremes per owner."""
    if len(centres) == 0 or tree.n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pairs = cKDTree(centres).sparse_distance_matrix(tree, radius, output_type="ndarray")
    return pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)


def ball_pairs_grouped(tree: cKDTree, centres: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """`ball_pairs` with owner ascending but the points of one owner in no particular order (the
    tree-to-tree query, then a stable counting sort of the owners): for callers whose reductions
    per owner (counts, min, max, any) do not depend on the order."""
    owner, index = ball_pairs_unordered(tree, centres, radius)
    if len(owner) == 0:
        return owner, index
    key = owner.astype(np.uint16) if len(centres) <= np.iinfo(np.uint16).max else owner
    order = np.argsort(key, kind="stable")  # a radix sort for 16-bit keys
    return owner[order], index[order]


def _segment_sum(values: np.ndarray, owner: np.ndarray, n: int) -> np.ndarray:
    """Sum of rows of `values` (P,...) per owner (P,) in [0, n): (n,...)."""
    flat = values.reshape(len(values), -1)
    out = np.stack([np.bincount(owner, weights=flat[:, j], minlength=n) for j in range(flat.shape[1])], axis=1)
    return out.reshape((n,) + values.shape[1:])


@dataclass(frozen=True)
class LocalFrames:
    """Frames at S samples, all (S,3) unit vectors in the cloud's frame, right-handed
    (normal, binormal, axis): normal x binormal = axis.

    origins: the sample points.  normal: outward surface normal (towards the camera).
    axis: principal curvature axis.  valid: (S,) frames with enough neighbours.
    sample_index: (S,) index of each sample in the cloud.  flat: (S,) the neighbour normals
    do not vary (a plane), so the curvature axis is a guess and the binormal is as good an axis.
    """

    origins: np.ndarray
    normal: np.ndarray
    binormal: np.ndarray
    axis: np.ndarray
    valid: np.ndarray
    sample_index: np.ndarray
    flat: np.ndarray

    def __len__(self) -> int:
        return len(self.origins)

    def subset(self, keep: np.ndarray) -> "LocalFrames":
        return LocalFrames(self.origins[keep], self.normal[keep], self.binormal[keep], self.axis[keep],
                           self.valid[keep], self.sample_index[keep], self.flat[keep])


def local_frames(points: np.ndarray, normals: np.ndarray, sample_index: np.ndarray, radius: float,
                 axis_radius: float = 0.0, tree: cKDTree | None = None, workers: int = 1) -> LocalFrames:
    """Frames at `points[sample_index]` from `normals` (N,3) within `radius` metres.

    axis_radius > radius turns on the wider-ring axis on flat patches (see module doc);
    0 gives GPD's frames exactly. Vectorised over samples (one eigen-decomposition batch).
    """
    tree = cKDTree(points) if tree is None else tree
    S = len(sample_index)
    origins = points[sample_index]
    owner, idx = ball_pairs(tree, origins, radius, workers)
    nb = normals[idx]
    M = _segment_sum(nb[:, :, None] * nb[:, None, :], owner, S)
    count = np.bincount(owner, minlength=S)
    w, v = np.linalg.eigh(M)  # ascending eigenvalues, eigenvectors in columns
    normal = v[:, :, 2]
    axis = v[:, :, 0]
    # Eigenvectors have no sign: point the normal like the sample's own (camera-facing) normal.
    flip = np.einsum("ij,ij->i", normal, normals[sample_index]) < 0
    normal[flip] *= -1
    flat = w[:, 1] < 0.02 * np.maximum(w[:, 2], 1e-12)
    if axis_radius > radius:
        axis = _flat_patch_axis(tree, normals, origins, normal, axis, w, count, axis_radius, workers)
    # Re-orthogonalise: axis exactly perpendicular to the normal.
    axis = axis - np.einsum("ij,ij->i", axis, normal)[:, None] * normal
    axis_norm = np.linalg.norm(axis, axis=1)
    valid = (count >= 3) & (axis_norm > 1e-6)
    axis = axis / np.maximum(axis_norm, 1e-12)[:, None]
    binormal = np.cross(axis, normal)
    return LocalFrames(origins, normal, binormal, axis, valid, np.asarray(sample_index, np.int64), flat)


def _flat_patch_axis(tree, normals, origins, normal, axis, w, count, axis_radius, workers):
    """Replace the axis of flat samples by the tangent direction along which the wider
    ring's normals vary least. Flat: the normals' spread across the tangent plane is small
    (second eigenvalue below 2 % of the first) so GPD's axis is noise."""
    flat = w[:, 1] < 0.02 * np.maximum(w[:, 2], 1e-12)
    if not np.any(flat):
        return axis
    sel = np.flatnonzero(flat)
    owner, idx = ball_pairs(tree, origins[sel], axis_radius, workers)
    nb = normals[idx]
    n_s = normal[sel][owner]
    # Tangential part of each neighbour normal: zero on the same face, large on an adjacent one.
    t = nb - np.einsum("ij,ij->i", nb, n_s)[:, None] * n_s
    T = _segment_sum(t[:, :, None] * t[:, None, :], owner, len(sel))
    wt, vt = np.linalg.eigh(T)
    # At least a couple of neighbours from another face, not normal noise on this one.
    strong = wt[:, 2] > np.maximum(1.0, 0.02 * np.bincount(owner, minlength=len(sel)))
    # The dominant tangential direction points across the edge; the axis runs along it.
    across = vt[:, :, 2]
    new_axis = np.cross(normal[sel], across)
    out = axis.copy()
    out[sel[strong]] = new_axis[strong]
    return out
