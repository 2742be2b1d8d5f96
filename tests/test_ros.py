"""mrgpd.ros: the ROS 2 node's pure parts (run everywhere) and the node (marked `ros`: `make test-ros`)."""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from mrgpd import io, ros
from mrgpd.errors import InputError

FIXTURE = Path(__file__).parent / "fixtures" / "scene_packed"


def _image(arr: np.ndarray, encoding: str, pad: int = 0):
    h, w = arr.shape[:2]
    row = arr.reshape(h, -1).view(np.uint8)
    data = np.zeros((h, row.shape[1] + pad), np.uint8)
    data[:, :row.shape[1]] = row
    return SimpleNamespace(height=h, width=w, encoding=encoding, step=data.shape[1], data=data.tobytes(),
                           is_bigendian=False)


def test_messages_make_the_same_frame_as_the_scene_folder():
    frame = io.read_scene(FIXTURE)
    depth_mm = np.round(frame.depth_m * 1000).astype(np.uint16)
    bgr = np.ascontiguousarray(frame.color[:, :, ::-1])
    info = SimpleNamespace(width=640, height=480, k=frame.intrinsics.K.reshape(-1).tolist())
    got = ros.frame_from_messages(_image(bgr, "bgr8", pad=8), _image(depth_mm, "16UC1", pad=4), info,
                                  frame.T_world_camera)
    np.testing.assert_array_equal(got.color, frame.color)
    np.testing.assert_allclose(got.depth_m, frame.depth_m, atol=1e-6)
    assert got.intrinsics == frame.intrinsics
    metres = ros.image_to_array(_image(frame.depth_m.astype(np.float32), "32FC1"), "depth")
    np.testing.assert_allclose(metres, frame.depth_m, atol=1e-7)


def test_bad_messages_are_input_errors():
    with pytest.raises(InputError, match="encoding"):
        ros.image_to_array(_image(np.zeros((2, 2, 3), np.uint8), "yuv422"), "color")
    short = _image(np.zeros((4, 4, 3), np.uint8), "rgb8")
    short.data = short.data[:10]
    with pytest.raises(InputError, match="do not hold"):
        ros.image_to_array(short, "color")


def test_node_config_names_the_world_frame():
    assert ros.node_config(None, "panda", "").output.world_frame_id == "world"   # the config's default
    cfg = ros.node_config(None, "robotiq_2f85", "panda_link0")
    assert cfg.output.world_frame_id == "panda_link0" and cfg.gripper == "robotiq_2f85"
    with pytest.raises(InputError, match="world_frame"):
        ros.node_config(None, "panda", "/world")


def test_without_rclpy_the_node_says_so(capsys, monkeypatch):
    monkeypatch.setattr(ros, "ros_available", lambda: False)  # as on a machine without ROS 2
    assert ros.main([]) == 2
    err = capsys.readouterr().err
    assert "rclpy" in err and len(err.strip().splitlines()) == 1


@pytest.mark.ros  # `make test-ros`, in a sourced ROS 2 install; `make test` leaves it out
def test_node_answers_grasp_planning():
    import rclpy  # noqa: F401
    from moveit_msgs.msg import Grasp
    from rosidl_runtime_py.set_message import set_message_fields

    from mrgpd import formats
    from mrgpd.gripper import GripperGeometry
    from mrgpd.types import GraspSet

    # The moveit dicts fill real moveit_msgs/Grasp messages.
    g = GripperGeometry.load("panda")
    d = formats.to_moveit(GraspSet(np.eye(4)[None], [0.03], [0.5], [1]), g, "flange", np.array([0, 0, 1.0]),
                          0.05, 0.1, 60.0)[0]
    msg = Grasp()
    set_message_fields(msg, d)
    assert msg.allowed_touch_objects == ["mrgpd_object_1"] and abs(msg.grasp_pose.pose.position.z + 0.0834) < 1e-9
    assert msg.post_place_retreat.desired_distance == pytest.approx(0.05)
