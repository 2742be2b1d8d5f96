"""Collision of the open hand with the observed scene: every object and the table.

Fingers (fully open, as the hand arrives) and palm are three boxes per grasp
(mrgpd.gripper). Each observed point is a ball of `point_radius` metres; the table
plane, when known, is a half-space. Points within `table_distance` of the plane are
the table and are judged by the half-space; every other point is a ball.

Batched in two steps:
1. a vectorised point-in-box prefilter over all grasps (KD-tree neighbourhoods, one
   numpy pass): a point centre inside a box is a collision, a grasp with no point
   within `point_radius` of any box is free of points;
2. python-fcl decides the rest: the boxes of the undecided grasps and the balls near
   them go into two DynamicAABBTreeCollisionManagers, FCL's broad phase pairs them
   and its narrow phase (box-sphere) gives the final word.
The half-space test is exact on the box corners, for every grasp.
"""
from __future__ import annotations

import fcl
import numpy as np
from scipy.spatial import cKDTree

from ..geometry import backed_off
from ..gripper import GripperGeometry
from .local_frame import ball_pairs_unordered


def hand_boxes(poses: np.ndarray, gripper: GripperGeometry, width: float | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Box centres (N,3,3) in the poses' frame and half extents (3,3) of (left finger,
    right finger, palm), the fingers at opening `width` (default: fully open). The boxes'
    axes are the grasp axes (poses[:, :3, :3])."""
    centres_grasp, half = hand_boxes_grasp_frame(gripper, width)
    R, t = poses[:, :3, :3], poses[:, :3, 3]
    centres = np.einsum("nij,bj->nbi", R, centres_grasp) + t[:, None, :]
    return centres, half


def hand_boxes_grasp_frame(gripper: GripperGeometry, width: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Centres (3,3) in the grasp frame and half extents (3,3) of (left finger, right finger, palm)."""
    w = gripper.max_width if width is None else width
    fc, fh = gripper.finger_boxes(w)
    pc, ph = gripper.palm_box()
    return np.concatenate([fc, pc[None]], axis=0), np.concatenate([fh, ph[None]], axis=0)


def lowest_box_heights(poses: np.ndarray, gripper: GripperGeometry, plane: np.ndarray,
                       width: float | None = None) -> np.ndarray:
    """(N,B) signed distance (m) above `plane` (4,) of the lowest point of each hand box of each
    pose (N,4,4) in the plane's frame; negative: that box reaches below the plane."""
    centres, half = hand_boxes(poses, gripper, width)
    k = np.einsum("nij,i->nj", poses[:, :3, :3], plane[:3])  # plane normal in grasp axes (N,3)
    # Lowest point of a box along the plane normal: centre distance minus the support.
    return centres @ plane[:3] + plane[3] - np.abs(k) @ half.T


def boxes_below_plane(poses: np.ndarray, gripper: GripperGeometry, plane: np.ndarray | None,
                      clearance: float = 0.0, width: float | None = None) -> np.ndarray:
    """(N,) True where any hand box comes within `clearance` of the plane's lower side."""
    if plane is None or len(poses) == 0:
        return np.zeros(len(poses), bool)
    return np.any(lowest_box_heights(poses, gripper, plane, width) < clearance, axis=1)


class SceneCollider:
    """The observed scene as collision geometry.

    points: (N,3) metres, the whole observed cloud (objects and table), any frame.
    table_plane: (4,) plane (sampling.find_table_plane) or None. point_radius: m.
    """

    def __init__(self, points: np.ndarray, table_plane: np.ndarray | None = None, point_radius: float = 0.0015,
                 table_distance: float = 0.005) -> None:
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if table_plane is not None:
            # The table is the half-space; its points would only duplicate it (with their noise).
            points = points[points @ table_plane[:3] + table_plane[3] > table_distance]
        self.points = points
        self.table_plane = table_plane
        self.point_radius = float(point_radius)
        self.tree = cKDTree(points) if len(points) else None

    def collision_free(self, poses: np.ndarray, gripper: GripperGeometry, width: float | None = None,
                       chunk: int = 512) -> np.ndarray:
        """(N,) True where the hand at `poses` (N,4,4) touches neither a point nor the table.
        The prefilter takes `chunk` grasps at a time."""
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        free = ~boxes_below_plane(poses, gripper, self.table_plane, 0.0, width)
        if self.tree is None or not np.any(free):
            return free
        idx_free = np.flatnonzero(free)
        parts = [self._prefilter(poses[idx_free[i:i + chunk]], gripper, width) for i in range(0, len(idx_free), chunk)]
        hit = np.concatenate([p[0] for p in parts])  # chunks bound memory on dense clouds
        offsets = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
        near_owner = np.concatenate([p[1] + o for p, o in zip(parts, offsets)])
        near_point = np.concatenate([p[2] for p in parts])
        free[idx_free[hit]] = False
        undecided = np.unique(near_owner[~hit[near_owner]])
        if len(undecided):
            keep = ~hit[near_owner]
            fcl_hit = self._fcl(poses[idx_free[undecided]], gripper, width,
                                np.searchsorted(undecided, near_owner[keep]), near_point[keep])
            free[idx_free[undecided[fcl_hit]]] = False
        return free

    def approach_free(self, poses: np.ndarray, gripper: GripperGeometry, distance: float) -> np.ndarray:
        """(N,) True where the open hand is free at `poses` and all along its approach from
        `distance` metres back (-z of each pose), as a robot brings it in.

        The path is checked at poses stepped back by at most the shortest box (the palm)
        along z, so the boxes at the steps cover the whole swept volume."""
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        free = self.collision_free(poses, gripper)
        if distance <= 0.0:
            return free
        step = min(gripper.palm_depth, gripper.finger_depth)
        for d in np.linspace(0.0, distance, int(np.ceil(distance / step)) + 1)[1:]:
            idx = np.flatnonzero(free)
            if len(idx) == 0:
                break
            free[idx] = self.collision_free(backed_off(poses[idx], d), gripper)
        return free

    def _prefilter(self, poses, gripper, width):
        """Point centres inside a box -> hit (N,); pairs (grasp, point) within point_radius of a
        box but with no centre inside (the undecided ones). One ball query per box kind."""
        r = self.point_radius
        centres, half = hand_boxes(poses, gripper, width)
        R = poses[:, :3, :3]
        hit = np.zeros(len(poses), bool)
        near_o, near_i = [], []
        for b in range(3):
            # Query balls around pieces of the box no longer than they are thick (the palm is
            # flat and wide: one ball around it would hold several times the points).
            n_pieces = max(1, int(np.ceil(half[b, 1] / max(half[b, 0], half[b, 2]))))
            piece = half[b].copy()
            piece[1] /= n_pieces
            offsets = (2 * np.arange(n_pieces) - (n_pieces - 1)) * piece[1]
            # Any order: a grasp is hit by any centre inside, and the undecided pairs go to FCL as sets.
            pairs = [ball_pairs_unordered(self.tree, centres[:, b] + off * R[:, :, 1], float(np.linalg.norm(piece)) + r)
                     for off in offsets]
            owner = np.concatenate([o for o, _ in pairs])
            idx = np.concatenate([i for _, i in pairs])
            if len(owner) == 0:
                continue
            rel = np.abs(np.einsum("pij,pi->pj", R[owner], self.points[idx] - centres[owner, b]))  # box axes
            inside = np.all(rel <= half[b], axis=1)
            near = np.all(rel <= half[b] + r, axis=1) & ~inside
            hit[owner[inside]] = True
            near_o.append(owner[near])
            near_i.append(idx[near])
        if not near_o:
            return hit, np.zeros(0, np.int64), np.zeros(0, np.int64)
        owner, idx = np.concatenate(near_o), np.concatenate(near_i)
        order = np.argsort(owner, kind="stable")
        return hit, owner[order], idx[order]

    def _fcl(self, poses, gripper, width, owner, point_index) -> np.ndarray:
        """FCL broad + narrow phase between the boxes of `poses` and the balls `point_index`
        that the prefilter found near them. Returns hit (N,)."""
        centres, half = hand_boxes(poses, gripper, width)
        geoms = [fcl.Box(*(2 * h)) for h in half]
        boxes, key = [], {}
        for n in range(len(poses)):  # building the FCL objects (C++ does the queries)
            for b in range(3):
                obj = fcl.CollisionObject(geoms[b], fcl.Transform(poses[n, :3, :3], centres[n, b]))
                boxes.append(obj)
                key.setdefault(obj.getTranslation().tobytes(), []).append(n)
        pts = np.unique(point_index)
        ball = fcl.Sphere(self.point_radius)
        balls = [fcl.CollisionObject(ball, fcl.Transform(p)) for p in self.points[pts]]
        hands_mgr, balls_mgr = fcl.DynamicAABBTreeCollisionManager(), fcl.DynamicAABBTreeCollisionManager()
        hands_mgr.registerObjects(boxes)
        balls_mgr.registerObjects(balls)
        hands_mgr.setup()
        balls_mgr.setup()
        hit = np.zeros(len(poses), bool)
        request = fcl.CollisionRequest()

        def narrow_phase(o1, o2, _data):
            for o in (o1, o2):
                owners = key.get(o.getTranslation().tobytes())
                if owners is not None:
                    if not hit[owners].all() and fcl.collide(o1, o2, request, fcl.CollisionResult()):
                        hit[owners] = True
                    break
            return False  # keep going: every grasp needs its answer

        hands_mgr.collide(balls_mgr, None, narrow_phase)
        return hit
