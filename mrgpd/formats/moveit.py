"""moveit_msgs/Grasp (ROS 2 field names, every field of the message, nothing else;
tests/test_ros_messages.py builds them into the real message types): `grasp_pose` a PoseStamped of
the chosen hand frame (the flange by default, what MoveIt's pick moves), `grasp_quality`,
`pre_grasp_approach` / `post_grasp_retreat` / `post_place_retreat` GripperTranslations,
`pre_grasp_posture` / `grasp_posture` trajectory_msgs/JointTrajectory of the finger opening,
`allowed_touch_objects` the target's collision-object id; and the planning scene's
moveit_msgs/CollisionObject entries (each object's box, the support plane's). Distances in metres."""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..geometry import make_transform, quat_xyzw_to_matrix
from ..gripper import GripperGeometry
from ..types import GraspSet
from .common import _header, _pose_msg, _vec, _xyz, instance_of, object_id

SUPPORT_ID = "mrgpd_support_plane"     # the support plane's collision object
SUPPORT_THICKNESS = 0.01                # m, its box below the plane
SUPPORT_MARGIN = 0.10                   # m, its box beyond the objects' footprint


def _translation(frame_id: str, stamp: tuple[int, int], direction: np.ndarray, distance: float) -> dict:
    """moveit_msgs/GripperTranslation: unit `direction` in frame `frame_id`, over `distance` m
    (desired = minimum: mrgpd checks one distance)."""
    return {"direction": {"header": _header(frame_id, stamp), "vector": _xyz(direction)},
            "desired_distance": float(distance), "min_distance": float(distance)}


def _posture(gripper: GripperGeometry, opening: float, stamp: tuple[int, int]) -> dict:
    """trajectory_msgs/JointTrajectory of one point, 1 s from the start: two finger joints get half
    the opening each, one joint the whole (m); effort the gripper file's finger force (N). Its
    header names no frame (joint values have none)."""
    n = len(gripper.joint_names)
    value = float(opening) / n
    return {"header": _header("", stamp), "joint_names": list(gripper.joint_names),
            "points": [{"positions": [value] * n, "velocities": [], "accelerations": [],
                        "effort": [float(gripper.finger_force_n)] * n,
                        "time_from_start": {"sec": 1, "nanosec": 0}}]}


# ---- MoveIt -------------------------------------------------------------------------------
def to_moveit(grasps: GraspSet, gripper: GripperGeometry, pose: str, up: np.ndarray, approach_distance: float,
              retreat_distance: float, retreat_vertical_above_deg: float, frame_id: str | None = None,
              stamp: tuple[int, int] = (0, 0)) -> list[dict]:
    """moveit_msgs/Grasp dicts, one per grasp, every field of the message and nothing else.

    grasps: grasp-frame poses in grasps.frame; `frame_id` (default grasps.frame) is that frame's
    ROS name, used by every stamped field. up: (3,) the world's up in grasps.frame.
    `grasp_pose` is the hand frame `pose` (gripper.T_grasp_frame). `pre_grasp_approach`: along the
    grasp's approach (its z) over `approach_distance` m, from the pre-grasp (the detect JSON's
    `pregrasp`) to the pose: the corridor the candidate search checked free. `post_grasp_retreat`:
    `retreat_distance` m back along the approach, or straight up when the approach is more than
    `retreat_vertical_above_deg` from vertical, as the simulated executor lifts.
    `post_place_retreat`: the approach reversed, `approach_distance` m, in the same frame (right
    for a place with the hand turned as at the grasp). `allowed_touch_objects`: the target's
    collision-object id (object_id), none for an unassigned grasp.
    """
    fid = grasps.frame if frame_id is None else frame_id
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
            "pre_grasp_posture": _posture(gripper, gripper.max_width, stamp),
            "grasp_posture": _posture(gripper, float(grasps.widths[i]), stamp),
            "grasp_pose": {"header": _header(fid, stamp), "pose": _pose_msg(T_pose[i])},
            "grasp_quality": float(grasps.scores[i]),
            "pre_grasp_approach": _translation(fid, stamp, a, approach_distance),
            "post_grasp_retreat": _translation(fid, stamp, retreat, retreat_distance),
            "post_place_retreat": _translation(fid, stamp, -a, approach_distance),
            "max_contact_force": float(gripper.finger_force_n),
            "allowed_touch_objects": [object_id(iid)] if iid > 0 else [],
        })
    return out


def _box_object(oid: str, frame_id: str, stamp: tuple[int, int], T: np.ndarray, size: np.ndarray) -> dict:
    """moveit_msgs/CollisionObject (operation ADD) of one box (shape_msgs/SolidPrimitive BOX,
    `size` (3,) m along its own axes) centred at the pose T (4,4) in frame `frame_id`."""
    return {"header": _header(frame_id, stamp), "pose": _pose_msg(T), "id": oid, "type": {"key": "", "db": ""},
            "primitives": [{"type": 1, "dimensions": [float(v) for v in size], "polygon": {"points": []}}],
            "primitive_poses": [_pose_msg(np.eye(4))], "meshes": [], "mesh_poses": [], "planes": [],
            "plane_poses": [], "subframe_names": [], "subframe_poses": [], "operation": 0}


def collision_objects(objects, plane, frame_id: str, stamp: tuple[int, int] = (0, 0),
                      plane_margin: float = SUPPORT_MARGIN, plane_thickness: float = SUPPORT_THICKNESS) -> list[dict]:
    """moveit_msgs/CollisionObject dicts for a MoveIt planning scene, all in the world frame
    (`frame_id` its ROS name): per object (ObjectCloud, world points, instance id > 0) the
    axis-aligned box of its observed points, id object_id(instance id), at least 1 mm a side; and,
    where `plane` (world [a, b, c, d], n . p + d > 0 on the objects' side) is given and there are
    objects, the support as a box SUPPORT_ID `plane_thickness` m thick whose top face lies in the
    plane, spanning the objects' footprint on it plus `plane_margin` m each side. A box holds only
    what the camera saw of an object, not its hidden back."""
    out, points = [], []
    for o in objects:
        if int(o.instance_id) <= 0 or not len(o.points):
            continue
        p = np.asarray(o.points, dtype=np.float64)
        lo, hi = p.min(axis=0), p.max(axis=0)
        T = np.eye(4)
        T[:3, 3] = (lo + hi) / 2
        out.append(_box_object(object_id(o.instance_id), frame_id, stamp, T, np.maximum(hi - lo, 1e-3)))
        points.append(p)
    if plane is None or not points:
        return out
    abcd = np.asarray(plane, dtype=np.float64)
    scale = np.linalg.norm(abcd[:3])
    n, d = abcd[:3] / scale, abcd[3] / scale
    ref = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = ref - (ref @ n) * n
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross(n, x), n])        # z: the plane's normal, towards the objects
    all_points = np.concatenate(points)
    on_plane = all_points - ((all_points @ n) + d)[:, None] * n
    uv = on_plane @ R[:, :2]
    lo, hi = uv.min(axis=0) - plane_margin, uv.max(axis=0) + plane_margin
    centre = R[:, :2] @ ((lo + hi) / 2) - d * n - plane_thickness / 2 * n
    T = make_transform(R, centre)
    return out + [_box_object(SUPPORT_ID, frame_id, stamp, T, np.array([*(hi - lo), plane_thickness]))]


def from_moveit(msgs: list[dict], gripper: GripperGeometry, pose: str) -> GraspSet:
    """Grasps (grasp frame) from moveit_msgs/Grasp dicts (to_moveit's) whose grasp_pose is of hand
    frame `pose`; frame: the grasp_pose frame_id. Widths: the grasp_posture's joint positions
    summed; instance ids from `allowed_touch_objects` (instance_of)."""
    try:
        if not msgs:
            return GraspSet.empty()
        frames = {m["grasp_pose"]["header"]["frame_id"] for m in msgs}
        if len(frames) != 1:
            raise InputError(f"moveit grasps: more than one frame_id {sorted(frames)}")
        t = np.array([_vec(m["grasp_pose"]["pose"]["position"]) for m in msgs], dtype=np.float64)
        q = np.array([_vec(m["grasp_pose"]["pose"]["orientation"], "xyzw") for m in msgs], dtype=np.float64)
        widths = np.array([sum(m["grasp_posture"]["points"][0]["positions"]) for m in msgs], dtype=np.float64)
        scores = np.array([m["grasp_quality"] for m in msgs], dtype=np.float64)
        ids = np.array([max([instance_of(s) for s in m["allowed_touch_objects"]], default=0) for m in msgs])
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise InputError(f"moveit grasps: not moveit_msgs/Grasp-shaped ({type(e).__name__}: {e})") from None
    return GraspSet.from_poses_as(make_transform(quat_xyzw_to_matrix(q), t), pose, gripper, widths, scores, ids,
                                  frames.pop())
