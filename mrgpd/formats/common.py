"""What every output format shares: the formats and their default hand frames (`resolve_output`),
ROS frame ids, the pieces of ROS messages (std_msgs/Header with builtin_interfaces/Time {sec,
nanosec}, geometry_msgs/Point, Vector3, Pose), our collision-object ids, and `grasp_info`: what
mrgpd knows beyond a message (instance id, label, depth tolerance), one entry per grasp beside the
messages, never inside them."""
from __future__ import annotations

import re

import numpy as np

from ..errors import InputError
from ..geometry import matrix_to_quat_xyzw
from ..gripper import POSE_KINDS
from ..types import GraspSet

FORMATS = ("mrgpd", "moveit", "graspnet", "gpd")


# A ROS TF frame name as tf2 takes it (no leading '/').
FRAME_ID = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_./-]{0,255}")
OBJECT_ID_PREFIX = "mrgpd_object_"      # + instance id: a target's MoveIt collision-object id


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


# ---- ROS message pieces (ROS 2 field names: builtin_interfaces Time {sec, nanosec}) ---------
def check_frame_id(value, where: str) -> str:
    """`value` if it is a ROS TF frame name: 1 to 256 of letters, digits, '_', '.', '/', '-', not
    starting with '/' (tf2 refuses those); else an InputError naming `where`."""
    if not isinstance(value, str) or not FRAME_ID.fullmatch(value):
        shown = repr(value) if len(repr(value)) <= 80 else repr(value)[:77] + "..."
        raise InputError(f"{where}: expected a ROS frame id (1-256 letters, digits, '_', '.', '/', '-'; "
                         f"not starting with '/'), got {shown}")
    return value


def frame_id_of(frame: str, world_frame_id: str, camera_frame_id: str) -> str:
    """The ROS frame id of our frame `frame` ('world' or 'camera')."""
    if frame not in ("world", "camera"):
        raise InputError(f"frame: expected 'world' or 'camera', got {frame!r}")
    return world_frame_id if frame == "world" else camera_frame_id


def object_id(instance_id: int) -> str:
    """The MoveIt collision-object id of our instance `instance_id` (> 0): 'mrgpd_object_<id>'."""
    return f"{OBJECT_ID_PREFIX}{int(instance_id)}"


def instance_of(collision_id: str) -> int:
    """The instance id an `object_id` names; 0 for any other string."""
    m = re.fullmatch(re.escape(OBJECT_ID_PREFIX) + r"([1-9][0-9]*)", str(collision_id))
    return int(m.group(1)) if m else 0


def _header(frame_id: str, stamp: tuple[int, int]) -> dict:
    """std_msgs/Header: stamp (sec, nanosec; 0, 0 = the latest transform), frame_id."""
    return {"stamp": {"sec": int(stamp[0]), "nanosec": int(stamp[1])}, "frame_id": frame_id}


def _xyz(v) -> dict:
    """geometry_msgs/Point or Vector3 of (3,) numbers."""
    return dict(zip("xyz", map(float, v)))


def _pose_msg(T: np.ndarray) -> dict:
    """geometry_msgs/Pose of a (4,4) transform (metres, unit quaternion)."""
    q = matrix_to_quat_xyzw(T[:3, :3])
    return {"position": _xyz(T[:3, 3]), "orientation": dict(zip("xyzw", map(float, q)))}


def grasp_info(grasps: GraspSet, labels: dict[int, str] | None, depth_tolerant) -> list[dict]:
    """What mrgpd knows of each grasp beyond its message, one entry per grasp in the same order
    (the document's `grasp_info`): instance_id, label, collision_object_id (object_id, or None for
    an unassigned grasp), depth_tolerant (None where not checked)."""
    labels = labels or {}
    out = []
    for i in range(len(grasps)):
        iid = int(grasps.instance_ids[i])
        out.append({"instance_id": iid, "label": labels.get(iid, ""),
                    "collision_object_id": object_id(iid) if iid > 0 else None,
                    "depth_tolerant": None if depth_tolerant is None else bool(depth_tolerant[i])})
    return out


def _vec(d: dict, keys: str = "xyz") -> list[float]:
    """The numbers of a Point / Vector3 / Quaternion dict, exactly its keys."""
    if not isinstance(d, dict) or set(d) != set(keys):
        raise ValueError(f"expected the fields {', '.join(keys)}, got {d!r}")
    return [float(d[k]) for k in keys]
