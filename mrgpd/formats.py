"""Grasps in the shapes other planners read, and readers for each (round trips in tests/test_formats.py).

- `moveit`: moveit_msgs/Grasp dicts (ROS 2 field names, every field of the message, nothing
  else; tests/test_ros_messages.py builds them into the real message types): `grasp_pose` a
  PoseStamped of the chosen hand frame (the flange by default, what MoveIt's pick moves),
  `grasp_quality`, `pre_grasp_approach` / `post_grasp_retreat` / `post_place_retreat`
  GripperTranslations, `pre_grasp_posture` / `grasp_posture` JointTrajectories of the finger
  opening, `allowed_touch_objects` the target's collision-object id ('mrgpd_object_<instance id>').
- `graspnet`: graspnetAPI's GraspGroup array (N,17) float32, as graspnet-baseline's
  `GraspGroup.save_npy` dumps it: score, width, height, depth, rotation (9, row-major),
  translation (3), object_id.
- `gpd`: gpd_ros/GraspConfig dicts (position, approach, binormal, axis, width, score, sample)
  and the GraspConfigList header.

What mrgpd knows beyond a message (instance id, label, depth tolerance) is `grasp_info`, one
entry per grasp beside the messages, never inside them. Poses are in the caller's frame
('world' or 'camera'; each header names it by its ROS frame id, config `output.world_frame_id`
/ `output.camera_frame_id`); the hand frames come from the gripper file
(GripperGeometry.T_grasp_frame). Distances in metres, forces in newtons.
"""
from __future__ import annotations

import io as _io
import re
from pathlib import Path

import numpy as np

from .errors import InputError
from .geometry import make_transform, matrix_to_quat_xyzw, quat_xyzw_to_matrix
from .gripper import POSE_KINDS, GripperGeometry
from .types import GraspSet

FORMATS = ("mrgpd", "moveit", "graspnet", "gpd")
GRASPNET_COLUMNS = 17
# A ROS TF frame name as tf2 takes it (no leading '/').
FRAME_ID = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_./-]{0,255}")
OBJECT_ID_PREFIX = "mrgpd_object_"      # + instance id: a target's MoveIt collision-object id
SUPPORT_ID = "mrgpd_support_plane"     # the support plane's collision object
SUPPORT_THICKNESS = 0.01                # m, its box below the plane
SUPPORT_MARGIN = 0.10                   # m, its box beyond the objects' footprint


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


def _vec(d: dict, keys: str = "xyz") -> list[float]:
    """The numbers of a Point / Vector3 / Quaternion dict, exactly its keys."""
    if not isinstance(d, dict) or set(d) != set(keys):
        raise ValueError(f"expected the fields {', '.join(keys)}, got {d!r}")
    return [float(d[k]) for k in keys]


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
    """gpd_ros/GraspConfig dicts, one per grasp, every field of the message and nothing else:
    `position` (geometry_msgs/Point) GPD's hand base, m; unit `approach`, `binormal`, `axis`
    (geometry_msgs/Vector3, GPD's hand axes: our z, y, -x); `width` (std_msgs/Float32) the opening,
    m; `score` (std_msgs/Float32); `sample` (geometry_msgs/Point): the target's observed point
    nearest the grasp centre (GPD's is the cloud point its hand search started from; mrgpd does
    not keep that point, so this is the closest stand-in it can state). All in grasps.frame;
    samples: (N,3) in that frame."""
    d = grasps.to_gpd(gripper.base_to_grasp_center)
    samples = np.asarray(samples, dtype=np.float64).reshape(-1, 3)
    return [{"position": _xyz(d["position"][i]), "approach": _xyz(d["approach"][i]),
             "binormal": _xyz(d["binormal"][i]), "axis": _xyz(d["axis"][i]),
             "width": {"data": float(d["width"][i])}, "score": {"data": float(d["score"][i])},
             "sample": _xyz(samples[i])} for i in range(len(grasps))]


def to_gpd_list(grasps: GraspSet, gripper: GripperGeometry, samples: np.ndarray, frame_id: str | None = None,
                stamp: tuple[int, int] = (0, 0)) -> dict:
    """A gpd_ros/GraspConfigList dict: `header` (frame_id, default grasps.frame; stamp) and
    `grasps`, to_gpd's GraspConfigs."""
    return {"header": _header(grasps.frame if frame_id is None else frame_id, stamp),
            "grasps": to_gpd(grasps, gripper, samples)}


def from_gpd(configs, gripper: GripperGeometry, frame: str = "world", instance_ids=None) -> GraspSet:
    """Grasps (grasp frame, in `frame`) from gpd_ros/GraspConfig dicts, or a GraspConfigList dict
    ({header, grasps}). instance_ids: (N,) the target of each (the document's `grasp_info`); 0s
    where not given."""
    try:
        if isinstance(configs, dict):
            configs = configs["grasps"]
        if not configs:
            return GraspSet.empty(frame)
        d = {k: np.array([_vec(c[k]) for c in configs], dtype=np.float64)
             for k in ("position", "approach", "binormal", "axis")}
        for k in ("width", "score"):
            d[k] = np.array([float(c[k]["data"]) for c in configs], dtype=np.float64)
        ids = np.zeros(len(configs), dtype=np.int64) if instance_ids is None else np.asarray(instance_ids, np.int64)
        if ids.shape != (len(configs),):
            raise ValueError(f"{ids.shape[0] if ids.ndim else 1} instance ids for {len(configs)} grasps")
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"gpd grasps: not GraspConfig-shaped ({type(e).__name__}: {e})") from None
    return GraspSet.from_gpd(d, gripper.base_to_grasp_center, frame).with_instance_ids(ids)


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
