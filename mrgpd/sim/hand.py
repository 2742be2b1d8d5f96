"""A free-floating parallel-jaw hand built from `GripperGeometry` (configs/gripper/*.yaml).

The YAML is the single source of the geometry: the palm and finger boxes here are the ones
`GripperGeometry.palm_box()` / `finger_boxes()` describe, so the simulator and the grasp
sampler see the same hand. The body frame is the grasp frame of docs/FORMATS.md (z =
approach, y = closing, origin = centre of the closing region). Two prismatic fingers (link 0
at -y, link 1 at +y) whose joint value is half the gap between the pads, coupled by a gear
constraint. The hand is moved by a fixed constraint to the world whose target pose is updated
with `changeConstraint`, as VGN does.

A gripper file with `collision_meshes` (configs/gripper/panda_mesh.yaml: the Panda hand's meshes)
gives the palm and the fingers those meshes instead of the boxes, placed as
`GripperGeometry.collision_meshes` says; the links and joints stay the same.
"""
from __future__ import annotations

import numpy as np
import pybullet

from ..geometry import make_transform, matrix_to_quat_xyzw, quat_xyzw_to_matrix
from ..gripper import GripperGeometry

FINGERS = (0, 1)
_COLOR = [0.55, 0.55, 0.6, 1.0]


def pose_to_pybullet(T: np.ndarray) -> tuple[list[float], list[float]]:
    """(position, quaternion xyzw) lists of a (4,4) pose."""
    T = np.asarray(T, dtype=np.float64)
    return T[:3, 3].tolist(), matrix_to_quat_xyzw(T[:3, :3]).tolist()


def pose_from_pybullet(pos, orn) -> np.ndarray:
    return make_transform(quat_xyzw_to_matrix(np.asarray(orn, dtype=np.float64)), np.asarray(pos, dtype=np.float64))


class Hand:
    """The hand in one PyBullet client; `spawn` creates the body, `remove` deletes it.
    Make a new Hand after `resetSimulation` (its cached shapes die with the simulation)."""

    def __init__(self, client, gripper: GripperGeometry, max_force: float = 300.0) -> None:
        self.client = client
        self.gripper = gripper
        self.max_force = max_force
        self.body: int | None = None
        self._constraint: int | None = None
        self._shapes: tuple | None = None

    # ---- life cycle --------------------------------------------------------------
    def spawn(self, T_world_grasp: np.ndarray, opening: float) -> None:
        """Create the hand at `T_world_grasp` (4,4) with the pads `opening` metres apart."""
        c, g = self.client, self.gripper
        self.remove()
        palm_col, palm_vis, finger_cols, finger_vis = self._make_shapes()
        t = g.finger_thickness
        pos, orn = pose_to_pybullet(T_world_grasp)
        self.body = c.createMultiBody(
            baseMass=g.mass_kg, baseCollisionShapeIndex=palm_col, baseVisualShapeIndex=palm_vis,
            basePosition=pos, baseOrientation=orn,
            # The link frame sits at the finger's centre; the joint value q moves the inner pad to -q / +q.
            linkMasses=[0.05, 0.05], linkCollisionShapeIndices=list(finger_cols),
            linkVisualShapeIndices=list(finger_vis),
            linkPositions=[[0.0, -t / 2, 0.0], [0.0, t / 2, 0.0]], linkOrientations=[[0, 0, 0, 1]] * 2,
            linkInertialFramePositions=[[0, 0, 0]] * 2, linkInertialFrameOrientations=[[0, 0, 0, 1]] * 2,
            linkParentIndices=[0, 0], linkJointTypes=[pybullet.JOINT_PRISMATIC] * 2,
            linkJointAxis=[[0, -1, 0], [0, 1, 0]])
        for link in (-1,) + FINGERS:
            c.changeDynamics(self.body, link, lateralFriction=g.finger_friction, spinningFriction=0.001)
        gear = c.createConstraint(self.body, FINGERS[0], self.body, FINGERS[1], pybullet.JOINT_GEAR,
                                  [0, 1, 0], [0, 0, 0], [0, 0, 0])
        c.changeConstraint(gear, gearRatio=-1, erp=0.1, maxForce=50)
        self.set_opening(opening)
        self._constraint = c.createConstraint(self.body, -1, -1, -1, pybullet.JOINT_FIXED, [0, 0, 0],
                                              [0, 0, 0], pos, childFrameOrientation=orn)
        c.changeConstraint(self._constraint, pos, orn, maxForce=self.max_force)

    def _make_shapes(self) -> tuple[int, int, tuple[int, int], tuple[int, int]]:
        """Palm collision/visual shapes and the (-y, +y) fingers' collision/visual shapes, created
        once per simulation."""
        if self._shapes is None:
            self._shapes = self._mesh_shapes() if self.gripper.collision_meshes else self._box_shapes()
        return self._shapes

    def _box_shapes(self):
        c, g = self.client, self.gripper
        palm_centre, palm_half = g.palm_box()
        finger_half = g.finger_boxes(0.0)[1][0]
        finger_col = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=finger_half.tolist())
        finger_vis = c.createVisualShape(pybullet.GEOM_BOX, halfExtents=finger_half.tolist(), rgbaColor=_COLOR)
        return (c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=palm_half.tolist(),
                                       collisionFramePosition=palm_centre.tolist()),
                c.createVisualShape(pybullet.GEOM_BOX, halfExtents=palm_half.tolist(),
                                    visualFramePosition=palm_centre.tolist(), rgbaColor=_COLOR),
                (finger_col, finger_col), (finger_vis, finger_vis))

    def _mesh_shapes(self):
        """The meshes, each frame given relative to its link: the palm's in the base (grasp)
        frame; the +y finger's link sits at y = t/2 (pads together), so its mesh is at
        finger_position - (0, t/2, 0); the -y finger's mesh is that turned half a turn about z."""
        c, g = self.client, self.gripper
        m, t = g.collision_meshes, g.finger_thickness
        fx, fy, fz = m.finger_position
        half_turn = [0.0, 0.0, 1.0, 0.0]
        frames = (([-fx, -fy + t / 2, fz], half_turn), ([fx, fy - t / 2, fz], [0.0, 0.0, 0.0, 1.0]))
        cols = tuple(c.createCollisionShape(pybullet.GEOM_MESH, fileName=str(m.finger), collisionFramePosition=p,
                                            collisionFrameOrientation=q) for p, q in frames)
        viss = tuple(c.createVisualShape(pybullet.GEOM_MESH, fileName=str(m.finger), visualFramePosition=p,
                                         visualFrameOrientation=q, rgbaColor=_COLOR) for p, q in frames)
        return (c.createCollisionShape(pybullet.GEOM_MESH, fileName=str(m.palm),
                                       collisionFramePosition=list(m.palm_position)),
                c.createVisualShape(pybullet.GEOM_MESH, fileName=str(m.palm), visualFramePosition=list(m.palm_position),
                                    rgbaColor=_COLOR), cols, viss)

    def remove(self) -> None:
        if self.body is not None:
            self.client.removeBody(self.body)
        self.body = None
        self._constraint = None

    # ---- motion --------------------------------------------------------------------
    def set_target(self, T_world_grasp: np.ndarray) -> None:
        """Drive the hand towards `T_world_grasp` (through the fixed constraint)."""
        pos, orn = pose_to_pybullet(T_world_grasp)
        self.client.changeConstraint(self._constraint, pos, orn, maxForce=self.max_force)

    def pose(self) -> np.ndarray:
        """T_world_grasp (4,4) of the hand now."""
        return pose_from_pybullet(*self.client.getBasePositionAndOrientation(self.body))

    def set_opening(self, opening: float) -> None:
        """Teleport the fingers to `opening` metres between the pads (no motion)."""
        q = float(np.clip(opening, 0.0, self.gripper.max_width)) / 2
        for j in FINGERS:
            self.client.resetJointState(self.body, j, q)
            self.client.setJointMotorControl2(self.body, j, pybullet.POSITION_CONTROL, targetPosition=q,
                                              force=self.gripper.finger_force_n)

    def close(self, speed: float = 0.05) -> None:
        """Start closing both fingers at `speed` m/s each with the gripper's force (the motor
        keeps squeezing)."""
        for j in FINGERS:
            self.client.setJointMotorControl2(self.body, j, pybullet.POSITION_CONTROL, targetPosition=0.0,
                                              maxVelocity=speed, force=self.gripper.finger_force_n)

    def gap(self) -> float:
        """Distance between the pads in metres."""
        return float(sum(self.client.getJointState(self.body, j)[0] for j in FINGERS))

    # ---- contacts ------------------------------------------------------------------
    def contacts(self, penetration: float = 0.0) -> list[tuple[int, int]]:
        """(other body, hand link) pairs touching now (distance <= `penetration`; inf: every
        contact point PyBullet reports, as VGN/GIGA's `get_contacts`); link -1 is the palm."""
        pts = self.client.getContactPoints(bodyA=self.body)
        return sorted({(p[2], p[3]) for p in pts if p[2] != self.body and p[8] <= penetration})

    def finger_contacts(self) -> dict[int, set[int]]:
        """Other body -> the set of fingers (0, 1) touching it."""
        out: dict[int, set[int]] = {}
        for body, link in self.contacts(penetration=0.001):
            if link in FINGERS:
                out.setdefault(body, set()).add(link)
        return out
