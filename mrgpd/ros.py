"""A ROS 2 node answering moveit_msgs/srv/GraspPlanning with mrgpd's grasps, when rclpy is importable.

    python -m mrgpd.ros --ros-args -p gripper:=robotiq_2f85 -p world_frame:=base_link \\
        -r color:=/camera/color/image_raw -r depth:=/camera/aligned_depth_to_color/image_raw \\
        -r camera_info:=/camera/color/camera_info

The node keeps the latest colour image, depth image (16UC1 in millimetres, or 32FC1 in metres)
and camera info, looks up T_world_camera in TF (`world_frame` <- the camera info's frame_id),
and on each `plan_grasps` request runs the pipeline and answers the moveit_msgs/Grasp messages
mrgpd.formats.to_moveit makes: `grasp_pose` the flange (or the `pose` parameter's hand frame)
in `world_frame` (the parameter; empty: the config's output.world_frame_id), every direction
in that frame too, the target's collision-object id ('mrgpd_object_<instance id>') in
`allowed_touch_objects`. The request's `target.id`, when not empty, is the class to grasp (a
comma list gives an order).

Nothing here imports ROS at module level: the pure parts (image decoding, the frame) are
tested without a ROS install; the node itself only where rclpy is present.
"""
from __future__ import annotations

import sys

import numpy as np

from .commands.common import parse_targets
from .config import Config, load_config, with_values
from .errors import InputError
from .formats import check_frame_id, resolve_output
from .geometry import CameraIntrinsics, make_transform, quat_xyzw_to_matrix
from .pipeline import GraspPipeline
from .results import output_document
from .types import RGBDFrame


def ros_available() -> bool:
    """True when rclpy and the message packages the node needs import."""
    try:  # lazy: ROS 2 is optional, and present only where its set-up was sourced
        import moveit_msgs.srv  # noqa: F401
        import rclpy  # noqa: F401
        import sensor_msgs.msg  # noqa: F401
    except ImportError:
        return False
    return True


def image_to_array(msg, source: str) -> np.ndarray:
    """A sensor_msgs/Image (anything with height, width, encoding, step, data) to an array:
    (H,W,3) uint8 RGB for rgb8/bgr8/rgba8/bgra8, (H,W) float32 metres for 16UC1 (mm) / 32FC1 (m)."""
    enc = str(msg.encoding).lower()
    kinds = {"rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "rgba8": (np.uint8, 4), "bgra8": (np.uint8, 4),
             "16uc1": (np.uint16, 1), "mono16": (np.uint16, 1), "32fc1": (np.float32, 1)}
    if enc not in kinds:
        raise InputError(f"{source}: unsupported image encoding {msg.encoding!r} (expected one of {', '.join(kinds)})")
    dtype, ch = kinds[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    item = np.dtype(dtype).itemsize
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if h <= 0 or w <= 0 or step < w * ch * item or len(data) < h * step:
        raise InputError(f"{source}: {len(data)} bytes do not hold a {w}x{h} {msg.encoding} image with step {step}")
    rows = data[:h * step].reshape(h, step)[:, :w * ch * item]
    big = bool(getattr(msg, "is_bigendian", False))
    arr = rows.copy().view(np.dtype(dtype).newbyteorder(">" if big else "<")).reshape(h, w, ch).astype(dtype)
    if ch == 1:
        depth = arr[:, :, 0].astype(np.float32)
        depth = depth / 1000.0 if dtype == np.uint16 else np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0)
        return depth
    rgb = arr[:, :, :3]
    return np.ascontiguousarray(rgb[:, :, ::-1] if enc.startswith("bgr") else rgb)


def frame_from_messages(color, depth, info, T_world_camera: np.ndarray) -> RGBDFrame:
    """An RGBDFrame from sensor_msgs Image (colour), Image (depth, registered to the colour) and
    CameraInfo (`k`, the row-major 3x3 intrinsics)."""
    rgb = image_to_array(color, "color")
    depth_m = image_to_array(depth, "depth")
    if rgb.ndim != 3 or depth_m.ndim != 2:
        raise InputError("color/depth: expected a colour image and a one-channel depth image")
    if rgb.shape[:2] != depth_m.shape:
        raise InputError(f"depth: {depth_m.shape[1]}x{depth_m.shape[0]} differs from the colour image "
                         f"{rgb.shape[1]}x{rgb.shape[0]}; register the depth to the colour camera")
    if not np.any(depth_m > 0):
        raise InputError("depth: the image holds no readings")
    k = np.asarray(info.k, dtype=np.float64).reshape(3, 3)
    intr = CameraIntrinsics.from_dict({"width": int(info.width), "height": int(info.height), "fx": k[0, 0],
                                       "fy": k[1, 1], "cx": k[0, 2], "cy": k[1, 2]}, "camera_info")
    if (intr.width, intr.height) != (depth_m.shape[1], depth_m.shape[0]):
        raise InputError(f"camera_info: {intr.width}x{intr.height} does not match the images")
    return RGBDFrame(rgb, depth_m, intr, np.asarray(T_world_camera, dtype=np.float64))


def node_config(config: str | None, gripper: str, world_frame: str | None) -> Config:
    """The node's config: the file `config` (None: the defaults) with the gripper `gripper` and,
    where `world_frame` is not empty, that TF frame as output.world_frame_id (the frame_id of
    every grasp pose and direction the node answers); a bad frame name is an InputError."""
    cfg = load_config(config or None, [f"gripper={gripper}"])
    if world_frame:
        cfg = with_values(cfg, {"output.world_frame_id": check_frame_id(world_frame, "parameter world_frame")},
                          "parameter world_frame")
    return cfg


def transform_to_matrix(t) -> np.ndarray:
    """geometry_msgs/Transform (translation, rotation xyzw) to (4,4)."""
    q = np.array([t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w], dtype=np.float64)
    return make_transform(quat_xyzw_to_matrix(q), np.array([t.translation.x, t.translation.y, t.translation.z]))


def main(argv: list[str] | None = None) -> int:
    """Run the node (needs rclpy, moveit_msgs, sensor_msgs, tf2_ros, rosidl_runtime_py)."""
    if not ros_available():
        print("mrgpd.ros: rclpy (with moveit_msgs and sensor_msgs) is not importable; source your ROS 2 "
              "set-up first, or call the HTTP service (mrgpd serve) instead", file=sys.stderr)
        return 2
    # lazy: ROS 2 (checked above)
    import rclpy
    from moveit_msgs.msg import Grasp, MoveItErrorCodes
    from moveit_msgs.srv import GraspPlanning
    from rclpy.node import Node
    from rosidl_runtime_py.set_message import set_message_fields
    from sensor_msgs.msg import CameraInfo, Image
    from tf2_ros import Buffer, TransformListener

    class GraspPlanningNode(Node):
        def __init__(self) -> None:
            super().__init__("mrgpd")
            config = self.declare_parameter("config", "").value
            gripper = self.declare_parameter("gripper", "panda").value
            world_frame = self.declare_parameter("world_frame", "").value
            self.pose = self.declare_parameter("pose", "flange").value
            self.cfg = node_config(config, gripper, world_frame)
            self.world_frame = self.cfg.output.world_frame_id
            self.pipeline = GraspPipeline(self.cfg)
            self.tf = Buffer()
            self.tf_listener = TransformListener(self.tf, self)
            self.latest: dict = {}
            for topic, kind in (("color", Image), ("depth", Image), ("camera_info", CameraInfo)):
                self.create_subscription(kind, topic, lambda m, t=topic: self.latest.__setitem__(t, m), 1)
            self.create_service(GraspPlanning, "plan_grasps", self.plan)

        def plan(self, request, response):
            response.error_code.val = MoveItErrorCodes.FAILURE
            if not all(k in self.latest for k in ("color", "depth", "camera_info")):
                self.get_logger().warn("plan_grasps: no colour, depth and camera info received yet")
                return response
            info = self.latest["camera_info"]
            try:
                tf = self.tf.lookup_transform(self.world_frame, info.header.frame_id, rclpy.time.Time())
                frame = frame_from_messages(self.latest["color"], self.latest["depth"], info,
                                            transform_to_matrix(tf.transform))
                target = parse_targets(request.target.id) if request.target.id else None
                pose, frame_out = resolve_output("moveit", self.pose, "world")
                result = self.pipeline.run(frame, target)
                doc = output_document(result, frame.T_world_camera, frame_out, False, "moveit", pose,
                                      self.pipeline.gripper, self.cfg)
            except Exception as e:  # keep serving; say what failed
                self.get_logger().error(f"plan_grasps: {type(e).__name__}: {e}")
                return response
            grasps = []
            for d in doc["grasps"]:  # exactly moveit_msgs/Grasp's fields, frame ids already world_frame's
                msg = Grasp()
                set_message_fields(msg, d)
                grasps.append(msg)
            response.grasps = grasps
            response.error_code.val = MoveItErrorCodes.SUCCESS
            return response

    rclpy.init(args=argv)
    node = GraspPlanningNode()
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
