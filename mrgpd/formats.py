"""Grasps in the shapes other planners read, and readers for each (round trips in tests/test_formats.py).

- `moveit`: a list of dicts shaped like moveit_msgs/Grasp (ROS 2 field names): `grasp_pose` a
  PoseStamped of the chosen hand frame (the flange by default, what MoveIt's pick moves),
  `grasp_quality`, `pre_grasp_approach` / `post_grasp_retreat` GripperTranslations,
  `pre_grasp_posture` / `grasp_posture` JointTrajectories of the finger opening,
  `allowed_touch_objects` the target's instance id.
- `graspnet`: graspnetAPI's GraspGroup array (N,17) float32, as graspnet-baseline's
  `GraspGroup.save_npy` dumps it: score, width, height, depth, rotation (9, row-major),
  translation (3), object_id.
- `gpd`: GPD's GraspConfig message fields (gpd_ros): position (the hand base), approach,
  binormal, axis, width, score, sample.

Poses are in the caller's frame ('world' or 'camera'); the hand frames come from the gripper
file (GripperGeometry.T_grasp_frame).
"""
from __future__ import annotations

import io as _io
from pathlib import Path

import numpy as np

from .errors import InputError
from .geometry import make_transform, matrix_to_quat_xyzw, quat_xyzw_to_matrix
from .gripper import POSE_KINDS, GripperGeometry
from .types import GraspSet

FORMATS = ("mrgpd", "moveit", "graspnet", "gpd")
GRASPNET_COLUMNS = 17


def resolve_output(fmt: str, pose: str | None, frame: str | None) -> tuple[str, str]:
    """The (pose, frame) an output of format `fmt` is written in; None picks the format's own:
    moveit the flange, graspnet graspnetAPI's frame in the camera frame (what GraspNet's evaluation
    reads), gpd GPD's hand base; otherwise the grasp frame, world. Raises InputError on a mismatch."""
    if fmt not in FORMATS:
        raise InputError(f"format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    if pose is None:
        pose = {"moveit": "flange", "graspnet": "graspnet", "gpd": "gpd"}.get(fmt, "grasp")
    if pose not in POSE_KINDS:
        raise InputError(f"pose: expected one of {', '.join(POSE_KINDS)}, got {pose!r}")
    if fmt in ("graspnet", "gpd") and pose != fmt:
        raise InputError(f"pose: the {fmt} format is always in {fmt}'s own hand frame; "
                         f"give pose '{fmt}' or leave it out (got {pose!r})")
    if frame is None:
        frame = "camera" if fmt == "graspnet" else "world"
    if frame not in ("world", "camera"):
        raise InputError(f"frame: expected 'world' or 'camera', got {frame!r}")
    return pose, frame


# ---- MoveIt -------------------------------------------------------------------------------
def _pose_msg(T: np.ndarray) -> dict:
    q = matrix_to_quat_xyzw(T[:3, :3])
    return {"position": dict(zip("xyz", map(float, T[:3, 3]))),
            "orientation": dict(zip("xyzw", map(float, q)))}


def _vector(frame_id: str, v: np.ndarray) -> dict:
    return {"header": {"frame_id": frame_id}, "vector": dict(zip("xyz", map(float, v)))}


def _posture(gripper: GripperGeometry, opening: float, frame_id: str) -> dict:
    """A one-point JointTrajectory: two finger joints get half the opening each, one the whole (m)."""
    n = len(gripper.joint_names)
    value = float(opening) / n
    return {"header": {"frame_id": frame_id}, "joint_names": list(gripper.joint_names),
            "points": [{"positions": [value] * n, "effort": [float(gripper.finger_force_n)] * n,
                        "time_from_start": {"sec": 1, "nanosec": 0}}]}


def to_moveit(grasps: GraspSet, gripper: GripperGeometry, pose: str, up: np.ndarray, approach_distance: float,
              retreat_distance: float, retreat_vertical_above_deg: float) -> list[dict]:
    """moveit_msgs/Grasp-shaped dicts, one per grasp, frame_id = grasps.frame.

    up: (3,) the world's up in grasps.frame. The approach runs along the grasp's approach over
    `approach_distance` (the corridor the candidate search checked free: desired = minimum); the
    retreat lifts `retreat_distance` back along the approach, or straight up when the approach is
    more than `retreat_vertical_above_deg` from vertical, as the simulated executor does.
    """
    fid = grasps.frame
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    T_pose = grasps.poses_as(pose, gripper)
    out = []
    for i in range(len(grasps)):
        a = grasps.poses[i, :3, 2]
        angle = np.degrees(np.arccos(np.clip(-a @ up, -1.0, 1.0)))
        retreat = up if angle > retreat_vertical_above_deg else -a
        iid = int(grasps.instance_ids[i])
        out.append({
            "id": f"grasp_{i}_object_{iid}",
            "pre_grasp_posture": _posture(gripper, gripper.max_width, fid),
            "grasp_posture": _posture(gripper, float(grasps.widths[i]), fid),
            "grasp_pose": {"header": {"frame_id": fid}, "pose": _pose_msg(T_pose[i])},
            "grasp_quality": float(grasps.scores[i]),
            "pre_grasp_approach": {"direction": _vector(fid, a), "desired_distance": float(approach_distance),
                                   "min_distance": float(approach_distance)},
            "post_grasp_retreat": {"direction": _vector(fid, retreat), "desired_distance": float(retreat_distance),
                                   "min_distance": float(retreat_distance)},
            "max_contact_force": float(gripper.finger_force_n),
            "allowed_touch_objects": [str(iid)] if iid > 0 else [],
        })
    return out


def from_moveit(msgs: list[dict], gripper: GripperGeometry, pose: str) -> GraspSet:
    """Grasps (grasp frame) from `to_moveit`'s dicts whose grasp_pose is of hand frame `pose`."""
    try:
        if not msgs:
            return GraspSet.empty()
        frames = {m["grasp_pose"]["header"]["frame_id"] for m in msgs}
        if len(frames) != 1:
            raise InputError(f"moveit grasps: more than one frame_id {sorted(frames)}")
        t = np.array([[m["grasp_pose"]["pose"]["position"][k] for k in "xyz"] for m in msgs], dtype=np.float64)
        q = np.array([[m["grasp_pose"]["pose"]["orientation"][k] for k in "xyzw"] for m in msgs], dtype=np.float64)
        widths = np.array([sum(m["grasp_posture"]["points"][0]["positions"]) for m in msgs], dtype=np.float64)
        scores = np.array([m["grasp_quality"] for m in msgs], dtype=np.float64)
        ids = np.array([int(m["allowed_touch_objects"][0]) if m["allowed_touch_objects"] else 0 for m in msgs])
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise InputError(f"moveit grasps: not moveit_msgs/Grasp-shaped ({type(e).__name__}: {e})") from None
    return GraspSet.from_poses_as(make_transform(quat_xyzw_to_matrix(q), t), pose, gripper, widths, scores, ids,
                                  frames.pop())


# ---- graspnet ------------------------------------------------------------------------------
def to_graspnet(grasps: GraspSet, gripper: GripperGeometry) -> np.ndarray:
    """(N,17) float32 graspnetAPI GraspGroup array (types.GraspSet.to_graspnet_array), in grasps.frame."""
    return grasps.to_graspnet_array(gripper.finger_depth, gripper.hand_height).astype(np.float32)


def graspnet_bytes(arr: np.ndarray) -> bytes:
    """The .npy file's bytes of an (N,17) array."""
    buf = _io.BytesIO()
    np.save(buf, np.asarray(arr), allow_pickle=False)
    return buf.getvalue()


def read_graspnet(path: str | Path, gripper: GripperGeometry, frame: str = "camera") -> GraspSet:
    """Our reader of a graspnet (N,17) .npy (ours or graspnet-baseline's): grasps in the grasp frame.

    Nothing in the file is executed (allow_pickle=False); a wrong shape, non-finite values,
    a rotation that is not one, or a negative width is an InputError naming the file.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: graspnet file not found")
    try:
        arr = np.load(p, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise InputError(f"{p}: not a numeric .npy array ({e})") from None
    if arr.dtype.kind not in "fiu" or arr.ndim != 2 or arr.shape[1] != GRASPNET_COLUMNS:
        raise InputError(f"{p}: expected a numeric (N,{GRASPNET_COLUMNS}) graspnet array, got {arr.dtype} "
                         f"{arr.shape}")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{p}: contains NaN or infinite values")
    R = arr[:, 4:13].reshape(-1, 3, 3)
    bad = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2)) > 1e-4 if len(arr) else np.zeros(0, bool)
    bad |= np.linalg.det(R) < 0 if len(arr) else bad
    if np.any(bad):
        raise InputError(f"{p}: row {int(np.argmax(bad))} has a rotation that is not a rotation")
    if np.any(arr[:, 1] < 0):
        raise InputError(f"{p}: row {int(np.argmax(arr[:, 1] < 0))} has a negative width")
    return GraspSet.from_graspnet_array(arr, gripper.finger_depth, frame)


# ---- GPD -----------------------------------------------------------------------------------
def to_gpd(grasps: GraspSet, gripper: GripperGeometry, samples: np.ndarray) -> list[dict]:
    """GraspConfig-shaped dicts. samples: (N,3) per grasp, in grasps.frame: the target's observed
    point nearest the grasp centre (GPD's `sample` is the cloud point its hand search started
    from; mrgpd does not keep that point, so this is the closest stand-in it can state)."""
    d = grasps.to_gpd(gripper.base_to_grasp_center)
    samples = np.asarray(samples, dtype=np.float64).reshape(-1, 3)
    return [{"position": d["position"][i].tolist(), "approach": d["approach"][i].tolist(),
             "binormal": d["binormal"][i].tolist(), "axis": d["axis"][i].tolist(),
             "width": float(d["width"][i]), "score": float(d["score"][i]), "sample": samples[i].tolist(),
             "instance_id": int(grasps.instance_ids[i])} for i in range(len(grasps))]


def from_gpd(configs: list[dict], gripper: GripperGeometry, frame: str = "world") -> GraspSet:
    """Grasps (grasp frame) from GraspConfig-shaped dicts."""
    if not configs:
        return GraspSet.empty(frame)
    try:
        d = {k: np.array([c[k] for c in configs], dtype=np.float64)
             for k in ("position", "approach", "binormal", "axis", "width", "score")}
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"gpd grasps: not GraspConfig-shaped ({type(e).__name__}: {e})") from None
    g = GraspSet.from_gpd(d, gripper.base_to_grasp_center, frame)
    return g.with_instance_ids([int(c.get("instance_id", 0)) for c in configs])


def nearest_object_points(grasps_world: GraspSet, objects) -> np.ndarray:
    """(N,3) world: per grasp, the point of its target object (ObjectCloud with that instance id)
    nearest the grasp centre; the grasp centre itself where the target has no cloud."""
    from scipy.spatial import cKDTree  # lazy: 0.5 s, and the CLI reads this module to build its parser

    out = grasps_world.positions.copy()
    for o in objects:
        sel = np.flatnonzero(grasps_world.instance_ids == o.instance_id)
        if len(sel) and len(o.points):
            _, j = cKDTree(o.points).query(out[sel])
            out[sel] = o.points[j]
    return out
