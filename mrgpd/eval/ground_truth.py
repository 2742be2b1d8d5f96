"""Ground-truth geometry of a scene and the one judge of grasps on it.

Grasps are judged on the complete true surfaces (the meshes at their true poses, or a
complete scan), never on the partial view the planner saw: `GraspJudge` serves the
offline evaluation (eval.offline), the scorer's labels (graspdata) and the grasp-stage
bench's `--gt` (eval.grasp_stage).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..candidates.antipodal import AntipodalResult, antipodal_test
from ..candidates.collision import SceneCollider, hand_boxes, lowest_box_heights
from ..config import Config
from ..errors import InputError
from ..gripper import GripperGeometry
from ..types import GraspSet, ObjectInfo

TABLE_PLANE_WORLD = np.array([0.0, 0.0, 1.0, 0.0])  # the table top, z = 0, normal up (simulator and recorded scenes)
# True surfaces have no sensor noise: only samples within 1 mm of the table plane are the table.
TRUE_TABLE_DISTANCE = 0.001


def mesh_in_world(info: ObjectInfo):
    """The object's mesh (trimesh), scaled to metres and placed at T_world_object."""
    import trimesh  # lazy: 0.7 s, only judging on true meshes needs it

    from ..sim.objects import resolve_mesh  # lazy: mrgpd.sim loads the simulator (PyBullet, trimesh)

    path = resolve_mesh(info.mesh)
    if not path.exists():
        raise InputError(f"objects.json: mesh '{info.mesh}' of instance {info.instance_id} not found ({path})")
    mesh = trimesh.load(str(path), force="mesh", process=False)
    mesh.apply_scale(info.scale)
    mesh.apply_transform(np.asarray(info.T_world_object))
    return mesh


@dataclass
class SurfaceSamples:
    """Dense samples of the true surfaces, world frame: points (N,3), outward normals (N,3),
    instance id (N,) of each (0 = table)."""

    points: np.ndarray
    normals: np.ndarray
    instance_ids: np.ndarray


def sample_surfaces(meshes: dict[int, object], rng: np.random.Generator, spacing: float = 0.002,
                    table_half_size: float = 0.25, table_spacing: float = 0.004) -> SurfaceSamples:
    """Sample each mesh at about one point per `spacing`^2 of area, plus the table plane z = 0
    as a grid (normal +z) over [-table_half_size, table_half_size]^2."""
    import trimesh  # lazy: 0.7 s, only judging on true meshes needs it

    pts, nrm, ids = [], [], []
    for iid, mesh in meshes.items():
        n = int(np.clip(mesh.area / spacing**2, 200, 60000))
        p, face = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))
        pts.append(p)
        nrm.append(mesh.face_normals[face])
        ids.append(np.full(n, iid))
    g = np.arange(-table_half_size, table_half_size + 1e-9, table_spacing)
    xx, yy = np.meshgrid(g, g)
    table = np.c_[xx.ravel(), yy.ravel(), np.zeros(xx.size)]
    pts.append(table)
    nrm.append(np.tile([0.0, 0.0, 1.0], (len(table), 1)))
    ids.append(np.zeros(len(table), np.int64))
    return SurfaceSamples(np.concatenate(pts), np.concatenate(nrm), np.concatenate(ids).astype(np.int64))


def scene_ground_truth(objects: list[ObjectInfo], rng: np.random.Generator, spacing: float = 0.002) -> SurfaceSamples:
    """`sample_surfaces` of a recorded scene's objects.json."""
    if not objects:
        raise InputError("objects.json: the scene has no ground-truth objects to judge grasps against")
    return sample_surfaces({o.instance_id: mesh_in_world(o) for o in objects}, rng, spacing)


class GraspJudge:
    """Judges grasps on complete true geometry, the way GPD labels its data: antipodal (GPD's
    friction-cone test, cfg.candidates' contacts) on the true surfaces, and the open hand free of
    them (each point a ball of cfg.candidates.point_radius) and of the table.

    points, normals: (N,3) the true surfaces with outward unit normals, one frame, metres.
    table_plane: (4,) the table in that frame, a half-space (its own samples, those within
    TRUE_TABLE_DISTANCE of it, are dropped: the plane stands for them), or None (no table, or
    one that is among the points).
    """

    def __init__(self, points: np.ndarray, normals: np.ndarray, gripper: GripperGeometry, cfg: Config,
                 table_plane: np.ndarray | None = None, workers: int = 1,
                 instance_ids: np.ndarray | None = None) -> None:
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        ids = np.zeros(len(points), np.int64) if instance_ids is None else np.asarray(instance_ids, np.int64)
        if table_plane is not None:
            table_plane = np.asarray(table_plane, dtype=np.float64).reshape(4)
            keep = points @ table_plane[:3] + table_plane[3] > TRUE_TABLE_DISTANCE
            points, normals, ids = points[keep], normals[keep], ids[keep]
        self.points, self.normals, self.table_plane, self.instance_ids = points, normals, table_plane, ids
        self.gripper, self.cfg, self.workers = gripper, cfg, workers
        self.tree = cKDTree(points) if len(points) else None
        self.collider = SceneCollider(points, table_plane, cfg.candidates.point_radius, TRUE_TABLE_DISTANCE)

    @classmethod
    def of_scene(cls, truth: "SurfaceSamples", gripper: GripperGeometry, cfg: Config,
                 table_plane: np.ndarray | None = TABLE_PLANE_WORLD, workers: int = 1) -> "GraspJudge":
        """The judge of a scene's `SurfaceSamples` (world frame): its objects' surfaces, and the
        table as the plane (default z = 0) rather than its grid of samples."""
        objects = truth.instance_ids > 0
        return cls(truth.points[objects], truth.normals[objects], gripper, cfg, table_plane, workers,
                   truth.instance_ids[objects])

    @staticmethod
    def _poses(grasps) -> np.ndarray:
        return np.asarray(grasps.poses if isinstance(grasps, GraspSet) else grasps, dtype=np.float64).reshape(-1, 4, 4)

    def collision_free(self, grasps) -> np.ndarray:
        """(N,) the fully open hand at each grasp (GraspSet or (N,4,4) poses) touches neither a true
        surface nor the table."""
        poses = self._poses(grasps)
        if len(poses) == 0:
            return np.zeros(0, bool)
        return self.collider.collision_free(poses, self.gripper)

    def hand_contacts(self, grasps) -> list[dict]:
        """What the fully open hand at each grasp (a few: it loops over them) goes into: per grasp
        {"table": m below the table plane of its lowest box (0 if none), "points": {instance id:
        deepest penetration (m) of that instance's surface samples, each a ball of point_radius,
        into a box}, "index": (K,) the samples that touch}."""
        poses = self._poses(grasps)
        out = []
        if len(poses) == 0:
            return out
        centres, half = hand_boxes(poses, self.gripper)
        r = self.collider.point_radius
        low = (lowest_box_heights(poses, self.gripper, self.table_plane) if self.table_plane is not None
               else np.zeros((len(poses), 3)))
        for n in range(len(poses)):
            depth = np.zeros(len(self.points))
            for b in range(3):
                idx = np.asarray(self.tree.query_ball_point(centres[n, b], float(np.linalg.norm(half[b])) + r)
                                 if self.tree is not None else [], dtype=np.int64)
                if len(idx) == 0:
                    continue
                local = np.abs((self.points[idx] - centres[n, b]) @ poses[n, :3, :3])
                pen = np.min(half[b] + r - local, axis=1)            # > 0: the ball reaches into the box
                depth[idx] = np.maximum(depth[idx], pen)
            touch = np.flatnonzero(depth > 0)
            per_instance = {int(i): float(depth[touch][self.instance_ids[touch] == i].max())
                            for i in np.unique(self.instance_ids[touch])}
            out.append({"table": float(max(0.0, -low[n].min())), "points": per_instance, "index": touch})
        return out

    def antipodal_test(self, grasps, friction_deg: float | None = None) -> AntipodalResult:
        """GPD's antipodal test on the true surfaces (friction cone default cfg.candidates.friction_deg)."""
        c = self.cfg.candidates
        f = c.friction_deg if friction_deg is None else friction_deg
        return antipodal_test(self._poses(grasps), self.points, self.normals, self.gripper, f,
                              c.antipodal_min_contacts, c.contact_thresh, tree=self.tree, workers=self.workers)

    def antipodal(self, grasps, friction_deg: float | None = None) -> np.ndarray:
        """(N,) bool: antipodal on the true surfaces."""
        return self.antipodal_test(grasps, friction_deg).antipodal

    def success(self, grasps, friction_deg: float | None = None) -> np.ndarray:
        """(N,) antipodal on the true surfaces and collision-free with the true scene."""
        if len(self._poses(grasps)) == 0:
            return np.zeros(0, bool)
        return self.antipodal(grasps, friction_deg) & self.collision_free(grasps)
