"""The data that flows between mrgpd's stages.

`RGBDFrame` (what a camera saw), `InstanceMasks` (what a segmenter found),
`ObjectCloud` (one object's points), `GraspSet` (array-backed grasps) and
`Outcome` (what happened when a grasp was executed).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError
from .geometry import CameraIntrinsics, invert, make_transform, matrix_to_quat_xyzw, quat_xyzw_to_matrix


@dataclass(frozen=True)
class ObjectInfo:
    """Ground truth of one object in a scene (objects.json, docs/FORMATS.md)."""

    instance_id: int
    label: str
    mesh: str
    scale: float
    T_world_object: np.ndarray
    source_label: str | None = None  # the object set's own class name, where a class map renamed it

    def to_dict(self) -> dict:
        d = {"instance_id": int(self.instance_id), "class": self.label, "mesh": self.mesh,
             "scale": float(self.scale), "T_world_object": np.asarray(self.T_world_object).tolist()}
        if self.source_label is not None:
            d["source_class"] = self.source_label
        return d


@dataclass
class RGBDFrame:
    """One camera view.

    color: (H,W,3) uint8 RGB.  depth_m: (H,W) float32 metres, 0 = no reading.
    intrinsics: pinhole model of this H x W image.  T_world_camera: (4,4) camera pose
    in the world (optical frame: +z forward, +y image-down).
    instances: optional (H,W) uint16 ground-truth instance ids, 0 = background.
    objects: optional ground truth, one `ObjectInfo` per instance id.
    world_from_support: True where the input had no T_world_camera and the world frame is made
    from the support plane (z up, origin on the plane under the objects): T_world_camera is None
    until `support_plane.frame_in_world` makes it (the pipeline does, first thing).
    table_height: world z (m) of the table top where the input states it (a recorded scene's
    camera.json, the simulator), else None; the depth scale is calibrated against it
    (mrgpd.depth_scale).
    world_support: where the world frame was made from the support plane, that plane's finding
    (a mrgpd.support_plane.SupportPlane, world frame: z = 0), which every stage then uses.
    """

    color: np.ndarray
    depth_m: np.ndarray
    intrinsics: CameraIntrinsics
    T_world_camera: np.ndarray | None
    instances: np.ndarray | None = None
    objects: list[ObjectInfo] = field(default_factory=list)
    name: str = ""
    world_from_support: bool = False
    table_height: float | None = None
    world_support: object | None = field(default=None, repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth_m.shape  # type: ignore[return-value]


@dataclass
class InstanceMasks:
    """Instances found in one image.

    masks: (K,H,W) bool at the input image's resolution.  instance_ids: (K,) int, >= 1.
    labels: (K,) class names.  scores: (K,) float confidences in [0, 1].
    """

    masks: np.ndarray
    instance_ids: np.ndarray
    labels: list[str]
    scores: np.ndarray

    def __post_init__(self) -> None:
        self.masks = np.asarray(self.masks, dtype=bool)
        if self.masks.ndim != 3:
            raise ValueError(f"masks must be (K,H,W), got shape {self.masks.shape}")
        self.instance_ids = np.asarray(self.instance_ids, dtype=np.int64).reshape(-1)
        self.scores = np.asarray(self.scores, dtype=np.float64).reshape(-1)
        k = self.masks.shape[0]
        if not (len(self.instance_ids) == len(self.labels) == len(self.scores) == k):
            raise ValueError("masks, instance_ids, labels and scores must have the same length")

    def __len__(self) -> int:
        return self.masks.shape[0]

    @classmethod
    def empty(cls, height: int, width: int) -> "InstanceMasks":
        return cls(np.zeros((0, height, width), bool), np.zeros(0, np.int64), [], np.zeros(0))

    @classmethod
    def from_id_image(cls, ids: np.ndarray, labels: dict[int, str] | None = None) -> "InstanceMasks":
        """From an (H,W) instance-id image (0 = background); scores are 1."""
        ids = np.asarray(ids)
        uniq = [int(i) for i in np.unique(ids) if i != 0]
        masks = np.stack([ids == i for i in uniq]) if uniq else np.zeros((0,) + ids.shape, bool)
        labels = labels or {}
        return cls(masks, np.array(uniq, np.int64), [labels.get(i, "object") for i in uniq], np.ones(len(uniq)))

    def to_id_image(self) -> np.ndarray:
        """(H,W) uint16 instance ids, 0 = background; higher-scored masks win overlaps."""
        H, W = self.masks.shape[1:]
        out = np.zeros((H, W), np.uint16)
        for k in np.argsort(self.scores):  # ascending: the best is painted last
            out[self.masks[k]] = self.instance_ids[k]
        return out


@dataclass
class ObjectCloud:
    """The points of one object (or of a whole scene when instance_id is 0).

    points: (N,3) float64 in `frame` ('world' or 'camera'), metres.
    normals: (N,3) unit normals in the same frame, oriented towards the camera, or None.
    pixel_index: (N,) int64 flat pixel index v*W+u of each point in its image, -1 if none.
    """

    instance_id: int
    label: str
    points: np.ndarray
    normals: np.ndarray | None
    pixel_index: np.ndarray
    score: float = 1.0
    frame: str = "world"

    def __len__(self) -> int:
        return int(self.points.shape[0])


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


class GraspSet:
    """Grasps as arrays, one row each (grasp frame: docs/FORMATS.md, "Frames").

    poses: (N,4,4) float64 `T_frame_grasp`.  widths: (N,) opening in metres.
    scores: (N,) float, higher is better.  instance_ids: (N,) int, the object each
    grasp is meant for (0 = unassigned).  frame: the frame of `poses` ('world' or 'camera').

    Arrays are read-only; indexing (int, slice, bool mask, index array, numpy
    integers) and every method return a new set and never mutate this one.
    """

    __slots__ = ("poses", "widths", "scores", "instance_ids", "frame")

    def __init__(self, poses: Any, widths: Any, scores: Any = None, instance_ids: Any = None,
                 frame: str = "world") -> None:
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        n = poses.shape[0]
        widths = np.asarray(widths, dtype=np.float64).reshape(-1)
        scores = np.zeros(n) if scores is None else np.asarray(scores, dtype=np.float64).reshape(-1)
        ids = np.zeros(n, np.int64) if instance_ids is None else np.asarray(instance_ids, dtype=np.int64).reshape(-1)
        if not (len(widths) == len(scores) == len(ids) == n):
            raise ValueError(f"GraspSet: {n} poses but {len(widths)} widths, {len(scores)} scores, {len(ids)} ids")
        object.__setattr__(self, "poses", _readonly(poses))
        object.__setattr__(self, "widths", _readonly(widths))
        object.__setattr__(self, "scores", _readonly(scores))
        object.__setattr__(self, "instance_ids", _readonly(ids))
        object.__setattr__(self, "frame", str(frame))

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("GraspSet is immutable")

    @classmethod
    def empty(cls, frame: str = "world") -> "GraspSet":
        return cls(np.zeros((0, 4, 4)), np.zeros(0), frame=frame)

    def __len__(self) -> int:
        return self.poses.shape[0]

    def __getitem__(self, index: Any) -> "GraspSet":
        if isinstance(index, (int, np.integer)):
            index = [int(index)]
        return GraspSet(self.poses[index], self.widths[index], self.scores[index], self.instance_ids[index], self.frame)

    def __repr__(self) -> str:
        return f"GraspSet(n={len(self)}, frame={self.frame!r})"

    @property
    def positions(self) -> np.ndarray:
        """(N,3) grasp-frame origins (closing-region centres)."""
        return self.poses[:, :3, 3]

    @property
    def approaches(self) -> np.ndarray:
        """(N,3) unit approach directions (z axes)."""
        return self.poses[:, :3, 2]

    @property
    def closing_directions(self) -> np.ndarray:
        """(N,3) unit closing directions (y axes)."""
        return self.poses[:, :3, 1]

    def quaternions_xyzw(self) -> np.ndarray:
        """(N,4) orientation quaternions x,y,z,w."""
        return matrix_to_quat_xyzw(self.poses[:, :3, :3]) if len(self) else np.zeros((0, 4))

    def with_scores(self, scores: Any) -> "GraspSet":
        return GraspSet(self.poses, self.widths, scores, self.instance_ids, self.frame)

    def with_instance_ids(self, instance_ids: Any) -> "GraspSet":
        return GraspSet(self.poses, self.widths, self.scores, instance_ids, self.frame)

    def sorted_by_score(self) -> "GraspSet":
        """Best first (stable for ties)."""
        return self[np.argsort(-self.scores, kind="stable")]

    def transformed(self, T_new_old: np.ndarray, new_frame: str) -> "GraspSet":
        """Express the poses in another frame: returns poses T_new_old @ T_old_grasp."""
        return GraspSet(np.asarray(T_new_old) @ self.poses, self.widths, self.scores, self.instance_ids, new_frame)

    @staticmethod
    def concatenate(sets: list["GraspSet"], frame: str | None = None) -> "GraspSet":
        sets = [s for s in sets if s is not None]
        if not sets:
            return GraspSet.empty(frame or "world")
        frames = {s.frame for s in sets}
        if len(frames) > 1:
            raise ValueError(f"cannot concatenate grasp sets in different frames {sorted(frames)}")
        return GraspSet(np.concatenate([s.poses for s in sets]), np.concatenate([s.widths for s in sets]),
                        np.concatenate([s.scores for s in sets]), np.concatenate([s.instance_ids for s in sets]),
                        sets[0].frame)

    # ---- tool frames -----------------------------------------------------------------
    def poses_as(self, pose: str, gripper) -> np.ndarray:
        """(N,4,4) T_frame_<pose>: each grasp given as another frame of the hand (the flange a
        planner moves, the TCP, GPD's or graspnetAPI's frame; mrgpd.gripper.POSE_KINDS), as
        `gripper` (a GripperGeometry) places it in the grasp frame."""
        return self.poses @ gripper.T_grasp_frame(pose)

    @classmethod
    def from_poses_as(cls, poses: Any, pose: str, gripper, widths: Any, scores: Any = None,
                      instance_ids: Any = None, frame: str = "world") -> "GraspSet":
        """Inverse of `poses_as`: grasps from (N,4,4) poses of the hand frame `pose`."""
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        return cls(poses @ invert(gripper.T_grasp_frame(pose)), widths, scores, instance_ids, frame)

    # ---- files -------------------------------------------------------------------
    def save_npz(self, path: str | Path) -> None:
        """Write `poses`, `widths`, `scores`, `instance_ids`, `frame` to an .npz file."""
        np.savez(path, poses=self.poses, widths=self.widths, scores=self.scores,
                 instance_ids=self.instance_ids, frame=np.array(self.frame))

    @classmethod
    def load_npz(cls, path: str | Path) -> "GraspSet":
        path = Path(path)
        if not path.exists():
            raise InputError(f"{path}: grasp file not found")
        with np.load(path, allow_pickle=False) as d:  # data only: no pickled objects
            for key in ("poses", "widths"):
                if key not in d:
                    raise InputError(f"{path}: missing array '{key}'")
            return cls(d["poses"], d["widths"], d.get("scores"), d.get("instance_ids"),
                       str(d["frame"]) if "frame" in d else "world")

    # ---- converters ----------------------------------------------------------------
    def to_gpd(self, base_to_grasp_center: float) -> dict[str, np.ndarray]:
        """GPD's hand-base frame: `position` (N,3) of the hand base (where the fingers start),
        `approach`, `binormal`, `axis` (N,3) unit vectors, `width` (N,), `score` (N,).

        GPD's frame is (approach, binormal, axis) = (z, y, -x) of ours.
        """
        R = self.poses[:, :3, :3]
        position = self.positions - base_to_grasp_center * R[:, :, 2]
        return {"position": position, "approach": R[:, :, 2].copy(), "binormal": R[:, :, 1].copy(),
                "axis": -R[:, :, 0], "width": self.widths.copy(), "score": self.scores.copy()}

    @classmethod
    def from_gpd(cls, gpd: dict[str, np.ndarray], base_to_grasp_center: float, frame: str = "world") -> "GraspSet":
        a, b, ax = (np.asarray(gpd[k], dtype=np.float64).reshape(-1, 3) for k in ("approach", "binormal", "axis"))
        R = np.stack([-ax, b, a], axis=2)
        t = np.asarray(gpd["position"], dtype=np.float64).reshape(-1, 3) + base_to_grasp_center * a
        return cls(make_transform(R, t), gpd["width"], gpd.get("score"), None, frame)

    def to_graspnet_array(self, finger_depth: float, hand_height: float) -> np.ndarray:
        """graspnetAPI `GraspGroup` array (N,17): score, width, height, depth, rotation (9,
        row-major), translation (3), object_id.

        graspnet's rotation columns are (approach, closing, approach x closing) = (z, y, -x) of
        ours; its translation is `depth` behind the fingertips, so depth = finger_depth / 2.
        """
        n = len(self)
        R = self.poses[:, :3, :3]
        R_gn = np.stack([R[:, :, 2], R[:, :, 1], -R[:, :, 0]], axis=2)
        out = np.zeros((n, 17))
        out[:, 0] = self.scores
        out[:, 1] = self.widths
        out[:, 2] = hand_height
        out[:, 3] = finger_depth / 2
        out[:, 4:13] = R_gn.reshape(n, 9)
        out[:, 13:16] = self.positions
        out[:, 16] = self.instance_ids
        return out

    @classmethod
    def from_graspnet_array(cls, arr: np.ndarray, finger_depth: float, frame: str = "world") -> "GraspSet":
        """Inverse of `to_graspnet_array`: fingertips kept where graspnet put them."""
        arr = np.asarray(arr, dtype=np.float64).reshape(-1, 17)
        R_gn = arr[:, 4:13].reshape(-1, 3, 3)
        R = np.stack([-R_gn[:, :, 2], R_gn[:, :, 1], R_gn[:, :, 0]], axis=2)
        approach = R[:, :, 2]
        t = arr[:, 13:16] + (arr[:, 3] - finger_depth / 2)[:, None] * approach
        return cls(make_transform(R, t), arr[:, 1], arr[:, 0], arr[:, 16].astype(np.int64), frame)

    def to_json_list(self, labels: dict[int, str] | None = None) -> list[dict]:
        """The `grasps` entries of the detect JSON (docs/FORMATS.md)."""
        labels = labels or {}
        q = self.quaternions_xyzw()
        return [{"instance_id": int(self.instance_ids[i]), "label": labels.get(int(self.instance_ids[i]), ""),
                 "position": self.positions[i].tolist(), "quaternion_xyzw": q[i].tolist(),
                 "width": float(self.widths[i]), "score": float(self.scores[i])} for i in range(len(self))]


def poses_from_json(grasps: list[dict]) -> np.ndarray:
    """(N,4,4) poses from the detect JSON's `grasps` entries (position + quaternion_xyzw)."""
    if not grasps:
        return np.zeros((0, 4, 4))
    q = np.array([g["quaternion_xyzw"] for g in grasps], dtype=np.float64)
    t = np.array([g["position"] for g in grasps], dtype=np.float64)
    return make_transform(quat_xyzw_to_matrix(q), t)


OUTCOME_REASONS = ("success", "collision_pregrasp", "collision_approach", "no_contact", "slipped", "no_grasp")


@dataclass(frozen=True)
class Outcome:
    """Result of executing one grasp in the simulator.

    reason: one of OUTCOME_REASONS.  instance_id: the object held at the end (0 if none).
    width: finger gap in metres after closing (NaN when the hand never closed).
    touched: instance ids (0 = the table) the hand touched where it stopped short: at the
    pre-grasp, or where its approach halted.  approach_short_m: how far short of the grasp pose
    the approach ended (0 when it reached it; NaN when it never moved).
    """

    success: bool
    reason: str
    instance_id: int = 0
    width: float = float("nan")
    touched: tuple[int, ...] = ()
    approach_short_m: float = float("nan")

    def __post_init__(self) -> None:
        if self.reason not in OUTCOME_REASONS:
            raise ValueError(f"unknown outcome reason {self.reason!r}")

    def to_dict(self) -> dict:
        return {"success": bool(self.success), "reason": self.reason, "instance_id": int(self.instance_id),
                "width": None if np.isnan(self.width) else float(self.width),
                "touched": [int(i) for i in self.touched],
                "approach_short_m": None if np.isnan(self.approach_short_m) else float(self.approach_short_m)}


__all__ = ["ObjectInfo", "RGBDFrame", "InstanceMasks", "ObjectCloud", "GraspSet", "Outcome", "OUTCOME_REASONS",
           "poses_from_json", "invert"]
