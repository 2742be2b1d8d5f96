"""The PyBullet world: a table, clutter scenes as in the VGN/GIGA benchmark, a camera, a hand.

World frame: the table top is z = 0 and the square workspace (side `sim.workspace_size`) is
centred at the origin. Every World owns its own `BulletClient` in DIRECT mode (no global
PyBullet state), and all randomness comes from the generator it was given.

    world = World(cfg, seed=0)
    objects = world.reset_scene("packed", 5, "train")   # list[ObjectInfo], ids 1..K
    frame = world.render()                              # RGBDFrame with instances + objects
    outcome = world.execute_grasp(T_world_grasp, width) # types.Outcome
    world.close()
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
import pybullet
import trimesh

from ..config import PROTOCOLS, Config
from ..errors import InputError
from ..geometry import make_transform, matrix_to_quat_xyzw, quat_xyzw_to_matrix, rotation_about_z
from ..gripper import GripperGeometry
from ..types import ObjectInfo, Outcome, RGBDFrame
from .bullet_output import connect_direct
from .camera import Camera, apply_depth_noise, side_view_pose
from .execution import execute_grasp
from .hand import Hand, pose_from_pybullet
from .objects import ObjectSpec, load_object_set

SCENE_TYPES = ("pile", "packed")
_TABLE_HALF = 0.5      # m, half side of the table
_TABLE_THICK = 0.02
# GIGA's table top lies at z = finger_depth = 0.05 in its workspace frame (src/vgn/simulation.py,
# ClutterRemovalSim.reset: table_height = gripper.finger_depth); ours is at z = 0.
_GIGA_TABLE_HEIGHT = 0.05
TABLE_TOP_Z = 0.0      # m, world z of our table top (every scene, every protocol)
AZIMUTH_DRAWS = ("attempt", "round", "fixed")


@dataclass
class _Body:
    uid: int
    spec: ObjectSpec
    instance_id: int = 0


@lru_cache(maxsize=256)
def _load_mesh(path: str, scale: float) -> trimesh.Trimesh:
    mesh = trimesh.load(path, force="mesh", process=False)
    mesh.apply_scale(scale)
    return mesh


def _first_hits(mesh: trimesh.Trimesh, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Möller-Trumbore of R rays against all F triangles, in chunks of rays (memory bounded for
    any F): the distance (R,)
    to each ray's first hit past 0.1 mm (inf for none) and the face it hits (R,) (-1)."""
    tri = mesh.triangles  # (F,3,3)
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    t_first = np.full(len(origins), np.inf)
    face = np.full(len(origins), -1)
    chunk = max(1, min(32, 2_000_000 // max(1, len(tri))))  # (chunk, F) arrays of ~2M entries at most
    for lo in range(0, len(origins), chunk):
        o, d = origins[lo:lo + chunk, None, :], directions[lo:lo + chunk, None, :]
        p = np.cross(d, e2)
        det = np.einsum("rfk,fk->rf", p, e1)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = o - v0
        u = np.einsum("rfk,rfk->rf", s, p) * inv
        q = np.cross(s, e1)
        v = np.einsum("rk,rfk->rf", d[:, 0], q) * inv
        t = np.einsum("fk,rfk->rf", e2, q) * inv
        t = np.where(ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-4), t, np.inf)
        face[lo:lo + chunk] = np.where(np.isfinite(t.min(axis=1)), t.argmin(axis=1), -1)
        t_first[lo:lo + chunk] = t.min(axis=1)
    return t_first, face


@lru_cache(maxsize=256)
def fits_hand(path: str, scale: float, max_width: float, samples: int = 512) -> bool:
    """Whether a parallel-jaw hand opening `max_width` (m) fits the mesh at `path` (scaled) on
    some side: from `samples` surface points (area-weighted, a fixed seed), a line into the
    object along the inward normal leaves it within `max_width` through a surface facing the
    other way (within 30 degrees): a wall, rim, handle or side the fingers can close on. A solid
    wider than the opening on every side has none. Normals that point inwards (some scans) are
    tried the other way round too."""
    mesh = _load_mesh(path, scale)
    rng = np.random.default_rng(0)
    area = mesh.area_faces / mesh.area_faces.sum()
    faces = rng.choice(len(mesh.faces), size=samples, p=area)
    a, b = rng.random((2, samples, 1))
    flip = a + b > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    tri = mesh.triangles[faces]
    points = tri[:, 0] + a * (tri[:, 1] - tri[:, 0]) + b * (tri[:, 2] - tri[:, 0])
    normals = mesh.face_normals[faces]
    for sign in (1.0, -1.0):
        inward = -sign * normals
        t, hit = _first_hits(mesh, points + inward * 1e-4, inward)
        hit_normals = sign * mesh.face_normals[np.maximum(hit, 0)]
        opposed = np.einsum("ij,ij->i", hit_normals, normals * sign) < -np.cos(np.radians(30.0))
        if np.any((hit >= 0) & (t <= max_width) & opposed):
            return True
    return False


@lru_cache(maxsize=256)
def _hull_planes(path: str, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """The convex hull's face planes of the scaled mesh, object frame: unit normals (F,3) and
    offsets (F,), n . x <= offset inside."""
    hull = _load_mesh(path, scale).convex_hull
    normals = np.asarray(hull.face_normals)
    return normals, np.einsum("ij,ij->i", normals, hull.vertices[hull.faces[:, 0]])


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation (3,3) uniform on SO(3) (from a uniform unit quaternion)."""
    q = rng.normal(size=4)
    return quat_xyzw_to_matrix(q / np.linalg.norm(q))


class World:
    """A simulated table-top world; see the module docstring."""

    def __init__(self, cfg: Config, seed: int | np.random.Generator = 0) -> None:
        self.cfg = cfg
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.gripper = GripperGeometry.load(cfg.gripper)
        self.object_set = load_object_set(cfg.sim.object_set)
        self.camera = Camera(cfg.camera)
        self.last_depth_scale = 1.0  # the last view's whole-image depth noise factor (trial records only)
        self.knocked_out = 0         # objects removed outside the workspace since the scene was made
        self._round_azimuth = 0.0    # the azimuth drawn for this scene (camera.azimuth_draw "round")
        self.client = connect_direct()  # DIRECT, its "argv[0]=" line kept off stdout
        self._bodies: dict[int, _Body] = {}   # by instance id
        self._reset_physics()

    # ---- set-up --------------------------------------------------------------------
    def _reset_physics(self) -> None:
        c, s = self.client, self.cfg.sim
        c.resetSimulation()
        c.setPhysicsEngineParameter(fixedTimeStep=s.time_step, numSolverIterations=s.solver_iterations,
                                    deterministicOverlappingPairs=1)
        c.setGravity(0, 0, -9.81)
        col = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=[_TABLE_HALF, _TABLE_HALF, _TABLE_THICK / 2])
        colour = np.r_[self.rng.uniform(0.55, 0.85, 3), 1.0]
        vis = c.createVisualShape(pybullet.GEOM_BOX, halfExtents=[_TABLE_HALF, _TABLE_HALF, _TABLE_THICK / 2],
                                  rgbaColor=colour.tolist())
        self.table = c.createMultiBody(0, col, vis, basePosition=[0, 0, -_TABLE_THICK / 2])
        c.changeDynamics(self.table, -1, lateralFriction=s.table_friction)
        self.hand = Hand(c, self.gripper)
        self._shapes: dict[tuple, int] = {}
        self._bodies = {}

    def close(self) -> None:
        """Disconnect the physics client (the world is unusable afterwards)."""
        if self.client is not None:
            self.client.disconnect()
            self.client = None  # type: ignore[assignment]

    def __enter__(self) -> "World":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.client.stepSimulation()

    # ---- objects ---------------------------------------------------------------------
    def _collision_shape(self, spec: ObjectSpec) -> int:
        key = (str(spec.collision), spec.scale)
        if key not in self._shapes:
            self._shapes[key] = self.client.createCollisionShape(
                pybullet.GEOM_MESH, fileName=str(spec.collision), meshScale=[spec.scale] * 3)
        return self._shapes[key]

    def add_object(self, spec: ObjectSpec, T_world_object: np.ndarray, color=None) -> int:
        """Add `spec` at pose `T_world_object` (4,4) (RGBA `color` or a random one); returns its
        instance id (the next free one; `reset_scene` renumbers its scene 1..K)."""
        c = self.client
        if color is None:
            color = np.r_[self.rng.uniform(0.05, 0.95, 3), 1.0]
        vis = c.createVisualShape(pybullet.GEOM_MESH, fileName=str(spec.visual), meshScale=[spec.scale] * 3,
                                  rgbaColor=list(map(float, color)))
        T = np.asarray(T_world_object, dtype=np.float64)
        uid = c.createMultiBody(spec.mass, self._collision_shape(spec), vis, basePosition=T[:3, 3].tolist(),
                                baseOrientation=matrix_to_quat_xyzw(T[:3, :3]).tolist())
        c.changeDynamics(uid, -1, lateralFriction=self.cfg.sim.object_friction, spinningFriction=0.002,
                         rollingFriction=0.0005, linearDamping=0.05, angularDamping=0.05)
        iid = max(self._bodies, default=0) + 1
        self._bodies[iid] = _Body(uid, spec, iid)
        return iid

    def _number(self) -> None:
        """Give the bodies instance ids 1..K in creation order."""
        bodies = [self._bodies[k] for k in sorted(self._bodies)]
        self._bodies = {}
        for i, b in enumerate(bodies, start=1):
            b.instance_id = i
            self._bodies[i] = b

    def remove_object(self, instance_id: int) -> None:
        """Delete an object from the world (its instance id is not reused)."""
        body = self._bodies.pop(int(instance_id), None)
        if body is None:
            raise InputError(f"instance_id {instance_id}: no such object in the world")
        self.client.removeBody(body.uid)

    def unfit_objects(self) -> list[int]:
        """Instance ids of the objects now in the world that are wider than the hand's opening
        (`max_width`) on every side (`fits_hand` on the visual mesh): no grasp of this hand can
        hold them."""
        return [iid for iid in sorted(self._bodies)
                if not fits_hand(str(self._bodies[iid].spec.visual), float(self._bodies[iid].spec.scale),
                                 float(self.gripper.max_width))]

    def object_at(self, point_world: np.ndarray, within: float = 0.03) -> int:
        """The instance id of the object the world point (3,) lies in, or nearest to within
        `within` metres (by its convex hull: the largest signed distance to the hull's face
        planes, negative inside); else 0. Names what a grasp went for when it held nothing:
        the centre of its closing region lies in or by its target."""
        best, best_d = 0, within
        p = np.asarray(point_world, dtype=np.float64)
        for iid in sorted(self._bodies):
            b = self._bodies[iid]
            T = pose_from_pybullet(*self.client.getBasePositionAndOrientation(b.uid))
            normals, offsets = _hull_planes(str(b.spec.collision), float(b.spec.scale))
            p_object = T[:3, :3].T @ (p - T[:3, 3])
            d = float(np.max(normals @ p_object - offsets))
            if d < best_d:
                best, best_d = iid, d
        return best

    def objects(self) -> list[ObjectInfo]:
        """Ground truth of the objects now in the world, by instance id."""
        out = []
        for iid in sorted(self._bodies):
            b = self._bodies[iid]
            T = pose_from_pybullet(*self.client.getBasePositionAndOrientation(b.uid))
            out.append(ObjectInfo(iid, b.spec.label, b.spec.mesh_ref, b.spec.scale, T, b.spec.source_label or None))
        return out

    def object_mesh(self, instance_id: int) -> trimesh.Trimesh:
        """The object's visual mesh (ground-truth geometry) in the world frame, metres."""
        b = self._bodies.get(int(instance_id))
        if b is None:
            raise InputError(f"instance_id {instance_id}: no such object in the world")
        T = pose_from_pybullet(*self.client.getBasePositionAndOrientation(b.uid))
        mesh = _load_mesh(str(b.spec.visual), b.spec.scale).copy()
        mesh.apply_transform(T)
        return mesh

    def body_to_instance(self) -> dict[int, int]:
        """PyBullet body id -> instance id."""
        return {b.uid: iid for iid, b in self._bodies.items()}

    # ---- scenes --------------------------------------------------------------------
    def reset_scene(self, scene_type: str | None = None, num_objects: int | None = None,
                    split: str | None = None, specs: list[ObjectSpec] | None = None) -> list[ObjectInfo]:
        """A new scene of `num_objects` objects of `split` (defaults from `cfg.sim`), settled.

        pile: dropped one by one from about `drop_height` into a box at random orientations,
        the box then removed (GIGA). packed: upright at random yaw, placed without touching.
        Objects that end outside the workspace are removed, so fewer may remain. `specs`, when
        given, are the objects to place (instead of drawing `num_objects` from `split`).
        Returns the objects with instance ids 1..K.
        """
        s = self.cfg.sim
        scene_type = scene_type or s.scene_type
        num_objects = s.objects if num_objects is None else int(num_objects)
        split = split or s.split
        if scene_type not in SCENE_TYPES:
            raise InputError(f"scene_type '{scene_type}': expected pile or packed")
        if num_objects < 0:
            raise InputError(f"num_objects {num_objects}: must be >= 0")
        if s.protocol not in PROTOCOLS:
            raise InputError(f"sim.protocol: expected one of {', '.join(PROTOCOLS)}, got {s.protocol!r}")
        self._reset_physics()
        if scene_type == "packed" and s.protocol == "giga":
            self._make_packed_giga(num_objects, split, specs)
        else:
            if specs is None:
                specs = self.object_set.sample(split, num_objects, self.rng)
            if scene_type == "pile":
                self._make_pile(specs)
            else:
                self._make_packed(specs)
            self.settle_and_clear()
        self._number()
        self.knocked_out = 0
        if self.cfg.camera.azimuth_draw == "round":
            self._round_azimuth = float(self.rng.uniform(0.0, 360.0))
        return self.objects()

    def _scaled(self, spec: ObjectSpec, scene_type: str) -> ObjectSpec:
        """`spec` with its size times a factor from `sim.object_scale_<scene_type>` (GIGA: U(0.8, 1.0)
        in generate_pile_scene, U(0.7, 0.9) in generate_packed_scene); no draw when lo == hi."""
        rng_lo_hi = self.cfg.sim.object_scale_pile if scene_type == "pile" else self.cfg.sim.object_scale_packed
        if (not isinstance(rng_lo_hi, list) or len(rng_lo_hi) != 2
                or not all(isinstance(v, (int, float)) and v > 0 for v in rng_lo_hi) or rng_lo_hi[0] > rng_lo_hi[1]):
            raise InputError(f"sim.object_scale_{scene_type}: expected [lo, hi] with 0 < lo <= hi, got {rng_lo_hi!r}")
        lo, hi = float(rng_lo_hi[0]), float(rng_lo_hi[1])
        factor = lo if lo == hi else float(self.rng.uniform(lo, hi))
        return spec if factor == 1.0 else replace(spec, scale=spec.scale * factor)

    def _lowest_z(self, spec: ObjectSpec, R: np.ndarray) -> float:
        """Lowest z of the collision geometry of `spec` rotated by R (3,3), object origin at 0."""
        verts = _load_mesh(str(spec.collision), spec.scale).vertices
        return float((verts @ R.T)[:, 2].min())

    def _make_pile(self, specs: list[ObjectSpec]) -> None:
        s, c = self.cfg.sim, self.client
        half = s.pile_box_size / 2
        wall_h = 0.15
        walls = []
        for dx, dy, hx, hy in ((half, 0, 0.005, half), (-half, 0, 0.005, half),
                               (0, half, half, 0.005), (0, -half, half, 0.005)):
            col = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=[hx, hy, wall_h / 2])
            walls.append(c.createMultiBody(0, col, -1, basePosition=[dx + np.sign(dx) * 0.005,
                                                                      dy + np.sign(dy) * 0.005, wall_h / 2]))
        giga = s.protocol == "giga"
        for spec in specs:
            R = _random_rotation(self.rng)
            if giga:
                # GIGA (src/vgn/simulation.py, generate_pile_scene): x, y ~ U(size/3, 2 size/3) of
                # its corner-origin workspace, i.e. the middle third; exactly 0.2 m above the table;
                # then wait_for_objects_to_rest(timeout=1.0).
                xy = self.rng.uniform(-s.workspace_size / 6, s.workspace_size / 6, 2)
                z, wait_s = s.drop_height, 1.0
            else:
                xy = self.rng.uniform(-half / 2, half / 2, 2)
                z, wait_s = s.drop_height + self.rng.uniform(0.0, 0.05), 0.6
            self.add_object(self._scaled(spec, "pile"), make_transform(R, np.r_[xy, z]))
            self.settle(max_steps=int(wait_s / s.time_step))  # let each one land (GIGA waits too)
        for w in walls:
            c.removeBody(w)

    def _make_packed(self, specs: list[ObjectSpec]) -> None:
        s, c = self.cfg.sim, self.client
        lim = s.workspace_size / 2 - s.packed_margin
        for spec in specs:
            spec = self._scaled(spec, "packed")
            for _ in range(s.packed_attempts):
                R = rotation_about_z(self.rng.uniform(0, 2 * np.pi))
                xy = self.rng.uniform(-lim, lim, 2)
                z = -self._lowest_z(spec, R) + 0.001
                iid = self.add_object(spec, make_transform(R, np.r_[xy, z]))
                uid = self._bodies[iid].uid
                touching = any(c.getClosestPoints(uid, b.uid, s.packed_gap) for b in self._bodies.values()
                               if b.uid != uid)
                if not touching:
                    break
                self.remove_object(iid)

    def _make_packed_giga(self, num_objects: int, split: str, specs: list[ObjectSpec] | None) -> None:
        """GIGA's packed scene (src/vgn/simulation.py, generate_packed_scene): `sim.packed_attempts`
        (12) tries for the whole scene, each a fresh object drawn from the set, upright at a
        random yaw, its centre uniform in the middle 14 cm square (U(0.08, 0.22) of the 0.3 m
        workspace: `packed_margin` 0.08 here), scaled, lowered to half its bounding box's height
        plus 2 mm above the table; after one physics step any contact removes it and restores
        the saved state, else the scene settles (remove_and_wait). `specs`, when given, are
        tried in order instead of drawing."""
        s, c = self.cfg.sim, self.client
        lim = s.workspace_size / 2 - s.packed_margin
        queue = list(specs) if specs is not None else None
        attempts = 0
        while len(self._bodies) < num_objects and attempts < s.packed_attempts:
            if queue is not None and not queue:
                break
            state = c.saveState()
            spec = queue.pop(0) if queue is not None else self.object_set.sample(split, 1, self.rng)[0]
            xy = self.rng.uniform(-lim, lim, 2)
            R = rotation_about_z(self.rng.uniform(0.0, 2.0 * np.pi))
            iid = self.add_object(self._scaled(spec, "packed"), make_transform(R, np.r_[xy, 1.0 - _GIGA_TABLE_HEIGHT]))
            uid = self._bodies[iid].uid
            lower, upper = c.getAABB(uid)
            z = 0.5 * (upper[2] - lower[2]) + 0.002
            c.resetBasePositionAndOrientation(uid, np.r_[xy, z].tolist(), matrix_to_quat_xyzw(R).tolist())
            self.step()
            if c.getContactPoints(bodyA=uid):
                self.remove_object(iid)
                c.restoreState(stateId=state)
            else:
                self.settle_and_clear()
            c.removeState(state)
            attempts += 1

    def settle(self, max_steps: int | None = None) -> int:
        """Step until every object is still (speed below `sim.settle_speed`); returns the steps run.

        protocol "giga": GIGA's wait_for_objects_to_rest (src/vgn/simulation.py): 60 steps at a
        time, still when the norm of each body's (linear, angular) velocity pair is at most
        settle_speed (0.01), for at most settle_max_steps (2 s)."""
        s = self.cfg.sim
        max_steps = s.settle_max_steps if max_steps is None else max_steps
        giga = s.protocol == "giga"
        check_every = 60 if giga else 10
        for n in range(0, max_steps, check_every):
            self.step(check_every)
            still = True
            for b in self._bodies.values():
                lin, ang = self.client.getBaseVelocity(b.uid)
                if giga:
                    moving = np.linalg.norm([lin, ang]) > s.settle_speed
                else:
                    moving = np.linalg.norm(lin) > s.settle_speed or np.linalg.norm(ang) > 20 * s.settle_speed
                if moving:
                    still = False
                    break
            if still:
                return n + check_every
        return max_steps

    def settle_and_clear(self) -> None:
        """Let the objects come to rest and remove those outside the workspace: once, or
        (protocol "giga") GIGA's remove_and_wait, repeated until nothing more is removed."""
        self.settle()
        while self.remove_outside_workspace() and self.cfg.sim.protocol == "giga":
            self.settle()

    def remove_outside_workspace(self) -> list[int]:
        """Remove objects that left the workspace or fell off the table (as GIGA does after every
        grasp); returns their instance ids and counts them in `knocked_out`.

        protocol "giga": GIGA's remove_objects_outside_workspace, a body's origin outside its
        0.3 m cube, the table at 0.05 (z from -0.05 to 0.25 here)."""
        lim = self.cfg.sim.workspace_size / 2
        if self.cfg.sim.protocol == "giga":
            z_lo, z_hi = -_GIGA_TABLE_HEIGHT, self.cfg.sim.workspace_size - _GIGA_TABLE_HEIGHT
        else:
            z_lo, z_hi = -0.01, np.inf
        removed = []
        for key, b in list(self._bodies.items()):
            p, _ = self.client.getBasePositionAndOrientation(b.uid)
            if abs(p[0]) > lim or abs(p[1]) > lim or not z_lo <= p[2] <= z_hi:
                self.client.removeBody(b.uid)
                del self._bodies[key]
                removed.append(key)
        self.knocked_out += len(removed)
        return removed

    # ---- camera ----------------------------------------------------------------------
    def default_camera_pose(self) -> np.ndarray:
        """The GIGA-like side view, T_world_camera (4,4): `camera.polar_deg` from vertical at
        `camera.distance` from the point `camera.target_height` above the workspace centre;
        azimuth `camera.azimuth_deg` plus, by `camera.azimuth_draw`, a draw from the world's
        generator at every view ("attempt"), one per scene ("round") or none ("fixed": GIGA's
        side view, phi = -pi/2 in ClutterRemovalSim.acquire_tsdf); polar, distance and the
        look-at point jittered when `camera.randomize_view`."""
        cam = self.cfg.camera
        if cam.azimuth_draw not in AZIMUTH_DRAWS:
            raise InputError(f"camera.azimuth_draw: expected one of {', '.join(AZIMUTH_DRAWS)}, got {cam.azimuth_draw!r}")
        azimuth = cam.azimuth_deg + {"attempt": lambda: self.rng.uniform(0.0, 360.0),
                                     "round": lambda: self._round_azimuth, "fixed": lambda: 0.0}[cam.azimuth_draw]()
        polar, distance, target = cam.polar_deg, cam.distance, np.array([0.0, 0.0, cam.target_height])
        if cam.randomize_view:
            polar = float(np.clip(polar + self.rng.uniform(-1, 1) * cam.polar_jitter_deg, 0.0, 80.0))
            distance = float(max(0.3, distance + self.rng.uniform(-1, 1) * cam.distance_jitter))
            target = np.r_[self.rng.uniform(-0.03, 0.03, 2), cam.target_height]
        return side_view_pose(polar, azimuth, distance, target)

    def render(self, T_world_camera: np.ndarray | None = None, noise: bool = True) -> RGBDFrame:
        """One RGB-D view with ground truth: instances (H,W) uint16 with the objects' instance ids
        (0 = table/background), depth in metres with `camera.noise` applied when `noise`."""
        if T_world_camera is None:
            T_world_camera = self.default_camera_pose()
        color, depth, seg = self.camera.render(self.client, T_world_camera)
        lut = self.body_to_instance()
        instances = np.zeros(seg.shape, np.uint16)
        for uid, iid in lut.items():
            instances[seg == uid] = iid
        self.last_depth_scale = 1.0
        if noise:
            depth, self.last_depth_scale = apply_depth_noise(depth, self.cfg.camera, self.rng)
        # The simulator knows its table (top at z = 0) and states it, as a calibrated cell would.
        return RGBDFrame(color=color, depth_m=depth, intrinsics=self.camera.intrinsics,
                         T_world_camera=np.asarray(T_world_camera, dtype=np.float64), instances=instances,
                         objects=self.objects(), table_height=TABLE_TOP_Z)

    # ---- grasps -------------------------------------------------------------------
    def execute_grasp(self, T_world_grasp: np.ndarray, width: float, aim_past: float = 0.0) -> Outcome:
        """Run one grasp trial (see mrgpd.sim.execution); a successful grasp removes the object."""
        return execute_grasp(self, T_world_grasp, width, aim_past)
