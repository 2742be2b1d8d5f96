"""Parallel-jaw gripper geometry, read from `configs/gripper/*.yaml`.

All boxes are given in the grasp frame of docs/FORMATS.md ("Frames"): z = approach,
y = closing direction, x = y cross z, origin = centre of the closing region
(midway between the pads along y, half the finger depth back from the tips).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import pybullet_data

from .config import read_yaml_file
from .errors import InputError
from .io import MAX_MESH_BYTES, check_file

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_GRIPPER = "panda"
# The frames a grasp can be given in (GripperGeometry.T_grasp_frame): ours; the flange (the link a
# planner moves, MoveIt's grasp_pose); the tool centre point; GPD's hand base frame; graspnetAPI's.
POSE_KINDS = ("grasp", "flange", "tcp", "gpd", "graspnet")
# Gripper-file fields that are not positive numbers.
_FRAME_FIELDS = ("flange_xyz", "flange_rpy", "tcp_xyz", "tcp_rpy")
_NON_NUMERIC = ("name", "joint_names", "collision_meshes") + _FRAME_FIELDS
# Upper bounds of the positive fields: a size (m) over MAX_HAND_SIZE is no parallel-jaw hand (most
# likely a file in millimetres, which would clamp every width); the others in their own units.
MAX_HAND_SIZE = 1.0
_MAXIMA = {"mass_kg": 100.0, "finger_force_n": 10_000.0, "finger_friction": 10.0}
# (approach, closing, approach x closing) = (z, y, -x) of ours: GPD's (approach, binormal, axis)
# and graspnetAPI's (x, y, z) axes.
_R_GRASP_APPROACH_FIRST = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])


def gripper_path(name_or_path: str | Path = DEFAULT_GRIPPER) -> Path:
    """A gripper name (`panda`) or a YAML path to the YAML file's path."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml"):
        return p
    cand = REPO_ROOT / "configs" / "gripper" / f"{name_or_path}.yaml"
    if cand.exists():
        return cand
    raise InputError(f"gripper '{name_or_path}': no configs/gripper/{name_or_path}.yaml")


@dataclass(frozen=True)
class CollisionMeshes:
    """Mesh collision shapes of the simulated hand (gripper key `collision_meshes`).

    palm/finger: absolute mesh paths. palm_position (3,): the palm mesh frame's origin in the
    grasp frame (axes aligned with it). finger_position (3,): the +y finger mesh frame's origin
    in the grasp frame with the pads together (opening 0), its axes aligned, the pad facing -y;
    the -y finger is the same mesh turned half a turn about z (as the Panda URDF's right finger).
    """

    palm: Path
    palm_position: tuple
    finger: Path
    finger_position: tuple


def _mesh_path(ref: str, yaml_dir: Path) -> Path:
    """'pybullet_data:REL' (inside the installed pybullet_data), an absolute path, or one
    relative to the gripper file's folder."""
    if ref.startswith("pybullet_data:"):
        return Path(pybullet_data.getDataPath()) / ref.split(":", 1)[1]
    p = Path(ref)
    return p if p.is_absolute() else yaml_dir / p


def _collision_meshes(d, path: Path) -> CollisionMeshes:
    where = f"{path}: collision_meshes"
    if not isinstance(d, dict) or set(d) != {"palm", "finger"}:
        raise InputError(f"{where}: expected a mapping with exactly 'palm' and 'finger'")
    out = {}
    for part in ("palm", "finger"):
        e = d[part]
        if not isinstance(e, dict) or set(e) != {"file", "position"} or not isinstance(e["file"], str):
            raise InputError(f"{where}.{part}: expected {{file: MESH, position: [x, y, z]}}")
        pos = e["position"]
        if (not isinstance(pos, list) or len(pos) != 3
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and abs(v) <= MAX_HAND_SIZE
                           for v in pos)):
            raise InputError(f"{where}.{part}.position: expected three numbers (m, within "
                             f"{MAX_HAND_SIZE:g} m), got {pos!r}")
        mesh = _mesh_path(e["file"], path.parent)
        if mesh.suffix.lower() != ".obj":
            raise InputError(f"{where}.{part}.file: {mesh} is not an .obj mesh")
        # PyBullet reads it by name: a FIFO would hang it and /dev/zero fill memory.
        check_file(mesh, f"hand mesh ({where}.{part}.file)", MAX_MESH_BYTES)
        out[part], out[f"{part}_position"] = mesh, tuple(float(v) for v in pos)
    return CollisionMeshes(**out)


@dataclass(frozen=True)
class GripperGeometry:
    """Hand dimensions in metres; see configs/gripper/panda.yaml for each field."""

    name: str
    max_width: float
    min_width: float
    finger_depth: float
    finger_thickness: float
    hand_height: float
    palm_depth: float
    palm_height: float
    base_to_grasp_center: float
    mass_kg: float = 0.8
    finger_force_n: float = 40.0
    finger_friction: float = 1.0
    # Tool frames in the grasp frame: origin (m) and URDF roll-pitch-yaw (rad, R = Rz Ry Rx).
    # None: the flange right behind the palm, the TCP at the grasp-frame origin, axes as ours.
    flange_xyz: tuple | None = None
    flange_rpy: tuple = (0.0, 0.0, 0.0)
    tcp_xyz: tuple | None = None
    tcp_rpy: tuple = (0.0, 0.0, 0.0)
    # The finger joints a planner commands (MoveIt grasp_posture): two joints get half the opening
    # each (prismatic fingers), one joint the whole opening, in metres.
    joint_names: tuple = ("panda_finger_joint1", "panda_finger_joint2")
    # The palm's extent along the closing direction (y); None: as wide as the open fingers.
    palm_width: float | None = None
    # Mesh collision shapes for the simulated hand instead of the boxes (see CollisionMeshes);
    # the boxes above, fitted to enclose them, stay what the grasp sampler checks.
    collision_meshes: CollisionMeshes | None = None

    @classmethod
    def load(cls, name_or_path: str | Path = DEFAULT_GRIPPER) -> "GripperGeometry":
        path = gripper_path(name_or_path)
        if not path.exists():
            raise InputError(f"{path}: gripper file not found")
        # Bounded and read as data: a regular file of at most 1 MiB, no YAML aliases (config.read_yaml_file).
        d = read_yaml_file(path, "gripper file")
        if not isinstance(d, dict):
            raise InputError(f"{path}: expected a mapping of gripper fields, got {type(d).__name__}")
        fields = cls.__dataclass_fields__
        unknown = set(d) - set(fields)
        if unknown:
            raise InputError(f"{path}: unknown gripper field(s) {sorted(unknown)}")
        if d.get("collision_meshes") is not None:
            d["collision_meshes"] = _collision_meshes(d["collision_meshes"], path)
        try:
            g = cls(**d)
        except TypeError as e:
            raise InputError(f"{path}: {e}") from None
        g = _checked_frames(g, path)
        if not isinstance(g.name, str) or not g.name:
            raise InputError(f"{path}: field 'name' must be a non-empty string, got {g.name!r}")
        for k, v in asdict(g).items():
            if k in _NON_NUMERIC or (k == "palm_width" and v is None):
                continue
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and 0 < v < float("inf")):
                raise InputError(f"{path}: field '{k}' must be a finite positive number, got {v!r}")
            limit = _MAXIMA.get(k, MAX_HAND_SIZE)
            if v > limit:
                unit = "" if k in _MAXIMA else " m (sizes are in metres, not millimetres)"
                raise InputError(f"{path}: field '{k}' must be at most {limit:g}{unit}, got {v!r}")
        if g.min_width >= g.max_width:
            raise InputError(f"{path}: field 'min_width' {g.min_width:g} must be below max_width {g.max_width:g}")
        if abs(g.base_to_grasp_center - g.finger_depth / 2) > 1e-6:
            raise InputError(f"{path}: base_to_grasp_center must equal finger_depth / 2")
        return g

    def T_grasp_frame(self, pose: str) -> np.ndarray:
        """(4,4) T_grasp_<pose>: the named frame (one of POSE_KINDS) in the grasp frame.

        A grasp's pose in that frame is T_world_grasp @ T_grasp_frame(pose). 'gpd': GPD's hand
        base (the palm face, base_to_grasp_center back along the approach), axes (approach,
        binormal, axis); 'graspnet': graspnetAPI's (approach along x, translation `depth` =
        finger_depth / 2 behind the fingertips, i.e. our origin).
        """
        if pose == "grasp":
            return np.eye(4)
        if pose in ("gpd", "graspnet"):
            T = np.eye(4)
            T[:3, :3] = _R_GRASP_APPROACH_FIRST
            if pose == "gpd":
                T[2, 3] = -self.base_to_grasp_center
            return T
        if pose == "flange":
            xyz = self.flange_xyz if self.flange_xyz is not None else (0.0, 0.0, -self.finger_depth / 2 - self.palm_depth)
            return _xyz_rpy(xyz, self.flange_rpy)
        if pose == "tcp":
            return _xyz_rpy(self.tcp_xyz if self.tcp_xyz is not None else (0.0, 0.0, 0.0), self.tcp_rpy)
        raise InputError(f"pose: expected one of {', '.join(POSE_KINDS)}, got {pose!r}")

    def finger_boxes(self, width: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Centres (...,2,3) and half-extents (...,2,3) of the (left, right) fingers at opening `width`.

        Left is -y, right is +y. The fingers span z in [-finger_depth/2, +finger_depth/2].
        """
        w = np.asarray(width, dtype=np.float64)
        off = w / 2 + self.finger_thickness / 2
        centres = np.zeros(w.shape + (2, 3))
        centres[..., 0, 1] = -off
        centres[..., 1, 1] = off
        half = np.broadcast_to(
            np.array([self.hand_height / 2, self.finger_thickness / 2, self.finger_depth / 2]), w.shape + (2, 3)
        ).copy()
        return centres, half

    def palm_box(self) -> tuple[np.ndarray, np.ndarray]:
        """Centre (3,) and half-extents (3,) of the palm, behind the finger bases, at full opening."""
        span = self.palm_width or self.max_width + 2 * self.finger_thickness
        centre = np.array([0.0, 0.0, -self.finger_depth / 2 - self.palm_depth / 2])
        half = np.array([self.palm_height / 2, span / 2, self.palm_depth / 2])
        return centre, half

    def closing_region_half_extents(self, width: float | None = None) -> np.ndarray:
        """Half-extents (3,) of the closing region box (hand height, width, finger depth)."""
        w = self.max_width if width is None else width
        return np.array([self.hand_height / 2, w / 2, self.finger_depth / 2])


def _xyz_rpy(xyz, rpy) -> np.ndarray:
    """(4,4) from a translation and URDF roll-pitch-yaw (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    r, p, y = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    T = np.eye(4)
    T[:3, :3] = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                 [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                 [-sp, cp * sr, cp * cr]]
    T[:3, 3] = [float(a) for a in xyz]
    return T


def _checked_frames(g: GripperGeometry, path: Path) -> GripperGeometry:
    """The tool-frame fields as tuples of 3 finite numbers, the joint names as a tuple of strings."""
    fixed = {}
    for k in _FRAME_FIELDS:
        v = getattr(g, k)
        if v is None and k.endswith("_xyz"):
            continue
        # An origin (m) within MAX_HAND_SIZE of the grasp frame; angles (rad) any finite number.
        bound = MAX_HAND_SIZE if k.endswith("_xyz") else float("inf")
        if (not isinstance(v, (list, tuple)) or len(v) != 3
                or not all(isinstance(a, (int, float)) and not isinstance(a, bool) and np.isfinite(a)
                           and abs(a) <= bound for a in v)):
            unit = f" (m, within {MAX_HAND_SIZE:g} m)" if k.endswith("_xyz") else " (rad)"
            raise InputError(f"{path}: field '{k}' must be a list of 3 finite numbers{unit}, got {v!r}")
        fixed[k] = tuple(float(a) for a in v)
    names = g.joint_names
    if (not isinstance(names, (list, tuple)) or len(names) not in (1, 2)
            or not all(isinstance(n, str) and n for n in names)):
        raise InputError(f"{path}: field 'joint_names' must be a list of 1 or 2 joint names, got {names!r}")
    fixed["joint_names"] = tuple(names)
    return replace(g, **fixed)
