"""Parallel-jaw gripper geometry, read from `configs/gripper/*.yaml`.

All boxes are given in the grasp frame of CONTRACTS section 3: z = approach,
y = closing direction, x = y cross z, origin = centre of the closing region
(midway between the pads along y, half the finger depth back from the tips).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import yaml

from .errors import InputError

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_GRIPPER = "panda"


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
        import pybullet_data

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
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in pos)):
            raise InputError(f"{where}.{part}.position: expected three numbers (m), got {pos!r}")
        mesh = _mesh_path(e["file"], path.parent)
        if mesh.suffix.lower() != ".obj" or not mesh.is_file():
            raise InputError(f"{where}.{part}.file: {mesh} is not an existing .obj mesh")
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
        with open(path) as f:
            d = yaml.safe_load(f) or {}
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
        for k, v in asdict(g).items():
            if k in ("name", "collision_meshes") or (k == "palm_width" and v is None):
                continue
            if not (isinstance(v, (int, float)) and v > 0):
                raise InputError(f"{path}: field '{k}' must be a positive number, got {v!r}")
        if abs(g.base_to_grasp_center - g.finger_depth / 2) > 1e-6:
            raise InputError(f"{path}: base_to_grasp_center must equal finger_depth / 2")
        return g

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
