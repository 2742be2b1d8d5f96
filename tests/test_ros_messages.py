"""--format moveit and gpd build real ROS 2 messages: each document is converted, field by field and
refusing any key the .msg does not declare (or leaving one out), into the message classes of
rosbags' type store (moveit_msgs and gpd_ros registered from their .msg text below), and serialised
to CDR and back. Needs rosbags (the dev extra), no ROS install."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from mrgpd import formats
from mrgpd.cli import main
from mrgpd.errors import InputError
from mrgpd.config import load_config
from mrgpd.geometry import invert, make_transform
from mrgpd.gripper import GripperGeometry
from mrgpd.types import ObjectCloud

typesys = pytest.importorskip("rosbags.typesys")
Nodetype = pytest.importorskip("rosbags.interfaces").Nodetype

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "scene_packed"
SMALL = ["segmentation.kind=oracle", "scoring.kind=antipodal", "candidates.num_samples=100"]

# The public interface definitions (moveit_msgs, ROS 2 Humble; object_recognition_msgs; gpd_ros),
# constants and comments left out. The standard std/geometry/trajectory/shape messages come with rosbags.
MSGS = {
    "moveit_msgs/msg/GripperTranslation": """
geometry_msgs/Vector3Stamped direction
float32 desired_distance
float32 min_distance
""",
    "moveit_msgs/msg/Grasp": """
string id
trajectory_msgs/JointTrajectory pre_grasp_posture
trajectory_msgs/JointTrajectory grasp_posture
geometry_msgs/PoseStamped grasp_pose
float64 grasp_quality
moveit_msgs/GripperTranslation pre_grasp_approach
moveit_msgs/GripperTranslation post_grasp_retreat
moveit_msgs/GripperTranslation post_place_retreat
float32 max_contact_force
string[] allowed_touch_objects
""",
    "object_recognition_msgs/msg/ObjectType": """
string key
string db
""",
    "moveit_msgs/msg/CollisionObject": """
std_msgs/Header header
geometry_msgs/Pose pose
string id
object_recognition_msgs/ObjectType type
shape_msgs/SolidPrimitive[] primitives
geometry_msgs/Pose[] primitive_poses
shape_msgs/Mesh[] meshes
geometry_msgs/Pose[] mesh_poses
shape_msgs/Plane[] planes
geometry_msgs/Pose[] plane_poses
string[] subframe_names
geometry_msgs/Pose[] subframe_poses
byte ADD=0
byte REMOVE=1
byte APPEND=2
byte MOVE=3
byte operation
""",
    "gpd_ros/msg/GraspConfig": """
geometry_msgs/Point position
geometry_msgs/Vector3 approach
geometry_msgs/Vector3 binormal
geometry_msgs/Vector3 axis
std_msgs/Float32 width
std_msgs/Float32 score
geometry_msgs/Point sample
""",
    "gpd_ros/msg/GraspConfigList": """
std_msgs/Header header
gpd_ros/GraspConfig[] grasps
""",
}

_INTS = {"int8": (-2**7, 2**7 - 1), "uint8": (0, 2**8 - 1), "byte": (0, 255), "octet": (0, 255), "char": (0, 255),
         "int16": (-2**15, 2**15 - 1), "uint16": (0, 2**16 - 1), "int32": (-2**31, 2**31 - 1),
         "uint32": (0, 2**32 - 1), "int64": (-2**63, 2**63 - 1), "uint64": (0, 2**64 - 1)}
_FLOATS = {"float32": np.float32, "float64": np.float64}


@pytest.fixture(scope="module")
def store():
    ts = typesys.get_typestore(typesys.Stores.ROS2_HUMBLE)
    types = {}
    for name, text in MSGS.items():
        types.update(typesys.get_types_from_msg(text, name))
    ts.register(types)
    return ts


def _base(kind: str, value, where: str):
    if kind in ("string", "wstring"):
        if not isinstance(value, str):
            raise TypeError(f"{where}: expected a string, got {value!r}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise TypeError(f"{where}: expected true or false, got {value!r}")
        return value
    if kind in _INTS:
        lo, hi = _INTS[kind]
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise TypeError(f"{where}: expected a {kind}, got {value!r}")
        return value
    if kind in _FLOATS:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise TypeError(f"{where}: expected a finite {kind}, got {value!r}")
        return float(value)
    raise TypeError(f"{where}: unhandled base type {kind}")


def _field(ts, desc, value, where: str):
    kind, arg = desc
    if kind == Nodetype.BASE:
        return _base(arg[0], value, where)
    if kind == Nodetype.NAME:
        return build(ts, arg, value, where)
    sub, count = arg  # ARRAY (count: its length) or SEQUENCE (count: its bound, 0 = none)
    if not isinstance(value, list):
        raise TypeError(f"{where}: expected a list, got {value!r}")
    if kind == Nodetype.ARRAY and len(value) != count:
        raise TypeError(f"{where}: expected {count} values, got {len(value)}")
    if kind == Nodetype.SEQUENCE and count and len(value) > count:
        raise TypeError(f"{where}: at most {count} values, got {len(value)}")
    items = [_field(ts, sub, v, f"{where}[{i}]") for i, v in enumerate(value)]
    if sub[0] == Nodetype.BASE and sub[1][0] in _FLOATS:
        return np.array(items, dtype=_FLOATS[sub[1][0]])
    if sub[0] == Nodetype.BASE and sub[1][0] in _INTS:
        return np.array(items, dtype=np.dtype("uint8" if sub[1][0] in ("byte", "octet", "char") else sub[1][0]))
    return items


def build(ts, typename: str, value, where: str = ""):
    """The rosbags message `typename` of the dict `value`: exactly the .msg's fields, each of its type."""
    where = where or typename
    _, fields = ts.fielddefs[typename]
    names = [f[0] for f in fields]
    if not isinstance(value, dict):
        raise TypeError(f"{where}: expected a {typename} mapping, got {value!r}")
    if set(value) != set(names):
        raise KeyError(f"{where}: unknown {sorted(set(value) - set(names))}, missing {sorted(set(names) - set(value))}")
    return ts.types[typename](**{n: _field(ts, d, value[n], f"{where}.{n}") for n, d in fields})


def _roundtrip(ts, msg, typename: str):
    raw = ts.serialize_cdr(msg, typename)
    back = ts.deserialize_cdr(raw, typename)
    assert ts.serialize_cdr(back, typename) == raw
    return back


def _detect(tmp_path, name: str, *extra: str) -> dict:
    out = tmp_path / name
    args = ["detect", str(FIXTURE), "--json", str(out), *extra]
    for s in SMALL:
        args += ["--set", s]
    assert main(args) == 0
    return json.loads(out.read_text())


@pytest.fixture(scope="module")
def docs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ros_messages")
    return {"mrgpd": _detect(tmp, "d.json", "--pose", "flange"),
            "moveit": _detect(tmp, "m.json", "--format", "moveit", "--world-frame-id", "panda_link0"),
            "gpd": _detect(tmp, "g.json", "--format", "gpd", "--frame", "camera",
                           "--camera-frame-id", "camera_color_optical_frame")}


def test_moveit_output_builds_and_serialises_grasp_messages(store, docs):
    doc = docs["moveit"]
    assert len(doc["grasps"]) == len(doc["grasp_info"]) == len(docs["mrgpd"]["grasps"]) >= 3
    scene_ids = set()
    for co in doc["collision_objects"]:
        msg = _roundtrip(store, build(store, "moveit_msgs/msg/CollisionObject", co), "moveit_msgs/msg/CollisionObject")
        assert msg.header.frame_id == "panda_link0" and msg.operation == 0
        assert [p.type for p in msg.primitives] == [1] and np.all(msg.primitives[0].dimensions > 0)
        scene_ids.add(msg.id)
    for d, info, ours in zip(doc["grasps"], doc["grasp_info"], docs["mrgpd"]["grasps"]):
        msg = _roundtrip(store, build(store, "moveit_msgs/msg/Grasp", d), "moveit_msgs/msg/Grasp")
        stamped = [msg.grasp_pose.header] + [t.direction.header for t in
                                             (msg.pre_grasp_approach, msg.post_grasp_retreat, msg.post_place_retreat)]
        assert {h.frame_id for h in stamped} == {"panda_link0"}
        assert list(msg.allowed_touch_objects) == [f"mrgpd_object_{ours['instance_id']}"]
        assert set(msg.allowed_touch_objects) <= scene_ids  # names a collision object of the scene
        assert info == {"instance_id": ours["instance_id"], "label": ours["label"],
                        "collision_object_id": msg.allowed_touch_objects[0], "depth_tolerant": ours["depth_tolerant"]}
        assert msg.grasp_quality == pytest.approx(ours["score"])
        assert msg.grasp_posture.points[0].positions.sum() == pytest.approx(ours["width"])
        np.testing.assert_allclose([msg.grasp_pose.pose.position.x, msg.grasp_pose.pose.position.y,
                                    msg.grasp_pose.pose.position.z], ours["position"], atol=1e-12)
    assert scene_ids >= {f"mrgpd_object_{o['instance_id']}" for o in doc["objects"]} | {formats.SUPPORT_ID}
    # The converter is strict: a field left out, or one the message does not have, is refused.
    short = {k: v for k, v in doc["grasps"][0].items() if k != "post_place_retreat"}
    with pytest.raises(KeyError, match="post_place_retreat"):
        build(store, "moveit_msgs/msg/Grasp", short)
    with pytest.raises(KeyError, match="instance_id"):
        build(store, "moveit_msgs/msg/Grasp", dict(doc["grasps"][0], instance_id=1))


def test_gpd_output_builds_and_serialises_a_grasp_config_list(store, docs):
    doc = docs["gpd"]
    message = {"header": doc["header"], "grasps": doc["grasps"]}
    msg = _roundtrip(store, build(store, "gpd_ros/msg/GraspConfigList", message), "gpd_ros/msg/GraspConfigList")
    assert msg.header.frame_id == "camera_color_optical_frame" and len(msg.grasps) == len(doc["grasp_info"]) >= 3
    T_camera_world = invert(np.asarray(doc["T_world_camera"]))
    for c, ours in zip(msg.grasps, docs["mrgpd"]["grasps"]):
        R = np.array([[c.approach.x, c.binormal.x, c.axis.x], [c.approach.y, c.binormal.y, c.axis.y],
                      [c.approach.z, c.binormal.z, c.axis.z]])
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        assert c.width.data == pytest.approx(ours["width"], abs=1e-6)  # float32 on the wire
        assert c.score.data == pytest.approx(ours["score"], abs=1e-6)
    # The old shape (lists, plain floats, our instance_id inside) is what a strict converter refuses.
    old = dict(doc["grasps"][0], instance_id=1)
    with pytest.raises(KeyError, match="instance_id"):
        build(store, "gpd_ros/msg/GraspConfig", old)
    with pytest.raises(TypeError, match="width"):
        build(store, "gpd_ros/msg/GraspConfig", dict(doc["grasps"][0], width=0.04))
    # Read back: the same grasps as the mrgpd format, in the camera frame.
    ids = [i["instance_id"] for i in doc["grasp_info"]]
    panda = GripperGeometry.load("panda")
    back = formats.from_gpd(message, panda, "camera", ids)
    ours_camera = T_camera_world @ formats.from_moveit(docs["moveit"]["grasps"], panda, "flange").poses
    np.testing.assert_allclose(back.poses, ours_camera, atol=1e-9)
    assert list(back.instance_ids) == [g["instance_id"] for g in docs["mrgpd"]["grasps"]]


def _urdf_rpy(xyz, rpy) -> np.ndarray:
    return make_transform(Rotation.from_euler("xyz", rpy).as_matrix(), xyz)  # URDF: fixed axes x, y, z


def test_flange_pose_and_pre_grasp_approach_agree_with_the_gripper_file(docs):
    """From the gripper file's numbers alone: the flange in the grasp frame, the finger joints, the
    opening; the approach runs along the grasp's z from the detect JSON's pre-grasp to the pose."""
    hand = yaml.safe_load((ROOT / "configs" / "gripper" / "panda.yaml").read_text())
    T_grasp_flange = _urdf_rpy(hand["flange_xyz"], hand["flange_rpy"])
    approach_distance = docs["moveit"]["config"]["candidates"]["approach_distance"]
    assert approach_distance > 0
    for m, ours in zip(docs["moveit"]["grasps"], docs["mrgpd"]["grasps"]):
        p, q = m["grasp_pose"]["pose"]["position"], m["grasp_pose"]["pose"]["orientation"]
        T_flange = make_transform(Rotation.from_quat([q[k] for k in "xyzw"]).as_matrix(), [p[k] for k in "xyz"])
        T_grasp = T_flange @ invert(T_grasp_flange)
        approach = m["pre_grasp_approach"]
        a = np.array([approach["direction"]["vector"][k] for k in "xyz"])
        np.testing.assert_allclose(a, T_grasp[:3, 2], atol=1e-9)  # the grasp frame's z, in the header's frame
        # the flange's own axes see the approach as the file's rotation does
        np.testing.assert_allclose(T_flange[:3, :3].T @ a, T_grasp_flange[:3, :3].T @ [0, 0, 1], atol=1e-9)
        assert approach["desired_distance"] == approach["min_distance"] == approach_distance
        pre = np.array(ours["pregrasp"]["position"])  # the flange at the pre-grasp (--pose flange)
        np.testing.assert_allclose(pre + approach["desired_distance"] * a, T_flange[:3, 3], atol=1e-9)
        np.testing.assert_allclose(ours["pregrasp"]["quaternion_xyzw"], ours["quaternion_xyzw"], atol=1e-12)
        place = m["post_place_retreat"]
        np.testing.assert_allclose([place["direction"]["vector"][k] for k in "xyz"], -a, atol=1e-12)
        retreat = np.array([m["post_grasp_retreat"]["direction"]["vector"][k] for k in "xyz"])
        assert np.allclose(retreat, [0, 0, 1]) or np.allclose(retreat, -a)
        for posture, opening in ((m["pre_grasp_posture"], hand["max_width"]), (m["grasp_posture"], ours["width"])):
            assert posture["joint_names"] == hand["joint_names"]
            np.testing.assert_allclose(posture["points"][0]["positions"], [opening / 2] * 2, atol=1e-12)
        assert m["max_contact_force"] == hand["finger_force_n"]


def test_collision_object_boxes_hold_their_points_and_the_table_lies_under_them(store):
    rng = np.random.default_rng(0)
    pts = rng.uniform([0.1, -0.05, 0.0], [0.16, 0.02, 0.09], (200, 3))
    objects = [ObjectCloud(7, "mug", pts, None, np.full(200, -1)),
               ObjectCloud(0, "scene", pts, None, np.full(200, -1))]     # id 0: no object of the scene
    tilt = Rotation.from_euler("x", 10, degrees=True).as_matrix()
    n = tilt @ [0, 0, 1.0]
    plane = [*(2 * n), 2 * 0.01]                                          # n . p + 0.01 = 0, scaled by 2
    boxes = formats.collision_objects(objects, plane, "base_link")
    assert [b["id"] for b in boxes] == ["mrgpd_object_7", formats.SUPPORT_ID]
    for b in boxes:
        build(store, "moveit_msgs/msg/CollisionObject", b)
    box, table = boxes
    c = [box["pose"]["position"][k] for k in "xyz"]
    np.testing.assert_allclose(c, (pts.min(0) + pts.max(0)) / 2, atol=1e-12)
    np.testing.assert_allclose(box["primitives"][0]["dimensions"], pts.max(0) - pts.min(0), atol=1e-12)
    q = table["pose"]["orientation"]
    R = Rotation.from_quat([q[k] for k in "xyzw"]).as_matrix()
    np.testing.assert_allclose(R[:, 2], n, atol=1e-9)
    centre = np.array([table["pose"]["position"][k] for k in "xyz"])
    size = np.array(table["primitives"][0]["dimensions"])
    assert size[2] == formats.SUPPORT_THICKNESS
    assert (centre + size[2] / 2 * n) @ n + 0.01 == pytest.approx(0, abs=1e-12)   # top face in the plane
    local = (pts - centre) @ R                                               # every point over the box
    assert np.all(np.abs(local[:, :2]) <= size[:2] / 2 - formats.SUPPORT_MARGIN + 1e-9)
    assert formats.collision_objects(objects[1:], plane, "base_link") == []


@pytest.mark.parametrize("flag,value", [("--world-frame-id", "/world"), ("--camera-frame-id", "my camera"),
                                        ("--world-frame-id", "")])
def test_bad_frame_ids_are_one_line_errors(tmp_path, capsys, flag, value):
    assert main(["detect", str(FIXTURE), "--json", str(tmp_path / "x.json"), flag, value]) == 2
    err = capsys.readouterr().err
    assert flag in err and len(err.strip().splitlines()) == 1


def test_frame_id_keys_are_checked_where_they_are_set(tmp_path):
    cfg = load_config(None, ["output.world_frame_id=panda_link0", "output.camera_frame_id=cam/optical"])
    assert (cfg.output.world_frame_id, cfg.output.camera_frame_id) == ("panda_link0", "cam/optical")
    for bad in ("/world", "a b", "x" * 257, "12:00"):
        with pytest.raises(InputError, match="output.world_frame_id"):
            load_config(None, [f"output.world_frame_id={bad}"])
    (tmp_path / "c.yaml").write_text("output:\n  camera_frame_id: 5\n")
    with pytest.raises(InputError, match="camera_frame_id.*string"):
        load_config(tmp_path / "c.yaml")
