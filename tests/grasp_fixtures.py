"""A box on a table as a depth camera sees it, and grasps on it with known quality.

World frame: table top z = 0, camera up and to the side (VIEWPOINT). The box is 5 cm x
5 cm x 8 cm (x, y, z) at the origin; only its faces turned to the camera are sampled,
at 3 mm, like a voxel-filtered partial view. Normals are outward (towards the camera).
"""
from __future__ import annotations

import numpy as np

from mrgpd.geometry import make_transform

BOX = np.array([0.05, 0.05, 0.08])
VIEWPOINT = np.array([0.35, 0.15, 0.45])
# Top-down grasp frame: approach -z (down), closing along world y, x = y cross z.
R_DOWN = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])


def _face_grid(u_range, v_range, step):
    u = np.arange(u_range[0], u_range[1] + 1e-9, step)
    v = np.arange(v_range[0], v_range[1] + 1e-9, step)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    return uu.ravel(), vv.ravel()


def box_cloud(step: float = 0.003, visible_only: bool = True, table: bool = True):
    """(points (N,3), outward normals (N,3)) of the box (and the table around it)."""
    hx, hy, h = BOX[0] / 2, BOX[1] / 2, BOX[2]
    pts, nrm = [], []
    for axis, sign in ((0, 1), (0, -1), (1, 1), (1, -1)):
        half = hx if axis == 0 else hy
        other = hy if axis == 0 else hx
        a, z = _face_grid((-other, other), (0.0, h), step)
        p = np.zeros((len(a), 3))
        p[:, axis] = sign * half
        p[:, 1 - axis] = a
        p[:, 2] = z
        n = np.zeros_like(p)
        n[:, axis] = sign
        pts.append(p)
        nrm.append(n)
    a, b = _face_grid((-hx, hx), (-hy, hy), step)
    pts.append(np.c_[a, b, np.full(len(a), h)])
    nrm.append(np.tile([0.0, 0.0, 1.0], (len(a), 1)))
    if table:
        a, b = _face_grid((-0.15, 0.15), (-0.15, 0.15), step)
        off = (np.abs(a) > hx + 1e-6) | (np.abs(b) > hy + 1e-6)
        pts.append(np.c_[a[off], b[off], np.zeros(off.sum())])
        nrm.append(np.tile([0.0, 0.0, 1.0], (int(off.sum()), 1)))
    points, normals = np.concatenate(pts), np.concatenate(nrm)
    if visible_only:
        seen = np.einsum("ij,ij->i", normals, VIEWPOINT - points) > 0
        points, normals = points[seen], normals[seen]
    return points, normals


def good_grasp():
    """Top-down across the box's opposite y faces, fingertips 3 cm below its top: antipodal."""
    return make_transform(R_DOWN, [0.0, 0.0, BOX[2] - 0.005]), 0.05


def edge_grasp():
    """Sideways at a vertical edge, closing across the corner at 45 degrees to both faces:
    the fingertips reach 5 mm past the edge and the contact normals lie outside any
    sensible friction cone. Not antipodal."""
    c = s = np.sqrt(0.5)
    corner = np.array([BOX[0] / 2, BOX[1] / 2, 0.04])
    approach = -np.array([c, s, 0.0])
    closing = np.array([-s, c, 0.0])
    R = np.stack([np.cross(closing, approach), closing, approach], axis=1)
    return make_transform(R, corner - 0.02 * approach), 0.03


def air_grasp():
    """Top-down beside the box, over bare table: nothing between the fingers but the table."""
    return make_transform(R_DOWN, [0.0, 0.10, 0.03]), 0.05
